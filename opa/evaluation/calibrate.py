"""Measure the work-clock unit costs (`WORK_COST_S`) of every method on this machine.

    .venv/bin/python -m opa.evaluation.calibrate [--budget 3] [--repeats 3] [--methods ...]

Runs each method's adaptation in the training scene of OPA-CanInspection-v1 (ground truth) with the
work clock and prints, per unit, the smallest CPU time per unit over the repeats (the least
disturbed by other processes on a shared machine) next to the constant in the code.
"""
from __future__ import annotations

import argparse
import json


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="OPA-CanInspection-v1")
    ap.add_argument("--methods", default="online_star,online,ferl,unified,opa")
    ap.add_argument("--budget", type=float, default=3.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--checkpoint", default="opa_3d")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from opa.evaluation.config import EvalConfig, parse_methods
    from opa.evaluation.harness import _make_method, prepare
    from policies.baselines import Budget

    methods = parse_methods(args.methods)
    cfg = EvalConfig(task=args.task, methods=methods, budgets=(args.budget,), scenes=0, trials=1, steps=args.steps,
                     checkpoint=args.checkpoint)
    work = prepare(cfg, None, log=lambda *_: None)
    out = {}
    for m in methods:
        best: dict = {}
        for r in range(args.repeats):
            meth = _make_method(m, r, work)
            b = Budget(args.budget, "work")
            meth.adapt(work.scenes[0].planning, work.perturbations[0][: meth.n_perturbations], b)
            for k, v in b.measured_cost_s().items():
                best[k] = min(best.get(k, float("inf")), v)
        out[m] = {k: {"measured_s": v, "in_code_s": type(meth).WORK_COST_S.get(k)} for k, v in best.items()}
        print(m, json.dumps(out[m]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
