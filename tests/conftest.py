"""Shared fixtures for the task-suite tests: one env per task id and module, small cameras."""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest  # noqa: E402

SMALL_CAMERAS = {"width": 320, "height": 240}


def make_env(task_id: str, obs_mode: str = "rgbd", **kw):
    import opa_tasks

    if obs_mode in ("rgbd", "rgb", "depth", "sensor_data"):
        kw.setdefault("sensor_configs", dict(SMALL_CAMERAS))
    return opa_tasks.make(task_id, obs_mode=obs_mode, **kw)


@pytest.fixture(scope="session")
def make_task_env():
    """`make_task_env(task_id, obs_mode="rgbd", **gym_make_kwargs)`: an OPA env with 320x240 cameras."""
    return make_env


@pytest.fixture(scope="module")
def env_factory():
    """Builds envs on demand and closes them when the module is done."""
    made = []

    def factory(task_id: str, obs_mode: str = "rgbd", **kw):
        env = make_env(task_id, obs_mode, **kw)
        made.append(env)
        return env

    yield factory
    for env in made:
        env.close()
