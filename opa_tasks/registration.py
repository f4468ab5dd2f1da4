"""Task registration that keeps `import opa_tasks` cheap (docs/tasks.md, "ManiSkill's tools").

`import opa_tasks` registers every task id with gymnasium (and, once it is imported, with ManiSkill's
own registry) through lazy entries, so `gym.make("OPA-...")`, `gym.make_vec("OPA-...")` and
`mani_skill.utils.registration.make("OPA-...")` work right away, while ManiSkill, SAPIEN and torch
are only imported when an env is made (the `opa` CLI stays fast). A task module registers itself
for real with `@register_task(...)`, which replaces the lazy entries by ManiSkill's own.

From a plain shell (ManiSkill's replay tool, demo_random_action) nothing imports this package:
the installed start-up hook (opa_tasks/_gym_hook.py, run by a .pth file setup.py installs) does,
as soon as gymnasium is imported.
"""
from __future__ import annotations

import importlib
from functools import partial
from typing import Dict, Tuple

# task id -> (module, max_episode_steps). A new task adds one line here (see CONTRIBUTING.md).
TASKS: Dict[str, Tuple[str, int]] = {
    "OPA-CanInspection-v1": ("opa_tasks.can_inspection", 200),
    "OPA-ScanItem-v1": ("opa_tasks.scan_item", 200),
    "OPA-CupLowTable-v1": ("opa_tasks.cup_low_table", 200),
}


def check_task(task_id: str) -> str:
    """`task_id` if it is a registered OPA task, else a ValueError listing the known ones."""
    if task_id not in TASKS:
        raise ValueError(f"unknown task {task_id!r}; known tasks: {sorted(TASKS)}")
    return task_id


def load_task_module(task_id: str):
    return importlib.import_module(TASKS[check_task(task_id)][0])


def _lazy_make(task_id: str, **kwargs):
    load_task_module(task_id)  # its @register_task replaces the lazy entries by ManiSkill's own
    from mani_skill.utils.registration import make

    return make(task_id, **kwargs)


def _lazy_make_vec(task_id: str, **kwargs):
    load_task_module(task_id)
    from mani_skill.utils.registration import make_vec

    return make_vec(task_id, **kwargs)


def _gym_spec_kwargs(task_id: str) -> dict:
    from gymnasium.envs.registration import WrapperSpec

    steps = TASKS[task_id][1]
    return dict(
        max_episode_steps=steps,
        disable_env_checker=True,
        additional_wrappers=(
            WrapperSpec("MSTimeLimit", "mani_skill.utils.registration:TimeLimitWrapper", {"max_episode_steps": steps}),
        ),
    )


def register_lazy() -> None:
    """Register every task id without importing the simulator (what `import opa_tasks` does).

    The gymnasium entries have the same shape as ManiSkill's `register_env` makes (entry point,
    vector entry point, MSTimeLimit wrapper), so `gym.make`, `gym.make_vec` and
    `gym.make_vec(..., vectorization_mode=...)` behave the same before and after the first env is
    made; ManiSkill's own registry (`mani_skill.utils.registration.make`) gets lazy entries as soon
    as it is imported. Also the ``gymnasium.envs`` entry point (pyproject.toml) for gymnasium
    versions that still load plugins. Idempotent."""
    from gymnasium.envs.registration import register, registry

    for task_id in TASKS:
        if task_id in registry:
            continue
        register(task_id, entry_point=partial(_lazy_make, task_id), vector_entry_point=partial(_lazy_make_vec, task_id),
                 **_gym_spec_kwargs(task_id))
    from opa_tasks._gym_hook import when_imported

    when_imported("mani_skill.utils.registration", _add_lazy_maniskill_specs)


def _add_lazy_maniskill_specs(ms_registration) -> None:
    """Lazy entries in ManiSkill's REGISTERED_ENVS: the first `make` / `.cls` imports the task module,
    whose real registration then replaces the entry."""

    class LazyEnvSpec(ms_registration.EnvSpec):
        def __init__(self, uid: str):
            super().__init__(uid, None, max_episode_steps=TASKS[uid][1])

        @property
        def cls(self):
            return self._real().cls

        @cls.setter
        def cls(self, value):  # EnvSpec.__init__ assigns it; the real class comes from the module
            pass

        def _real(self):
            load_task_module(self.uid)
            real = ms_registration.REGISTERED_ENVS[self.uid]
            if isinstance(real, LazyEnvSpec):
                raise RuntimeError(f"importing {TASKS[self.uid][0]} did not register {self.uid}")
            return real

        def make(self, **kwargs):
            return self._real().make(**kwargs)

    for task_id in TASKS:
        if task_id not in ms_registration.REGISTERED_ENVS:
            ms_registration.REGISTERED_ENVS[task_id] = LazyEnvSpec(task_id)
    _LAZY_SPEC_TYPES.append(LazyEnvSpec)


_LAZY_SPEC_TYPES: list = []


# task id -> env class, filled by `register_task` when a task module is imported
_CLASSES: Dict[str, type] = {}


def register_task(task_id: str):
    """Class decorator for a task module: ManiSkill registration under `task_id` (listed in TASKS);
    the class is recorded for `task_class`."""
    import gymnasium as gym
    from mani_skill.utils import registration as ms_registration

    if task_id not in TASKS:
        raise ValueError(f"task {task_id!r} is missing from opa_tasks.registration.TASKS; add it there")
    gym.registry.pop(task_id, None)  # drop the lazy entries; ManiSkill registers its own
    if isinstance(ms_registration.REGISTERED_ENVS.get(task_id), tuple(_LAZY_SPEC_TYPES)):
        ms_registration.REGISTERED_ENVS.pop(task_id)
    register = ms_registration.register_env(task_id, max_episode_steps=TASKS[task_id][1])

    def record(cls):
        _CLASSES[task_id] = cls
        return register(cls)

    return record


def task_class(task_id: str) -> type:
    """The env class of a task id (imports its module; ValueError listing the known ids)."""
    load_task_module(task_id)
    if task_id not in _CLASSES:
        raise RuntimeError(f"importing {TASKS[task_id][0]} did not register {task_id} (no @register_task)")
    return _CLASSES[task_id]
