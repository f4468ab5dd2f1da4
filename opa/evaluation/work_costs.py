"""Measure the work-clock unit costs (`WORK_COST_S`) of every method on this machine (`opa eval calibrate`).

Runs each method's adaptation in the training scene of a task (ground truth) with the work clock and
returns, per unit, the smallest CPU time per unit over the repeats (the least disturbed by other
processes on a shared machine) next to the constant in the code.
"""
from __future__ import annotations

from typing import Callable, Dict, Sequence


def measure_work_costs(task: str, methods: Sequence[str], budget_s: float = 3.0, repeats: int = 3, steps: int = 30,
                       checkpoint: str = "opa_3d", log: Callable[[str], None] = print) -> Dict[str, dict]:
    """{method: {unit: {"measured_s", "in_code_s"}}}; `log` gets one JSON line per method."""
    import json

    import torch

    torch.set_num_threads(1)
    from opa.evaluation.config import EvalConfig
    from opa.evaluation.harness import _make_method, prepare
    from policies.baselines import Budget

    cfg = EvalConfig(task=task, methods=tuple(methods), budgets=(budget_s,), scenes=0, trials=1, steps=steps,
                     checkpoint=checkpoint)
    work = prepare(cfg, None, log=lambda *_: None)
    out: Dict[str, dict] = {}
    for m in methods:
        best: dict = {}
        for r in range(repeats):
            meth = _make_method(m, r, work)
            b = Budget(budget_s, "work")
            meth.adapt(work.scenes[0].planning, work.perturbations[0][: meth.n_perturbations], b)
            for k, v in b.measured_cost_s().items():
                best[k] = min(best.get(k, float("inf")), v)
        out[m] = {k: {"measured_s": v, "in_code_s": type(meth).WORK_COST_S.get(k)} for k, v in best.items()}
        log(f"{m} {json.dumps(out[m])}")
    return out
