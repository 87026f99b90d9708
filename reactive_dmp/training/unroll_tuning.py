"""Tuning a coupling network through its own closed-loop unroll (not the paper's).

The Levenberg-Marquardt fit, and the closed-loop rounds after it, match C_t targets one row at a
time. What a user needs is the unrolled path: clear of the obstacle and at the goal at T. Small
errors of the net add up along an unroll, and most near the end, where nothing pulls the path back
but the DMP's spring: the multi-setting nets of the report at c4e53c1 ended up to 2.4 / 2.8 / 3.3 cm
from the goal on their own training settings.

This step differentiates the unroll itself: a compiled reverse pass (adjoint) of the DMP's Euler
steps, the 17 features (the 3 nearest points are chosen, then differentiated as points), the net and
the paper's post-processing, as :func:`reactive_dmp.planning.rollout` computes them (tests hold the
forward pass to it to 1e-11 m, and the gradient to torch autograd). It then takes Adam steps (a cosine
decay of the step size) on the weights and biases of

    goal:      mean over the scenes of w_goal * (max(0, |y(T) - g| - goal_margin) / 1 cm)^2
  + clearance: mean of w_clear * max(0, clearance_margin - min_t d_n)^2 (the paper's normalised distance)
  + surface:   mean of w_clear * (max(0, surface_margin - min_t sd) / r)^2, sd the true signed distance to
               the obstacle's surface, r its virtual radius (a cylinder's ends and a box's corners lie
               outside its virtual sphere, so a path can pass through them at d_n > 0)
  + anchor:    anchor_weight * mean of the squared change of the net's scaled outputs on the
               training rows, / 0.01 (keeps the fitted coupling where the demonstrations were)

The scenes: each training setting unrolled from the baseline start to its goal with up to
``durations_per_setting`` of its demonstrations' durations (w_goal = 1, w_clear = ``clearance_weight``),
and its obstacle moved by each of ``shifts`` along local +-y and +-z at the setting's median duration
(w_goal = 0, w_clear = ``shift_weight``: a clearance that needs no demonstration). Every ``check_every``
steps the net is scored by the caller's ``score`` (training: the closed-loop check of the training
settings, touching settings first); the best-scored iterate is kept, so the step never returns a net
the check ranks worse than the one it was given. With ``patience`` > 0 it stops once the best score
passes (the caller's ``good_enough``) and that many checks in a row have not beaten it.

Only the training demonstrations' obstacles are used: nothing here sees a test scene. Measured with
the seed study (training seeds 0-3, ``reports/synthetic-40x15-seed0/seed_study_unroll_tuning.md``):
see the README's "Unroll tuning" section.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._fused import _DOT_FASTMATH, _PARALLEL_LOCK, PARALLEL_MIN_SCENES, PackedNet, nearest_three
from .._jit import HAVE_NUMBA, jit, prange
from ..coupling import MinMaxMLP
from ..dmp import DMPConfig, Primitive, forcing_sequence, n_steps
from ..metrics import virtual_sphere
from ..obstacles import Box, Cylinder, Obstacle, Sphere
from ..postprocess import PostProcessing
from ._mlp import Layout, _sensitivities, gauss_newton, init_theta
from ._mlp import forward as mlp_forward
from .nn import TrainingCancelled

#: the goal term's unit (m): a 1 cm miss past the margin costs 1
GOAL_SCALE_M = 0.01
#: the anchor term's unit: an rms change of 0.1 in the net's scaled outputs ([-1, 1]) costs 1
ANCHOR_SCALE = 0.01


@dataclass(frozen=True)
class UnrollTuning:
    """Options of :func:`tune_through_unroll`. ``steps = 0`` turns the step off."""

    steps: int = 60
    learning_rate: float = 1e-3
    goal_margin: float = 0.012
    clearance_margin: float = 0.3
    anchor_weight: float = 1.0
    durations_per_setting: int = 15
    check_every: int = 10
    patience: int = 0
    shifts: tuple[float, ...] = (0.02, 0.04)
    shift_weight: float = 1.0
    clearance_weight: float = 30.0
    surface_margin: float | None = 0.03

    def __post_init__(self) -> None:
        for name in ("steps", "durations_per_setting", "check_every", "patience"):
            value, least = getattr(self, name), 0 if name in ("steps", "patience") else 1
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < least:
                raise ValueError(f"unroll tuning {name} must be an integer >= {least}, got {value!r}")
        try:
            shifts = tuple(float(d) for d in self.shifts)
        except (TypeError, ValueError):
            raise ValueError(f"unroll tuning shifts must be distances in m, got {self.shifts!r}") from None
        if any(not (np.isfinite(d) and d > 0) for d in shifts):
            raise ValueError(f"unroll tuning shifts must be positive distances in m, got {list(shifts)}")
        object.__setattr__(self, "shifts", shifts)
        for name in ("learning_rate", "goal_margin", "clearance_margin", "anchor_weight", "shift_weight",
                     "clearance_weight"):
            value = getattr(self, name)
            ok = not isinstance(value, bool) and isinstance(value, int | float) and np.isfinite(value)
            if not ok or value < 0 or (name == "learning_rate" and value == 0):
                kind = "positive" if name == "learning_rate" else "non-negative"
                raise ValueError(f"unroll tuning {name} must be a {kind} number, got {value!r}")
        margin = self.surface_margin
        if margin is not None and (isinstance(margin, bool) or not isinstance(margin, int | float)
                                   or not np.isfinite(margin) or margin < 0):
            raise ValueError("unroll tuning surface_margin must be a non-negative distance in m or None, "
                             f"got {margin!r}")


#: the compiled signed distances' shape codes (``UnrollBatch.surface_kind``)
SURFACE_NONE, SURFACE_SPHERE, SURFACE_BOX, SURFACE_CYLINDER, SURFACE_POINTS = 0, 1, 2, 3, 4


class UnrollBatch:
    """Scenes to unroll: one obstacle cloud (local frame) and one duration each, all from the
    primitive's own start to its goal, in the layout of :func:`_scene_loss_and_gradient`.

    ``obstacles`` (world frame, one per scene or None) give each scene's true surface for the surface
    term: a sphere, box or cylinder by its exact signed distance, any other obstacle by the distance
    to the nearest point of its scene's cloud (a point cloud's own measure). Without them, or for a
    scene whose obstacle is None, the term is off.
    """

    def __init__(self, primitive: Primitive, clouds_local: Sequence[ArrayLike], durations: ArrayLike,
                 obstacles: Sequence[Obstacle | None] | None = None) -> None:
        clouds = [np.asarray(c, dtype=float) for c in clouds_local]
        dur = np.asarray(durations, dtype=float).reshape(-1)
        if not clouds or len(clouds) != dur.size:
            raise ValueError(f"need one duration per obstacle cloud, got {len(clouds)} clouds and {dur.size} durations")
        if obstacles is not None and len(obstacles) != len(clouds):
            raise ValueError(f"need one obstacle (or None) per cloud, got {len(obstacles)} for {len(clouds)} clouds")
        cfg = primitive.config
        self.primitive = primitive
        self.points = np.zeros((len(clouds), max(c.shape[0] for c in clouds), 3))
        for i, c in enumerate(clouds):
            self.points[i, : c.shape[0]] = c
        self.n_points = np.array([c.shape[0] for c in clouds], dtype=np.int64)
        spheres = [virtual_sphere(c) for c in clouds]
        self.centroid = np.stack([c.mean(axis=0) for c in clouds])
        self.x_max = np.array([c[:, 0].max() for c in clouds])
        self.sphere_center = np.stack([sp[0] for sp in spheres])
        self.sphere_radius = np.array([sp[1] for sp in spheres])
        self.duration = dur.copy()
        self.steps = np.array([n_steps(float(t), cfg.dt) for t in dur], dtype=np.int64)
        n_max = int(self.steps.max())
        unique, which = np.unique(dur, return_inverse=True)
        # the primitive's own start and goal: amplitude scaling is 1
        forcing = np.stack([forcing_sequence(cfg, primitive.weights, float(t), cfg.dt, n_max) for t in unique])
        self.forcing = np.ascontiguousarray(forcing[which])
        frame = primitive.frame
        self.start = np.asarray(frame.points_to_local(primitive.start), dtype=float)
        self.goal = np.asarray(frame.points_to_local(primitive.goal), dtype=float)
        self.beyond_goal = self.goal[0] < np.array([c[:, 0].min() for c in clouds])
        s = len(clouds)
        self.surface_kind = np.zeros(s, dtype=np.int64)
        self.surface_center = np.zeros((s, 3))
        self.surface_rotation = np.broadcast_to(np.eye(3), (s, 3, 3)).copy()  # own frame -> local frame
        self.surface_dims = np.zeros((s, 3))
        for i, ob in enumerate(obstacles if obstacles is not None else [None] * s):
            if ob is None:
                continue
            if isinstance(ob, Sphere | Box | Cylinder):
                self.surface_center[i] = frame.points_to_local(ob.position)
                self.surface_rotation[i] = frame.rotation.T @ ob.rotation
            if isinstance(ob, Sphere):
                self.surface_kind[i], self.surface_dims[i, 0] = SURFACE_SPHERE, ob.radius
            elif isinstance(ob, Box):
                self.surface_kind[i], self.surface_dims[i] = SURFACE_BOX, 0.5 * ob.size
            elif isinstance(ob, Cylinder):
                self.surface_kind[i] = SURFACE_CYLINDER
                self.surface_dims[i, :2] = ob.radius, 0.5 * ob.height
            else:
                self.surface_kind[i] = SURFACE_POINTS

    def __len__(self) -> int:
        return int(self.points.shape[0])


def unroll_loss(params: MinMaxMLP, batch: UnrollBatch, post: PostProcessing, *, goal_margin: float,
                clearance_margin: float, goal_weight: ArrayLike = 1.0, clearance_weight: ArrayLike = 1.0,
                surface_margin: float | None = None, parallel: bool = True) -> dict[str, Any]:
    """The unroll's goal, clearance and surface terms and their gradient with respect to ``params``.

    ``goal_weight`` and ``clearance_weight`` (scalars or one per scene) weight each scene's terms (the
    clearance weight both the virtual-sphere and the surface term); ``surface_margin`` (m): the surface
    term's margin, None: no surface term; ``parallel``: spread the scenes over numba's threads (False:
    one thread).
    Returns ``goal``, ``clearance`` and ``surface`` (the terms of the module docstring, weighted means over
    the scenes), ``final`` (S, 3) the last positions (local frame), ``d_n_min`` (S,), ``surface_min`` (S,,
    m; inf where a scene has no surface) and ``grad_weights`` / ``grad_biases``: the gradient of the sum
    of the terms, one array per layer as ``params.weights``.
    """
    packed = PackedNet.from_mlp(params)
    if packed is None:
        raise ValueError(f"unroll tuning takes layers up to the compiled kernel's width, got {params.layer_sizes}")
    cfg = batch.primitive.config
    s = len(batch)
    consts = np.array([cfg.alpha_z, cfg.beta_z, cfg.alpha_g, cfg.dt, post.fade_gain, float(post.zero_x),
                       float(post.fade_past_obstacle), float(post.drop_beyond_goal), goal_margin, GOAL_SCALE_M,
                       clearance_margin, -1.0 if surface_margin is None else float(surface_margin)])
    n_layers, width = packed.W.shape[0], packed.W.shape[1]
    grad_w = np.zeros((s, n_layers, width, width))
    grad_b = np.zeros((s, n_layers, width))
    out = np.zeros((s, 8))  # goal term, clearance term, final position, d_n min, surface term, surface min
    scene_weights = np.empty((s, 2))
    scene_weights[:, 0], scene_weights[:, 1] = goal_weight, clearance_weight
    # numba's default threading layer runs one parallel kernel at a time: take the compiled unroll's lock,
    # waiting for it (a serial fallback would change the gradient by ~1e-14, and a tuning would no longer
    # repeat); the unroll itself never waits for it (it runs serially while this holds it)
    threaded = parallel and HAVE_NUMBA and s >= PARALLEL_MIN_SCENES and _PARALLEL_LOCK.acquire()
    try:
        kernel = _loss_and_gradient_parallel if threaded else _loss_and_gradient_serial
        kernel(batch.points, batch.n_points, batch.centroid, batch.x_max, batch.beyond_goal, batch.sphere_center,
               batch.sphere_radius, batch.surface_kind, batch.surface_center, batch.surface_rotation,
               batch.surface_dims, batch.duration, batch.steps, batch.forcing, batch.start, batch.goal, consts,
               packed.W, packed.B, packed.sizes, packed.out_scale, packed.out_shift, packed.tanh_out, scene_weights,
               grad_w, grad_b, out)
    finally:
        if threaded:
            _PARALLEL_LOCK.release()
    gw, gb = grad_w.sum(axis=0) / s, grad_b.sum(axis=0) / s
    sizes = params.layer_sizes
    weights, biases = [], []
    for k in range(n_layers):
        w = gw[k, : sizes[k + 1], : sizes[k]]
        if k == 0:  # the packed first layer folds in the input scaling: W0 * x_gain, b0 + W0 @ shift
            shift = params.x_ymin - params.x_offset * params.x_gain
            w = w * params.x_gain + np.outer(gb[0, : sizes[1]], shift)
        weights.append(w)
        biases.append(gb[k, : sizes[k + 1]].copy())
    terms = scene_weights * out[:, :2]
    return {"goal": float(terms[:, 0].mean()), "clearance": float(terms[:, 1].mean()),
            "surface": float((scene_weights[:, 1] * out[:, 6]).mean()), "final": out[:, 2:5].copy(),
            "d_n_min": out[:, 5].copy(), "surface_min": out[:, 7].copy(), "grad_weights": weights,
            "grad_biases": biases}


@jit(parallel=True)
def _loss_and_gradient_parallel(pts, n_pts, centroid, x_max, beyond, sph_c, sph_r, sk, sc, srot, sdim, dur, steps,
                                forcing, start, goal, consts, net_w, net_b, sizes, out_scale, out_shift, tanh_out,
                                weights, grad_w, grad_b, out):
    for s in prange(pts.shape[0]):
        _scene_loss_and_gradient(s, pts, n_pts, centroid, x_max, beyond, sph_c, sph_r, sk, sc, srot, sdim, dur, steps,
                                 forcing, start, goal, consts, net_w, net_b, sizes, out_scale, out_shift, tanh_out,
                                 weights, grad_w, grad_b, out)


@jit()
def _loss_and_gradient_serial(pts, n_pts, centroid, x_max, beyond, sph_c, sph_r, sk, sc, srot, sdim, dur, steps,
                              forcing, start, goal, consts, net_w, net_b, sizes, out_scale, out_shift, tanh_out,
                              weights, grad_w, grad_b, out):
    for s in range(pts.shape[0]):
        _scene_loss_and_gradient(s, pts, n_pts, centroid, x_max, beyond, sph_c, sph_r, sk, sc, srot, sdim, dur, steps,
                                 forcing, start, goal, consts, net_w, net_b, sizes, out_scale, out_shift, tanh_out,
                                 weights, grad_w, grad_b, out)


# the compiled unroll's flags: LLVM may reorder the net's sums to vectorise them
@jit(fastmath=_DOT_FASTMATH)
def _scene_loss_and_gradient(s, pts, n_pts, centroid, x_max, beyond, sph_c, sph_r, sk, sc, srot, sdim, dur, steps,
                             forcing, start, goal, consts, net_w, net_b, sizes, out_scale, out_shift, tanh_out, weights,
                             grad_w, grad_b, out):
    """Scene ``s``: the coupled unroll (as ``reactive_dmp.planning``'s), its loss terms and, by the adjoint
    of every step in reverse, the gradient of their sum with respect to the packed net's weights.

    The state after step i is (y, z, yd) with ``y' = y + yd dt``, ``z' = z + dt tau_r (alpha_z (beta_z
    (g - y') - z) + f + C_t(y, yd))``, ``yd' = tau_r z``; the goal filter g does not depend on the net.
    """
    alpha_z, beta_z, alpha_g, dt, fade_gain = consts[0], consts[1], consts[2], consts[3], consts[4]
    zero_x, fade_on, drop_on = consts[5] != 0.0, consts[6] != 0.0, consts[7] != 0.0
    goal_margin, goal_scale, clear_margin, surf_margin = consts[8], consts[9], consts[10], consts[11]
    surfaced = surf_margin >= 0.0 and sk[s] != SURFACE_NONE
    n_layers = sizes.shape[0] - 1
    width = net_w.shape[1]
    n = steps[s]
    tr = 0.5 / dur[s]
    vscale = dur[s] / 0.5
    ys = np.empty((n, 3))
    vs = np.empty((n, 3))
    acts = np.zeros((n, n_layers + 1, width))  # each layer's input; [n_layers] the net's output
    fades = np.ones(n)
    y = start.copy()
    g = start.copy()
    z = np.zeros(3)
    yd = np.zeros(3)
    ct = np.zeros(3)
    d_min = np.inf
    i_min = -1
    sd_min = np.inf
    i_sd = -1
    coupled = not (drop_on and beyond[s])
    for i in range(n):
        ys[i, :] = y
        vs[i, :] = yd
        ct[:] = 0.0
        if coupled:
            i1, i2, i3 = nearest_three(pts[s], 0, n_pts[s], y[0], y[1], y[2])  # the compiled unroll's choice
            if surfaced and sk[s] == SURFACE_POINTS and i > 0:  # a cloud's surface distance after step i - 1
                dx, dy, dz = y[0] - pts[s, i1, 0], y[1] - pts[s, i1, 1], y[2] - pts[s, i1, 2]
                sd = math.sqrt(dx * dx + dy * dy + dz * dz)
                if sd < sd_min:
                    sd_min, i_sd = sd, i - 1
            f = acts[i, 0]
            for a in range(3):
                f[a] = centroid[s, a] - y[a]
                f[3 + 3 * a] = pts[s, i1, a] - y[a]
                f[4 + 3 * a] = pts[s, i2, a] - y[a]
                f[5 + 3 * a] = pts[s, i3, a] - y[a]
                f[12 + a] = yd[a] * vscale
            f[15] = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
            n1 = math.sqrt(f[3] * f[3] + f[6] * f[6] + f[9] * f[9])
            speed = math.sqrt(yd[0] * yd[0] + yd[1] * yd[1] + yd[2] * yd[2])
            denom = n1 * speed
            f[16] = (f[3] * yd[0] + f[6] * yd[1] + f[9] * yd[2]) / denom if denom > 0.0 else -1.0
            for layer in range(n_layers):
                last = layer == n_layers - 1
                for r in range(sizes[layer + 1]):
                    acc = net_b[layer, r]
                    for c in range(sizes[layer]):
                        acc += net_w[layer, r, c] * acts[i, layer, c]
                    if not last:
                        acc = acc if acc > 0.0 else 0.0
                    elif tanh_out:
                        acc = math.tanh(acc)
                    acts[i, layer + 1, r] = acc
            for a in range(3):
                ct[a] = acts[i, n_layers, a] * out_scale[a] + out_shift[a]
            if zero_x:
                ct[0] = 0.0
            if fade_on and y[0] > x_max[s]:
                past = y[0] - x_max[s]
                fades[i] = math.exp(-fade_gain * past * past)
                for a in range(3):
                    ct[a] *= fades[i]
        for a in range(3):
            y_new = y[a] + yd[a] * dt
            zd = tr * (alpha_z * (beta_z * (g[a] - y_new) - z[a]) + forcing[s, i, a] + ct[a])
            yd[a] = tr * z[a]
            z[a] = z[a] + zd * dt
            g[a] = g[a] + tr * alpha_g * (goal[a] - g[a]) * dt
            y[a] = y_new
        dc0, dc1, dc2 = y[0] - sph_c[s, 0], y[1] - sph_c[s, 1], y[2] - sph_c[s, 2]
        d_n = (math.sqrt(dc0 * dc0 + dc1 * dc1 + dc2 * dc2) - sph_r[s]) / sph_r[s]
        if d_n < d_min:
            d_min, i_min = d_n, i
        # a cloud's nearest point is the next step's first feature point (above): searched here only at the end
        if surfaced and not (coupled and sk[s] == SURFACE_POINTS and i + 1 < n):
            sd, _, _, _ = _surface_distance(sk[s], sc[s], srot[s], sdim[s], pts[s], n_pts[s], y[0], y[1], y[2])
            if sd < sd_min:
                sd_min, i_sd = sd, i
    # loss terms, then the adjoint (lam_*) of the state after each step, from the last step back
    e0, e1, e2 = y[0] - goal[0], y[1] - goal[1], y[2] - goal[2]
    gd = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    miss = max(gd - goal_margin, 0.0)
    short = max(clear_margin - d_min, 0.0)
    # the surface term in units of the virtual radius, as d_n: a shortfall of 0.1 r costs as much in both
    inside = max(surf_margin - sd_min, 0.0) / sph_r[s] if surfaced else 0.0
    out[s, 0] = (miss / goal_scale) ** 2
    out[s, 1] = short * short
    out[s, 2], out[s, 3], out[s, 4], out[s, 5] = y[0], y[1], y[2], d_min
    out[s, 6], out[s, 7] = inside * inside, sd_min
    if not ((miss > 0.0 and weights[s, 0] != 0.0) or ((short > 0.0 or inside > 0.0) and weights[s, 1] != 0.0)):
        return  # no loss from this scene: its adjoint is zero throughout
    lam_y = np.zeros(3)
    lam_z = np.zeros(3)
    lam_v = np.zeros(3)
    if miss > 0.0:
        k = weights[s, 0] * 2.0 * miss / (goal_scale * goal_scale * gd)
        lam_y[0], lam_y[1], lam_y[2] = k * e0, k * e1, k * e2
    lam_pre = np.zeros(width)
    lam_act = np.zeros(width)
    lam_f = np.zeros(width)
    lam_ct = np.empty(3)  # written in full at each step before it is read
    for i in range(n - 1, -1, -1):
        if i == i_min and short > 0.0 and weights[s, 1] != 0.0:  # d_n at the state after step i
            yn = np.empty(3)
            for a in range(3):  # the position after step i: the next step's input, or the last one
                yn[a] = ys[i + 1, a] if i + 1 < n else y[a]
            dc0, dc1, dc2 = yn[0] - sph_c[s, 0], yn[1] - sph_c[s, 1], yn[2] - sph_c[s, 2]
            dist = math.sqrt(dc0 * dc0 + dc1 * dc1 + dc2 * dc2)
            k = -weights[s, 1] * 2.0 * short / (sph_r[s] * dist)
            lam_y[0] += k * dc0
            lam_y[1] += k * dc1
            lam_y[2] += k * dc2
        if i == i_sd and inside > 0.0 and weights[s, 1] != 0.0:  # the surface distance there, likewise
            p0, p1, p2 = (ys[i + 1, 0], ys[i + 1, 1], ys[i + 1, 2]) if i + 1 < n else (y[0], y[1], y[2])
            _, g0, g1, g2 = _surface_distance(sk[s], sc[s], srot[s], sdim[s], pts[s], n_pts[s], p0, p1, p2)
            k = -weights[s, 1] * 2.0 * inside / sph_r[s]
            lam_y[0] += k * g0
            lam_y[1] += k * g1
            lam_y[2] += k * g2
        for a in range(3):
            lam_ynew = lam_y[a] - lam_z[a] * dt * tr * alpha_z * beta_z
            lam_ct[a] = lam_z[a] * dt * tr
            lam_z[a] = lam_z[a] * (1.0 - dt * tr * alpha_z) + lam_v[a] * tr
            lam_y[a] = lam_ynew
            lam_v[a] = lam_ynew * dt
        if not coupled:
            continue
        # C_t = mask(y) * (out_scale * o + out_shift): the fade's dependence on y_x, then the net
        if zero_x:
            lam_ct[0] = 0.0
        if fades[i] != 1.0:
            past = ys[i, 0] - x_max[s]
            dfade = -2.0 * fade_gain * past * fades[i]
            for a in range(3):
                u = acts[i, n_layers, a] * out_scale[a] + out_shift[a]
                lam_y[0] += lam_ct[a] * u * dfade
                lam_ct[a] *= fades[i]
        for r in range(3):
            o = acts[i, n_layers, r]
            lam_pre[r] = lam_ct[r] * out_scale[r] * ((1.0 - o * o) if tanh_out else 1.0)
        for layer in range(n_layers - 1, -1, -1):
            n_in, n_out = sizes[layer], sizes[layer + 1]
            for c in range(n_in):
                lam_act[c] = 0.0
            for r in range(n_out):
                lp = lam_pre[r]
                if lp == 0.0:
                    continue
                grad_b[s, layer, r] += lp
                for c in range(n_in):
                    grad_w[s, layer, r, c] += lp * acts[i, layer, c]
                    lam_act[c] += net_w[layer, r, c] * lp
            if layer > 0:  # through the ReLU of the layer below
                for c in range(n_in):
                    lam_pre[c] = lam_act[c] if acts[i, layer, c] > 0.0 else 0.0
            else:
                for c in range(n_in):
                    lam_f[c] = lam_act[c]
        # the features' dependence on the state (y, yd) at step i; the nearest points stay chosen
        f = acts[i, 0]
        for a in range(3):
            lam_y[a] -= lam_f[a] + lam_f[3 + 3 * a] + lam_f[4 + 3 * a] + lam_f[5 + 3 * a]
            lam_v[a] += lam_f[12 + a] * vscale
        if f[15] > 0.0:
            for a in range(3):
                lam_y[a] -= lam_f[15] * f[a] / f[15]
        v0, v1, v2 = vs[i, 0], vs[i, 1], vs[i, 2]
        speed = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        n1x, n1y, n1z = f[3], f[6], f[9]
        n1 = math.sqrt(n1x * n1x + n1y * n1y + n1z * n1z)
        if n1 * speed > 0.0:
            cos = f[16]
            for a, na, va in ((0, n1x, v0), (1, n1y, v1), (2, n1z, v2)):
                lam_y[a] -= lam_f[16] * (va / (n1 * speed) - cos * na / (n1 * n1))
                lam_v[a] += lam_f[16] * (na / (n1 * speed) - cos * va / (speed * speed))


@jit()
def _surface_distance(kind, c, rot, dims, pts, n_pts, p0, p1, p2):
    """Signed distance (m) from (p0, p1, p2) to a scene's surface (:class:`UnrollBatch`'s codes, local
    frame) and its gradient in the point; on an edge or the axis, one of the one-sided gradients."""
    if kind == SURFACE_POINTS:  # the nearest point of the cloud, as PointCloud.signed_distance
        best, k_best = np.inf, 0
        for k in range(n_pts):
            dx, dy, dz = p0 - pts[k, 0], p1 - pts[k, 1], p2 - pts[k, 2]
            d = dx * dx + dy * dy + dz * dz
            if d < best:
                best, k_best = d, k
        d = math.sqrt(best)
        if d == 0.0:
            return 0.0, 0.0, 0.0, 0.0
        return d, (p0 - pts[k_best, 0]) / d, (p1 - pts[k_best, 1]) / d, (p2 - pts[k_best, 2]) / d
    r0, r1, r2 = p0 - c[0], p1 - c[1], p2 - c[2]
    if kind == SURFACE_SPHERE:
        d = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
        if d == 0.0:
            return -dims[0], 0.0, 0.0, 0.0
        return d - dims[0], r0 / d, r1 / d, r2 / d
    # scalars, not 3-arrays: this runs at every step of every scene, and a numba array is a heap
    # allocation (with them a cube scene's unroll and adjoint took ~1.15x as long)
    q0 = rot[0, 0] * r0 + rot[1, 0] * r1 + rot[2, 0] * r2  # the point in the obstacle's own frame: rot^T (p - c)
    q1 = rot[0, 1] * r0 + rot[1, 1] * r1 + rot[2, 1] * r2
    q2 = rot[0, 2] * r0 + rot[1, 2] * r1 + rot[2, 2] * r2
    g0 = g1 = g2 = 0.0
    if kind == SURFACE_BOX:
        e0, e1, e2 = abs(q0) - dims[0], abs(q1) - dims[1], abs(q2) - dims[2]
        worst, e_worst = 0, e0
        if e1 > e_worst:
            worst, e_worst = 1, e1
        if e2 > e_worst:
            worst, e_worst = 2, e2
        if e_worst > 0.0:  # outside: the distance to the nearest point of the box
            sq = 0.0
            if e0 > 0.0:
                sq += e0 * e0
            if e1 > 0.0:
                sq += e1 * e1
            if e2 > 0.0:
                sq += e2 * e2
            d = math.sqrt(sq)
            if e0 > 0.0:
                g0 = math.copysign(e0 / d, q0)
            if e1 > 0.0:
                g1 = math.copysign(e1 / d, q1)
            if e2 > 0.0:
                g2 = math.copysign(e2 / d, q2)
        else:  # inside: the nearest face
            d = e_worst
            if worst == 0:
                g0 = math.copysign(1.0, q0)
            elif worst == 1:
                g1 = math.copysign(1.0, q1)
            else:
                g2 = math.copysign(1.0, q2)
    else:  # SURFACE_CYLINDER: radius dims[0], half height dims[1], along its own z
        rho = math.sqrt(q0 * q0 + q1 * q1)
        er, ea = rho - dims[0], abs(q2) - dims[1]
        gr = ga = 0.0
        if er > 0.0 or ea > 0.0:
            mr, ma = max(er, 0.0), max(ea, 0.0)
            d = math.sqrt(mr * mr + ma * ma)
            gr, ga = mr / d, ma / d
        elif er > ea:
            d, gr = er, 1.0
        else:
            d, ga = ea, 1.0
        if rho > 0.0:
            g0, g1 = gr * q0 / rho, gr * q1 / rho
        g2 = math.copysign(ga, q2)
    # back to the local frame: rot g
    return (d, rot[0, 0] * g0 + rot[0, 1] * g1 + rot[0, 2] * g2,
            rot[1, 0] * g0 + rot[1, 1] * g1 + rot[1, 2] * g2,
            rot[2, 0] * g0 + rot[2, 1] * g1 + rot[2, 2] * g2)


def _with_theta(params: MinMaxMLP, layout: Layout, theta: NDArray[np.float64]) -> MinMaxMLP:
    """``params`` with the weights and biases of the flat vector ``theta`` (copies)."""
    weights, biases = layout.unpack(theta)
    return replace(params, weights=[w.copy() for w in weights], biases=[b.copy() for b in biases])


def _anchor_term(layout: Layout, theta: NDArray[np.float64], rows: NDArray[np.float64],
                 anchor: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
    """The anchor term (mean squared change of the scaled outputs at the scaled ``rows``, / ANCHOR_SCALE)
    and its gradient with respect to ``theta``."""
    out, acts, sens = _sensitivities(layout, theta, rows)
    change = out - anchor
    residual = 2.0 * change / (out.size * ANCHOR_SCALE)
    grad = np.empty_like(theta)
    for (lo, hi), a, g in zip(layout.offsets, acts, sens, strict=True):
        back = np.einsum("nm,nmo->no", residual, g)  # d term / d z_l, per row
        grad[lo:hi] = (back.T @ a).ravel()
    return float(np.sum(change**2) / (out.size * ANCHOR_SCALE)), grad


def pick_durations(durations: ArrayLike, count: int) -> NDArray[np.float64]:
    """``count`` of a setting's durations spread from its shortest to its longest (all if it has fewer)."""
    d = np.sort(np.asarray(durations, dtype=float))
    if d.size <= count:
        return d
    return d[np.unique(np.linspace(0, d.size - 1, count).round().astype(int))]


def tune_through_unroll(params: MinMaxMLP, primitive: Primitive, settings: Sequence[tuple[Any, ...]],
                        anchor_features: ArrayLike, score: Callable[[MinMaxMLP], tuple], *,
                        options: UnrollTuning | None = None, post: PostProcessing | None = None,
                        progress: Callable[[float, dict[str, Any]], None] | None = None,
                        cancel: Callable[[], bool] | None = None, parallel: bool = True,
                        good_enough: Callable[[tuple], bool] | None = None) -> tuple[MinMaxMLP, dict[str, Any]]:
    """Tune ``params`` by gradient steps through the unroll (module docstring).

    Args:
        params: the fitted network (its scaling is kept; only weights and biases change).
        primitive: the baseline primitive the net is unrolled with.
        settings: per training setting, its obstacle points (P, 3, local frame), its demonstrations'
            durations (s) and, optionally, the obstacle itself (world frame: its true surface for the surface
            term; without it the setting has none).
        anchor_features: (M, 17) training rows at which the net's outputs are kept near the fitted ones.
        score: ranks a net, lower is better (the closed-loop check's key); the best-scored iterate
            is returned, ``params`` itself unless a step beats it.
        options: :class:`UnrollTuning`; post: the post-processing of the unroll (its far gate and
            return pull are not used: the tuning judges the network itself).
        progress: ``progress(fraction, info)`` after each step; cancel: polled before each step.
        parallel: unroll the scenes on numba's threads (False: on the calling thread only).
        good_enough: whether a score passes (the training's: no setting fails the check); with
            ``options.patience`` > 0 the tuning stops once the best score is good enough and that many
            checks in a row have not beaten it (the later steps rarely do, and each costs an unroll of
            every scene).

    Returns the kept network and a summary (``steps`` taken, ``kept_step`` (-1: the input), the score
    before and of the kept net, the loss at each step and the ``seconds`` it took).
    """
    options = options or UnrollTuning()
    post = post or PostProcessing()
    started = time.perf_counter()
    first = score(params)
    summary: dict[str, Any] = {"options": {**options.__dict__}, "score_before": list(first), "kept_step": -1,
                               "loss": []}
    if options.steps == 0 or not settings:
        summary["score_kept"] = list(first)
        return params, summary
    clouds, durations, obstacles, shifted = [], [], [], []
    frame = primitive.frame
    for setting in settings:
        points, durs = setting[0], setting[1]
        obstacle = setting[2] if len(setting) > 2 else None
        for t in pick_durations(durs, options.durations_per_setting):
            clouds.append(points)
            durations.append(t)
            obstacles.append(obstacle)
        for d in options.shifts:  # the obstacle moved across the path: no demonstration, clearance only
            for offset in ((0.0, d, 0.0), (0.0, -d, 0.0), (0.0, 0.0, d), (0.0, 0.0, -d)):
                clouds.append(np.asarray(points, dtype=float) + offset)
                durations.append(float(np.median(durs)))
                obstacles.append(None if obstacle is None else
                                 obstacle.moved(position=obstacle.center + frame.vectors_to_world(np.array(offset))))
                shifted.append(len(clouds) - 1)
    batch = UnrollBatch(primitive, clouds, durations, obstacles)
    goal_weight = np.ones(len(batch))
    clearance_weight = np.full(len(batch), options.clearance_weight)
    goal_weight[shifted] = 0.0
    clearance_weight[shifted] = options.shift_weight
    layout = Layout(tuple(params.layer_sizes), params.output_activation)
    theta = layout.pack(params.weights, params.biases)
    rows = (np.asarray(anchor_features, dtype=float) - params.x_offset) * params.x_gain + params.x_ymin
    anchor = mlp_forward(layout, theta, rows)
    # Adam (Kingma & Ba) with a cosine decay of the step size, on the flat [W | b] vector
    mean, second = np.zeros_like(theta), np.zeros_like(theta)
    beta1, beta2, eps = 0.9, 0.999, 1e-8
    best = (tuple(first), None, -1)
    stale = 0  # checks since the best score last improved
    for step in range(options.steps):
        if cancel is not None and cancel():
            raise TrainingCancelled("training cancelled")
        current = _with_theta(params, layout, theta)
        terms = unroll_loss(current, batch, post, goal_margin=options.goal_margin,
                            clearance_margin=options.clearance_margin, goal_weight=goal_weight,
                            clearance_weight=clearance_weight, surface_margin=options.surface_margin,
                            parallel=parallel)
        drift, drift_grad = _anchor_term(layout, theta, rows, anchor)
        grad = layout.pack(terms["grad_weights"], terms["grad_biases"]) + options.anchor_weight * drift_grad
        mean = beta1 * mean + (1.0 - beta1) * grad
        second = beta2 * second + (1.0 - beta2) * grad * grad
        rate = options.learning_rate * 0.5 * (1.0 + math.cos(math.pi * step / options.steps))
        theta = theta - rate * (mean / (1.0 - beta1 ** (step + 1))) / (np.sqrt(second / (1.0 - beta2 ** (step + 1)))
                                                                       + eps)
        summary["loss"].append({"goal": terms["goal"], "clearance": terms["clearance"], "surface": terms["surface"],
                                "anchor": drift})
        stop = False
        if (step + 1) % options.check_every == 0 or step == options.steps - 1:
            candidate = _with_theta(params, layout, theta)
            key = tuple(score(candidate))
            if key < best[0]:
                best, stale = (key, candidate, step), 0
            else:
                stale += 1
            stop = (options.patience > 0 and stale >= options.patience and good_enough is not None
                    and good_enough(best[0]))
        if progress is not None:
            progress((step + 1) / options.steps, {"stage": "unroll tuning", "step": step + 1})
        if stop:
            break
    summary["steps"] = len(summary["loss"])  # taken: fewer than options.steps where it stopped early
    summary["seconds"] = time.perf_counter() - started
    summary["kept_step"] = best[2]
    summary["score_kept"] = list(best[0])
    return (best[1] if best[1] is not None else params), summary


def warm_up_training_kernels() -> None:
    """Compile (or load from numba's cache) the kernels a training runs: the normal equations' input
    products (float32 and float64) and the unroll tuning's loss and gradient, threaded and serial.
    ``reactive-dmp compile`` (the Docker image's build) calls it beside the planning's
    (:func:`reactive_dmp.planning.warm_up_kernels`), so that the first retraining of a fresh install does
    not compile them. Cheap where the cache is filled."""
    if not HAVE_NUMBA:
        return
    rng = np.random.default_rng(0)
    layout = Layout((17, 4, 3))
    x, y = rng.uniform(-1, 1, (8, 17)), rng.uniform(-1, 1, (8, 3))
    theta = init_theta(layout, rng)
    for single in (True, False):
        gauss_newton(layout, theta, x, y, single=single)
    weights, biases = layout.unpack(theta)
    net = MinMaxMLP(weights, biases, np.zeros(17), np.ones(17), np.zeros(3), np.ones(3))
    primitive = Primitive(np.zeros((3, DMPConfig().n_basis)), 0.1, np.zeros(3), np.array([0.1, 0.0, 0.0]))
    cloud = np.array([[0.05, 0.01, 0.0], [0.05, -0.01, 0.0]])
    batch = UnrollBatch(primitive, [cloud] * PARALLEL_MIN_SCENES, [0.1] * PARALLEL_MIN_SCENES,
                        [Sphere(position=primitive.frame.points_to_world(cloud.mean(axis=0)), radius=0.01)]
                        * PARALLEL_MIN_SCENES)
    for parallel in (True, False):
        unroll_loss(net, batch, PostProcessing(), goal_margin=0.0, clearance_margin=1.0, surface_margin=0.03,
                    parallel=parallel)
