"""Local coordinate frames and rotation conventions.

This module is the single home for frame maths in the project:

* the DMP's local frame (REFERENCE §2): origin at the start, x-axis from start to goal, and a z-axis
  chosen either by the paper's rule (closest to "up") or by the reference code's smooth blend;
* homogeneous transforms between the world and the local frame for points, trajectories and 4x4
  poses;
* quaternion conventions: viser uses ``wxyz``, pinocchio uses ``xyzw``. Convert only here.

All positions are in metres in the frame named by the argument.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

FrameRule = Literal["reference", "paper", "identity"]

_WORLD_Y = np.array([0.0, 1.0, 0.0])
_WORLD_Z = np.array([0.0, 0.0, 1.0])
_MIN_SEPARATION = 1e-6  # m; start and goal closer than this define no direction


def as_point(value: ArrayLike, name: str) -> NDArray[np.float64]:
    """Return ``value`` as a finite float array of shape (3,), or raise ValueError naming ``name``."""
    arr = np.asarray(value, dtype=float)
    if arr.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def _unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    return v / np.linalg.norm(v)


def local_axes(start: ArrayLike, goal: ArrayLike, rule: FrameRule = "reference") -> NDArray[np.float64]:
    """Rotation matrix whose columns are the local x, y, z axes expressed in the world frame.

    Args:
        start: (3,) start position, world frame, m.
        goal: (3,) goal position, world frame, m.
        rule: ``"reference"`` (the authors' smooth Gaussian blend of five anchor vectors, default),
            ``"paper"`` (z is the unit vector orthogonal to x closest to world up; singular when the
            movement is vertical) or ``"identity"`` (no local frame: the world axes).

    Returns:
        (3, 3) rotation to the world frame from the local frame.
    """
    start = as_point(start, "start")
    goal = as_point(goal, "goal")
    if rule == "identity":
        return np.eye(3)
    diff = goal - start
    if np.linalg.norm(diff) < _MIN_SEPARATION:
        raise ValueError("start and goal coincide: the local frame's x-axis (start -> goal) is undefined")
    x = _unit(diff)
    if rule == "paper":
        z = _WORLD_Z - np.dot(_WORLD_Z, x) * x
        if np.linalg.norm(z) < 1e-9:
            raise ValueError("start -> goal is vertical: the paper's frame rule is singular, use 'reference'")
        z = _unit(z)
        y = np.cross(z, x)
        return np.column_stack([x, y, z])
    if rule != "reference":
        raise ValueError(f"rule must be 'reference', 'paper' or 'identity', got {rule!r}")
    theta = np.arccos(np.clip(np.dot(_WORLD_Z, x), -1.0, 1.0))
    centres = np.linspace(0.0, np.pi, 5)
    precision = 1.0 / (np.diff(centres) * 0.55) ** 2
    precision = np.append(precision, precision[-1])
    weights = np.exp(-0.5 * (theta - centres) ** 2 * precision)
    zx = np.cross(_WORLD_Z, x)
    basis = np.column_stack([_WORLD_Y, zx, _WORLD_Z, -zx, -_WORLD_Y])
    anchor_z = _unit(basis @ weights / weights.sum())
    y = _unit(np.cross(anchor_z, x))
    z = _unit(np.cross(x, y))
    return np.column_stack([x, y, z])


class LocalFrame:
    """A rigid local frame: ``p_world = R @ p_local + origin``.

    Attributes:
        rotation: (3, 3) rotation to the world frame from the local frame.
        origin: (3,) origin of the local frame in the world frame, m.
    """

    __slots__ = ("rotation", "origin")

    def __init__(self, rotation: ArrayLike, origin: ArrayLike) -> None:
        rot = np.asarray(rotation, dtype=float)
        if rot.shape != (3, 3) or not np.all(np.isfinite(rot)):
            raise ValueError(f"rotation must be a finite (3, 3) matrix, got shape {rot.shape}")
        if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-6):
            raise ValueError("rotation is not orthonormal")
        self.rotation = rot
        self.origin = as_point(origin, "origin")

    @classmethod
    def from_start_goal(cls, start: ArrayLike, goal: ArrayLike, rule: FrameRule = "reference") -> LocalFrame:
        """The DMP local frame of a movement from ``start`` to ``goal`` (world, m)."""
        start = as_point(start, "start")
        origin = start if rule != "identity" else np.zeros(3)
        return cls(local_axes(start, goal, rule), origin)

    @classmethod
    def from_matrix(cls, local_to_world: ArrayLike) -> LocalFrame:
        """From a 4x4 homogeneous transform to the world frame from the local frame."""
        h = np.asarray(local_to_world, dtype=float)
        if h.shape != (4, 4):
            raise ValueError(f"homogeneous transform must have shape (4, 4), got {h.shape}")
        return cls(h[:3, :3], h[:3, 3])

    @property
    def local_to_world(self) -> NDArray[np.float64]:
        """(4, 4) homogeneous transform to the world frame from the local frame."""
        h = np.eye(4)
        h[:3, :3] = self.rotation
        h[:3, 3] = self.origin
        return h

    @property
    def world_to_local(self) -> NDArray[np.float64]:
        """(4, 4) homogeneous transform to the local frame from the world frame."""
        h = np.eye(4)
        h[:3, :3] = self.rotation.T
        h[:3, 3] = -self.rotation.T @ self.origin
        return h

    def points_to_local(self, points: ArrayLike) -> NDArray[np.float64]:
        """Map points (..., 3) from the world to the local frame."""
        return (np.asarray(points, dtype=float) - self.origin) @ self.rotation

    def points_to_world(self, points: ArrayLike) -> NDArray[np.float64]:
        """Map points (..., 3) from the local to the world frame."""
        return np.asarray(points, dtype=float) @ self.rotation.T + self.origin

    def vectors_to_local(self, vectors: ArrayLike) -> NDArray[np.float64]:
        """Rotate free vectors (velocities, forces) (..., 3) from the world to the local frame."""
        return np.asarray(vectors, dtype=float) @ self.rotation

    def vectors_to_world(self, vectors: ArrayLike) -> NDArray[np.float64]:
        """Rotate free vectors (..., 3) from the local to the world frame."""
        return np.asarray(vectors, dtype=float) @ self.rotation.T

    def pose_to_local(self, pose: ArrayLike) -> NDArray[np.float64]:
        """Map 4x4 poses (..., 4, 4) given in the world frame to the local frame."""
        return self.world_to_local @ np.asarray(pose, dtype=float)

    def pose_to_world(self, pose: ArrayLike) -> NDArray[np.float64]:
        """Map 4x4 poses (..., 4, 4) given in the local frame to the world frame."""
        return self.local_to_world @ np.asarray(pose, dtype=float)


def batch_local_frames(
    starts: ArrayLike, goals: ArrayLike, rule: FrameRule = "reference"
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Local frames for many movements at once (vectorised :func:`local_axes`).

    Returns:
        rotations (S, 3, 3) to the world frame from each local frame, and origins (S, 3), m.
    """
    starts = np.asarray(starts, dtype=float).reshape(-1, 3)
    goals = np.asarray(goals, dtype=float).reshape(-1, 3)
    if starts.shape != goals.shape:
        raise ValueError(f"starts {starts.shape} and goals {goals.shape} must have the same shape")
    if not (np.all(np.isfinite(starts)) and np.all(np.isfinite(goals))):
        raise ValueError("starts and goals must be finite")
    s = starts.shape[0]
    if rule == "identity":
        return np.broadcast_to(np.eye(3), (s, 3, 3)).copy(), np.zeros((s, 3))
    diff = goals - starts
    dist = np.linalg.norm(diff, axis=1)
    if np.any(dist < _MIN_SEPARATION):
        k = int(np.argmax(dist < _MIN_SEPARATION))
        raise ValueError(f"start and goal coincide (scene {k}): the local frame's x-axis (start -> goal) is undefined")
    x = diff / dist[:, None]
    if rule == "paper":
        z = _WORLD_Z - (x @ _WORLD_Z)[:, None] * x
        zn = np.linalg.norm(z, axis=1)
        if np.any(zn < 1e-9):
            raise ValueError("start -> goal is vertical: the paper's frame rule is singular, use 'reference'")
        z = z / zn[:, None]
        y = np.cross(z, x)
        return np.stack([x, y, z], axis=2), starts.copy()
    if rule != "reference":
        raise ValueError(f"rule must be 'reference', 'paper' or 'identity', got {rule!r}")
    theta = np.arccos(np.clip(x @ _WORLD_Z, -1.0, 1.0))
    centres = np.linspace(0.0, np.pi, 5)
    precision = 1.0 / (np.diff(centres) * 0.55) ** 2
    precision = np.append(precision, precision[-1])
    weights = np.exp(-0.5 * (theta[:, None] - centres) ** 2 * precision)  # (S, 5)
    zx = np.cross(_WORLD_Z, x)
    basis = np.stack([np.broadcast_to(_WORLD_Y, x.shape), zx, np.broadcast_to(_WORLD_Z, x.shape), -zx,
                      np.broadcast_to(-_WORLD_Y, x.shape)], axis=2)  # (S, 3, 5)
    anchor = np.einsum("skb,sb->sk", basis, weights) / weights.sum(axis=1)[:, None]
    anchor /= np.linalg.norm(anchor, axis=1)[:, None]
    y = np.cross(anchor, x)
    y /= np.linalg.norm(y, axis=1)[:, None]
    z = np.cross(x, y)
    z /= np.linalg.norm(z, axis=1)[:, None]
    return np.stack([x, y, z], axis=2), starts.copy()


# --- quaternion conventions -------------------------------------------------------------------------


def wxyz_to_xyzw(q: ArrayLike) -> NDArray[np.float64]:
    """Reorder quaternions (..., 4) from viser's (w, x, y, z) to pinocchio's (x, y, z, w)."""
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def xyzw_to_wxyz(q: ArrayLike) -> NDArray[np.float64]:
    """Reorder quaternions (..., 4) from pinocchio's (x, y, z, w) to viser's (w, x, y, z)."""
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def quat_wxyz_to_matrix(q: ArrayLike) -> NDArray[np.float64]:
    """Rotation matrices (..., 3, 3) from unit quaternions (..., 4) in (w, x, y, z) order."""
    q = np.asarray(q, dtype=float)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm < 1e-12) or not np.all(np.isfinite(q)):
        raise ValueError("quaternion must be finite and non-zero")
    w, x, y, z = np.moveaxis(q / norm, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat_wxyz(rot: ArrayLike) -> NDArray[np.float64]:
    """Unit quaternion (4,) in (w, x, y, z) order, w >= 0, from a (3, 3) rotation matrix."""
    m = np.asarray(rot, dtype=float)
    if m.shape != (3, 3):
        raise ValueError(f"rotation must have shape (3, 3), got {m.shape}")
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = np.empty(4)
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q
