"""Plain-text tables of `opa eval perception` results (also pasted into docs/perception.md)."""
from __future__ import annotations

COLUMNS = (
    ("detection_rate", "det", "{:.1%}"),
    ("translation_mm_median", "t med mm", "{:.2f}"),
    ("translation_mm_p90", "t p90 mm", "{:.2f}"),
    ("rotation_deg_median", "r med deg", "{:.2f}"),
    ("rotation_deg_p90", "r p90 deg", "{:.2f}"),
    ("add_success_rate", "ADD(-S)", "{:.1%}"),
    ("marker_only_translation_mm_median", "mk t mm", "{:.2f}"),
    ("marker_only_rotation_deg_median", "mk r deg", "{:.2f}"),
    ("icp_accept_rate", "ICP ok", "{:.0%}"),
)


def _fmt(v, f):
    return "-" if v is None else f.format(v)


def _rows(summary: dict):
    rows = [("overall", summary["overall"])] + list(summary["per_object"].items())
    head = "| object | " + " | ".join(c[1] for c in COLUMNS) + " |"
    sep = "|" + "---|" * (len(COLUMNS) + 1)
    lines = [head, sep]
    for name, s in rows:
        lines.append(f"| {name} | " + " | ".join(_fmt(s.get(k), f) for k, _, f in COLUMNS) + " |")
    return lines


def eval_table(out: dict) -> str:
    o = out["overall"]
    lines = [f"## {out['task']}  seeds {out['seed']}..{out['seed'] + out['n'] - 1}  cameras {out['cameras']}",
             f"frame (all cameras, render excluded): median {o['frame_ms_median']:.1f} ms wall, "
             f"{o.get('frame_cpu_ms_median', float('nan')):.1f} ms CPU; stages (wall) "
             + ", ".join(f"{k} {v:.1f}" for k, v in out.get("timings_ms_median", {}).items()),
             "", "robot at rest:", ""] + _rows(out)
    if "occluded" in out:
        oc = out["occluded"]["overall"]
        lines += ["", f"arm reaching over the objects: object-frames with no visible marker {oc['hidden_frames']}; "
                      f"of those seen earlier {oc['hidden_seen_before']}, kept as tracked {oc['hidden_tracked']}; "
                      f"never seen (so missing) {oc['hidden_never_seen']}", ""] + _rows(out["occluded"])
    return "\n".join(lines)
