"""Franka Emika Panda, loaded from ``example-robot-data`` (its URDF and meshes ship in that package).

The fingers (``panda_finger_joint1/2``) are locked by ``pinocchio.buildReducedModel`` in
``RobotModel.panda()``, leaving the 7 arm joints. The end effector is ``panda_hand_tcp`` (the tool
centre point between the fingertips, 0.1034 m beyond the flange).
"""

from __future__ import annotations

from pathlib import Path

import pinocchio as pin

PANDA_FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
PANDA_EE_FRAME = "panda_hand_tcp"


def load_panda_full() -> tuple[pin.Model, str]:
    """The full Panda model (9 joints, fingers included) at the origin and its URDF text.

    Uses ``example_robot_data.load_full("panda")`` (the ``example-robot-data-loaders`` API). The URDF
    references meshes by ``package://`` paths inside example-robot-data's ``robots`` directory.
    """
    import example_robot_data

    robot, _q0, urdf_path, _srdf = example_robot_data.load_full("panda")
    return robot.model, Path(urdf_path).read_text(encoding="utf-8")
