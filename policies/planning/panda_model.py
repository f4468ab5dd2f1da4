"""The Panda arm as a MuJoCo model, built from ManiSkill's own ``panda_v2.urdf`` (no downloads).

Using the very URDF that ManiSkill simulates makes our forward kinematics match ManiSkill's
``panda_hand_tcp`` exactly. Visual and collision meshes are stripped (IK needs kinematics only),
the two finger joints are removed (they do not move the TCP), and static-body fusion is disabled
so the massless ``panda_hand_tcp`` link survives as a MuJoCo body.
"""
from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from functools import lru_cache

import numpy as np

TCP_BODY = "panda_hand_tcp"
ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
# ManiSkill's Panda "rest" keyframe (arm joints only): the posture the IK is pulled towards.
REST_QPOS = np.array([0.0, np.pi / 8, 0.0, -np.pi * 5 / 8, 0.0, np.pi * 3 / 4, np.pi / 4])
# Joint speed limits (rad/s) from the URDF <limit velocity=...>, joints 1..7.
VELOCITY_LIMITS = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
_FINGER_LINKS = ("panda_leftfinger", "panda_rightfinger", "panda_leftfinger_pad", "panda_rightfinger_pad")


def panda_urdf_path() -> str:
    """Path of ``panda_v2.urdf`` inside the installed mani_skill package."""
    import mani_skill

    path = os.path.join(os.path.dirname(mani_skill.__file__), "assets", "robots", "panda", "panda_v2.urdf")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"ManiSkill's Panda URDF is missing: {path} (is mani-skill installed?)")
    return path


def panda_mjcf_string() -> str:
    """The URDF text rewritten for MuJoCo: no meshes, no fingers, static bodies kept."""
    root = ET.parse(panda_urdf_path()).getroot()
    for link in list(root.findall("link")):
        if link.get("name") in _FINGER_LINKS:
            root.remove(link)
            continue
        for tag in ("visual", "collision"):
            for e in link.findall(tag):
                link.remove(e)
    for joint in list(root.findall("joint")):
        if joint.find("child").get("link") in _FINGER_LINKS:
            root.remove(joint)
    ext = ET.SubElement(root, "mujoco")
    ET.SubElement(ext, "compiler", fusestatic="false", discardvisual="true")
    return ET.tostring(root, encoding="unicode")


@lru_cache(maxsize=1)
def _cached_xml() -> str:
    return panda_mjcf_string()


def load_panda_model():
    """A fresh ``mujoco.MjModel`` of the 7-dof Panda arm (base at the origin)."""
    import mujoco

    model = mujoco.MjModel.from_xml_string(_cached_xml())
    names = tuple(model.joint(i).name for i in range(model.njnt))
    if names != ARM_JOINTS or model.body(TCP_BODY).id < 0:
        raise RuntimeError(f"unexpected Panda model: joints {names}")
    return model
