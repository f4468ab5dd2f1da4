"""`opa eval seeds`: one protocol's results over several run seeds, per task, method and budget.

A run seed draws the new scenes, the corrections and the methods' seeds, so one seed's table is
one sample of a method's success; a claim such as "at least 0.8 on every task" is about the
spread over seeds. The files of each seed are merged as `opa eval report` merges them (the same
protocol, the same scenes, no cell twice); across seeds every protocol field but the seed must
agree (ValueError naming both files and the fields). Per row (a method and its poses) and budget:
the new-scene successes of every seed, pooled and per seed, the lowest seed, the seeds below
`goal`, the mean combined loss and the misses by first cause (`report.miss_cause`).
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Dict, List, Sequence, Tuple

from opa.evaluation.merge import PROTOCOL_KEYS, Merged, _protocol, check_same_protocol, merge
from opa.evaluation.metrics import combined
from opa.evaluation.report import LABELS, _hand, _ordered, _records, miss_cause

ACROSS = ("seed",)  # what may differ between the files of one spread
SPREAD_KEYS = tuple(k for k in PROTOCOL_KEYS if k not in ACROSS)


@dataclass
class SeedRow:
    """One method (and poses) at one budget over the seeds: per seed (successes, plans, mean combined loss)."""

    label: str
    budget: str
    per_seed: Dict[int, Tuple[int, int, float]] = field(default_factory=dict)
    causes: Counter = field(default_factory=Counter)

    def rate(self, seed: int) -> float:
        ok, n, _ = self.per_seed[seed]
        return ok / n if n else float("nan")

    def pooled(self) -> Tuple[int, int]:
        return sum(v[0] for v in self.per_seed.values()), sum(v[1] for v in self.per_seed.values())

    def lowest(self) -> int:
        """The seed with the lowest success rate (the smaller seed on a tie)."""
        return min(sorted(self.per_seed), key=self.rate)

    def below(self, goal: float) -> List[int]:
        return [s for s in sorted(self.per_seed) if self.rate(s) < goal]

    def to_dict(self, goal: float) -> dict:
        ok, n = self.pooled()
        return {"method": self.label, "budget_s": float(self.budget), "seeds": sorted(self.per_seed),
                "successes": ok, "plans": n, "success_rate": ok / n if n else None,
                "per_seed": {str(s): {"successes": v[0], "plans": v[1], "combined_loss": v[2]}
                             for s, v in sorted(self.per_seed.items())},
                "lowest_seed": self.lowest(), "lowest_rate": self.rate(self.lowest()),
                "seeds_below_goal": self.below(goal), "misses_by_cause": dict(self.causes.most_common())}


@dataclass
class SeedSpread:
    """One task's rows over the seeds, and the protocol they share (seed left out)."""

    task: str
    protocol: dict
    rows: List[SeedRow]
    sources: Dict[int, List[str]]  # seed -> files


def _by_seed(files: Sequence[Tuple[str, dict]]) -> Dict[int, List[Tuple[str, dict]]]:
    out: Dict[int, List[Tuple[str, dict]]] = {}
    for path, doc in files:
        out.setdefault(int(doc["config"].get("seed", 0)), []).append((path, doc))
    return dict(sorted(out.items()))


def _check_spread(task: str, seen: Dict[str, Tuple[str, dict]], path: str, doc: dict) -> None:
    """ValueError unless `doc` has the protocol of the first file of `task` seen, the seed aside."""
    if task not in seen:
        seen[task] = (path, doc)
        return
    ref_path, ref = seen[task]
    check_same_protocol(task, path, doc, ref_path, ref, SPREAD_KEYS, "opa eval seeds",
                        "only the run seed may differ between the files of one spread")


def spread(files: Sequence[Tuple[str, dict]]) -> List[SeedSpread]:
    """One `SeedSpread` per task, in the order first met; every file checked before anything is counted."""
    seen: Dict[str, Tuple[str, dict]] = {}
    merged: Dict[int, List[Merged]] = {}
    for seed, group in _by_seed(files).items():
        for path, doc in group:
            _check_spread(doc["config"].get("task"), seen, path, doc)
        merged[seed] = merge(group)  # within a seed: `opa eval report`'s checks
    out = []
    for task, (_, ref) in seen.items():
        rows: Dict[Tuple[str, str], SeedRow] = {}
        sources: Dict[int, List[str]] = {}
        for seed, ms in merged.items():
            for m in (m for m in ms if m.task == task):
                sources[seed] = sorted({f for fs in m.sources.values() for f in fs})
                res = m.doc["results"]
                for label in _ordered(res):
                    for budget in res[label]:
                        records = _records(m.doc, label, budget, "new")
                        if not records:
                            continue
                        row = rows.setdefault((label, budget), SeedRow(label, budget))
                        ok = sum(bool(r["preference_success"]) for r in records)
                        row.per_seed[seed] = (ok, len(records), sum(map(combined, records)) / len(records))
                        row.causes.update(c for c in map(miss_cause, records) if c is not None)
        proto = {k: v for k, v in _protocol(ref).items() if k in SPREAD_KEYS}
        out.append(SeedSpread(task, proto, list(rows.values()), sources))
    return out


def _seed_list(seeds: List[int]) -> str:
    return ", ".join(map(str, seeds)) if seeds else "none"


def markdown(spreads: List[SeedSpread], goal: float) -> str:
    parts = []
    for sp in spreads:
        seeds = sorted(sp.sources)
        p = sp.protocol
        parts += [f"## {sp.task} over run seeds {_seed_list(seeds)}", "",
                  f"{p.get('scenes')} new scenes per seed, scene set `{p.get('scene_set')}`, clock `{p.get('clock')}`, "
                  f"fixture clearance `{p.get('fixture_clearance')}`, hand model `{_hand(p)}`; new-scene "
                  f"`preference_success` per seed (successes / plans), pooled over the seeds; goal {goal:g}.", "",
                  "| method | budget (s) | seeds | success (pooled) | lowest seed | seeds below goal | "
                  "combined loss (mean over seeds) | misses by cause |", "|---|---|---|---|---|---|---|---|"]
        for row in sp.rows:
            ok, n = row.pooled()
            low = row.lowest()
            below = row.below(goal)
            comb = sum(v[2] for v in row.per_seed.values()) / len(row.per_seed)
            cause = ", ".join(f"{k} {v}" for k, v in row.causes.most_common()) or "–"
            parts.append(f"| {LABELS.get(row.label, row.label)} | {row.budget} | {len(row.per_seed)} | "
                         f"{ok} / {n} = {ok / n:.2f} | {low}: {row.rate(low):.2f} | {len(below)} ({_seed_list(below)}) | "
                         f"{comb:.3f} | {cause} |")
        parts += ["", "Per seed (successes / plans):", "",
                  "| method | budget (s) | " + " | ".join(map(str, seeds)) + " |",
                  "|---|---|" + "---|" * len(seeds)]
        for row in sp.rows:
            cells = [f"{row.per_seed[s][0]} / {row.per_seed[s][1]}" if s in row.per_seed else "–" for s in seeds]
            parts.append(f"| {LABELS.get(row.label, row.label)} | {row.budget} | " + " | ".join(cells) + " |")
        parts.append("")
    return "\n".join(parts).strip() + "\n"


def to_json(spreads: List[SeedSpread], goal: float) -> dict:
    return {"kind": "seed_spread", "goal": goal,
            "tasks": {sp.task: {"protocol": sp.protocol, "seeds": sorted(sp.sources),
                                "sources": {str(s): f for s, f in sorted(sp.sources.items())},
                                "rows": [r.to_dict(goal) for r in sp.rows]} for sp in spreads}}
