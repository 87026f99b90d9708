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


def _inv_sym3(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Inverse of a symmetric positive definite (3, 3) matrix by cofactors (faster than LAPACK here)."""
    m00, m01, m02, _, m11, m12, _, _, m22 = a.ravel().tolist()
    c00 = m11 * m22 - m12 * m12
    c01 = m02 * m12 - m01 * m22
    c02 = m01 * m12 - m02 * m11
    c11 = m00 * m22 - m02 * m02
    c12 = m01 * m02 - m00 * m12
    c22 = m00 * m11 - m01 * m01
    k = 1.0 / (m00 * c00 + m01 * c01 + m02 * c02)
    c01 *= k
    c02 *= k
    c12 *= k
    return np.array((c00 * k, c01, c02, c01, c11 * k, c12, c02, c12, c22 * k)).reshape(3, 3)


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
        self._lam2 = self.config.damping**2 * np.eye(3)
        self._lam2_r = self.config.orientation_damping**2 * np.eye(3)
        self._eps2 = _NULL_EPS**2 * np.eye(3)
        self._lo = robot.q_lower.copy()
        self._hi = robot.q_upper.copy()
        self._vmax = robot.v_max.copy()
        self._home = robot.home.copy()
        self.home_rotation = robot.forward_kinematics(robot.home)[1]
        self._lo_m = self._lo + self.config.limit_margin
        self._hi_m = self._hi - self.config.limit_margin
        self._lwa = pin.LOCAL_WORLD_ALIGNED
        self._dt = -1.0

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
            self._inv_vstep = 1.0 / (self._vmax * dt)
            self._k_post = min(1.0, cfg.posture_rate * dt)
            self._k_rot = min(1.0, cfg.orientation_rate * dt)
            self._k_lim = cfg.limit_rate * dt / cfg.limit_margin if cfg.limit_margin > 0 else 0.0
        lo, hi = self._lo, self._hi
        q = np.minimum(np.maximum(np.asarray(q, dtype=float), lo), hi)
        jac = pin.computeFrameJacobian(self._model, self._data, q, self._fid, self._lwa)
        pose = self._data.oMf[self._fid]
        e_p = np.asarray(target_pos, dtype=float) - pose.translation
        norm = math.sqrt(e_p @ e_p)
        if norm > cfg.max_position_step:
            e_p *= cfg.max_position_step / norm
        jp = jac[:3]
        if target_rot is None and cfg.hold_orientation:
            target_rot = self.home_rotation
        if target_rot is not None:
            jr = jac[3:]
            e_r = pin.log3(np.asarray(target_rot, dtype=float) @ pose.rotation.T) * self._k_rot
        else:
            jr = e_r = None
        # posture and joint-limit repulsion, a joint-space step (rad)
        z = (self._home - q) * self._k_post
        if self._k_lim:
            z += (np.maximum(0.0, self._lo_m - q) - np.maximum(0.0, q - self._hi_m)) * self._k_lim
        active = None
        dq_fix = None
        for attempt in range(cfg.limit_passes + 1):
            dq_p, dq_n = self._solve(jp, e_p, jr, e_r, z, active, dq_fix)
            q_new = q + self._velocity_bound(dq_p, dq_n)
            clipped = np.minimum(np.maximum(q_new, lo), hi)
            if attempt == cfg.limit_passes:
                break
            over = clipped != q_new
            if not over.any():
                break
            # lock the offending joints at their limits and re-solve the tasks with the others
            keep = ~over if active is None else (active > 0) & ~over
            active = keep.astype(float)
            dq_fix = np.where(keep, 0.0, clipped - q)
        return clipped

    def _solve(
        self,
        jp: NDArray[np.float64],
        e_p: NDArray[np.float64],
        jr: NDArray[np.float64] | None,
        e_r: NDArray[np.float64] | None,
        z: NDArray[np.float64],
        active: NDArray[np.float64] | None,
        dq_fix: NDArray[np.float64] | None,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Prioritised DLS step: ``(dq_p, dq_n)``, (nv,) each, the position part and the null-space part.

        Recursive form ``dq_k = dq_{k-1} + (J_k N_{k-1})^+ (e_k - J_k dq_{k-1})`` starting from the
        posture step, equal to projecting each lower level into the null space of the higher ones.
        The position step uses the damped pseudo-inverse, but its null-space projector ``N_1`` the
        (nearly) exact one: a damped ``N_1`` would let the lower tasks leak into the position by
        ``lambda^2 / (sigma^2 + lambda^2)`` along weak directions and stall it near singularities.
        With ``active`` (0/1 per joint), inactive joints are locked and move by ``dq_fix`` (counted in
        ``dq_p``) instead.
        """
        if active is not None:
            e_p = e_p - jp @ dq_fix
            jp = jp * active
            z = z * active
            if jr is not None:
                e_r = e_r - jr @ dq_fix
                jr = jr * active
        a = jp @ jp.T
        jp_pinv = jp.T @ _inv_sym3(a + self._lam2)  # (n, 3) damped, for the position step
        jp_proj = jp.T @ _inv_sym3(a + self._eps2)  # (n, 3) ~exact, for the null-space projector N_1
        dq_p = jp_pinv @ e_p
        dq_n = z - jp_proj @ (jp @ z)
        if jr is not None:
            jrn = jr - (jr @ jp_proj) @ jp  # J_r N_1
            dq_n += jrn.T @ (_inv_sym3(jrn @ jrn.T + self._lam2_r) @ (e_r - jr @ (dq_p + dq_n)))
        if active is not None:
            return dq_p * active + dq_fix, dq_n * active
        return dq_p, dq_n

    def _velocity_bound(self, dq_p: NDArray[np.float64], dq_n: NDArray[np.float64]) -> NDArray[np.float64]:
        """``dq_p + alpha dq_n`` within ``v_max dt``, keeping the position part first.

        The position step ``dq_p`` is scaled down uniformly if it alone is too fast (and the
        null-space step dropped); otherwise ``alpha`` in [0, 1] is the largest that fits.
        """
        inv = self._inv_vstep
        dq = dq_p + dq_n
        if (np.abs(dq) * inv).max() <= 1.0:
            return dq
        s = (np.abs(dq_p) * inv).max()
        if s >= 1.0:
            return dq_p / s
        vstep = self._vmax * self._dt
        with np.errstate(divide="ignore", invalid="ignore"):
            alpha = (np.copysign(vstep, dq_n) - dq_p) / dq_n
        alpha = np.nanmin(np.where(dq_n == 0.0, np.inf, alpha))
        return dq_p + min(1.0, float(alpha)) * dq_n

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
