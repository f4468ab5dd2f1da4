"""The results file: finished cells (raw, per scene) + the aggregated table, written atomically.

    {"format": 1, "config": <EvalConfig.identity()>, "run": <last run's full config>,
     "cells": {"<method>|<budget>|<trial>": {"scenes": [...], "adapt": {...}}},
     "results": {method: {budget: {"original"|"new": {metric: {"mean", "std", "n"}}}}},
     "wall_time_s": ...}

Resuming: a file whose "config" differs from this run's identity is refused (ValueError, file
untouched); cells already in the file are skipped. Every write goes to a temporary file that then
replaces the old one, so an interrupted run never leaves a half-written file.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Dict, Iterable, Optional

import numpy as np

from opa.evaluation.config import EvalConfig, budget_key, cell_key

FORMAT = 1


class ResultsFile:
    def __init__(self, path: Path, config: EvalConfig) -> None:
        self.path = Path(path)
        self.config = config
        self.cells: Dict[str, dict] = {}
        self.wall_time_s = 0.0
        if self.path.exists():
            self._load()

    def _load(self) -> None:
        try:
            doc = json.loads(self.path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"--json {self.path}: exists but is not a readable results file ({exc}); "
                             "move it away or choose another --json") from exc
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
        self.wall_time_s = float(doc.get("wall_time_s", 0.0))

    def done(self, method: str, budget: float, trial: int) -> bool:
        return cell_key(method, budget, trial) in self.cells

    def add(self, record: dict) -> None:
        self.cells[cell_key(record["method"], record["budget"], record["trial"])] = record

    def aggregate(self) -> dict:
        return aggregate(self.cells.values(), self.config.methods, self.config.budgets, self.config.trials)

    def save(self) -> None:
        doc = {"format": FORMAT, "config": self.config.identity(), "run": self.config.to_dict(),
               "results": self.aggregate(), "wall_time_s": self.wall_time_s,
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


def scene_values(cells: Iterable[dict], method: str, budget: float, trials: int, kind: str) -> Dict[str, list]:
    """Per-scene metric values of the requested cells, in (trial, scene) order."""
    vals = {"position_loss_m": [], "rotation_loss_rad": [], "goal_reached_rate": []}
    bk = budget_key(budget)
    chosen = sorted((c for c in cells if c["method"] == method and budget_key(c["budget"]) == bk and c["trial"] < trials),
                    key=lambda c: c["trial"])
    for c in chosen:
        for s in c["scenes"]:
            if s["kind"] != kind:
                continue
            vals["position_loss_m"].append(s["position_loss_m"])
            vals["rotation_loss_rad"].append(s["rotation_loss_rad"])
            vals["goal_reached_rate"].append(1.0 if s["goal_reached"] else 0.0)
    return vals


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
