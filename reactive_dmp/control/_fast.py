"""Single-state fast paths for the control tick (private).

The library's batched functions (``dmp.dmp_step``, ``features.obstacle_features``,
``MinMaxMLP.forward``, ``PostProcessing.apply``, ``robot.min_clearance``) are written for batches of
scenes; on one state per tick their per-call overhead (basis recomputation, validation, small-array
allocations) dominates. These helpers compute the *same* quantities for one state with cached
constants and plain floats; ``tests/control/test_fastpath.py`` checks each against the library
function it mirrors (to 1e-9), and ``LoopConfig(fast=False)`` runs the loop on the library path.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from ..coupling import MinMaxMLP
from ..dmp import DMPConfig
from ..features import N_NEAREST, REFERENCE_DURATION
from ..obstacles import Sphere
from ..planning import DMPController


class FastDMP:
    """One DMP's state as floats, stepped like ``dmp.dmp_step`` (local frame, m, s).

    The owning ``DMPController`` keeps the frame, goal G, tau_r and amplitude; ``load`` copies its
    state (after ``reset``), ``refresh`` re-reads goal and tau_r (after ``set_goal``/``set_duration``).
    """

    def __init__(self, controller: DMPController) -> None:
        self.controller = controller
        cfg: DMPConfig = controller.primitive.config
        self.cfg = cfg
        c, d = cfg.basis()
        self._c = c
        self._hd = -0.5 * d
        self._w = np.ascontiguousarray(controller.primitive.weights)
        self.load()

    def load(self) -> None:
        """Copy the controller's full state (call after ``controller.reset``)."""
        s = self.controller.state
        self.y = s.y[0].tolist()
        self.z = s.z[0].tolist()
        self.yd = s.yd[0].tolist()
        self.ydd = s.ydd[0].tolist()
        self.g = s.g[0].tolist()
        self.x = float(s.x[0])
        self.v = float(s.v[0])
        self.time = self.controller.time
        self.refresh()
        fr = self.controller.frame
        self.rot = fr.rotation.tolist()
        self.origin = fr.origin.tolist()

    def refresh(self) -> None:
        """Re-read the goal G, tau_r and amplitude from the controller."""
        s = self.controller.state
        self.goal = s.goal[0].tolist()
        self.tau_r = float(s.tau_r[0])
        self.amplitude = float(s.amplitude[0])

    def store(self) -> None:
        """Write the state back into the controller (so its ``state`` and ``time`` are current)."""
        s = self.controller.state
        s.y[0], s.z[0], s.yd[0], s.ydd[0], s.g[0] = self.y, self.z, self.yd, self.ydd, self.g
        s.x[0], s.v[0] = self.x, self.v
        self.controller.time = self.time

    def step(self, ct: list[float], dt: float) -> None:
        """One reference step with coupling ``ct`` (3 floats, local frame) and step ``dt`` (s)."""
        cfg = self.cfg
        x, v = self.x, self.v
        e = x - self._c
        psi = np.exp(self._hd * (e * e))
        gate = v if cfg.canonical_order == 2 else x
        f = (self._w @ psi) * (gate * self.amplitude / float(psi.sum()))
        f0, f1, f2 = f.tolist()
        tr = self.tau_r
        az, bz = cfg.alpha_z, cfg.beta_z
        y, z, yd, g = self.y, self.z, self.yd, self.g
        ny = [y[0] + yd[0] * dt, y[1] + yd[1] * dt, y[2] + yd[2] * dt]
        zd = [tr * (az * (bz * (g[i] - ny[i]) - z[i]) + fi + ct[i]) for i, fi in enumerate((f0, f1, f2))]
        self.ydd = [tr * zd[0], tr * zd[1], tr * zd[2]]
        self.yd = [tr * z[0], tr * z[1], tr * z[2]]
        self.z = [z[0] + zd[0] * dt, z[1] + zd[1] * dt, z[2] + zd[2] * dt]
        self.y = ny
        if cfg.canonical_order == 2:
            xd = tr * v
            vd = tr * cfg.alpha_v * (cfg.beta_v * (0.0 - x) - v)
            self.x, self.v = x + xd * dt, v + vd * dt
        else:
            self.x = x - tr * cfg.alpha_s * x * dt
        k = tr * cfg.alpha_g * dt
        gl = self.goal
        self.g = [g[0] + k * (gl[0] - g[0]), g[1] + k * (gl[1] - g[1]), g[2] + k * (gl[2] - g[2])]
        self.time += dt

    def to_world(self, p: list[float], vector: bool = False) -> list[float]:
        """Map a local point (or free vector) to the world frame."""
        r = self.rot
        o = (0.0, 0.0, 0.0) if vector else self.origin
        return [r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2] + o[i] for i in range(3)]


class FastMLP:
    """``MinMaxMLP.forward`` for one feature vector, with the min-max scalings folded into the weights."""

    def __init__(self, params: MinMaxMLP) -> None:
        ws = [np.array(w, dtype=float) for w in params.weights]
        bs = [np.array(b, dtype=float) for b in params.biases]
        # a0 = (x - xo) * xg + xmin  =>  W a0 + b = (W * xg) x + (b + W (xmin - xo * xg))
        shift = params.x_ymin - params.x_offset * params.x_gain
        bs[0] = bs[0] + ws[0] @ shift
        ws[0] = ws[0] * params.x_gain
        self._w = [np.ascontiguousarray(w) for w in ws]
        self._b = bs
        self._tanh = params.output_activation == "tanh"
        self._out_scale = 1.0 / params.y_gain
        self._out_shift = params.y_offset - params.y_ymin / params.y_gain

    def __call__(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """(n_out,) unscaled outputs for (n_in,) features."""
        a = x
        last = len(self._w) - 1
        for i, (w, b) in enumerate(zip(self._w, self._b, strict=True)):
            a = w @ a
            a += b
            if i < last:
                np.maximum(a, 0.0, out=a)
        if self._tanh:
            np.tanh(a, out=a)
        a *= self._out_scale
        a += self._out_shift
        return a


class LocalObstacle:
    """An estimated obstacle's points in the DMP's local frame, with the constants the tick needs."""

    __slots__ = ("points", "centroid", "x_max", "x_min", "n")

    def __init__(self, points_local: NDArray[np.float64]) -> None:
        self.points = np.ascontiguousarray(points_local, dtype=float)
        self.centroid = self.points.mean(axis=0).tolist()
        self.x_max = float(self.points[:, 0].max())
        self.x_min = float(self.points[:, 0].min())
        self.n = int(self.points.shape[0])


def features_one(out: NDArray[np.float64], p: list[float], v: list[float], obs: LocalObstacle,
                 duration: float) -> NDArray[np.float64]:
    """The 17 features (``features.obstacle_features``) of one state into ``out`` (17,), local frame."""
    rel = obs.points - p
    d2 = np.einsum("pk,pk->p", rel, rel)
    order = np.argsort(d2, kind="stable")[:N_NEAREST]
    if obs.n < N_NEAREST:
        order = np.concatenate([order, np.repeat(order[-1:], N_NEAREST - obs.n)])
    near = rel[order]  # (3 points, 3 axes)
    c = obs.centroid
    oc0, oc1, oc2 = c[0] - p[0], c[1] - p[1], c[2] - p[2]
    s = duration / REFERENCE_DURATION
    n1x, n1y, n1z = near[0].tolist()
    out[0], out[1], out[2] = oc0, oc1, oc2
    out[3:12] = near.T.ravel()
    out[12], out[13], out[14] = v[0] * s, v[1] * s, v[2] * s
    out[15] = math.sqrt(oc0 * oc0 + oc1 * oc1 + oc2 * oc2)
    denom = math.sqrt(n1x * n1x + n1y * n1y + n1z * n1z) * math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    out[16] = (n1x * v[0] + n1y * v[1] + n1z * v[2]) / denom if denom > 0 else -1.0
    return out


def sphere_params(obstacles: list[object]) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """``(centres (K, 3), radii (K,))`` if every obstacle is a ``Sphere`` (world, m), else ``None``."""
    if not all(type(o) is Sphere for o in obstacles):
        return None
    if not obstacles:
        return np.zeros((0, 3)), np.zeros(0)
    return (np.array([o.position for o in obstacles], dtype=float),  # type: ignore[attr-defined]
            np.array([o.radius for o in obstacles], dtype=float))  # type: ignore[attr-defined]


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

    def ee_position(self, q: NDArray[np.float64]) -> list[float]:
        """(3,) ee position at ``q``, world frame, m."""
        pin = self._pin
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, self.frames[0]).translation.tolist()

    def segments(self, q: NDArray[np.float64]) -> tuple[list[float], NDArray[np.float64], NDArray[np.float64]]:
        """``(ee position (3,), a (L, 3), b (L, 3))`` at ``q``, world frame, m."""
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
    ab = b - a  # (L, 3)
    ac = centres[:, None, :] - a[None]  # (K, L, 3)
    den = (ab * ab).sum(-1)
    t = (ac * ab).sum(-1) / np.maximum(den, 1e-18)  # (K, L)
    t = np.minimum(np.maximum(t, 0.0), 1.0)
    diff = ac - t[..., None] * ab
    dist = np.sqrt((diff * diff).sum(-1)) - sphere_radii[:, None] - radii[None]
    k = int(np.argmin(dist))
    return float(dist.flat[k]), k % a.shape[0]
