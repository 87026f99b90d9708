"""Default placements, home poses and collision capsules of the WAM and the Panda.

The paper's reference movement goes from ``PAPER_START`` to ``PAPER_GOAL`` (world = Vicon frame, m):
a 0.66 m move along world x at table height (~0.94 m). Both robots are placed so that every point
within +-0.15 m (a box) of that segment is reachable by the IK while holding the home orientation,
away from singularities (smallest singular value of the 3 x 7 position Jacobian over that region:
0.11 m/rad for the WAM, 0.14 m/rad for the Panda; checked by a grid search when choosing these
numbers, and by ``tests/robot/test_placements.py``).

WAM: the base's mounting plane (``wam_footprint``) stands on a 0.70 m pedestal at
(-0.39, 1.52, 0.70), yawed by +90 deg so the base x-axis points along world +y, at the workspace; the
shoulder is then 1.046 m high, 0.10 m above the movement, 0.5 m behind its middle. The home pose puts
the flange at the paper's start (within 0.1 mm) with the tool axis pointing straight down.

Panda: base ``panda_link0`` at (-0.39, 1.57, 0.80), yawed by +90 deg (the Panda's reach is 0.855 m
against the WAM's 0.91 m, so it stands closer and higher); home puts ``panda_hand_tcp`` at the start,
fingers pointing down.
"""

from __future__ import annotations

import numpy as np

from ..paper_setup import AUTHORS_GOAL, AUTHORS_START
from .model import CapsuleSpec, yaw_transform

__all__ = [
    "PANDA_CAPSULES",
    "PANDA_DEFAULT_BASE",
    "PANDA_HOME",
    "PAPER_GOAL",
    "PAPER_START",
    "WAM_CAPSULES",
    "WAM_DEFAULT_BASE",
    "WAM_HOME",
]

PAPER_START = AUTHORS_START
"""(3,) the paper's movement start, world (Vicon) frame, m."""
PAPER_GOAL = AUTHORS_GOAL
"""(3,) the paper's movement goal, world (Vicon) frame, m."""

WAM_DEFAULT_BASE = yaw_transform(-0.39, 1.52, 0.70, np.pi / 2)
"""(4, 4) default pose of ``wam_footprint`` in the world frame."""
WAM_HOME = np.array([0.5512, 1.0289, 0.0981, 1.9529, -0.4813, 0.1823, -0.4943])
"""(7,) WAM home configuration, rad: flange at ``PAPER_START``, tool axis down."""

PANDA_DEFAULT_BASE = yaw_transform(-0.39, 1.57, 0.80, np.pi / 2)
"""(4, 4) default pose of ``panda_link0`` in the world frame."""
PANDA_HOME = np.array([0.3328, 0.2892, 0.3238, -2.2333, -0.1525, 2.5026, 1.5522])
"""(7,) Panda home configuration, rad: ``panda_hand_tcp`` at ``PAPER_START``, fingers down."""

_O = (0.0, 0.0, 0.0)

WAM_CAPSULES: tuple[CapsuleSpec, ...] = (
    # base box 0.22 x 0.22 x 0.24 m on the mounting plane (frame wam_footprint)
    CapsuleSpec("base", "wam_footprint", (0.0, 0.0, 0.08), "wam_footprint", (0.0, 0.0, 0.16), 0.16),
    # rotating shoulder housing and pitch sphere around DH frame 0
    CapsuleSpec("shoulder", "wam_base", (0.0, 0.0, -0.14), "wam_base", _O, 0.11),
    # upper arm along z of DH frame 2, 0.55 m
    CapsuleSpec("upper_arm", "wam_frame2", (0.0, 0.0, 0.05), "wam_frame2", (0.0, 0.0, 0.55), 0.06),
    # elbow: the two 0.045 m offsets around joint 4
    CapsuleSpec("elbow_upper", "wam_frame2", (0.0, 0.0, 0.55), "wam_frame3", _O, 0.065),
    CapsuleSpec("elbow", "wam_frame3", _O, "wam_frame4", _O, 0.065),
    # forearm along z of DH frame 4, 0.3 m to the wrist centre
    CapsuleSpec("forearm", "wam_frame4", (0.0, 0.0, 0.02), "wam_frame4", (0.0, 0.0, 0.28), 0.045),
    # wrist centre to the flange
    CapsuleSpec("wrist", "wam_frame6", _O, "wam_frame6", (0.0, 0.0, 0.06), 0.055),
)
"""WAM collision capsules, matching the URDF's simple shapes (no hand is modelled)."""

PANDA_CAPSULES: tuple[CapsuleSpec, ...] = (
    CapsuleSpec("link0", "panda_link0", (0.0, 0.0, 0.03), "panda_link0", (0.0, 0.0, 0.14), 0.09),
    CapsuleSpec("link1", "panda_link1", (0.0, 0.0, -0.19), "panda_link1", _O, 0.075),
    CapsuleSpec("link2", "panda_link2", _O, "panda_link3", _O, 0.075),
    CapsuleSpec("link3", "panda_link3", _O, "panda_link4", _O, 0.07),
    CapsuleSpec("link4", "panda_link4", _O, "panda_link5", (0.0, 0.0, -0.26), 0.07),
    CapsuleSpec("link5", "panda_link5", (0.0, 0.0, -0.26), "panda_link5", _O, 0.06),
    CapsuleSpec("link6", "panda_link6", _O, "panda_link7", _O, 0.06),
    CapsuleSpec("link7", "panda_link7", _O, "panda_hand", _O, 0.05),
    CapsuleSpec("hand", "panda_hand", (0.0, -0.08, 0.04), "panda_hand", (0.0, 0.08, 0.04), 0.035),
    CapsuleSpec("fingers", "panda_hand", (0.0, 0.0, 0.06), "panda_hand_tcp", _O, 0.02),
)
"""Panda collision capsules, a coarse hand-fitted approximation of its meshes."""
