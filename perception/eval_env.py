"""The env perception is evaluated in (`opa eval perception`, `opa bench perception`, `opa viz
perception`): the task in rgbd mode with optional camera overrides (`--width`, `--height`,
`--camera-pose`), and the reset options of an evaluation scene."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Tuple


@dataclass(frozen=True)
class CameraOverride:
    """--camera-pose NAME=ex,ey,ez,tx,ty,tz : put camera NAME at eye e looking at target t."""

    name: str
    eye: Tuple[float, float, float]
    target: Tuple[float, float, float]

    @staticmethod
    def parse(text: str) -> "CameraOverride":
        try:
            name, vals = text.split("=", 1)
            v = [float(x) for x in vals.split(",")]
        except ValueError:
            v, name = [], ""
        if len(v) != 6 or not name:
            raise ValueError(f"--camera-pose: expected NAME=ex,ey,ez,tx,ty,tz (metres), got {text!r}")
        return CameraOverride(name, tuple(v[:3]), tuple(v[3:]))


def sensor_overrides(width: Optional[int], height: Optional[int], cams: Sequence[CameraOverride]) -> dict:
    """ManiSkill `sensor_configs` kwarg: global width/height, per-camera pose."""
    cfg: dict = {}
    for key, val in (("width", width), ("height", height)):
        if val is None:
            continue
        if not 1 <= int(val) <= 8192:  # SAPIEN aborts with an obscure error on these
            raise ValueError(f"--{key}: camera {key} must be in [1, 8192] px, got {val}")
        cfg[key] = int(val)
    if cams:
        from mani_skill.utils import sapien_utils

        for c in cams:
            cfg[c.name] = dict(pose=sapien_utils.look_at(list(c.eye), list(c.target)))
    return cfg


def make_env(task: str, width=None, height=None, cams: Sequence[CameraOverride] = ()):
    """`opa_tasks.make` in rgbd mode with the overrides; ValueErrors name the option (--task, --camera-pose)."""
    from opa_tasks import make
    from opa_tasks.registration import check_task

    try:
        check_task(task)
    except ValueError as exc:
        raise ValueError(f"--task: {exc}") from None
    try:
        return make(task, obs_mode="rgbd", sensor_configs=sensor_overrides(width, height, cams))
    except ValueError as exc:
        if not cams or "has no camera" not in str(exc):
            raise
        raise ValueError(f"--camera-pose: {exc}") from exc.__cause__


def scene_options(seed: int) -> dict:
    """Reset options for scene ``seed``: the task's randomised layout (the training layout is one fixed scene)."""
    return {"scene": "new", "scene_seed": int(seed)}
