"""Locate the example-robot-data URDFs and build matching Pinocchio models for tests."""

from __future__ import annotations

import sys
from pathlib import Path

ROBOT_FILES = {
    "panda": ("panda_description/urdf/panda.urdf", False),
    "ur5": ("ur_description/urdf/ur5_robot.urdf", False),
    "solo12": ("solo_description/robots/solo12.urdf", True),
    "talos_reduced": ("talos_data/robots/talos_reduced.urdf", True),
}


def robots_dir() -> Path:
    """``cmeel.prefix/share/example-robot-data/robots`` of the installed package."""
    for entry in sys.path:
        d = Path(entry) / "cmeel.prefix" / "share" / "example-robot-data" / "robots"
        if d.is_dir():
            return d
    raise RuntimeError("example-robot-data is not installed (pip install example-robot-data)")


def urdf_path(name: str) -> Path:
    return robots_dir() / ROBOT_FILES[name][0]


def is_floating(name: str) -> bool:
    return ROBOT_FILES[name][1]


def pin_model(name: str):
    """Pinocchio model of a robot, with a free-flyer root for the legged ones."""
    import pinocchio as pin

    path = str(urdf_path(name))
    if is_floating(name):
        return pin.buildModelFromUrdf(path, pin.JointModelFreeFlyer())
    return pin.buildModelFromUrdf(path)
