"""reactive_dmp: DMPs with learned obstacle-avoidance coupling terms (Rai et al., ICRA 2017).

Notation used throughout: ``p`` end-effector position (m), ``v`` its velocity (m/s), ``T`` movement
duration (s), ``C_t`` the coupling term added to the DMP's transformation system, ``o_k`` an
obstacle's points. Public boundaries use the world frame; features, coupling models and
post-processing use the movement's local frame (origin at the start, x towards the goal).
"""

from .coupling import CouplingModel, MinMaxMLP, NeuralCoupling, NoCoupling, load_authors_network
from .dmp import (
    DMPConfig,
    Primitive,
    Trajectory,
    coupling_term_targets,
    fit_primitive,
    load_authors_primitive,
)
from .features import obstacle_features
from .frames import LocalFrame
from .metrics import goal_distance, nmse, normalized_distance, virtual_sphere
from .obstacles import Box, Cylinder, Obstacle, PointCloud, Sphere, obstacle_from_dict
from .planning import DMPController, Rollout, rollout
from .postprocess import PostProcessing

__version__ = "0.1.0"

__all__ = [
    "Box", "CouplingModel", "Cylinder", "DMPConfig", "DMPController", "LocalFrame", "MinMaxMLP",
    "NeuralCoupling", "NoCoupling", "Obstacle", "PointCloud", "PostProcessing", "Primitive", "Rollout",
    "Sphere", "Trajectory", "coupling_term_targets", "fit_primitive", "goal_distance",
    "load_authors_network", "load_authors_primitive", "nmse", "normalized_distance", "obstacle_features",
    "obstacle_from_dict", "rollout", "virtual_sphere",
]
