"""Differential inverse kinematics: prioritised damped least squares with joint and velocity limits.

One tick maps the current configuration ``q`` and a desired ee position ``x*`` (world frame, m) to
the next configuration, in three priority levels:

1. position (primary): ``dq1 = J_p^+ e_p`` with ``e_p = x* - x(q)`` (clipped to ``max_position_step``)
   and the damped pseudo-inverse ``J^+ = J^T (J J^T + lambda^2 I)^-1``;
2. orientation (secondary, optional): ``dq2 = dq1 + (J_r N_1)^+ (k_r e_r - J_r dq1)`` with
   ``N_1 = I - J_p^+ J_p`` and ``e_r = log(R* R(q)^T)`` (world axes), so it never disturbs the position;
   ``R*`` is ``target_rot``, or the ee rotation at the robot's ``home`` when ``hold_orientation``;
3. posture (null space of both): ``N_2 (k_h (q_home - q) + limit repulsion)``.

Jacobians are pinocchio's ``LOCAL_WORLD_ALIGNED`` frame Jacobians (``computeFrameJacobian``).

Limits, per tick:

* velocity: ``|dq_i| <= v_max_i dt``, by priority: the null-space part (orientation, posture) is
  shortened first; only if the position step alone is too fast is it scaled down (direction kept);
* position: joints that the (scaled) step would push past a limit are moved exactly to it and
  locked, and the tasks are re-solved with the remaining joints (up to ``limit_passes`` times); a
  final clip guarantees ``q_lower <= q_new <= q_upper``. Joints within ``limit_margin`` of a limit are
  also pushed away in the null space.

``ik_step`` is the single-tick API for the 300 Hz loop; ``solve`` iterates it offline.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from .._jit import jit
from ._kinematics import ChainTables, forward_kinematics, frame_jacobian, log3
from .model import RobotModel

__all__ = ["DLSIK", "IKConfig", "IKResult", "ik_step", "solve"]


@dataclass(frozen=True)
class IKConfig:
    """Gains and limits of the differential IK.

    Attributes:
        damping: DLS damping lambda of the position task, m.
        orientation_damping: DLS damping of the orientation task, rad.
        hold_orientation: with no ``target_rot``, hold the ee orientation of the ``home`` pose as the
            secondary task; if False, orientation is free (position + posture only).
        orientation_rate: orientation error correction rate, 1/s (fraction ``min(1, rate dt)`` per tick).
        posture_rate: pull towards ``home`` in the null space, 1/s.
        limit_margin: joints closer than this to a limit (rad) are pushed away in the null space.
        limit_rate: strength of that push, 1/s at the limit.
        max_position_step: position error corrected in one tick at most, m.
        limit_passes: re-solves after locking joints at their limits.
    """

    damping: float = 0.01
    orientation_damping: float = 0.05
    hold_orientation: bool = True
    orientation_rate: float = 20.0
    posture_rate: float = 1.0
    limit_margin: float = 0.15
    limit_rate: float = 2.0
    max_position_step: float = 0.05
    limit_passes: int = 2

    def __post_init__(self) -> None:
        for name in ("damping", "orientation_damping", "max_position_step"):
            if not getattr(self, name) > 0:
                raise ValueError(f"IKConfig.{name} must be positive, got {getattr(self, name)}")
        for name in ("orientation_rate", "posture_rate", "limit_margin", "limit_rate"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"IKConfig.{name} must be non-negative, got {getattr(self, name)}")
        if self.limit_passes < 0:
            raise ValueError(f"IKConfig.limit_passes must be >= 0, got {self.limit_passes}")


@dataclass(frozen=True)
class IKResult:
    """Outcome of ``solve``.

    Attributes:
        q: (nq,) final configuration, rad (within the joint limits).
        position_error: final ee position error norm, m.
        rotation_error: final ee rotation error angle, rad (0.0 if no ``target_rot`` was given).
        iterations: ticks run.
        converged: ``position_error <= tol`` (and ``rotation_error <= rot_tol`` with a ``target_rot``).
    """

    q: NDArray[np.float64]
    position_error: float
    rotation_error: float
    iterations: int
    converged: bool


_NULL_EPS = 1e-3  # m/rad; regularises the (otherwise exact) position null-space projector
_NO_ROTATION = np.zeros(3)
_IDENTITY = np.eye(3)


class DLSIK:
    """Preallocated differential IK for one ``RobotModel`` (owns its own ``pinocchio.Data``).

    Args:
        robot: the robot; it must have nq == nv (revolute / prismatic joints).
        config: gains; ``IKConfig()`` if ``None``.
    """

    def __init__(self, robot: RobotModel, config: IKConfig | None = None) -> None:
        if robot.nq != robot.nv:
            raise ValueError(f"DLSIK needs nq == nv, got nq={robot.nq}, nv={robot.nv}")
        self.robot = robot
        self.config = config or IKConfig()
        self._model = robot.model
        self._data = robot.model.createData()
        self._fid = robot.ee_frame_id
        self._lo = robot.q_lower.copy()
        self._hi = robot.q_upper.copy()
        self._vmax = robot.v_max.copy()
        self._home = robot.home.copy()
        self.home_rotation = robot.forward_kinematics(robot.home)[1]
        self._lo_m = self._lo + self.config.limit_margin
        self._hi_m = self._hi - self.config.limit_margin
        self._lwa = pin.LOCAL_WORLD_ALIGNED
        self._dt = -1.0
        # the whole tick in one compiled call where the chain allows it (else pinocchio + the kernel)
        self._tables = ChainTables.from_model(self._model, [self._fid])

    def step(
        self,
        q: ArrayLike,
        target_pos: ArrayLike,
        dt: float,
        target_rot: ArrayLike | None = None,
    ) -> NDArray[np.float64]:
        """One IK tick.

        Args:
            q: (nq,) current configuration, rad; clipped to the position limits first.
            target_pos: (3,) desired ee position, world frame, m.
            dt: tick length, s (> 0); bounds the step by the velocity limits.
            target_rot: (3, 3) desired ee rotation (to world from ee) as the secondary task; ``None``
                holds the home orientation or leaves it free (``IKConfig.hold_orientation``).

        Returns:
            (nq,) next configuration, within the limits, with ``|q_new - q| <= v_max dt``.
        """
        cfg = self.config
        if dt != self._dt:
            if not dt > 0:
                raise ValueError(f"dt must be positive, got {dt}")
            self._dt = dt
            self._k_post = min(1.0, cfg.posture_rate * dt)
            self._k_rot = min(1.0, cfg.orientation_rate * dt)
            self._k_lim = cfg.limit_rate * dt / cfg.limit_margin if cfg.limit_margin > 0 else 0.0
        lo, hi = self._lo, self._hi
        if target_rot is None and cfg.hold_orientation:
            target_rot = self.home_rotation
        if self._tables is not None:
            q_new = np.empty(self._lo.shape[0])
            _ik_step_chain(np.asarray(q, dtype=float), np.asarray(target_pos, dtype=float), target_rot is not None,
                           _IDENTITY if target_rot is None else np.asarray(target_rot, dtype=float), lo, hi,
                           self._lo_m, self._hi_m, self._home, self._vmax * dt, self._k_post, self._k_lim,
                           self._k_rot, cfg.damping**2, cfg.orientation_damping**2, _NULL_EPS**2,
                           cfg.max_position_step, cfg.limit_passes, *self._tables.args(), q_new)
            return q_new
        q = np.minimum(np.maximum(np.asarray(q, dtype=float), lo), hi)
        jac = pin.computeFrameJacobian(self._model, self._data, q, self._fid, self._lwa)
        pose = self._data.oMf[self._fid]
        e_p = np.asarray(target_pos, dtype=float) - pose.translation
        norm = math.sqrt(e_p @ e_p)
        if norm > cfg.max_position_step:
            e_p *= cfg.max_position_step / norm
        e_r = _NO_ROTATION
        if target_rot is not None:
            e_r = pin.log3(np.asarray(target_rot, dtype=float) @ pose.rotation.T) * self._k_rot
        q_new = np.empty_like(q)
        _ik_tick(q, jac, e_p, target_rot is not None, e_r, lo, hi, self._lo_m, self._hi_m,
                 self._home, self._vmax * dt, self._k_post, self._k_lim, cfg.damping**2, cfg.orientation_damping**2,
                 _NULL_EPS**2, cfg.limit_passes, q_new)
        return q_new

    def solve(
        self,
        target: ArrayLike,
        q0: ArrayLike | None = None,
        iters: int = 500,
        *,
        target_rot: ArrayLike | None = None,
        tol: float = 1e-4,
        rot_tol: float = 1e-3,
        dt: float = 0.02,
    ) -> IKResult:
        """Iterate ``step`` towards a fixed target (offline use).

        Args:
            target: (3,) ee position, world frame, m.
            q0: (nq,) initial configuration, rad; ``home`` if ``None``.
            iters: maximum ticks.
            target_rot: optional (3, 3) ee rotation (secondary task).
            tol: position tolerance, m.
            rot_tol: rotation tolerance, rad (only with ``target_rot``).
            dt: pseudo tick length, s (bounds each iteration's step by ``v_max dt``). Much longer
                ticks make null-space motions (orientation, posture) large enough that their
                second-order effect on the position stalls convergence near 1 mm.
        """
        target = np.asarray(target, dtype=float)
        if target.shape != (3,):
            raise ValueError(f"target must have shape (3,), got {target.shape}")
        q = self.robot.home.copy() if q0 is None else self.robot.clip(q0)
        rot_t = None if target_rot is None else np.asarray(target_rot, dtype=float)
        it = 0
        err_p, err_r = self._errors(q, target, rot_t)
        while it < iters and not (err_p <= tol and err_r <= rot_tol):
            q = self.step(q, target, dt, rot_t)
            it += 1
            err_p, err_r = self._errors(q, target, rot_t)
        return IKResult(q, err_p, err_r, it, bool(err_p <= tol and err_r <= rot_tol))

    def _errors(
        self, q: NDArray[np.float64], target: NDArray[np.float64], rot: NDArray[np.float64] | None
    ) -> tuple[float, float]:
        pin.framesForwardKinematics(self._model, self._data, q)
        pose = self._data.oMf[self._fid]
        err_p = float(np.linalg.norm(target - pose.translation))
        err_r = 0.0 if rot is None else float(np.linalg.norm(pin.log3(rot @ pose.rotation.T)))
        return err_p, err_r


def _solver(robot: RobotModel, config: IKConfig | None) -> DLSIK:
    key = config or IKConfig()
    cache = robot._ik_cache
    solver = cache.get(key)
    if solver is None:
        solver = cache[key] = DLSIK(robot, key)
    return solver  # type: ignore[return-value]


def ik_step(
    robot: RobotModel,
    q: ArrayLike,
    target_pos: ArrayLike,
    dt: float,
    target_rot: ArrayLike | None = None,
    *,
    config: IKConfig | None = None,
) -> NDArray[np.float64]:
    """One IK tick for ``robot`` (a cached ``DLSIK`` per robot and config); see ``DLSIK.step``.

    Args:
        robot: the robot model.
        q: (nq,) current configuration, rad.
        target_pos: (3,) desired ee position, world frame, m.
        dt: tick length, s.
        target_rot: optional (3, 3) desired ee rotation, to world from ee.
        config: IK gains; ``IKConfig()`` if ``None``.

    Returns:
        (nq,) next configuration, rad, within position limits and ``|dq| <= v_max dt``.
    """
    return _solver(robot, config).step(q, target_pos, dt, target_rot)


def solve(
    robot: RobotModel,
    target: ArrayLike,
    q0: ArrayLike | None = None,
    iters: int = 500,
    *,
    target_rot: ArrayLike | None = None,
    tol: float = 1e-4,
    config: IKConfig | None = None,
) -> IKResult:
    """Offline IK to a fixed ee position (and optional rotation); see ``DLSIK.solve``."""
    return _solver(robot, config).solve(target, q0, iters, target_rot=target_rot, tol=tol)


# --- the tick's arithmetic, compiled (reactive_dmp._jit): a 7-joint DLS is dozens of 3-vector and
# 3x3 operations, where numpy's per-call overhead was most of the control loop's tick time


@jit()
def _inv3(a00, a01, a02, a11, a12, a22, out):
    """Inverse of the symmetric positive definite 3x3 matrix [[a00 a01 a02] [. a11 a12] [. . a22]]."""
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    k = 1.0 / (a00 * c00 + a01 * c01 + a02 * c02)
    out[0, 0], out[0, 1], out[0, 2] = c00 * k, c01 * k, c02 * k
    out[1, 0], out[1, 1], out[1, 2] = c01 * k, c11 * k, c12 * k
    out[2, 0], out[2, 1], out[2, 2] = c02 * k, c12 * k, c22 * k


@jit()
def _gram_inv(j, lam2, out):
    """out = (j j^T + lam2 I)^-1 for j (3, n)."""
    g = np.zeros((3, 3))
    for r in range(3):
        for c in range(r, 3):
            acc = 0.0
            for k in range(j.shape[1]):
                acc += j[r, k] * j[c, k]
            g[r, c] = acc
    _inv3(g[0, 0] + lam2, g[0, 1], g[0, 2], g[1, 1] + lam2, g[1, 2], g[2, 2] + lam2, out)


@jit()
def _solve_levels(jp, e_p, jr, e_r, has_rot, z, lam2, lam2_r, eps2, dq_p, dq_n):
    """The prioritised DLS step (the module docstring's levels 1-3): dq_p, dq_n (n,) in place.

    ``dq_p = J_p^+ e_p`` with the damped pseudo-inverse; ``dq_n = N_1 z`` plus, with the orientation
    task, ``(J_r N_1)^+ (e_r - J_r (dq_p + N_1 z))``; ``N_1`` uses the (nearly) exact projector, as a
    damped one lets the lower tasks leak into the position along weak directions.
    """
    n = jp.shape[1]
    inv_d = np.empty((3, 3))
    inv_e = np.empty((3, 3))
    _gram_inv(jp, lam2, inv_d)
    _gram_inv(jp, eps2, inv_e)
    proj = np.empty((n, 3))  # J_p^T inv_e (explicit loops: no BLAS call for 7x3)
    for k in range(n):
        for c in range(3):
            proj[k, c] = jp[0, k] * inv_e[0, c] + jp[1, k] * inv_e[1, c] + jp[2, k] * inv_e[2, c]
    jz = np.zeros(3)
    for r in range(3):
        for k in range(n):
            jz[r] += jp[r, k] * z[k]
    for k in range(n):
        dq_p[k] = ((jp[0, k] * inv_d[0, 0] + jp[1, k] * inv_d[1, 0] + jp[2, k] * inv_d[2, 0]) * e_p[0]
                   + (jp[0, k] * inv_d[0, 1] + jp[1, k] * inv_d[1, 1] + jp[2, k] * inv_d[2, 1]) * e_p[1]
                   + (jp[0, k] * inv_d[0, 2] + jp[1, k] * inv_d[1, 2] + jp[2, k] * inv_d[2, 2]) * e_p[2])
        dq_n[k] = z[k] - (proj[k, 0] * jz[0] + proj[k, 1] * jz[1] + proj[k, 2] * jz[2])
    if not has_rot:
        return
    # jrn = J_r N_1 = J_r - (J_r proj) J_p
    jr_proj = np.zeros((3, 3))
    for r in range(3):
        for c in range(3):
            for k in range(n):
                jr_proj[r, c] += jr[r, k] * proj[k, c]
    jrn = np.empty((3, n))
    for r in range(3):
        for k in range(n):
            jrn[r, k] = jr[r, k] - (jr_proj[r, 0] * jp[0, k] + jr_proj[r, 1] * jp[1, k]
                                     + jr_proj[r, 2] * jp[2, k])
    inv_r = np.empty((3, 3))
    _gram_inv(jrn, lam2_r, inv_r)
    res = np.empty(3)
    for r in range(3):
        acc = e_r[r]
        for k in range(n):
            acc -= jr[r, k] * (dq_p[k] + dq_n[k])
        res[r] = acc
    w = np.empty(3)
    for r in range(3):
        w[r] = inv_r[r, 0] * res[0] + inv_r[r, 1] * res[1] + inv_r[r, 2] * res[2]
    for k in range(n):
        dq_n[k] += jrn[0, k] * w[0] + jrn[1, k] * w[1] + jrn[2, k] * w[2]


@jit()
def _velocity_bound(dq_p, dq_n, vstep, out):
    """out = ``dq_p + alpha dq_n`` within ``|dq| <= vstep``, keeping the position part first.

    The position step ``dq_p`` is scaled down uniformly if it alone is too fast (and the null-space
    step dropped); otherwise ``alpha`` in [0, 1] is the largest that fits.
    """
    n = dq_p.shape[0]
    worst = 0.0
    for k in range(n):
        worst = max(worst, abs(dq_p[k] + dq_n[k]) / vstep[k])
    if worst <= 1.0:
        for k in range(n):
            out[k] = dq_p[k] + dq_n[k]
        return
    s = 0.0
    for k in range(n):
        s = max(s, abs(dq_p[k]) / vstep[k])
    if s >= 1.0:
        for k in range(n):
            out[k] = dq_p[k] / s
        return
    alpha = 1.0
    for k in range(n):
        if dq_n[k] != 0.0:
            a = (math.copysign(vstep[k], dq_n[k]) - dq_p[k]) / dq_n[k]
            if a < alpha:  # a NaN compares False: skipped, like nanmin
                alpha = a
    for k in range(n):
        out[k] = dq_p[k] + alpha * dq_n[k]


@jit()
def _ik_tick(q, jac, e_p, has_rot, e_r, lo, hi, lo_m, hi_m, home, vstep, k_post, k_lim, lam2, lam2_r, eps2,
             passes, q_new):
    """One DLS tick from the (clipped) q, the frame Jacobian jac (6, n) and the position error e_p (already
    clipped to the step), into q_new; joints pushed past a limit are locked there and the tasks
    re-solved with the others, up to ``passes`` times, then clipped."""
    n = q.shape[0]
    z = np.empty(n)
    for k in range(n):
        z[k] = (home[k] - q[k]) * k_post
        if k_lim != 0.0:
            z[k] += (max(0.0, lo_m[k] - q[k]) - max(0.0, q[k] - hi_m[k])) * k_lim
    jp = jac[:3].copy()
    jr = jac[3:].copy()
    jp_a, jr_a = jp.copy(), jr.copy()
    ep_a, er_a, z_a = e_p.copy(), e_r.copy(), z.copy()
    active = np.ones(n)
    dq_fix = np.zeros(n)
    locked = False
    dq_p, dq_n, dq = np.empty(n), np.empty(n), np.empty(n)
    for attempt in range(passes + 1):
        if locked:  # locked joints move by dq_fix (onto their limit); the tasks use the others
            for r in range(3):
                fp = 0.0
                fr = 0.0
                for k in range(n):
                    fp += jp[r, k] * dq_fix[k]
                    fr += jr[r, k] * dq_fix[k]
                ep_a[r] = e_p[r] - fp
                er_a[r] = e_r[r] - fr
                for k in range(n):
                    jp_a[r, k] = jp[r, k] * active[k]
                    jr_a[r, k] = jr[r, k] * active[k]
            for k in range(n):
                z_a[k] = z[k] * active[k]
        _solve_levels(jp_a, ep_a, jr_a, er_a, has_rot, z_a, lam2, lam2_r, eps2, dq_p, dq_n)
        if locked:
            for k in range(n):
                dq_p[k] = dq_p[k] * active[k] + dq_fix[k]
                dq_n[k] = dq_n[k] * active[k]
        _velocity_bound(dq_p, dq_n, vstep, dq)
        over = False
        for k in range(n):
            raw = q[k] + dq[k]
            q_new[k] = min(max(raw, lo[k]), hi[k])
            if q_new[k] != raw:
                over = True
        if attempt == passes or not over:
            break
        for k in range(n):  # lock the offending joints at their limits
            raw = q[k] + dq[k]
            keep = q_new[k] == raw and active[k] > 0.0
            active[k] = 1.0 if keep else 0.0
            dq_fix[k] = 0.0 if keep else q_new[k] - q[k]
        locked = True


@jit()
def _ik_step_chain(q_in, target, has_rot, target_rot, lo, hi, lo_m, hi_m, home, vstep, k_post, k_lim, k_rot, lam2,
                   lam2_r, eps2, max_step, passes, parent, rot, pos, axis, kind, idx_q, frame_joint, frame_rot,
                   frame_pos, q_new):
    """``DLSIK.step`` in one call: clip, kinematics (:mod:`._kinematics`, frame 0 the ee), errors, tick."""
    n = q_in.shape[0]
    q = np.empty(n)
    for k in range(n):
        q[k] = min(max(q_in[k], lo[k]), hi[k])
    nj = parent.shape[0]
    o_rot, o_pos = np.empty((nj, 3, 3)), np.empty((nj, 3))
    f_rot, f_pos = np.empty((frame_joint.shape[0], 3, 3)), np.empty((frame_joint.shape[0], 3))
    forward_kinematics(q, parent, rot, pos, axis, kind, idx_q, frame_joint, frame_rot, frame_pos, o_rot, o_pos,
                       f_rot, f_pos)
    jac = np.empty((6, n))
    frame_jacobian(0, parent, axis, kind, idx_q, frame_joint, o_rot, o_pos, f_pos, jac)
    e_p = np.empty(3)
    for r in range(3):
        e_p[r] = target[r] - f_pos[0, r]
    norm = math.sqrt(e_p[0] * e_p[0] + e_p[1] * e_p[1] + e_p[2] * e_p[2])
    if norm > max_step:
        for r in range(3):
            e_p[r] *= max_step / norm
    e_r = np.zeros(3)
    if has_rot:
        m = np.empty((3, 3))  # target_rot @ R^T
        for r in range(3):
            for c in range(3):
                m[r, c] = (target_rot[r, 0] * f_rot[0, c, 0] + target_rot[r, 1] * f_rot[0, c, 1]
                           + target_rot[r, 2] * f_rot[0, c, 2])
        log3(m, e_r)
        for r in range(3):
            e_r[r] *= k_rot
    _ik_tick(q, jac, e_p, has_rot, e_r, lo, hi, lo_m, hi_m, home, vstep, k_post, k_lim, lam2, lam2_r, eps2, passes,
             q_new)
