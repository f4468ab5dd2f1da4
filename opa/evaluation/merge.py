"""`opa eval report`: results files of one protocol merged into one table per task (a leaderboard).

Files are grouped by task. Within a task every file must share the protocol — what decides the
scenes, corrections and scoring: `PROTOCOL_KEYS` of the stored identity — or the merge is refused
(ValueError naming both files and the fields that differ): numbers of different scenes or rules
are not comparable. What may differ between files is the pipeline under test: the methods, the
poses (gt, perception, an outside estimator, a robustness noise level), the OPA checkpoint, and
the outside methods' code. A row is a method and, when not plain gt, its poses ("online @
mypkg.perception:Est"); the same row at the same budget and trial in two files is refused too
(two answers to one question). Failed cells are carried over and listed under the table.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

from opa.evaluation.config import UNNAMED_HAND_MODEL, canonical_json, cell_key

PROTOCOL_KEYS = ("protocol", "task", "scenes", "seed", "preference", "clock", "perturbations", "steps", "scene_set",
                 "fixture_clearance", "clearance_rule", "hand_model")
# what a run's identity means when it leaves a key out (files from before the option keep their
# identity): no clearance (whose rule is then none), and the spheres, the hand before
# `EvalConfig.hand_model`'s default became the hull; `_protocol` gives a lift file without a rule rule 1
PROTOCOL_DEFAULTS = {"fixture_clearance": "none", "clearance_rule": None, "hand_model": UNNAMED_HAND_MODEL}


@dataclass
class Merged:
    """One task's merged results: a document `report.markdown_table` and the plots accept."""

    task: str
    doc: dict
    sources: Dict[str, List[str]]  # row label -> files


def _read(path: Path, who: str) -> dict:
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{who}: {path} is not a readable JSON file ({exc})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{who}: {path} is not a results file (expected a JSON object)")
    return doc


def is_perturbation_record(path, doc: dict) -> bool:
    """A run's record of its corrections (`perturbations.save_perturbations`, `<stem>_<task>.perturbations.json`
    beside the results file): what a glob over a runs folder also picks up."""
    return str(path).endswith(".perturbations.json") and set(doc) == {"source", "trials"}


def load_results(paths: Sequence[str], who: str = "opa eval report", skipped: Optional[List[str]] = None
                 ) -> List[Tuple[str, dict]]:
    """(path, results document) of every file, each once (by resolved path: a `--task all`
    combined file and its per-task files may both be given); a combined file and an `opa eval
    robustness` summary stand for the results files they list. A run's perturbation record is
    left out (appended to `skipped` when given). ValueError for anything else, naming `who`."""
    from opa.evaluation.results import FORMAT

    out, seen = [], set()

    def add(p):
        key = Path(p).resolve()
        if key in seen:
            return
        seen.add(key)
        doc = _read(Path(p), who)
        if doc.get("kind") == "combined":
            for t in doc.get("tasks", {}).values():
                add(t["json"])
            return
        if doc.get("kind") == "robustness":
            for level in doc.get("levels", {}).values():
                add(level)
            return
        if is_perturbation_record(p, doc):
            if skipped is not None:
                skipped.append(str(p))
            return
        if doc.get("format") != FORMAT or "config" not in doc or "cells" not in doc:
            raise ValueError(f"{who}: {p} is not a results file of `opa eval adaptation` (format {FORMAT} with "
                             f"'config' and 'cells'; got format {doc.get('format')!r})")
        out.append((str(p), doc))

    for p in paths:
        add(p)
    if not out:
        raise ValueError(f"{who}: give at least one results file")
    return out


def row_label(method: str, identity: dict, run: dict) -> str:
    """The table row of `method` in a file: the method, plus its poses unless plain gt."""
    poses = run.get("poses", identity.get("poses", "gt"))
    noise = identity.get("pose_noise")
    suffix = ""
    if poses != "gt":
        suffix = f" @ {poses}"
    if noise:
        suffix += " @ gt+noise " + "/".join(f"{noise[k]:g}" for k in ("noise_pos_mm", "noise_rot_deg", "drop_rate"))
    return method + suffix


def _protocol(doc: dict) -> dict:
    """The protocol part of a results file's stored identity (`PROTOCOL_KEYS`, defaults filled in)."""
    proto = {k: doc["config"].get(k, PROTOCOL_DEFAULTS.get(k)) for k in PROTOCOL_KEYS}
    if proto["fixture_clearance"] != "none" and proto["clearance_rule"] is None:
        proto["clearance_rule"] = 1  # written before the rule was versioned (`config.CLEARANCE_RULE`)
    return proto


def check_same_protocol(task: str, path: str, doc: dict, ref_path: str, ref: dict, keys: Sequence[str], who: str,
                        rule: str) -> None:
    """ValueError naming both files and the fields of `keys` in which their protocols differ (`rule`: why they must not)."""
    mine, theirs = _protocol(doc), _protocol(ref)
    diff = [k for k in keys if canonical_json(mine[k]) != canonical_json(theirs[k])]
    if diff:
        raise ValueError(f"{who}: {path} and {ref_path} are results of different protocols of {task} "
                         f"(differ in {diff}: { {k: mine[k] for k in diff} } vs { {k: theirs[k] for k in diff} }); "
                         f"{rule}. Nothing was written")


def merge(files: List[Tuple[str, dict]]) -> List[Merged]:
    """One `Merged` per task, in the order first met (ValueError: another protocol, a duplicate cell)."""
    from opa.evaluation.results import aggregate, failed_cells

    by_task: Dict[str, List[Tuple[str, dict]]] = {}
    for path, doc in files:
        by_task.setdefault(doc["config"].get("task"), []).append((path, doc))
    out = []
    for task, group in by_task.items():
        ref_path, ref = group[0]
        proto = _protocol(ref)
        cells: Dict[str, dict] = {}
        origin: Dict[str, str] = {}
        sources: Dict[str, List[str]] = {}
        budgets, trials = set(), 1
        for path, doc in group:
            check_same_protocol(task, path, doc, ref_path, ref, PROTOCOL_KEYS, "opa eval report",
                                "only runs of the same protocol are comparable")
            ours, theirs = ((d.get("scenes") or {}).get("layouts_sha256") for d in (doc, ref))
            if ours and theirs and ours != theirs:
                raise ValueError(f"opa eval report: {path} and {ref_path} were computed on different scenes of {task} "
                                 f"(layouts_sha256 {ours[:12]} vs {theirs[:12]}: the task's scene rules changed between "
                                 "the two runs); only runs on the same scenes are comparable. Nothing was written")
            run = doc.get("run", {})
            trials = max(trials, int(run.get("trials", 1)))
            for key, c in doc["cells"].items():
                label = row_label(c["method"], doc["config"], run)
                new_key = cell_key(label, float(c["budget"]), int(c["trial"]))
                if new_key in cells:
                    raise ValueError(f"opa eval report: cell {new_key} is in both {origin[new_key]} and {path}; merge "
                                     "files of different methods or pipelines (or different trials), not the same run twice. "
                                     "Nothing was written")
                cells[new_key] = dict(c, method=label)
                origin[new_key] = path
                budgets.add(float(c["budget"]))
                sources.setdefault(label, [])
                if path not in sources[label]:
                    sources[label].append(path)
        labels = list(sources)
        ref_run = ref.get("run", {})
        doc = {"config": proto, "cells": cells, "scenes": ref.get("scenes"), "failed": failed_cells(cells),
               "run": {"task": task, "poses": "per row", "scene_set": proto.get("scene_set", "random"),
                       "scenes": proto.get("scenes"), "trials": trials, "seed": proto.get("seed"),
                       "clock": proto.get("clock"), "steps": proto.get("steps"),
                       "fixture_clearance": proto.get("fixture_clearance"), "hand_model": proto.get("hand_model"),
                       "checkpoint": ref_run.get("checkpoint")},
               "results": aggregate(cells.values(), labels, sorted(budgets), trials), "sources": sources}
        out.append(Merged(task, doc, sources))
    return out


def markdown(merged: List[Merged]) -> str:
    from opa.evaluation.report import markdown_table

    parts = []
    for m in merged:
        parts.append(markdown_table(m.doc, f"{m.task} (merged)"))
        parts.append("\nrows from: " + "; ".join(f"`{label}`: {', '.join(files)}" for label, files in m.sources.items())
                     + "\n")
    return "\n".join(parts)


def write_merged(merged: List[Merged], markdown_path: Path, plots_dir: Optional[Path]) -> Dict[str, object]:
    from opa.evaluation.report import write_plots

    markdown_path.parent.mkdir(parents=True, exist_ok=True)
    markdown_path.write_text(markdown(merged))
    out: Dict[str, object] = {"markdown": str(markdown_path)}
    if plots_dir is not None:
        out["plots"] = [p for m in merged for p in write_plots(m.doc, Path(plots_dir) / m.task)]
    return out
