"""Compiled forward kinematics and frame Jacobians of serial 1-DoF chains, for the control tick (private).

pinocchio is the robot model and the reference (``tests/robot/test_kinematics.py`` holds these
functions to it); this module copies a model's joint tree into arrays once, so that the tick's
kinematics run inside one compiled call. Why: called from Python every 3.3 ms, each pinocchio or
numpy call finds the caches cold and costs 10-30x its warm time; a handful of compiled calls per tick
instead of dozens of small ones is what keeps the tick short in real time.

Supported joints: revolute and prismatic about one axis (pinocchio's R{X,Y,Z}, RevoluteUnaligned,
P{X,Y,Z}, PrismaticUnaligned), nq == nv; :meth:`ChainTables.from_model` returns None for any other
model (callers then use pinocchio). All poses are world frame ("to world from local"), m.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from .._jit import jit

_AXES = {"X": (1.0, 0.0, 0.0), "Y": (0.0, 1.0, 0.0), "Z": (0.0, 0.0, 1.0)}


class ChainTables:
    """A pinocchio model's joint tree and a few frames as arrays (built once per robot).

    Attributes:
        parent: (J,) parent joint index (joint 0 is the fixed world; parents come before children).
        rot, pos: (J, 3, 3), (J, 3) joint placements in their parent joint's frame.
        axis: (J, 3) motion axis in the joint frame; kind: (J,) 0 fixed (the world), 1 revolute,
            2 prismatic; idx_q: (J,) index of the joint's coordinate in q.
        frame_joint: (F,) parent joint of each requested frame; frame_rot, frame_pos: (F, 3, 3), (F, 3)
            its placement in that joint's frame.
    """

    def __init__(self, parent, rot, pos, axis, kind, idx_q, frame_joint, frame_rot, frame_pos) -> None:  # noqa: ANN001
        self.parent, self.rot, self.pos, self.axis, self.kind, self.idx_q = parent, rot, pos, axis, kind, idx_q
        self.frame_joint, self.frame_rot, self.frame_pos = frame_joint, frame_rot, frame_pos

    @classmethod
    def from_model(cls, model, frame_ids: list[int]) -> ChainTables | None:  # noqa: ANN001 - pinocchio.Model
        """Tables for ``model`` and the frames ``frame_ids``, or None if a joint is not supported."""
        if model.nq != model.nv:
            return None
        n = model.njoints
        parent = np.zeros(n, dtype=np.int64)
        rot = np.tile(np.eye(3), (n, 1, 1))
        pos = np.zeros((n, 3))
        axis = np.zeros((n, 3))
        kind = np.zeros(n, dtype=np.int64)
        idx_q = np.zeros(n, dtype=np.int64)
        for j in range(1, n):
            jm = model.joints[j]
            name = jm.shortname()
            if jm.nq != 1 or jm.nv != 1:
                return None
            if name in ("JointModelRX", "JointModelRY", "JointModelRZ"):
                kind[j], axis[j] = 1, _AXES[name[-1]]
            elif name in ("JointModelPX", "JointModelPY", "JointModelPZ"):
                kind[j], axis[j] = 2, _AXES[name[-1]]
            elif name == "JointModelRevoluteUnaligned":
                kind[j], axis[j] = 1, np.asarray(jm.extract().axis, dtype=float)
            elif name == "JointModelPrismaticUnaligned":
                kind[j], axis[j] = 2, np.asarray(jm.extract().axis, dtype=float)
            else:
                return None
            parent[j] = model.parents[j]
            if parent[j] >= j:
                return None
            placement = model.jointPlacements[j]
            rot[j], pos[j] = placement.rotation, placement.translation
            idx_q[j] = jm.idx_q
        frames = [model.frames[f] for f in frame_ids]
        return cls(parent, rot, pos, axis, kind, idx_q,
                   np.array([f.parentJoint for f in frames], dtype=np.int64),
                   np.array([f.placement.rotation for f in frames], dtype=float).reshape(-1, 3, 3),
                   np.array([f.placement.translation for f in frames], dtype=float).reshape(-1, 3))

    def args(self) -> tuple[NDArray, ...]:
        """The arrays in the kernels' argument order."""
        return (self.parent, self.rot, self.pos, self.axis, self.kind, self.idx_q, self.frame_joint,
                self.frame_rot, self.frame_pos)


@jit()
def _axis_rotation(ax, ay, az, angle, out):
    """out = rotation by ``angle`` about the unit axis (ax, ay, az) (Rodrigues)."""
    c, s = math.cos(angle), math.sin(angle)
    t = 1.0 - c
    out[0, 0], out[0, 1], out[0, 2] = c + ax * ax * t, ax * ay * t - az * s, ax * az * t + ay * s
    out[1, 0], out[1, 1], out[1, 2] = ay * ax * t + az * s, c + ay * ay * t, ay * az * t - ax * s
    out[2, 0], out[2, 1], out[2, 2] = az * ax * t - ay * s, az * ay * t + ax * s, c + az * az * t


@jit()
def forward_kinematics(q, parent, rot, pos, axis, kind, idx_q, frame_joint, frame_rot, frame_pos,
                       o_rot, o_pos, f_rot, f_pos):
    """Joint placements o_rot (J, 3, 3), o_pos (J, 3) and frame placements f_rot (F, 3, 3), f_pos (F, 3)
    at q, world frame, in place."""
    m = np.empty((3, 3))
    lr = np.empty((3, 3))
    o_rot[0] = np.eye(3)
    o_pos[0] = 0.0
    for j in range(1, parent.shape[0]):
        # local = placement * motion(q); world = parent world * local
        p = parent[j]
        lr[:, :] = rot[j]
        lp0, lp1, lp2 = pos[j, 0], pos[j, 1], pos[j, 2]
        qj = q[idx_q[j]]
        if kind[j] == 1:
            _axis_rotation(axis[j, 0], axis[j, 1], axis[j, 2], qj, m)
            for r in range(3):
                a0, a1, a2 = rot[j, r, 0], rot[j, r, 1], rot[j, r, 2]
                for c in range(3):
                    lr[r, c] = a0 * m[0, c] + a1 * m[1, c] + a2 * m[2, c]
        elif kind[j] == 2:
            for r in range(3):
                d = rot[j, r, 0] * axis[j, 0] + rot[j, r, 1] * axis[j, 1] + rot[j, r, 2] * axis[j, 2]
                if r == 0:
                    lp0 += d * qj
                elif r == 1:
                    lp1 += d * qj
                else:
                    lp2 += d * qj
        for r in range(3):
            a0, a1, a2 = o_rot[p, r, 0], o_rot[p, r, 1], o_rot[p, r, 2]
            for c in range(3):
                o_rot[j, r, c] = a0 * lr[0, c] + a1 * lr[1, c] + a2 * lr[2, c]
            o_pos[j, r] = o_pos[p, r] + a0 * lp0 + a1 * lp1 + a2 * lp2
    for f in range(frame_joint.shape[0]):
        p = frame_joint[f]
        for r in range(3):
            a0, a1, a2 = o_rot[p, r, 0], o_rot[p, r, 1], o_rot[p, r, 2]
            for c in range(3):
                f_rot[f, r, c] = a0 * frame_rot[f, 0, c] + a1 * frame_rot[f, 1, c] + a2 * frame_rot[f, 2, c]
            f_pos[f, r] = o_pos[p, r] + a0 * frame_pos[f, 0] + a1 * frame_pos[f, 1] + a2 * frame_pos[f, 2]


@jit()
def frame_jacobian(frame, parent, axis, kind, idx_q, frame_joint, o_rot, o_pos, f_pos, jac):
    """jac (6, nv) of frame ``frame`` in pinocchio's LOCAL_WORLD_ALIGNED convention (linear velocity of
    the frame's origin, then angular velocity, world axes), from a :func:`forward_kinematics` result."""
    jac[:, :] = 0.0
    px, py, pz = f_pos[frame, 0], f_pos[frame, 1], f_pos[frame, 2]
    j = frame_joint[frame]
    while j > 0:  # the frame's support: its joint and that joint's ancestors
        k = idx_q[j]
        a0 = o_rot[j, 0, 0] * axis[j, 0] + o_rot[j, 0, 1] * axis[j, 1] + o_rot[j, 0, 2] * axis[j, 2]
        a1 = o_rot[j, 1, 0] * axis[j, 0] + o_rot[j, 1, 1] * axis[j, 1] + o_rot[j, 1, 2] * axis[j, 2]
        a2 = o_rot[j, 2, 0] * axis[j, 0] + o_rot[j, 2, 1] * axis[j, 1] + o_rot[j, 2, 2] * axis[j, 2]
        if kind[j] == 1:
            d0, d1, d2 = px - o_pos[j, 0], py - o_pos[j, 1], pz - o_pos[j, 2]
            jac[0, k], jac[1, k], jac[2, k] = a1 * d2 - a2 * d1, a2 * d0 - a0 * d2, a0 * d1 - a1 * d0
            jac[3, k], jac[4, k], jac[5, k] = a0, a1, a2
        else:
            jac[0, k], jac[1, k], jac[2, k] = a0, a1, a2
        j = parent[j]


@jit()
def log3(r, out):
    """out = the rotation vector (axis * angle, angle in [0, pi]) of the rotation matrix r (3, 3)."""
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    cos_t = min(max(0.5 * (tr - 1.0), -1.0), 1.0)
    w0, w1, w2 = r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]  # 2 sin(theta) axis
    theta = math.atan2(0.5 * math.sqrt(w0 * w0 + w1 * w1 + w2 * w2), cos_t)  # acos loses digits near pi
    if theta < 1e-4:  # theta / (2 sin theta) ~ 1/2 + theta^2 / 12
        k = 0.5 + theta * theta / 12.0
        out[0], out[1], out[2] = k * w0, k * w1, k * w2
        return
    if theta < math.pi - 1e-3:
        k = theta / (2.0 * math.sin(theta))
        out[0], out[1], out[2] = k * w0, k * w1, k * w2
        return
    # near pi, from R = cos(t) I + sin(t) [a]x + (1 - cos(t)) a a^T: the axis from the symmetric part
    # (the largest diagonal entry is the best conditioned), its sign from the skew part
    i = 0
    if r[1, 1] > r[i, i]:
        i = 1
    if r[2, 2] > r[i, i]:
        i = 2
    a = np.empty(3)
    a[i] = math.sqrt(max((r[i, i] - cos_t) / (1.0 - cos_t), 0.0))
    for c in range(3):
        if c != i:
            a[c] = 0.5 * (r[i, c] + r[c, i]) / ((1.0 - cos_t) * a[i])
    norm = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
    sign = 1.0 if (a[0] * w0 + a[1] * w1 + a[2] * w2) >= 0.0 else -1.0
    for c in range(3):
        out[c] = sign * theta * a[c] / norm
