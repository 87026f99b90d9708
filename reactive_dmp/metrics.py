"""Metrics of the paper (REFERENCE §8): NMSE, normalised obstacle distance, goal distance, hits."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .obstacles import Obstacle

#: m; a virtual sphere smaller than this has no radius to normalise by
MIN_VIRTUAL_RADIUS_M = 1e-6


def nmse(prediction: ArrayLike, target: ArrayLike) -> NDArray[np.float64]:
    """Per-axis normalised mean squared error ``mean((pred - target)^2) / var(target)``.

    Args:
        prediction, target: (N, D) arrays.

    Returns:
        (D,) NMSE; an axis whose target has zero variance gets the plain MSE.
    """
    p = np.asarray(prediction, dtype=float)
    t = np.asarray(target, dtype=float)
    if p.shape != t.shape or p.ndim != 2:
        raise ValueError(f"prediction {p.shape} and target {t.shape} must be equal (N, D) shapes")
    if p.shape[0] == 0:
        raise ValueError("nmse needs at least one sample")
    mse = np.mean((p - t) ** 2, axis=0)
    var = np.var(t, axis=0)
    return np.where(var > 0, mse / np.where(var > 0, var, 1.0), mse)


def virtual_sphere(points: ArrayLike) -> tuple[NDArray[np.float64], float]:
    """The sphere the paper scores an obstacle by: centre = mean of its points, radius = mean distance."""
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
        raise ValueError(f"obstacle points must have shape (P, 3) with P > 0, got {pts.shape}")
    c = pts.mean(axis=0)
    r = float(np.mean(np.linalg.norm(pts - c, axis=1)))
    if not r > MIN_VIRTUAL_RADIUS_M:  # rounding leaves ~1e-17 m for equal points, and d_n ~1e13
        raise ValueError("obstacle points all lie within 1 um of their mean: the virtual sphere has no radius")
    return c, r


def normalized_distance(positions: ArrayLike, center: ArrayLike, radius: float) -> NDArray[np.float64]:
    """``d_n = (|p - c| - r) / r`` for positions (..., 3); <= 0 means inside the sphere (a hit)."""
    p = np.asarray(positions, dtype=float)
    return (np.linalg.norm(p - np.asarray(center, dtype=float), axis=-1) - radius) / radius


def normalized_shape_distance(positions: ArrayLike, obstacle: Obstacle, radius: float | None = None
                              ) -> NDArray[np.float64]:
    """True signed distance to the obstacle's surface divided by a size (default its virtual radius)."""
    if radius is None:
        _, radius = virtual_sphere(obstacle.points())
    return obstacle.signed_distance(positions) / radius


def goal_distance(final_positions: ArrayLike, goals: ArrayLike) -> NDArray[np.float64]:
    """``|p_end - goal|`` (m) for final positions (..., 3)."""
    return np.linalg.norm(np.asarray(final_positions, float) - np.asarray(goals, float), axis=-1)


def summarize(min_distances: ArrayLike, goal_distances: ArrayLike) -> dict[str, float | int]:
    """The paper's table columns from per-scene minima of d_n and final goal distances."""
    md = np.asarray(min_distances, dtype=float)
    gd = np.asarray(goal_distances, dtype=float)
    return {
        "goal_distance_mean": float(gd.mean()), "goal_distance_max": float(gd.max()),
        "obstacle_distance_mean": float(md.mean()), "obstacle_distance_min": float(md.min()),
        "hits": int(np.sum(md <= 0.0)), "n": int(md.size),
    }
