"""The package's front door: build a task's env, get its class, its shipped dataset, parse a preference.

Every caller (the CLI, the evaluations, the benches, the tests) goes through these four, so the
defaults of an OPA env (`obs_mode="state"`, SAPIEN's CPU renderer, camera overrides) and the rules
for a task id live in one place. Cheap to import: the simulator is imported only by `make` and
`task_class`.
"""
from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Optional

from opa_tasks.registration import check_task, task_class

__all__ = ["make", "task_class", "shipped_dataset", "parse_preference"]


def make(task: str, *, obs_mode: str = "state", render_backend: str = "cpu", sensor_configs: Optional[dict] = None,
         **kwargs):
    """The env of `task` (gymnasium's `make`, so ManiSkill's wrappers apply). `sensor_configs`:
    ManiSkill's camera overrides, global (``width``, ``height``) or per camera (``{name: {...}}``);
    a camera the task does not have is a ValueError naming it and the task's cameras."""
    import gymnasium as gym

    check_task(task)  # gymnasium's NameNotFound would surface as a traceback
    if sensor_configs:
        kwargs["sensor_configs"] = sensor_configs
    cams = sorted(k for k, v in (sensor_configs or {}).items() if isinstance(v, dict))
    try:
        env = gym.make(task, obs_mode=obs_mode, render_backend=render_backend, **kwargs)
    except AttributeError as exc:  # ManiSkill reads an unknown camera name as an unknown CameraConfig field
        from opa_tasks.base import CAMERA_NAMES

        raise ValueError(f"task {task} has no camera {cams} ({exc}); cameras: {list(CAMERA_NAMES)}") from exc
    known = set(env.unwrapped._sensor_configs)
    unknown = [c for c in cams if c not in known]
    if unknown:
        env.close()
        raise ValueError(f"task {task} has no camera {unknown[0]!r}; cameras: {sorted(known)}")
    return env


def shipped_dataset(task: str) -> Path:
    """The perturbation dataset shipped with the package for `task`: ``opa_tasks/data/<task>.h5``
    (FileNotFoundError naming the expected file when there is none)."""
    check_task(task)
    path = Path(str(resources.files("opa_tasks") / "data" / f"{task}.h5"))
    if not path.is_file():
        raise FileNotFoundError(f"no perturbation dataset is shipped for {task}: expected {path} "
                                "(record one with `opa dataset record`)")
    return path


def parse_preference(task: str, text: str):
    """`--preference` JSON -> `Preference`, keys missing from `text` taken from the task's default
    (`Preference.from_json`, the one parser), checked by the task's own rule (`check_preference`:
    a ValueError naming --preference and the allowed targets / distance)."""
    from opa_tasks.preference import Preference

    cls = task_class(task)
    pref = Preference.from_json(text, base=cls.DEFAULT_PREFERENCE)
    cls.check_preference(pref, "--preference")
    return pref

