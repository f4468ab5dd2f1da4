"""Task registration that keeps `import opa_tasks` cheap.

`import opa_tasks` registers every task id with gymnasium through a lazy entry point, so
`gym.make("OPA-...")` works right away, while ManiSkill, SAPIEN and torch are only imported when
an env is made (the `opa` CLI stays fast). A task module registers itself for real with
`@register_task(...)`, which replaces the lazy gymnasium entry by ManiSkill's own.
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
    load_task_module(task_id)
    from mani_skill.utils.registration import make

    return make(task_id, **kwargs)


def register_lazy() -> None:
    import gymnasium as gym
    from gymnasium.envs.registration import WrapperSpec

    for task_id, (_, steps) in TASKS.items():
        if task_id in gym.registry:
            continue
        gym.register(
            task_id,
            entry_point=partial(_lazy_make, task_id),
            max_episode_steps=steps,
            disable_env_checker=True,
            additional_wrappers=(
                WrapperSpec("MSTimeLimit", "mani_skill.utils.registration:TimeLimitWrapper", {"max_episode_steps": steps}),
            ),
        )


def register_task(task_id: str):
    """Class decorator for a task module: ManiSkill registration under `task_id` (listed in TASKS)."""
    import gymnasium as gym
    from mani_skill.utils.registration import register_env

    if task_id not in TASKS:
        raise ValueError(f"task {task_id!r} is missing from opa_tasks.registration.TASKS; add it there")
    gym.registry.pop(task_id, None)  # drop the lazy entry; ManiSkill registers its own
    return register_env(task_id, max_episode_steps=TASKS[task_id][1])
