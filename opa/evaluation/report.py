"""Markdown table and the two figures of the paper (Fig. 5: original vs new; Fig. 6: loss vs time)."""
from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from opa.evaluation.config import UNNAMED_HAND_MODEL
from opa.evaluation.results import scene_records

LABELS = {"online_star": "Online*", "online": "Online", "opa": "OPA (ours)", "unified": "Unified", "ferl": "FERL"}
PAPER_ORDER = ("online_star", "online", "opa", "unified", "ferl")


def _ordered(methods) -> List[str]:
    return [m for m in PAPER_ORDER if m in methods] + [m for m in methods if m not in PAPER_ORDER]


def _fmt(s: dict) -> str:
    return "–" if not s or s.get("n", 0) == 0 else f"{s['mean']:.3f} ± {s['std']:.3f}"


def _pair(r: dict, metric: str, rate: bool = False) -> str:
    f = _fmt_rate if rate else _fmt
    return f"{f(r['original'][metric])} / {f(r['new'][metric])}"


HAND_TEXT = {"hull": "the gripper's collision hulls as well as the spheres on its axis",
             "spheres": "three spheres on the gripper's axis only, the protocol's hand before issue 11's twenty-second round"}


def _hand(run: dict) -> str:
    """The hand a file was scored with (one that names none: the spheres)."""
    return run.get("hand_model") or UNNAMED_HAND_MODEL


def markdown_table(doc: dict, title: str = "") -> str:
    res = doc["results"]
    run = doc.get("run", {})
    sc = doc.get("scenes") or {}
    lines = [f"## {title}" if title else "", ""]
    lines.append(f"task `{run.get('task')}`, poses `{run.get('poses')}`, scene set `{run.get('scene_set', 'random')}` "
                 f"({run.get('scenes')} new scenes; {len(sc.get('rejected', []))} infeasible ones replaced), "
                 f"{run.get('trials')} trial(s), seed {run.get('seed')}, clock `{run.get('clock')}`"
                 + (f", fixture clearance `{run['fixture_clearance']}` (plans that touch a fixture or distractor lifted clear of it)"
                    if run.get("fixture_clearance", "none") != "none" else "")
                 + f", hand model `{_hand(run)}` ({HAND_TEXT.get(_hand(run), 'unknown to this version')})" + "; "
                 "original / new scenes, mean ± std over trials x scenes (n in the JSON); metrics on each "
                 "method's executed-feasible plan.")
    lines.append("")
    lines.append("| method | budget (s) | success | pos. loss (m) | rot. loss (rad) | rot. at closest (rad) | "
                 "half-angle rot. (rad) | combined (new) | collision | goal reached |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|")
    for m in _ordered(res):
        for b, r in res[m].items():
            comb = combined_loss(doc, m, b, kinds=("new",))
            lines.append(f"| {LABELS.get(m, m)} | {b} | {_pair(r, 'preference_success', True)} | "
                         f"{_pair(r, 'position_loss_m')} | {_pair(r, 'rotation_loss_rad')} | "
                         f"{_fmt(r['new']['rotation_at_closest_rad'])} | {_fmt(r['new']['rotation_loss_half_angle_rad'])} | "
                         f"{'–' if comb is None else f'{comb[0]:.3f}'} | {_pair(r, 'collision_rate', True)} | "
                         f"{_pair(r, 'goal_reached_rate', True)} |")
    causes = [(m, b, miss_causes(doc, m, b)) for m in _ordered(res) for b in res[m]]
    if any(by for _, _, (_, by) in causes):  # only when some plan missed
        lines += ["", "New-scene misses by cause (the first that applies: collision, with the object hit first and "
                  "the part that hit it; goal not reached; preference not met):", "",
                  "| method | budget (s) | misses / plans | causes |", "|---|---|---|---|"]
        for m, b, (n, by) in causes:
            cause = ", ".join(f"{k} {v}" for k, v in by.most_common()) or "–"
            lines.append(f"| {LABELS.get(m, m)} | {b} | {sum(by.values())} / {n} | {cause} |")
    failed = doc.get("failed") or {}
    if failed:  # their scenes are not in the means above (n in the JSON says how many are)
        lines += ["", f"{len(failed)} failed cell(s), left out of the means (rerun with `--retry-failed`):"]
        lines += [f"- `{k}`: {err}" for k, err in failed.items()]
    return "\n".join(lines).strip() + "\n"


def _fmt_rate(s: dict) -> str:
    return "–" if not s or s.get("n", 0) == 0 else f"{s['mean']:.2f}"


def plot_generalisation(doc: dict, path: Path) -> None:
    """Fig. 5 style: per method, position and rotation loss, original vs new; one panel per budget."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = doc["results"]
    methods = _ordered(res)
    budgets = list(next(iter(res.values())).keys())
    fig, axes = plt.subplots(1, len(budgets), figsize=(5.5 * len(budgets), 3.6), squeeze=False)
    bars = (("original", "position_loss_m", "Original position loss (m)", "#f4c7c7"),
            ("new", "position_loss_m", "New position loss (m)", "#e06666"),
            ("original", "rotation_loss_rad", "Original rotation loss (rad)", "#c9daf8"),
            ("new", "rotation_loss_rad", "New rotation loss (rad)", "#6d9eeb"))
    x = np.arange(len(methods))
    w = 0.2
    for ax, b in zip(axes[0], budgets):
        for i, (kind, met, label, color) in enumerate(bars):
            mean = [res[m][b][kind][met]["mean"] or 0.0 for m in methods]  # None: not applicable
            std = [res[m][b][kind][met]["std"] or 0.0 for m in methods]
            ax.bar(x + (i - 1.5) * w, mean, w, yerr=std, color=color, edgecolor="black", linewidth=0.5,
                   capsize=2, label=label)
        ax.set_xticks(x, [LABELS.get(m, m) for m in methods])
        ax.set_ylabel("Loss")
        ax.set_title(f"adaptation budget {b} s")
        ax.set_ylim(bottom=0)
    axes[0][0].legend(fontsize=7, ncol=2, loc="upper left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def miss_cause(record: dict) -> Optional[str]:
    """Why a scored plan is not a `preference_success` (None: it is). A collision comes first, as
    "<object> (<part>)" ("carried" or "gripper"; "?" in files written before parts were recorded)."""
    if record["preference_success"]:
        return None
    if record["collided"]:
        return f"{record.get('collision_object')} ({record.get('collision_part') or '?'})"
    return "goal not reached" if not record["goal_reached"] else "preference not met"


def _records(doc: dict, method: str, budget: str, kind: str) -> List[dict]:
    """The scene records of a results document's cells of one method, budget and kind, up to its run's trials."""
    trials = doc.get("run", {}).get("trials", 10 ** 9)
    return scene_records(doc["cells"].values(), method, float(budget), trials, kind)


def miss_causes(doc: dict, method: str, budget: str) -> Tuple[int, Counter]:
    """(new-scene plans, their misses counted by `miss_cause`) of one method and budget."""
    records = _records(doc, method, budget, "new")
    return len(records), Counter(c for c in map(miss_cause, records) if c is not None)


def combined_loss(doc: dict, method: str, budget: str, kinds=("original", "new")) -> Optional[tuple]:
    """Mean and std over the scenes of `kinds` of position + rotation loss (`metrics.combined`)."""
    from opa.evaluation.metrics import combined

    vals = [combined(r) for kind in kinds for r in _records(doc, method, budget, kind)]
    return (float(np.mean(vals)), float(np.std(vals))) if vals else None


def plot_loss_vs_time(doc: dict, path: Path) -> None:
    """Fig. 6 style: combined position + rotation loss against the adaptation budget, per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = doc["results"]
    methods = _ordered(res)
    budgets = list(next(iter(res.values())).keys())
    colors = ["#f4c7c7", "#e06666", "#c9daf8", "#6d9eeb", "#1c4587", "#999999", "#666666"]
    fig, ax = plt.subplots(figsize=(max(5.0, 1.3 * len(budgets) + 2), 3.4))
    x = np.arange(len(budgets))
    w = 0.8 / max(len(methods), 1)
    for i, m in enumerate(methods):
        stats = [combined_loss(doc, m, b) or (0.0, 0.0) for b in budgets]
        ax.bar(x + (i - (len(methods) - 1) / 2) * w, [s[0] for s in stats], w, yerr=[s[1] for s in stats],
               color=colors[i % len(colors)], edgecolor="black", linewidth=0.5, capsize=2, label=LABELS.get(m, m))
    ax.set_xticks(x, budgets)
    ax.set_xlabel("Adaptation time (s)")
    ax.set_ylabel("Position + rotation loss")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=7, ncol=len(methods), loc="upper right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def write_outputs(doc: dict, json_path: Path, plots_dir: Optional[Path], markdown_path: Optional[Path],
                  title: str = "") -> Dict[str, str]:
    out = {}
    md = markdown_path or Path(json_path).with_suffix(".md")
    md.parent.mkdir(parents=True, exist_ok=True)
    md.write_text(markdown_table(doc, title))
    out["markdown"] = str(md)
    if plots_dir is not None:
        out["plots"] = write_plots(doc, Path(plots_dir))
    return out


def write_plots(doc: dict, folder: Path) -> List[str]:
    """Fig. 5 and Fig. 6 style plots of one results document into `folder`; their paths."""
    paths = [folder / "generalization.png", folder / "loss_vs_time.png"]
    plot_generalisation(doc, paths[0])
    plot_loss_vs_time(doc, paths[1])
    return [str(p) for p in paths]
