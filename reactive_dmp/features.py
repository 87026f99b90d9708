"""Coupling-term features (REFERENCE §4), batched, local frame.

The 17 features of a state (end-effector position ``p``, velocity ``v``) against one obstacle given
by its points ``o_k``:

====== =====================================================================================
index  feature
====== =====================================================================================
0-2    ``o_c - p``, ``o_c`` the mean of the obstacle points
3-11   ``o_(j) - p`` for the 3 points nearest ``p``, ordered [p1x p2x p3x p1y p2y p3y p1z p2z p3z]
12-14  ``(T / 0.5) * v`` (duration-normalised velocity, which makes the features tau-invariant)
15     ``|o_c - p|``
16     cos of the angle between ``o_(1) - p`` and ``v``; -1 when ``|v| = 0``
====== =====================================================================================

(0-based here; REFERENCE numbers them from 1.)
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

N_FEATURES = 17
N_NEAREST = 3
REFERENCE_DURATION = 0.5  # s; the tau_r = 0.5 / T convention
FEATURE_NAMES: tuple[str, ...] = (
    "oc_minus_p_x", "oc_minus_p_y", "oc_minus_p_z",
    "near1_x", "near2_x", "near3_x", "near1_y", "near2_y", "near3_y", "near1_z", "near2_z", "near3_z",
    "v_scaled_x", "v_scaled_y", "v_scaled_z",
    "dist_oc", "cos_near1_v",
)

#: Per feature, its sign under the mirror y -> -y of the local frame (state and obstacle mirrored across
#: the plane of the start-goal line and local up): the y components flip, distances and the cosine do not.
#: The nearest points stay the nearest, so a mirrored state's features are these signs times its own.
MIRROR_Y_SIGNS: NDArray[np.float64] = np.array([-1.0 if name.endswith("_y") else 1.0 for name in FEATURE_NAMES])


def _check(p: ArrayLike, v: ArrayLike, obstacle_points: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
    p = np.asarray(p, dtype=float)
    v = np.asarray(v, dtype=float)
    o = np.asarray(obstacle_points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"p must have shape (B, 3), got {p.shape}")
    if v.shape != p.shape:
        raise ValueError(f"v must have the shape of p {p.shape}, got {v.shape}")
    if o.ndim == 2:
        o = np.broadcast_to(o, (p.shape[0], *o.shape))
    if o.ndim != 3 or o.shape[0] != p.shape[0] or o.shape[2] != 3:
        raise ValueError(f"obstacle_points must have shape (B, P, 3) or (P, 3), got {o.shape}")
    if o.shape[1] == 0:
        raise ValueError("obstacle_points is empty: an obstacle needs at least one point")
    return p, v, o


class ObstacleBatch:
    """Obstacle points of a batch with the quantities every step needs precomputed (static obstacles).

    Attributes:
        points: (B, P, 3), local frame, m. centroid: (B, 3). x_min, x_max: (B,) extent along local x.
    """

    __slots__ = ("points", "centroid", "x_min", "x_max")

    def __init__(self, points: ArrayLike) -> None:
        pts = np.asarray(points, dtype=float)
        if pts.ndim != 3 or pts.shape[2] != 3:
            raise ValueError(f"obstacle_points must have shape (B, P, 3), got {pts.shape}")
        if pts.shape[1] == 0:
            raise ValueError("obstacle_points is empty: an obstacle needs at least one point")
        self.points = pts
        self.centroid = pts.mean(axis=1)
        self.x_min = pts[:, :, 0].min(axis=1)
        self.x_max = pts[:, :, 0].max(axis=1)


def _nearest_indices(dist2: NDArray[np.float64]) -> NDArray[np.int64]:
    """Indices (B, min(3, P)) of the 3 smallest distances per row, ascending, ties by index (stable).

    A partial selection then a sort of the three is what a full stable sort gives, except when the 3rd
    and 4th distances tie; those rows fall back to the full stable sort.
    """
    n_pts = dist2.shape[1]
    if n_pts <= N_NEAREST + 1:
        return np.argsort(dist2, axis=1, kind="stable")[:, :N_NEAREST]
    part = np.argpartition(dist2, N_NEAREST, axis=1)
    rows = np.arange(dist2.shape[0])[:, None]
    top = part[:, :N_NEAREST]
    d_top = dist2[rows, top]
    order = top[rows, np.lexsort((top, d_top), axis=1)]
    tie = dist2[rows[:, 0], part[:, N_NEAREST]] <= d_top.max(axis=1)
    if np.any(tie):
        order[tie] = np.argsort(dist2[tie], axis=1, kind="stable")[:, :N_NEAREST]
    return order


def obstacle_features(
    p: ArrayLike, v: ArrayLike, obstacle_points: ArrayLike | ObstacleBatch, duration: ArrayLike
) -> NDArray[np.float64]:
    """The 17 features for a batch of states against one obstacle each.

    Args:
        p: (B, 3) end-effector positions, local frame, m.
        v: (B, 3) end-effector velocities, local frame, m/s.
        obstacle_points: (B, P, 3) obstacle points (or (P, 3) shared by the batch), local frame, m.
        duration: scalar or (B,) movement duration T, s.

    Returns:
        (B, 17) features, in the order of :data:`FEATURE_NAMES`. With fewer than 3 points the farthest
        available one is repeated.
    """
    if isinstance(obstacle_points, ObstacleBatch):
        o, oc = obstacle_points.points, obstacle_points.centroid - p
    else:
        p, v, o = _check(p, v, obstacle_points)
        oc = None
    b, n_pts = o.shape[0], o.shape[1]
    rel = o - p[:, None, :]  # (B, P, 3)
    # x*x + y*y + z*z in this order, as the compiled kernel sums it: the same rounding, so both
    # backends break an exact tie of distances (a point cloud symmetric about p) the same way.
    dist2 = rel[..., 0] * rel[..., 0] + rel[..., 1] * rel[..., 1] + rel[..., 2] * rel[..., 2]
    order = _nearest_indices(dist2)
    if n_pts < N_NEAREST:
        order = np.concatenate([order, np.repeat(order[:, -1:], N_NEAREST - n_pts, axis=1)], axis=1)
    nearest = rel[np.arange(b)[:, None], order]  # (B, 3, 3): [point j, axis]
    if oc is None:
        oc = rel.mean(axis=1)
    scale = np.asarray(duration, dtype=float) / REFERENCE_DURATION
    out = np.empty((b, N_FEATURES))
    out[:, 0:3] = oc
    out[:, 3:12] = nearest.transpose(0, 2, 1).reshape(b, 9)
    out[:, 12:15] = v * (scale[:, None] if scale.ndim else scale)
    out[:, 15] = np.sqrt(np.einsum("bk,bk->b", oc, oc))
    n1 = nearest[:, 0, :]
    speed = np.sqrt(np.einsum("bk,bk->b", v, v))
    denom = np.sqrt(np.einsum("bk,bk->b", n1, n1)) * speed
    moving = denom > 0
    cos = np.full(b, -1.0)
    cos[moving] = np.einsum("bk,bk->b", n1[moving], v[moving]) / denom[moving]
    out[:, 16] = cos
    return out
