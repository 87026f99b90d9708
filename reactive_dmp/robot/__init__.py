"""Robot kinematics for the simulated control loop: models, IK and whole-arm clearance.

* ``RobotModel``: a pinocchio model with an end-effector frame, limits, ``home`` and collision
  capsules; ``RobotModel.wam()`` (Barrett WAM from its DH table) and ``RobotModel.panda()`` (Franka
  Panda from example-robot-data) come placed in the paper's workspace; ``RobotModel.from_urdf`` for
  any other arm.
* ``ik_step`` (one 300 Hz tick) and ``solve`` (offline): prioritised damped least squares with joint
  position and velocity limits and a posture term.
* ``min_clearance``: smallest distance from the arm's capsules to obstacles.

All public positions are in the world frame, in metres; joint values in rad.
"""

from .clearance import capsule_samples, link_clearances, min_clearance
from .ik import DLSIK, IKConfig, IKResult, ik_step, solve
from .model import CapsuleSpec, RobotModel, yaw_transform
from .placements import (
    PANDA_DEFAULT_BASE,
    PANDA_HOME,
    PAPER_GOAL,
    PAPER_START,
    WAM_DEFAULT_BASE,
    WAM_HOME,
)
from .wam import dh_forward_kinematics, generate_wam_urdf, load_wam, write_wam_urdf

__all__ = [
    "DLSIK",
    "PANDA_DEFAULT_BASE",
    "PANDA_HOME",
    "PAPER_GOAL",
    "PAPER_START",
    "WAM_DEFAULT_BASE",
    "WAM_HOME",
    "CapsuleSpec",
    "IKConfig",
    "IKResult",
    "RobotModel",
    "capsule_samples",
    "dh_forward_kinematics",
    "generate_wam_urdf",
    "ik_step",
    "link_clearances",
    "load_wam",
    "min_clearance",
    "solve",
    "write_wam_urdf",
    "yaw_transform",
]
