"""Whole-arm clearance between the robot's collision capsules and obstacles.

A capsule is the set of points within ``r`` of a segment ``[a, b]``; its distance to an obstacle O
with a Euclidean signed distance function ``sd_O`` is ``min_{p in [a, b]} sd_O(p) - r``. We evaluate
that minimum at points sampled along each segment every ``spacing`` m at most (both endpoints
included), in one vectorised call per obstacle.

Approximation: the sampled minimum over-estimates the true one by at most ``spacing / 2`` (signed
distances are 1-Lipschitz), and by at most ``sqrt(d^2 + (spacing / 2)^2) - d`` when the closest
point of the segment, at distance d from the surface, lies inside the segment (the usual case): under
1.25 mm at d = 1 cm with the default 1 cm spacing. It is exact when the closest point falls on a
sample (for instance an endpoint). Inside an obstacle (negative values) the
result is a penetration estimate, not an exact depth. Obstacles whose ``signed_distance`` is not
Euclidean (e.g. a point cloud's distance to its nearest point) inherit that approximation.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..obstacles import Obstacle
from .model import RobotModel

__all__ = ["capsule_samples", "link_clearances", "min_clearance"]


def capsule_samples(
    a: NDArray[np.float64], b: NDArray[np.float64], spacing: float = 0.01
) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """Points along L segments, at most ``spacing`` m apart, endpoints included.

    Args:
        a: (L, 3) first endpoints, m.
        b: (L, 3) second endpoints, m.
        spacing: largest gap between consecutive samples, m.

    Returns:
        ``(points, owner)``: (S, 3) sample points and (S,) index of the segment each belongs to.
    """
    if not spacing > 0:
        raise ValueError(f"spacing must be positive, got {spacing}")
    length = np.linalg.norm(b - a, axis=1)
    counts = np.maximum(2, np.ceil(length / spacing).astype(int) + 1)
    owner = np.repeat(np.arange(len(a)), counts)
    starts = np.cumsum(counts) - counts
    t = (np.arange(owner.size) - starts[owner]) / (counts[owner] - 1)
    points = a[owner] + t[:, None] * (b[owner] - a[owner])
    return points, owner


def link_clearances(
    robot: RobotModel, q: ArrayLike, obstacles: Sequence[Obstacle], spacing: float = 0.01
) -> NDArray[np.float64]:
    """Clearance of every capsule to the nearest obstacle.

    Args:
        robot: the robot (its ``capsules``).
        q: (nq,) configuration, rad.
        obstacles: obstacles with ``signed_distance`` (world frame, m).
        spacing: sample spacing along each capsule axis, m.

    Returns:
        (L,) distance (m) from capsule ``l`` (``robot.capsule_names[l]``) to the nearest obstacle
        surface; negative when penetrating; ``inf`` with no obstacles.
    """
    a, b = robot.capsule_segments(q)
    out = np.full(len(a), np.inf)
    if not obstacles:
        return out
    points, owner = capsule_samples(a, b, spacing)
    dist = np.min(np.stack([np.asarray(o.signed_distance(points), dtype=float) for o in obstacles]), axis=0)
    np.minimum.at(out, owner, dist - robot.capsule_radii[owner])
    return out


def min_clearance(
    robot: RobotModel, q: ArrayLike, obstacles: Sequence[Obstacle], spacing: float = 0.01
) -> tuple[float, str]:
    """Whole-arm clearance: the smallest capsule-to-obstacle distance and the capsule's name.

    Args:
        robot: the robot.
        q: (nq,) configuration, rad.
        obstacles: obstacles (world frame).
        spacing: sample spacing along the capsule axes, m (see the module docstring for the error).

    Returns:
        ``(distance, link)``: distance in m (negative when penetrating; ``inf`` with no obstacles)
        and the name of the closest capsule (``""`` with no obstacles).
    """
    per_link = link_clearances(robot, q, obstacles, spacing)
    if not np.isfinite(per_link).any():
        return float("inf"), ""
    k = int(np.argmin(per_link))
    return float(per_link[k]), robot.capsule_names[k]
