"""Whole-arm clearance fast path for the control tick (private).

The DMP, features, network and post-processing have their one-step path in the library
(``DMPController.advance`` / ``coupling``). What is here is specific to the tick: the capsule segments
from one forward-kinematics pass, the command clamp, and the exact capsule-to-sphere distance used
when every obstacle is a sphere or a point cloud (``robot.clearance.min_clearance`` samples the
segments for any shape);
``tests/control/test_fastpath.py`` checks it against that function, and ``LoopConfig(fast=False)``
runs the loop on the sampled path.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from .._jit import jit
from ..obstacles import PointCloud, Sphere
from ..robot._kinematics import ChainTables, forward_kinematics


def ball_params(obstacles: list[object]) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """``(centres (K, 3), radii (K,))`` if every obstacle is a ``Sphere`` or a ``PointCloud`` (world,
    m), else ``None``. A cloud's points are balls of radius 0: its distance is that to the nearest
    point (``PointCloud.signed_distance``), so the exact capsule-to-sphere distance covers it too."""
    if not all(type(o) in (Sphere, PointCloud) for o in obstacles):
        return None
    centres, radii = [np.zeros((0, 3))], [np.zeros(0)]
    for o in obstacles:
        if type(o) is Sphere:
            centres.append(np.asarray(o.position, dtype=float)[None, :])  # type: ignore[attr-defined]
            radii.append(np.array([o.radius], dtype=float))  # type: ignore[attr-defined]
        else:
            cloud = np.asarray(o.cloud, dtype=float)  # type: ignore[attr-defined]
            centres.append(cloud)
            radii.append(np.zeros(len(cloud)))
    return np.ascontiguousarray(np.concatenate(centres)), np.concatenate(radii)


class CapsuleKinematics:
    """World capsule segments and the ee position from one forward-kinematics pass (any RobotModel).

    Built from the robot's public ``capsules`` (``CapsuleSpec``) and ``ee_frame_id``; owns its own
    ``pinocchio.Data``.
    """

    def __init__(self, robot: object) -> None:
        import pinocchio as pin

        self._pin = pin
        self.model = robot.model  # type: ignore[attr-defined]
        self.data = self.model.createData()
        caps = robot.capsules  # type: ignore[attr-defined]
        frames: list[int] = [robot.ee_frame_id]  # type: ignore[attr-defined]
        for c in caps:
            for name in (c.frame_a, c.frame_b):
                fid = self.model.getFrameId(name)
                if fid not in frames:
                    frames.append(fid)
        self.frames = frames
        index = {f: k for k, f in enumerate(frames)}
        self._ia = np.array([index[self.model.getFrameId(c.frame_a)] for c in caps], dtype=int)
        self._ib = np.array([index[self.model.getFrameId(c.frame_b)] for c in caps], dtype=int)
        self._off_a = np.array([c.offset_a for c in caps], dtype=float).reshape(-1, 3)
        self._off_b = np.array([c.offset_b for c in caps], dtype=float).reshape(-1, 3)
        self.radii = np.array([c.radius for c in caps], dtype=float)
        self.names = tuple(c.name for c in caps)
        self._tables = ChainTables.from_model(self.model, frames)  # None: pinocchio does the kinematics
        if self._tables is not None:
            nj, nf = self.model.njoints, len(frames)
            self._buf = (np.empty((nj, 3, 3)), np.empty((nj, 3)), np.empty((nf, 3, 3)), np.empty((nf, 3)))

    def sphere_clearances(self, q: NDArray[np.float64], centres: NDArray[np.float64],
                          radii: NDArray[np.float64]) -> tuple[list[float], float, float, int]:
        """``(ee position (3,), ee clearance, whole-arm clearance, capsule index)`` at ``q`` against
        spheres ``centres`` (K >= 1, 3), ``radii`` (K,), world frame, m: one pass where compiled."""
        if self._tables is None or centres.shape[0] == 0:
            ee, a, b = self.segments(q)
            ee_clear = min((math.dist(ee, c) - r for c, r in zip(centres.tolist(), radii.tolist(), strict=True)),
                           default=math.inf)
            return (ee, ee_clear, *capsule_sphere_clearance(a, b, self.radii, centres, radii))
        o_rot, o_pos, f_rot, f_pos = self._buf
        out = np.empty(3)
        k = _sphere_clearances(q, *self._tables.args(), o_rot, o_pos, f_rot, f_pos, self._ia, self._ib, self._off_a,
                               self._off_b, self.radii, centres, radii, out)
        return f_pos[0].tolist(), float(out[0]), float(out[1]), int(k)

    def ee_position(self, q: NDArray[np.float64]) -> list[float]:
        """(3,) ee position at ``q``, world frame, m."""
        if self._tables is not None:
            o_rot, o_pos, f_rot, f_pos = self._buf
            forward_kinematics(q, *self._tables.args(), o_rot, o_pos, f_rot, f_pos)
            return f_pos[0].tolist()
        pin = self._pin
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, self.frames[0]).translation.tolist()

    def segments(self, q: NDArray[np.float64]) -> tuple[list[float], NDArray[np.float64], NDArray[np.float64]]:
        """``(ee position (3,), a (L, 3), b (L, 3))`` at ``q``, world frame, m."""
        if self._tables is not None:
            o_rot, o_pos, f_rot, f_pos = self._buf
            a, b = np.empty((self._ia.shape[0], 3)), np.empty((self._ia.shape[0], 3))
            _segments(q, *self._tables.args(), o_rot, o_pos, f_rot, f_pos, self._ia, self._ib, self._off_a,
                      self._off_b, a, b)
            return f_pos[0].tolist(), a, b
        pin, model, data = self._pin, self.model, self.data
        pin.forwardKinematics(model, data, q)
        update = pin.updateFramePlacement
        poses = [update(model, data, f) for f in self.frames]
        rot = np.array([m.rotation for m in poses])
        pos = np.array([m.translation for m in poses])
        a = pos[self._ia] + (rot[self._ia] @ self._off_a[:, :, None])[:, :, 0]
        b = pos[self._ib] + (rot[self._ib] @ self._off_b[:, :, None])[:, :, 0]
        return pos[0].tolist(), a, b


def capsule_sphere_clearance(a: NDArray[np.float64], b: NDArray[np.float64], radii: NDArray[np.float64],
                             centres: NDArray[np.float64], sphere_radii: NDArray[np.float64]) -> tuple[float, int]:
    """Exact capsule-to-sphere clearance.

    Args:
        a, b: (L, 3) capsule segment endpoints, world frame, m; radii: (L,) capsule radii, m.
        centres: (K, 3) sphere centres, m; sphere_radii: (K,) m.

    Returns:
        ``(distance, capsule index)`` of the closest pair (m, negative when penetrating);
        ``(inf, -1)`` with no spheres.
    """
    if centres.shape[0] == 0:
        return math.inf, -1
    return _capsule_sphere(a, b, radii, centres, sphere_radii)


@jit()
def _capsule_sphere(a, b, radii, centres, sphere_radii):  # compiled: the tick calls it every time
    best, best_k = math.inf, -1
    for k in range(a.shape[0]):
        ab0, ab1, ab2 = b[k, 0] - a[k, 0], b[k, 1] - a[k, 1], b[k, 2] - a[k, 2]
        den = max(ab0 * ab0 + ab1 * ab1 + ab2 * ab2, 1e-18)
        for j in range(centres.shape[0]):
            ac0, ac1, ac2 = centres[j, 0] - a[k, 0], centres[j, 1] - a[k, 1], centres[j, 2] - a[k, 2]
            t = min(max((ac0 * ab0 + ac1 * ab1 + ac2 * ab2) / den, 0.0), 1.0)
            d0, d1, d2 = ac0 - t * ab0, ac1 - t * ab1, ac2 - t * ab2
            dist = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) - sphere_radii[j] - radii[k]
            if dist < best:
                best, best_k = dist, k
    return best, best_k


@jit()
def _segments(q, parent, rot, pos, axis, kind, idx_q, frame_joint, frame_rot, frame_pos, o_rot, o_pos, f_rot,
              f_pos, ia, ib, off_a, off_b, a, b):
    forward_kinematics(q, parent, rot, pos, axis, kind, idx_q, frame_joint, frame_rot, frame_pos, o_rot, o_pos,
                       f_rot, f_pos)
    for k in range(ia.shape[0]):
        fa, fb = ia[k], ib[k]
        for r in range(3):
            a[k, r] = f_pos[fa, r] + f_rot[fa, r, 0] * off_a[k, 0] + f_rot[fa, r, 1] * off_a[k, 1] \
                + f_rot[fa, r, 2] * off_a[k, 2]
            b[k, r] = f_pos[fb, r] + f_rot[fb, r, 0] * off_b[k, 0] + f_rot[fb, r, 1] * off_b[k, 1] \
                + f_rot[fb, r, 2] * off_b[k, 2]


@jit()
def clamp_command(q_prev, qd_prev, q_cand, clamp_acceleration, adt2, vstep, lo, hi, dt, q_new, qd_new):
    """The loop's last line: move from q_prev towards q_cand within the acceleration (if asked: the step
    within ``qd_prev dt +- adt2``), velocity (``|dq| <= vstep``) and position limits; q_new, qd_new out."""
    for k in range(q_prev.shape[0]):
        dq = q_cand[k] - q_prev[k]
        if clamp_acceleration:
            base = qd_prev[k] * dt
            dq = min(max(dq, base - adt2[k]), base + adt2[k])
        dq = min(max(dq, -vstep[k]), vstep[k])
        q_new[k] = min(max(q_prev[k] + dq, lo[k]), hi[k])
        qd_new[k] = (q_new[k] - q_prev[k]) / dt


@jit()
def _sphere_clearances(q, parent, rot, pos, axis, kind, idx_q, frame_joint, frame_rot, frame_pos, o_rot, o_pos,
                       f_rot, f_pos, ia, ib, off_a, off_b, cap_radii, centres, sphere_radii, out):
    """Kinematics, capsule segments and both clearances in one call: out = [ee clearance, arm clearance];
    returns the closest capsule's index."""
    a, b = np.empty((ia.shape[0], 3)), np.empty((ia.shape[0], 3))
    _segments(q, parent, rot, pos, axis, kind, idx_q, frame_joint, frame_rot, frame_pos, o_rot, o_pos, f_rot, f_pos,
              ia, ib, off_a, off_b, a, b)
    ee_best = np.inf
    for j in range(centres.shape[0]):
        d0, d1, d2 = f_pos[0, 0] - centres[j, 0], f_pos[0, 1] - centres[j, 1], f_pos[0, 2] - centres[j, 2]
        ee_best = min(ee_best, math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) - sphere_radii[j])
    arm, k = _capsule_sphere(a, b, cap_radii, centres, sphere_radii)
    out[0], out[1] = ee_best, arm
    return k
