"""A generic kinematic robot model on top of pinocchio.

``RobotModel`` wraps any fixed-base pinocchio model with one end-effector frame: joint names and
limits, forward kinematics and frame Jacobians in the world frame, a ``home`` configuration, and a
set of collision capsules (one or more per link) for whole-arm clearance. The WAM (built here from
its DH table) and the Franka Panda (from ``example-robot-data``) come with default placements in the
paper's workspace; any other arm loads with ``RobotModel.from_urdf``.

Frames: every position and rotation a public method returns is in the world frame, in metres. The
robot's root link is placed in the world by ``base_transform`` (4x4, to the world frame from the root
link frame), folded into the pinocchio model at construction so pinocchio's ``oMf`` are world poses.

Thread safety: each ``RobotModel`` owns one ``pinocchio.Data`` that its methods overwrite; use one
model per thread (``copy()``), or guard it with a lock. The IK solvers own their own ``Data``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from ..frames import matrix_to_quat_wxyz
from ..obstacles import Obstacle
from . import panda as _panda
from . import wam as _wam

__all__ = ["CapsuleSpec", "RobotModel"]


@dataclass(frozen=True)
class CapsuleSpec:
    """A collision capsule: a segment between two points fixed to frames, swept by a sphere.

    Attributes:
        name: link (or link part) name reported by ``min_clearance``.
        frame_a: pinocchio frame name the first endpoint is fixed to.
        offset_a: (3,) first endpoint in ``frame_a``'s coordinates, m.
        frame_b: frame of the second endpoint.
        offset_b: (3,) second endpoint in ``frame_b``'s coordinates, m.
        radius: capsule radius, m.
    """

    name: str
    frame_a: str
    offset_a: tuple[float, float, float]
    frame_b: str
    offset_b: tuple[float, float, float]
    radius: float


def _as_transform(value: ArrayLike | pin.SE3 | None, name: str) -> NDArray[np.float64]:
    if value is None:
        return np.eye(4)
    if isinstance(value, pin.SE3):
        return value.homogeneous.copy()
    h = np.asarray(value, dtype=float)
    if h.shape != (4, 4) or not np.all(np.isfinite(h)):
        raise ValueError(f"{name} must be a finite (4, 4) homogeneous transform, got shape {h.shape}")
    r = h[:3, :3]
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise ValueError(f"{name}'s rotation block is not a proper rotation")
    return h.copy()


def _place_base(model: pin.Model, base: NDArray[np.float64]) -> None:
    """Left-multiply every placement attached to the universe by ``base`` (in place)."""
    m = pin.SE3(base[:3, :3].copy(), base[:3, 3].copy())
    for j in range(1, model.njoints):
        if model.parents[j] == 0:
            model.jointPlacements[j] = m * model.jointPlacements[j]
    for f in model.frames:
        if f.parentJoint == 0:
            f.placement = m * f.placement


def yaw_transform(x: float, y: float, z: float, yaw: float) -> NDArray[np.float64]:
    """(4, 4) transform: rotation ``yaw`` (rad) about world z, then translation (x, y, z) m."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, z], [0.0, 0.0, 0.0, 1.0]])


class RobotModel:
    """A fixed-base arm: pinocchio model, end-effector frame, limits, home pose and capsules.

    Args:
        model: pinocchio model with the root link at the origin (a copy is kept).
        ee_frame: name of the end-effector frame.
        base_transform: (4, 4) or ``pin.SE3``, pose of the root link in the world (to world from
            root); identity if ``None``.
        home: (nq,) home configuration, rad; the neutral configuration clipped to limits if ``None``.
        capsules: collision capsules; if ``None``, one per segment between consecutive joint origins
            along the chain to ``ee_frame`` (and on to the ee), radius ``default_radius``.
        v_max: (nv,) velocity limits, rad/s; the model's ``velocityLimit`` if ``None``.
        name: a label.
        urdf: the URDF text the model came from, if any (for viewers).
        default_radius: capsule radius (m) used when ``capsules`` is ``None``.

    Raises:
        ValueError: unknown frame names, shapes that do not match the model, or a home pose outside
            the limits.
    """

    def __init__(
        self,
        model: pin.Model,
        ee_frame: str,
        *,
        base_transform: ArrayLike | pin.SE3 | None = None,
        home: ArrayLike | None = None,
        capsules: Sequence[CapsuleSpec] | None = None,
        v_max: ArrayLike | None = None,
        name: str = "robot",
        urdf: str | None = None,
        default_radius: float = 0.05,
    ) -> None:
        self.name = name
        self.urdf = urdf
        self.base_transform = _as_transform(base_transform, "base_transform")
        self.model = pin.Model(model)
        _place_base(self.model, self.base_transform)
        self.data = self.model.createData()
        if not self.model.existFrame(ee_frame):
            raise ValueError(f"ee_frame {ee_frame!r} is not a frame of the model")
        self.ee_frame = ee_frame
        self.ee_frame_id = self.model.getFrameId(ee_frame)
        self.nq, self.nv = self.model.nq, self.model.nv
        self.joint_names: tuple[str, ...] = tuple(self.model.names[1:])
        self.q_lower = np.array(self.model.lowerPositionLimit, dtype=float)
        self.q_upper = np.array(self.model.upperPositionLimit, dtype=float)
        self.v_max = np.array(self.model.velocityLimit if v_max is None else v_max, dtype=float)
        if self.v_max.shape != (self.nv,) or np.any(self.v_max <= 0):
            raise ValueError(f"v_max must be positive with shape ({self.nv},), got {self.v_max}")
        if home is None:
            home = np.clip(pin.neutral(self.model), self.q_lower, self.q_upper)
        self.home = np.array(home, dtype=float)
        if self.home.shape != (self.nq,):
            raise ValueError(f"home must have shape ({self.nq},), got {self.home.shape}")
        if not self.within_limits(self.home):
            raise ValueError(f"home {self.home.tolist()} is outside the joint limits")
        self.capsules: tuple[CapsuleSpec, ...] = tuple(
            capsules if capsules is not None else self._chain_capsules(default_radius)
        )
        self._compile_capsules()
        self._ik_cache: dict[object, object] = {}  # IKConfig -> DLSIK, filled by ik.ik_step

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_urdf(
        cls,
        urdf: str | Path,
        ee_frame: str,
        *,
        base_transform: ArrayLike | pin.SE3 | None = None,
        locked_joints: Sequence[str] = (),
        locked_values: ArrayLike | None = None,
        **kwargs: object,
    ) -> RobotModel:
        """Load a URDF file path or URDF text (a string starting with ``<``).

        Args:
            urdf: path to a ``.urdf`` file, or the URDF text itself.
            ee_frame: end-effector frame name.
            base_transform: (4, 4) pose of the root link in the world frame.
            locked_joints: joints removed by ``pinocchio.buildReducedModel`` (e.g. fingers).
            locked_values: (nq_full,) configuration the locked joints are frozen at; neutral if
                ``None``.
            **kwargs: passed to ``RobotModel`` (``home``, ``capsules``, ``v_max``, ``name``...).
        """
        text = str(urdf)
        if not text.lstrip().startswith("<"):
            text = Path(urdf).read_text(encoding="utf-8")
        model = pin.buildModelFromXML(text)
        model = _reduce(model, locked_joints, locked_values)
        return cls(model, ee_frame, base_transform=base_transform, urdf=text, **kwargs)  # type: ignore[arg-type]

    @classmethod
    def wam(cls, base_transform: ArrayLike | pin.SE3 | None = None) -> RobotModel:
        """The Barrett WAM, placed by default so the paper's start and goal lie well inside reach.

        Default pose of the base's mounting plane (``wam_footprint``): ``WAM_DEFAULT_BASE`` (see
        ``reactive_dmp.robot.placements``); home ``WAM_HOME``; end effector ``wam_ee`` (the flange).
        """
        from .placements import WAM_CAPSULES, WAM_DEFAULT_BASE, WAM_HOME

        urdf = _wam.wam_urdf_string()
        return cls(
            pin.buildModelFromXML(urdf),
            _wam.WAM_EE_FRAME,
            base_transform=WAM_DEFAULT_BASE if base_transform is None else base_transform,
            home=WAM_HOME,
            capsules=WAM_CAPSULES,
            v_max=_wam.WAM_V_MAX,
            name="barrett_wam",
            urdf=urdf,
        )

    @classmethod
    def panda(cls, base_transform: ArrayLike | pin.SE3 | None = None) -> RobotModel:
        """The Franka Panda from ``example-robot-data``, fingers locked (7 DOF), ee ``panda_hand_tcp``.

        Default base pose: ``PANDA_DEFAULT_BASE`` (see ``reactive_dmp.robot.placements``).
        """
        from .placements import PANDA_CAPSULES, PANDA_DEFAULT_BASE, PANDA_HOME

        model, urdf = _panda.load_panda_full()
        reduced = _reduce(model, _panda.PANDA_FINGER_JOINTS, None)
        return cls(
            reduced,
            _panda.PANDA_EE_FRAME,
            base_transform=PANDA_DEFAULT_BASE if base_transform is None else base_transform,
            home=PANDA_HOME,
            capsules=PANDA_CAPSULES,
            name="franka_panda",
            urdf=urdf,
        )

    def copy(self) -> RobotModel:
        """An independent copy (own pinocchio model and data), e.g. for another thread."""
        return RobotModel(
            self._root_model(),
            self.ee_frame,
            base_transform=self.base_transform,
            home=self.home,
            capsules=self.capsules,
            v_max=self.v_max,
            name=self.name,
            urdf=self.urdf,
        )

    def _root_model(self) -> pin.Model:
        model = pin.Model(self.model)
        _place_base(model, np.linalg.inv(self.base_transform))
        return model

    # ------------------------------------------------------------------ limits
    def reach(self) -> tuple[NDArray[np.float64], float]:
        """(centre, radius): every end-effector position lies within ``radius`` m of ``centre`` (world
        frame, the first joint's origin), whatever the joint angles: the sum of the link offsets along
        the chain. ``inf`` for a chain with joints other than revolute ones."""
        m = self.model
        joint = m.frames[self.ee_frame_id].parentJoint
        radius = float(np.linalg.norm(m.frames[self.ee_frame_id].placement.translation))
        chain = []
        while joint > 0:
            chain.append(joint)
            joint = m.parents[joint]
        if not chain:
            return np.array(self.base_transform[:3, 3], dtype=float), radius
        if any(not m.joints[j].shortname().startswith("JointModelR") for j in chain):
            return np.array(self.base_transform[:3, 3], dtype=float), float("inf")
        radius += sum(float(np.linalg.norm(m.jointPlacements[j].translation)) for j in chain[:-1])
        # the first joint hangs from the world (the base placement is in its placement) and a revolute
        # joint only rotates: its origin is fixed
        return np.array(m.jointPlacements[chain[-1]].translation, dtype=float), radius

    def within_limits(self, q: ArrayLike, tol: float = 1e-9) -> bool:
        """Whether (nq,) ``q`` lies within the position limits (rad), with tolerance ``tol``."""
        q = np.asarray(q, dtype=float)
        return bool(np.all(q >= self.q_lower - tol) and np.all(q <= self.q_upper + tol))

    def clip(self, q: ArrayLike) -> NDArray[np.float64]:
        """(nq,) ``q`` clipped to the position limits."""
        return np.clip(np.asarray(q, dtype=float), self.q_lower, self.q_upper)

    def random_configuration(self, rng: np.random.Generator | None = None) -> NDArray[np.float64]:
        """(nq,) configuration drawn uniformly within the position limits."""
        rng = np.random.default_rng() if rng is None else rng
        return rng.uniform(self.q_lower, self.q_upper)

    # ------------------------------------------------------------------ kinematics
    def _check_q(self, q: ArrayLike) -> NDArray[np.float64]:
        q = np.asarray(q, dtype=float)
        if q.shape != (self.nq,):
            raise ValueError(f"q must have shape ({self.nq},), got {q.shape}")
        return q

    def forward_kinematics(self, q: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """End-effector pose at ``q``.

        Args:
            q: (nq,) joint configuration, rad.

        Returns:
            ``(position, rotation)``: (3,) ee position (world, m) and (3, 3) rotation to the world
            frame from the ee frame.
        """
        pin.framesForwardKinematics(self.model, self.data, self._check_q(q))
        m = self.data.oMf[self.ee_frame_id]
        return m.translation.copy(), m.rotation.copy()

    fk = forward_kinematics

    def ee_position(self, q: ArrayLike) -> NDArray[np.float64]:
        """(3,) end-effector position at ``q``, world frame, m."""
        return self.forward_kinematics(q)[0]

    def ee_pose(self, q: ArrayLike) -> NDArray[np.float64]:
        """(4, 4) transform to the world frame from the ee frame at ``q``."""
        pin.framesForwardKinematics(self.model, self.data, self._check_q(q))
        return self.data.oMf[self.ee_frame_id].homogeneous.copy()

    def ee_pose_wxyz(self, q: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(position (3,), quaternion (4,) wxyz)`` of the ee at ``q``, world frame (for viser)."""
        pos, rot = self.forward_kinematics(q)
        return pos, matrix_to_quat_wxyz(rot)

    def frame_pose(self, q: ArrayLike, frame: str) -> NDArray[np.float64]:
        """(4, 4) transform to the world frame from the named frame at ``q``."""
        if not self.model.existFrame(frame):
            raise ValueError(f"frame {frame!r} is not a frame of the model")
        pin.framesForwardKinematics(self.model, self.data, self._check_q(q))
        return self.data.oMf[self.model.getFrameId(frame)].homogeneous.copy()

    def jacobian(self, q: ArrayLike, *, position_only: bool = False) -> NDArray[np.float64]:
        """End-effector frame Jacobian, ``LOCAL_WORLD_ALIGNED`` (origin at the ee, world axes).

        Args:
            q: (nq,) configuration, rad.
            position_only: return only the linear rows.

        Returns:
            (6, nv) ``[v; omega]`` per unit joint velocity (m/s and rad/s, world axes), or (3, nv).
        """
        j = pin.computeFrameJacobian(
            self.model, self.data, self._check_q(q), self.ee_frame_id, pin.LOCAL_WORLD_ALIGNED
        )
        return j[:3].copy() if position_only else j.copy()

    # ------------------------------------------------------------------ capsules
    def _chain_capsules(self, radius: float) -> list[CapsuleSpec]:
        chain = []
        j = self.model.frames[self.ee_frame_id].parentJoint
        while j > 0:
            chain.append(self.model.names[j])
            j = self.model.parents[j]
        names = [*reversed(chain), self.ee_frame]
        zero = (0.0, 0.0, 0.0)
        return [
            CapsuleSpec(f"{a}->{b}", a, zero, b, zero, radius)
            for a, b in zip(names[:-1], names[1:], strict=True)
        ]

    def _compile_capsules(self) -> None:
        ids_a, ids_b, off_a, off_b, radii = [], [], [], [], []
        for c in self.capsules:
            for f in (c.frame_a, c.frame_b):
                if not self.model.existFrame(f):
                    raise ValueError(f"capsule {c.name!r}: frame {f!r} is not a frame of the model")
            if not c.radius > 0:
                raise ValueError(f"capsule {c.name!r}: radius must be positive, got {c.radius}")
            ids_a.append(self.model.getFrameId(c.frame_a))
            ids_b.append(self.model.getFrameId(c.frame_b))
            off_a.append(c.offset_a)
            off_b.append(c.offset_b)
            radii.append(c.radius)
        self._cap_frames = sorted(set(ids_a) | set(ids_b))
        index = {f: k for k, f in enumerate(self._cap_frames)}
        self._cap_ia = np.array([index[f] for f in ids_a], dtype=int)
        self._cap_ib = np.array([index[f] for f in ids_b], dtype=int)
        self._cap_off_a = np.array(off_a, dtype=float).reshape(-1, 3)
        self._cap_off_b = np.array(off_b, dtype=float).reshape(-1, 3)
        self.capsule_radii = np.array(radii, dtype=float)
        self.capsule_names: tuple[str, ...] = tuple(c.name for c in self.capsules)

    def capsule_segments(self, q: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """World endpoints of every collision capsule's segment at ``q``.

        Args:
            q: (nq,) configuration, rad.

        Returns:
            ``(a, b)``: two (L, 3) arrays of segment endpoints, world frame, m; radii are
            ``capsule_radii`` (L,) and names ``capsule_names``.
        """
        pin.forwardKinematics(self.model, self.data, self._check_q(q))
        rot = np.empty((len(self._cap_frames), 3, 3))
        pos = np.empty((len(self._cap_frames), 3))
        for k, f in enumerate(self._cap_frames):
            m = pin.updateFramePlacement(self.model, self.data, f)
            rot[k] = m.rotation
            pos[k] = m.translation
        a = pos[self._cap_ia] + np.einsum("lij,lj->li", rot[self._cap_ia], self._cap_off_a)
        b = pos[self._cap_ib] + np.einsum("lij,lj->li", rot[self._cap_ib], self._cap_off_b)
        return a, b

    def min_clearance(
        self, q: ArrayLike, obstacles: Sequence[Obstacle], spacing: float = 0.01
    ) -> tuple[float, str]:
        """Whole-arm clearance ``(distance m, capsule name)``; see ``clearance.min_clearance``."""
        from .clearance import min_clearance

        return min_clearance(self, q, obstacles, spacing=spacing)

    def __repr__(self) -> str:
        return f"RobotModel(name={self.name!r}, nq={self.nq}, ee_frame={self.ee_frame!r})"


def _reduce(model: pin.Model, locked_joints: Sequence[str], locked_values: ArrayLike | None) -> pin.Model:
    if not locked_joints:
        return model
    ids = []
    for name in locked_joints:
        if not model.existJointName(name):
            raise ValueError(f"locked joint {name!r} is not a joint of the model")
        ids.append(model.getJointId(name))
    q = pin.neutral(model) if locked_values is None else np.asarray(locked_values, dtype=float)
    if q.shape != (model.nq,):
        raise ValueError(f"locked_values must have shape ({model.nq},), got {q.shape}")
    return pin.buildReducedModel(model, ids, q)
