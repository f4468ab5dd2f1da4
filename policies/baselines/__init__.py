"""Adaptation methods compared by `opa eval adaptation`: one module each, one interface (`base.py`).

`make_method(name, seed, preference)` builds one; `METHODS` lists the built-in names the CLI accepts
(outside methods are loaded by `opa.evaluation.plugins` and checked with `contract_problems`).
"""
from __future__ import annotations

import importlib
from typing import Optional

from opa_tasks.preference import Preference
from policies.baselines.base import AdaptationMethod, AdaptReport, Budget, PlanningScene, contract_problems

# name -> "module:Class"; imported on demand so listing methods stays cheap
_REGISTRY = {
    "opa": "policies.baselines.opa_method:OPAMethod",
    "online_star": "policies.baselines.online:OnlineStar",
    "online": "policies.baselines.online:Online",
    "unified": "policies.baselines.unified:Unified",
    "ferl": "policies.baselines.ferl:FERL",
}
METHODS = tuple(_REGISTRY)


def method_class(name: str) -> type:
    if name not in _REGISTRY:
        raise ValueError(f"unknown method {name!r}; allowed: {list(METHODS)}")
    mod, cls = _REGISTRY[name].split(":")
    return getattr(importlib.import_module(mod), cls)


def make_method(name: str, seed: int = 0, preference: Optional[Preference] = None, **kwargs) -> AdaptationMethod:
    return method_class(name)(seed=seed, preference=preference, **kwargs)


__all__ = ["AdaptationMethod", "AdaptReport", "Budget", "PlanningScene", "METHODS", "contract_problems", "make_method",
           "method_class"]
