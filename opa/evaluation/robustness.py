"""`opa eval robustness`: how much perception error a method tolerates.

The harness run on noised ground-truth scene graphs, one noise level at a time: every level of
the grid (product of the position, rotation and drop-rate lists) is an `opa eval adaptation` run
with gt poses whose `EvalConfig.pose_noise` makes `harness.prepare` noise the scene graphs (the
model: `opa.evaluation.noise`). Metrics are always
against ground truth. The zero level is no noise at all: the very scenes of `opa eval adaptation
--poses gt`, so it reproduces its numbers exactly. Each level is its own results file
(`<json stem>.levels/<level>.json`, resumable like any results file; its identity records the
noise), and the summary `--json` holds `rows` (see `rows_of`).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Dict, List, Sequence, Tuple

import numpy as np

from opa.evaluation.config import NOISE_KEYS, EvalConfig, budget_key

FORMAT = 1


@dataclass(frozen=True)
class NoiseLevel:
    pos_mm: float
    rot_deg: float
    drop_rate: float

    @property
    def zero(self) -> bool:
        return self.pos_mm == 0 and self.rot_deg == 0 and self.drop_rate == 0

    def label(self) -> str:
        return f"pos{self.pos_mm:g}mm_rot{self.rot_deg:g}deg_drop{self.drop_rate:g}"

    def as_tuple(self) -> Tuple[float, float, float]:
        return (float(self.pos_mm), float(self.rot_deg), float(self.drop_rate))


def parse_levels(text: str, flag: str, hi: float, unit: str) -> Tuple[float, ...]:
    """A comma-separated list of noise values in [0, hi] (ValueError naming `flag`)."""
    from opa.evaluation.config import parse_number_list

    return parse_number_list(text, flag, lambda v: 0 <= v <= hi, f"in [0, {hi:g}] {unit}", "0,5,10")


def grid(pos_mm: Sequence[float], rot_deg: Sequence[float], drop: Sequence[float]) -> List[NoiseLevel]:
    return [NoiseLevel(p, r, d) for p in pos_mm for r in rot_deg for d in drop]


def level_config(base: EvalConfig, level: NoiseLevel) -> EvalConfig:
    return replace(base, pose_noise=None if level.zero else level.as_tuple())


def level_path(json_path: Path, level: NoiseLevel) -> Path:
    json_path = Path(json_path)
    return json_path.parent / f"{json_path.stem}.levels" / f"{level.label()}.json"


def rows_of(doc: dict, level: NoiseLevel) -> List[dict]:
    """The summary rows of one level's results file: per method and budget, the new scenes'
    preference_success and combined (position + rotation) loss, means over scenes x trials; n
    scenes counted; failed cells (skipped in the means) counted too."""
    from opa.evaluation.report import combined_loss

    rows = []
    failed = doc.get("failed") or {}
    for m, by_budget in doc["results"].items():
        for b, r in by_budget.items():
            s = r["new"]["preference_success"]
            comb = combined_loss(doc, m, b, kinds=("new",))
            rows.append({"method": m, "budget": float(b), "noise_pos_mm": level.pos_mm, "noise_rot_deg": level.rot_deg,
                         "drop_rate": level.drop_rate, "preference_success": s["mean"],
                         "combined_loss": None if comb is None else comb[0], "n": int(s["n"]),
                         "failed": sum(1 for k in failed if k.split("|")[0] == m and k.split("|")[1] == b)})
    return rows


def run_robustness(base: EvalConfig, levels: List[NoiseLevel], json_path: Path, *, progress: bool = True,
                   log=print, backend=None) -> dict:
    """Every level of the grid, each a plain `harness.run` of `level_config` (resuming finished
    cells; on `backend`, as `opa eval adaptation`: local worker processes by default, or Ray), then
    the summary document."""
    from opa.evaluation.harness import run

    json_path = Path(json_path)
    rows, files = [], {}
    for lv in levels:
        path = level_path(json_path, lv)
        log(f"noise level {lv.label()}: {path}")
        run(level_config(base, lv), path, progress=progress, log=log, backend=backend)
        rows += rows_of(json.loads(path.read_text()), lv)
        files[lv.label()] = str(path)
    config = dict(base.to_dict(), noise_pos_mm=sorted({lv.pos_mm for lv in levels}),
                  noise_rot_deg=sorted({lv.rot_deg for lv in levels}), drop_rate=sorted({lv.drop_rate for lv in levels}))
    return {"format": FORMAT, "kind": "robustness", "config": config, "rows": rows, "levels": files}


def markdown(summary: dict) -> str:
    cfg = summary["config"]
    lines = [f"## Perception-noise robustness, {cfg['task']}", "",
             f"{cfg['scenes']} new scenes, {cfg['trials']} trial(s), seed {cfg['seed']}, clock `{cfg['clock']}`; noise on "
             "the ground-truth scene graphs (per-axis std; drop: probability an object is missing); means over new "
             "scenes x trials, metrics against ground truth.", "",
             "| method | budget (s) | pos. noise (mm) | rot. noise (deg) | drop rate | success (new) | combined loss (new) "
             "| n | failed cells |", "|---|---|---|---|---|---|---|---|---|"]
    for r in summary["rows"]:
        s = "–" if r["preference_success"] is None else f"{r['preference_success']:.2f}"
        c = "–" if r["combined_loss"] is None else f"{r['combined_loss']:.3f}"
        lines.append(f"| {r['method']} | {budget_key(r['budget'])} | {r['noise_pos_mm']:g} | {r['noise_rot_deg']:g} | "
                     f"{r['drop_rate']:g} | {s} | {c} | {r['n']} | {r['failed']} |")
    return "\n".join(lines) + "\n"


def plot(summary: dict, path: Path) -> None:
    """preference_success and combined loss against the noise level (grid order), one line per
    method and budget."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = summary["rows"]
    levels = list(dict.fromkeys((r["noise_pos_mm"], r["noise_rot_deg"], r["drop_rate"]) for r in rows))
    series: Dict[Tuple[str, float], dict] = {}
    for r in rows:
        series.setdefault((r["method"], r["budget"]), {})[(r["noise_pos_mm"], r["noise_rot_deg"], r["drop_rate"])] = r
    fig, axes = plt.subplots(1, 2, figsize=(max(8.0, 0.6 * len(levels) + 5), 3.8))
    x = np.arange(len(levels))
    for (m, b), by in series.items():
        for ax, key in zip(axes, ("preference_success", "combined_loss")):
            y = [by[lv][key] if lv in by and by[lv][key] is not None else np.nan for lv in levels]
            ax.plot(x, y, marker="o", label=f"{m} {budget_key(b)} s")
    for ax, ylabel in zip(axes, ("preference success (new scenes)", "position + rotation loss (new scenes)")):
        ax.set_xticks(x, [f"{p:g}/{r:g}/{d:g}" for p, r, d in levels], rotation=60, fontsize=7)
        ax.set_xlabel("noise: position mm / rotation deg / drop rate")
        ax.set_ylabel(ylabel)
    axes[0].set_ylim(-0.05, 1.05)
    axes[1].set_ylim(bottom=0)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)


__all__ = ["NOISE_KEYS", "NoiseLevel", "grid", "level_config", "level_path", "markdown", "parse_levels", "plot",
           "rows_of", "run_robustness"]
