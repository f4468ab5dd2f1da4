"""ManiSkill3 task suite for Object Preference Adaptation (docs/tasks.md).

Importing the package registers OPA-CanInspection-v1, OPA-ScanItem-v1 and OPA-CupLowTable-v1 with
gymnasium (and with ManiSkill's registry once that is imported); the simulator itself is imported
only when an env is made. ManiSkill's command-line tools, which never import this package, get the
ids through the start-up hook the package installs (opa_tasks/_gym_hook.py, docs/tasks.md).

The front door (opa_tasks/api.py): `make(task, **kw)`, `task_class(task)`, `shipped_dataset(task)`,
`parse_preference(task, text)`.
"""
from opa_tasks.api import make, parse_preference, shipped_dataset, task_class
from opa_tasks.registration import TASKS, register_lazy

register_lazy()

__all__ = ["TASKS", "make", "task_class", "shipped_dataset", "parse_preference"]
