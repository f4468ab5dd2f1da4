"""The results file: finished cells (raw, per scene) + the aggregated table, written atomically.

    {"format": 2, "config": <EvalConfig.identity()>, "run": <last run's full config>,
     "scenes": <how the new scenes were chosen: kept / rejected (infeasible) labels>,
     "cells": {"<method>|<budget>|<trial>": {"scenes": [...], "adapt": {...}}},
     "results": {method: {budget: {"original"|"new": {metric: {"mean", "std", "n"}}}}},
     "failed": {"<method>|<budget>|<trial>": "<error>"}, "wall_time_s": ...}

Failed cells (a method that raised or returned NaN, `harness.run_cell`) are kept in "cells" with
`"failed": true`, the error and no scenes: the aggregates skip them (n says how many scenes
count) and "failed" lists them. Resuming does not run them again (the same seed fails the same
way); `opa eval adaptation --retry-failed` removes them first (`forget_failed_cells`), and
`--rerun METHODS` every cell of those methods with what the file records of them
(`forget_method_cells`: after their code or settings changed, the other methods' cells kept).

metric: `opa.evaluation.metrics.METRICS` (preference_success, position_loss_m, rotation_loss_rad,
rotation_at_closest_rad, rotation_loss_half_angle_rad, collision_rate, goal_reached_rate).

Resuming: a file whose "config" differs from this run's identity is refused (ValueError, file
untouched), and so is a file of the old protocol (format 1); cells already in the file are skipped.
So is a file whose cells were computed on other scenes (`ResultsFile.adopt_scenes`: the kept
labels and the digest of the scenes' contents, `scenes.layouts_sha256`, which a change of a task's
scene rules changes while its labels stay).
The identity records files by content (the checkpoint's and the dataset's sha256, see
`config.normalised_identity`), not by path, and the methods by what decides their numbers: an
outside method by its code (`plugins.method_identities`), a built-in one by its settings (work
costs, hyperparameters, OPA's adaptation config: `plugins.builtin_method_settings`), compared for
the methods of the run only. Every write goes to a temporary file that then replaces
the old one, so an interrupted run never leaves a half-written file.

Concurrent runs: a run holds an exclusive `fcntl` lock on the sidecar `<json>.lock` from before it
reads the file until it has written its last cell. A second run on the same file is refused at
once (ValueError naming the file and the holder's pid), never merged: two runs of one
configuration would compute the same cells twice, and of two configurations one would be refused
anyway. The lock goes with the process (also on kill -9), so a stale `.lock` file never blocks.
"""
from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Dict, Iterable, List, Optional

import numpy as np

from opa.evaluation.config import EvalConfig, budget_key, cell_key
from opa.evaluation.metrics import per_scene_values

FORMAT = 2


def dataset_sha256(source: str) -> Optional[str]:
    """sha256 of a perturbation dataset given as a path (absolute, or relative to the cwd or the
    repository); None for "kinematic"."""
    from checkpoints.download import sha256_file
    from opa.evaluation.perturbations import REPO

    if source == "kinematic":
        return None
    p = Path(source)
    if not p.is_file() and (REPO / p).is_file():
        p = REPO / p
    return sha256_file(p)


def lock_path(path: Path) -> Path:
    path = Path(path)
    return path.with_name(path.name + ".lock")


@contextmanager
def results_lock(path: Path):
    """Hold the exclusive lock of results file `path` (sidecar `<path>.lock`) or refuse at once."""
    import fcntl

    lp = lock_path(path)
    lp.parent.mkdir(parents=True, exist_ok=True)
    while True:
        fd = os.open(lp, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = os.read(fd, 64).decode(errors="replace").strip() or "?"
            finally:
                os.close(fd)
            raise ValueError(f"--json {path}: another run (pid {holder}) is writing this results file (lock {lp}); "
                             "wait for it to finish, or choose another --json. Nothing was changed") from None
        # the holder before us may have removed the lock file after we opened it: lock the current one
        try:
            same = os.fstat(fd).st_ino == os.stat(lp).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        yield lp
    finally:
        try:
            os.unlink(lp)
        except FileNotFoundError:
            pass
        os.close(fd)


_PER_METHOD = ("plugins", "method_settings")  # identity keys holding one entry per method


class ResultsFile:
    def __init__(self, path: Path, config: EvalConfig, identity: Optional[dict] = None) -> None:
        """identity: what decides the numbers (default `config.identity()`; the harness passes the
        normalised one, with files replaced by their sha256)."""
        self.path = Path(path)
        self.config = config
        self.identity = json.loads(json.dumps(identity if identity is not None else config.identity()))
        self.cells: Dict[str, dict] = {}
        self.wall_time_s = 0.0
        self.scenes: Optional[dict] = None  # SceneSetReport.to_dict() of the run
        if self.path.exists():
            self._load()

    def _load(self) -> None:
        try:
            doc = json.loads(self.path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"--json {self.path}: exists but is not a readable results file ({exc}); "
                             "move it away or choose another --json") from exc
        if isinstance(doc, dict) and doc.get("format") == 1:
            raise ValueError(f"--json {self.path} holds results of the old evaluation protocol (format 1: narrow new scenes, "
                             f"metrics on kinematic plans); this run is format {FORMAT} (paper-scale feasible scenes, "
                             "executed-feasible metrics, one rule set for every method). Nothing was overwritten: "
                             "choose another --json or move the old file away")
        if not isinstance(doc, dict) or doc.get("format") != FORMAT or "config" not in doc:
            raise ValueError(f"--json {self.path}: exists but is not a results file of `opa eval adaptation` "
                             f"(format {FORMAT}); move it away or choose another --json")
        mine = self.identity
        stored = {k: dict(doc["config"].get(k) or {}) for k in _PER_METHOD}
        theirs = self._comparable(dict(doc["config"]), doc.get("cells", {}))
        if theirs != json.loads(json.dumps(mine)):
            diff = sorted(k for k in set(mine) | set(theirs) if json.dumps(mine.get(k)) != json.dumps(theirs.get(k)))
            raise ValueError(f"--json {self.path} holds results of another configuration (differs in {diff}: file "
                             f"{ {k: theirs.get(k) for k in diff} } vs this run { {k: mine.get(k) for k in diff} }); "
                             "nothing was overwritten. Use the same options to resume, or another --json"
                             + ("; a method whose code or settings changed: --rerun NAMES computes its cells again"
                                if any(k in _PER_METHOD for k in diff) else ""))
        for k in _PER_METHOD:  # keep what identifies the methods of earlier runs resumed into this file
            if stored[k]:
                self.identity[k] = {**stored[k], **mine.get(k, {})}
        self.cells = dict(doc.get("cells", {}))
        self.scenes = doc.get("scenes")
        self.wall_time_s = float(doc.get("wall_time_s", 0.0))

    def _comparable(self, theirs: dict, cells: dict) -> dict:
        """The stored identity, made comparable with this run's: a dataset recorded by path (files of
        before content hashing) by the sha256 of that file now, no preference by the task's default;
        the checkpoint only when the file holds OPA cells (it decides no other method's numbers, so a
        file of baseline cells adopts this run's checkpoint)."""
        p = theirs.get("perturbations")
        if isinstance(p, str) and p.endswith(".h5") and isinstance(self.identity.get("perturbations"), dict):
            theirs["perturbations"] = {"dataset_sha256": dataset_sha256(p)}
        if not any(k.startswith("opa|") for k in cells) and "checkpoint" in self.identity:
            theirs["checkpoint"] = self.identity["checkpoint"]
        elif isinstance(theirs.get("checkpoint"), str) and isinstance(self.identity.get("checkpoint"), dict):
            theirs["checkpoint"] = {"unverified": theirs["checkpoint"]}  # OPA cells of weights known by name only
        # outside methods' code (plugins.method_identities) and built-in methods' settings
        # (plugins.builtin_method_settings): only this run's methods are compared (their cells would
        # be reused); others' cells stay in the file untouched, new ones are added. A method the file
        # records nothing of (no cells yet, or settings recorded only since issue 11) adopts this run's.
        for key in _PER_METHOD:
            mine_k, theirs_k = self.identity.get(key) or {}, theirs.pop(key, None) or {}
            if mine_k:
                theirs[key] = {k: theirs_k.get(k, v) for k, v in mine_k.items()}
        if theirs.get("preference") is None:  # recorded before defaults were made explicit
            from opa.evaluation.config import task_default_preference

            theirs["preference"] = task_default_preference(theirs.get("task", self.config.task)).to_dict()
        return json.loads(json.dumps(theirs))

    def adopt_scenes(self, report: Optional[dict]) -> None:
        """Record the scenes this run built (`SceneSetReport.to_dict()`). ValueError, the file untouched,
        when the file's cells were computed on other scenes: other kept labels, or another
        `layouts_sha256` (the task's scene rules changed since). Files of before the digest was
        recorded are compared by their labels only, and get the digest with this run's cells."""
        stored = self.scenes or {}
        if self.cells and report is not None and stored:
            diff = [k for k in ("kept", "layouts_sha256") if k in stored and k in report and stored[k] != report[k]]
            if diff:
                what = {k: (stored[k], report[k]) if k == "kept" else (stored[k][:12], report[k][:12]) for k in diff}
                raise ValueError(f"--json {self.path}: its {len(self.cells)} cell(s) were computed on other scenes than "
                                 f"this run builds (differ in {diff}: file vs this run {what}); the task's scene rules "
                                 "or the feasibility check changed since it was written. Nothing was overwritten: "
                                 "choose another --json, or move the file away to compute every cell on these scenes")
        self.scenes = report

    def done(self, method: str, budget: float, trial: int) -> bool:
        return cell_key(method, budget, trial) in self.cells

    def add(self, record: dict) -> None:
        self.cells[cell_key(record["method"], record["budget"], record["trial"])] = record

    def aggregate(self) -> dict:
        """The table of every cell in the file (this run's methods and budgets first, then those of
        earlier runs resumed into it), over this run's trials."""
        methods = list(dict.fromkeys([*self.config.methods, *(c["method"] for c in self.cells.values())]))
        budgets = list(dict.fromkeys([*map(float, self.config.budgets), *(float(c["budget"]) for c in self.cells.values())]))
        return aggregate(self.cells.values(), methods, sorted(budgets), self.config.trials)

    def failed(self) -> Dict[str, str]:
        """{cell key: error} of the cells whose method failed (`harness.run_cell`)."""
        return failed_cells(self.cells)

    def save(self) -> None:
        doc = {"format": FORMAT, "config": self.identity, "run": self.config.to_dict(),
               "scenes": self.scenes, "results": self.aggregate(), "failed": self.failed(),
               "wall_time_s": self.wall_time_s, "cells": dict(sorted(self.cells.items()))}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        try:
            tmp.write_text(json.dumps(doc, indent=1, sort_keys=False))
            os.replace(tmp, self.path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise


def failed_cells(cells: Dict[str, dict]) -> Dict[str, str]:
    """{cell key: error text} of the failed cells (they hold no scenes: every table skips them)."""
    return {k: c.get("error", "?") for k, c in sorted(cells.items()) if c.get("failed")}


def _edit_cells(path: Path, edit) -> int:
    """Apply `edit(doc) -> removed count` to results file `path` under its lock and write it back
    atomically when it removed anything; returns the count. A missing file: 0."""
    path = Path(path)
    if not path.exists():
        return 0
    with results_lock(path):
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"--json {path}: exists but is not a readable results file ({exc})") from exc
        if not isinstance(doc, dict) or not isinstance(doc.get("cells", {}), dict):
            raise ValueError(f"--json {path}: exists but is not a results file of `opa eval adaptation`")
        n = edit(doc)
        if n:
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            tmp.write_text(json.dumps(doc, indent=1))
            os.replace(tmp, path)
    return n


def forget_failed_cells(path: Path) -> int:
    """Remove the failed cells from results file `path` (`--retry-failed`), under its lock, so the
    next run computes them again; returns how many. A missing file: 0."""
    def edit(doc: dict) -> int:
        cells = doc.get("cells", {})
        bad = [k for k, c in cells.items() if isinstance(c, dict) and c.get("failed")]
        for k in bad:
            del cells[k]
        if bad:
            doc["failed"] = {}
        return len(bad)

    return _edit_cells(path, edit)


def forget_method_cells(path: Path, methods: Iterable[str]) -> List[str]:
    """Remove every cell of `methods` from results file `path` (`--rerun`), with what the file
    records of those methods (a built-in's settings, a plug-in's code identity), under its lock,
    so the next run computes them again with the code of now; the other methods' cells stay. All
    of a method's cells go, whatever their budget, so a file never holds one method's cells of two
    codes. Returns the keys of the cells removed (a missing file: none)."""
    methods, removed = set(methods), []

    def edit(doc: dict) -> int:
        cells = doc.get("cells", {})
        removed.extend(k for k, c in cells.items() if isinstance(c, dict) and c.get("method") in methods)
        for k in removed:
            del cells[k]
        config = doc.get("config") if isinstance(doc.get("config"), dict) else {}
        recorded = 0  # entries of these methods in the identity (settings, plug-in code)
        for key in _PER_METHOD:
            per_method = config.get(key)
            for m in methods & set(per_method if isinstance(per_method, dict) else ()):
                del per_method[m]
                recorded += 1
        doc["failed"] = {k: v for k, v in (doc.get("failed") or {}).items() if k not in removed}
        for m in methods:
            (doc.get("results") or {}).pop(m, None)
        return len(removed) + recorded  # > 0: the file changed

    _edit_cells(path, edit)
    return removed


def _stats(values) -> dict:
    v = np.asarray(list(values), dtype=float)
    if v.size == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std()), "n": int(v.size)}


def scene_records(cells: Iterable[dict], method: str, budget: float, trials: int, kind: str) -> List[dict]:
    """Per-scene records of the requested cells, in (trial, scene) order."""
    bk = budget_key(budget)
    chosen = sorted((c for c in cells if c["method"] == method and budget_key(c["budget"]) == bk and c["trial"] < trials),
                    key=lambda c: c["trial"])
    return [s for c in chosen for s in c["scenes"] if s["kind"] == kind]


def scene_values(cells: Iterable[dict], method: str, budget: float, trials: int, kind: str) -> Dict[str, list]:
    """Per-scene metric values of the requested cells, in (trial, scene) order."""
    return per_scene_values(scene_records(cells, method, budget, trials, kind))


def aggregate(cells: Iterable[dict], methods, budgets, trials: int) -> dict:
    cells = list(cells)
    out: dict = {}
    for m in methods:
        out[m] = {}
        for b in budgets:
            out[m][budget_key(b)] = {
                kind: {k: _stats(v) for k, v in scene_values(cells, m, b, trials, kind).items()}
                for kind in ("original", "new")
            }
    return out
