"""The results file: finished cells (raw, per scene) + the aggregated table, written atomically.

    {"format": 2, "config": <EvalConfig.identity()>, "run": <last run's full config>,
     "scenes": <how the new scenes were chosen: kept / rejected (infeasible) labels>,
     "cells": {"<method>|<budget>|<trial>": {"scenes": [...], "adapt": {...}}},
     "results": {method: {budget: {"original"|"new": {metric: {"mean", "std", "n"}}}}},
     "wall_time_s": ...}

metric: `opa.evaluation.metrics.METRICS` (preference_success, position_loss_m, rotation_loss_rad,
rotation_at_closest_rad, rotation_loss_half_angle_rad, collision_rate, goal_reached_rate).

Resuming: a file whose "config" differs from this run's identity is refused (ValueError, file
untouched), and so is a file of the old protocol (format 1); cells already in the file are skipped. Every write goes to a temporary file that then
replaces the old one, so an interrupted run never leaves a half-written file.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Dict, Iterable, List, Optional

import numpy as np

from opa.evaluation.config import EvalConfig, budget_key, cell_key
from opa.evaluation.metrics import per_scene_values

FORMAT = 2


class ResultsFile:
    def __init__(self, path: Path, config: EvalConfig) -> None:
        self.path = Path(path)
        self.config = config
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
        mine = self.config.identity()
        theirs = doc["config"]
        if theirs != json.loads(json.dumps(mine)):
            diff = sorted(k for k in set(mine) | set(theirs) if json.dumps(mine.get(k)) != json.dumps(theirs.get(k)))
            raise ValueError(f"--json {self.path} holds results of another configuration (differs in {diff}: file "
                             f"{ {k: theirs.get(k) for k in diff} } vs this run { {k: mine.get(k) for k in diff} }); "
                             "nothing was overwritten. Use the same options to resume, or another --json")
        self.cells = dict(doc.get("cells", {}))
        self.scenes = doc.get("scenes")
        self.wall_time_s = float(doc.get("wall_time_s", 0.0))

    def done(self, method: str, budget: float, trial: int) -> bool:
        return cell_key(method, budget, trial) in self.cells

    def add(self, record: dict) -> None:
        self.cells[cell_key(record["method"], record["budget"], record["trial"])] = record

    def aggregate(self) -> dict:
        return aggregate(self.cells.values(), self.config.methods, self.config.budgets, self.config.trials)

    def save(self) -> None:
        doc = {"format": FORMAT, "config": self.config.identity(), "run": self.config.to_dict(),
               "scenes": self.scenes, "results": self.aggregate(), "wall_time_s": self.wall_time_s,
               "cells": dict(sorted(self.cells.items()))}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(doc, indent=1, sort_keys=False))
        os.replace(tmp, self.path)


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
