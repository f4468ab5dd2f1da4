"""ManiSkill3 task suite for Object Preference Adaptation (docs/tasks.md).

Importing the package registers OPA-CanInspection-v1, OPA-ScanItem-v1 and OPA-CupLowTable-v1 with
gymnasium; the simulator itself is imported only when an env is made.
"""
from opa_tasks.registration import TASKS, register_lazy

register_lazy()

__all__ = ["TASKS"]
