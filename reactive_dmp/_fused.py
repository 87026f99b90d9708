"""Compiled (numba) coupled DMP steps for the learned coupling term (private).

One kernel computes, per state, what :mod:`reactive_dmp.features`, :class:`reactive_dmp.coupling.MinMaxMLP`,
:class:`reactive_dmp.postprocess.PostProcessing` and :func:`reactive_dmp.dmp.dmp_step` compute in numpy:
the 17 features against each obstacle, the network, the post-processing, the obstacles' combination and
one reference DMP step. Those numpy modules stay the definition (and the path for any other
coupling model); ``tests/core/test_fused.py`` holds this kernel to them.

Why compiled: the numpy path spends its time in per-call overhead on arrays of 3 to 35 elements (about
30 us a single step, 2 us a scene-step batched); fused loops over plain floats do the same arithmetic
in well under a microsecond and release the GIL, so the 300 Hz loop thread and the request threads
never wait on an unroll (see :mod:`reactive_dmp._jit`).

Packed layouts (all float64 unless said; local frame, m, s):

* network ``net_W`` (L, width, width) and ``net_B`` (L, width): layer l's weights (out, in) and
  biases, zero-padded to the widest layer (indexing a padded block vectorises; slicing a flat array
  per layer costs more than the layer); the input min-max scaling is folded into the first layer
  and the output unscaling is ``a * out_scale + out_shift``. ``net_sizes`` (int64, L + 1): layer
  widths from the 17 inputs to the 3 outputs.
* ``dmp_p``: see ``P_*`` below (DMP constants, step, post-processing switches).
* obstacles (one scene): ``pts`` (sum P_k, 3) all obstacles' points; ``meta`` (M, 5) rows ``[cx, cy, cz, x_min,
  x_max]``; ``offsets`` (int64, M + 1) row ranges into ``pts``.
* state ``st`` (32,): ``y(3) z(3) yd(3) ydd(3) g(3) goal(3) x v tau_r amplitude y_u(3) z_u(3) yd_u(3) t``:
  the uncoupled twin's state and the time since the start, for ``PostProcessing.return_past_obstacle``.
"""

from __future__ import annotations

import math
import threading

import numpy as np
from numpy.typing import NDArray

from ._jit import HAVE_NUMBA, enabled, prange
from ._jit import jit as _jit

__all__ = ["enabled", "unroll", "step_one", "coupling_one", "PackedNet", "PackedDMP", "params", "initial_states",
           "pack_obstacles"]

# Lets LLVM vectorise the network's dot products (reordered sums: differences of order 1e-16 relative).
# No 'nnan'/'ninf': the finite checks on the network's output must stay.
_DOT_FASTMATH = {"reassoc", "contract", "nsz", "arcp"}

# dmp_p indices
P_AZ, P_BZ, P_AG, P_AV, P_BV, P_AS, P_ORDER, P_DUR_SCALE = 0, 1, 2, 3, 4, 5, 6, 7
P_ZERO_X, P_FADE, P_DROP, P_FINITE, P_FADE_GAIN, P_COUPLED = 8, 9, 10, 11, 12, 13
P_GATE, P_GATE_MARGIN, P_BOX = 14, 15, 16  # far_gate: flag, margin, box lo (4) then hi (4) at P_BOX..P_BOX+7
P_STRONGEST = 24  # 1: combine_obstacles "strongest", 0: "sum"
P_RETURN, P_RETURN_RAMP, P_DT, P_RETURN_SETTLE = 25, 26, 27, 28  # return_past_obstacle: largest speed-up
# (0: off), ramp (m), the step dt (s), postprocess.RETURN_SETTLE
N_DMP_P = 29
N_STATE = 32
S_Y, S_Z, S_YD, S_YDD, S_G, S_GOAL, S_X, S_V, S_TAU, S_AMP = 0, 3, 6, 9, 12, 15, 18, 19, 20, 21
S_YU, S_ZU, S_YDU = 22, 25, 28  # the same DMP without coupling (y, z, yd): the return pull's reference
S_T = 31  # time since the movement started (s)
MAX_WIDTH = 512  # wider networks take the numpy path (the padded layout grows as width^2)


@_jit(fastmath=_DOT_FASTMATH)
def _dense(net_W, net_B, layer, n_in, n_out, scratch, act):
    """scratch[1 - k] = act(W_l @ scratch[k] + b_l), k = layer % 2; act 0 linear, 1 ReLU, 2 tanh."""
    src = layer % 2
    dst = 1 - src
    for r in range(n_out):
        a = net_B[layer, r]
        for c in range(n_in):
            a += net_W[layer, r, c] * scratch[src, c]
        if act == 1:
            a = a if a > 0.0 else 0.0
        elif act == 2:
            a = math.tanh(a)
        scratch[dst, r] = a


@_jit()
def nearest_three(pts, lo, hi, y0, y1, y2):
    """Indices of the three rows of ``pts[lo:hi]`` nearest (y0, y1, y2), ascending; strict '<' keeps the
    lower index on ties (a stable sort); with fewer than three points the farthest one repeats."""
    i1 = i2 = i3 = -1
    d1 = d2 = d3 = np.inf
    for k in range(lo, hi):
        dx, dy, dz = pts[k, 0] - y0, pts[k, 1] - y1, pts[k, 2] - y2
        d = dx * dx + dy * dy + dz * dz
        if d < d1:
            i3, d3, i2, d2, i1, d1 = i2, d2, i1, d1, k, d
        elif d < d2:
            i3, d3, i2, d2 = i2, d2, k, d
        elif d < d3:
            i3, d3 = k, d
    if i2 < 0:
        i2 = i1
    if i3 < 0:
        i3 = i2
    return i1, i2, i3


@_jit()
def _coupling(st, pts, meta, offsets, net_W, net_B, net_sizes, out_scale, out_shift, tanh_out, p, scratch, feat, ct):
    """Post-processed C_t combined over obstacles into ct (3,) (``PostProcessing.combine``); returns True if
    a raw output was not finite.

    ``p[P_DUR_SCALE]`` is T / 0.5 (the features' velocity scale) for the movement at hand.
    """
    ct[0] = 0.0
    ct[1] = 0.0
    ct[2] = 0.0
    raw_bad = False
    if p[P_COUPLED] == 0.0:
        return raw_bad
    y0, y1, y2 = st[S_Y], st[S_Y + 1], st[S_Y + 2]
    v0, v1, v2 = st[S_YD], st[S_YD + 1], st[S_YD + 2]
    goal_x = st[S_GOAL]
    scale = p[P_DUR_SCALE]
    speed = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    n_layers = net_sizes.shape[0] - 1
    strongest = p[P_STRONGEST] != 0.0
    # per axis the largest positive and the most negative term; "c != c" lets a NaN through, as numpy's
    # max and min do
    hi0, hi1, hi2, lo0, lo1, lo2 = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    past_all = math.inf  # how far past the last counted obstacle (PostProcessing.return_weight)
    for m in range(meta.shape[0]):
        x_min, x_max = meta[m, 3], meta[m, 4]
        if p[P_DROP] != 0.0 and goal_x < x_min:
            continue  # the post-processing zeroes this obstacle's term: skip its network
        past_all = min(past_all, y0 - x_max)
        oc0, oc1, oc2 = meta[m, 0] - y0, meta[m, 1] - y1, meta[m, 2] - y2
        dist = math.sqrt(oc0 * oc0 + oc1 * oc1 + oc2 * oc2)
        gate = 1.0
        if p[P_GATE] != 0.0:  # far_gate (PostProcessing.gate): beyond the training range, no term
            excess = max(oc0 - p[P_BOX + 4], p[P_BOX] - oc0, oc1 - p[P_BOX + 5], p[P_BOX + 1] - oc1,
                         oc2 - p[P_BOX + 6], p[P_BOX + 2] - oc2, dist - p[P_BOX + 7])
            if excess > 0.0:
                u = excess / p[P_GATE_MARGIN]
                if u >= 1.0:
                    continue  # the term is zero: skip the nearest points and the network
                gate = 1.0 - u * u * (3.0 - 2.0 * u)
        i1, i2, i3 = nearest_three(pts, offsets[m], offsets[m + 1], y0, y1, y2)
        feat[0], feat[1], feat[2] = oc0, oc1, oc2
        for a in range(3):
            ya = st[S_Y + a]
            feat[3 + 3 * a] = pts[i1, a] - ya
            feat[4 + 3 * a] = pts[i2, a] - ya
            feat[5 + 3 * a] = pts[i3, a] - ya
        feat[12], feat[13], feat[14] = v0 * scale, v1 * scale, v2 * scale
        feat[15] = dist
        n1x, n1y, n1z = feat[3], feat[6], feat[9]
        denom = math.sqrt(n1x * n1x + n1y * n1y + n1z * n1z) * speed
        feat[16] = (n1x * v0 + n1y * v1 + n1z * v2) / denom if denom > 0.0 else -1.0
        # the network: ReLU hidden layers, tanh (or linear) output, ping-ponging between scratch rows
        for c in range(feat.shape[0]):
            scratch[0, c] = feat[c]
        for layer in range(n_layers):
            _dense(net_W, net_B, layer, net_sizes[layer], net_sizes[layer + 1], scratch,
                   1 if layer < n_layers - 1 else (2 if tanh_out else 0))
        out_row = n_layers % 2
        c0 = scratch[out_row, 0] * out_scale[0] + out_shift[0]
        c1 = scratch[out_row, 1] * out_scale[1] + out_shift[1]
        c2 = scratch[out_row, 2] * out_scale[2] + out_shift[2]
        if not (math.isfinite(c0) and math.isfinite(c1) and math.isfinite(c2)):
            raw_bad = True
        if gate != 1.0:
            c0, c1, c2 = c0 * gate, c1 * gate, c2 * gate
        if p[P_ZERO_X] != 0.0:
            c0 = 0.0
        if p[P_FADE] != 0.0 and y0 > x_max:
            past = y0 - x_max
            kf = math.exp(-p[P_FADE_GAIN] * past * past)
            c0, c1, c2 = c0 * kf, c1 * kf, c2 * kf
        if p[P_FINITE] != 0.0:
            c0 = c0 if math.isfinite(c0) else 0.0
            c1 = c1 if math.isfinite(c1) else 0.0
            c2 = c2 if math.isfinite(c2) else 0.0
        if strongest:
            if c0 > hi0 or c0 != c0:
                hi0 = c0
            if c1 > hi1 or c1 != c1:
                hi1 = c1
            if c2 > hi2 or c2 != c2:
                hi2 = c2
            if c0 < lo0 or c0 != c0:
                lo0 = c0
            if c1 < lo1 or c1 != c1:
                lo1 = c1
            if c2 < lo2 or c2 != c2:
                lo2 = c2
        else:
            ct[0] += c0
            ct[1] += c1
            ct[2] += c2
    if strongest:
        ct[0], ct[1], ct[2] = hi0 + lo0, hi1 + lo1, hi2 + lo2
    if p[P_RETURN] != 0.0 and past_all > 0.0 and past_all != math.inf:
        u = min(past_all / p[P_RETURN_RAMP], 1.0)
        w = u * u * (3.0 - 2.0 * u)
        az, tr = p[P_AZ], st[S_TAU]
        time_left = max(0.5 / tr - st[S_T], 1e-9)
        # fast enough to settle by T (PostProcessing.return_pull), capped, and where Euler would go unstable
        sp = max(1.0, min(p[P_RETURN], 1.0 / (tr * az * p[P_DT]), p[P_RETURN_SETTLE] / (0.5 * tr * az * time_left)))
        k_pos, k_vel = w * (sp * sp - 1.0) * az * p[P_BZ], w * (sp - 1.0) * az
        for a in range(1, 3):
            ct[a] -= k_pos * (st[S_Y + a] - st[S_YU + a]) + k_vel * (st[S_Z + a] - st[S_ZU + a])
    return raw_bad


@_jit()
def _forcing(st, weights, centers, widths, p, f):
    """The forcing term f (3,) at the phase of st (amplitude included)."""
    x, v = st[S_X], st[S_V]
    psum = 0.0
    f[0] = f[1] = f[2] = 0.0
    for k in range(centers.shape[0]):
        e = x - centers[k]
        psi = math.exp(-0.5 * widths[k] * e * e)
        psum += psi
        f[0] += weights[0, k] * psi
        f[1] += weights[1, k] * psi
        f[2] += weights[2, k] * psi
    gate = (v if p[P_ORDER] == 2.0 else x) * st[S_AMP] / psum
    f[0] *= gate
    f[1] *= gate
    f[2] *= gate


@_jit()
def _dmp_step(st, ct, f, p, dt):
    """One reference DMP step of st in place (the order of :func:`reactive_dmp.dmp.dmp_step`), forcing f."""
    x, v, tr = st[S_X], st[S_V], st[S_TAU]
    az, bz = p[P_AZ], p[P_BZ]
    for a in range(3):
        y = st[S_Y + a] + st[S_YD + a] * dt
        z = st[S_Z + a]
        zd = tr * (az * (bz * (st[S_G + a] - y) - z) + f[a] + ct[a])
        st[S_Y + a] = y
        st[S_YDD + a] = tr * zd
        st[S_YD + a] = tr * z
        st[S_Z + a] = z + zd * dt
        # the uncoupled twin: same g and f, no C_t; stepped even with the pull off, since a controller's
        # post-processing can be switched on mid-movement
        yu = st[S_YU + a] + st[S_YDU + a] * dt
        zu = st[S_ZU + a]
        st[S_YU + a] = yu
        st[S_YDU + a] = tr * zu
        st[S_ZU + a] = zu + tr * (az * (bz * (st[S_G + a] - yu) - zu) + f[a]) * dt
        g = st[S_G + a]
        st[S_G + a] = g + tr * p[P_AG] * (st[S_GOAL + a] - g) * dt
    st[S_T] += dt
    if p[P_ORDER] == 2.0:
        st[S_X] = x + tr * v * dt
        st[S_V] = v + tr * p[P_AV] * (p[P_BV] * (0.0 - x) - v) * dt
    else:
        st[S_X] = x - tr * p[P_AS] * x * dt


@_jit()
def step_one(st, ct_in, use_ct_in, hold_if_bad, pts, meta, offsets, net_W, net_B, net_sizes, out_scale, out_shift,
             tanh_out, weights, centers, widths, p, dt, rot, origin, out):
    """One controller step: C_t (from the network, or ``ct_in`` when ``use_ct_in``), then the DMP.

    ``out`` (4, 3) receives the world-frame position, velocity and acceleration after the step and the
    C_t used (local frame). Returns True if the network's raw output was not finite; then, with
    ``hold_if_bad``, the state is left as it was.
    """
    scratch = np.empty((2, net_W.shape[2]))
    feat = np.empty(net_sizes[0])
    ct = out[3]
    bad = False
    if use_ct_in:
        ct[0], ct[1], ct[2] = ct_in[0], ct_in[1], ct_in[2]
    else:
        bad = _coupling(st, pts, meta, offsets, net_W, net_B, net_sizes, out_scale, out_shift, tanh_out, p, scratch,
                        feat, ct)
        if bad and hold_if_bad:
            return bad
    f = np.empty(3)
    _forcing(st, weights, centers, widths, p, f)
    _dmp_step(st, ct, f, p, dt)
    for r in range(3):
        out[0, r] = origin[r] + rot[r, 0] * st[S_Y] + rot[r, 1] * st[S_Y + 1] + rot[r, 2] * st[S_Y + 2]
        out[1, r] = rot[r, 0] * st[S_YD] + rot[r, 1] * st[S_YD + 1] + rot[r, 2] * st[S_YD + 2]
        out[2, r] = rot[r, 0] * st[S_YDD] + rot[r, 1] * st[S_YDD + 1] + rot[r, 2] * st[S_YDD + 2]
    return bad


@_jit()
def coupling_one(st, pts, meta, offsets, net_W, net_B, net_sizes, out_scale, out_shift, tanh_out, p, ct):
    """C_t (3,) into ct for the state st without stepping; returns True if a raw output was not finite."""
    return _coupling(st, pts, meta, offsets, net_W, net_B, net_sizes, out_scale, out_shift, tanh_out, p,
                     np.empty((2, net_W.shape[2])), np.empty(net_sizes[0]), ct)


@_jit()
def _unroll_scene(s, st0, steps, dur_scale, forcing, which, pts, meta, offsets, net_W, net_B, net_sizes, out_scale,
                  out_shift, tanh_out, p0, dt, rot, origin, pos_l, pos, vel, acc, cts):
    scratch = np.empty((2, net_W.shape[2]))
    feat = np.empty(net_sizes[0])
    st = st0[s].copy()
    p = p0.copy()
    p[P_DUR_SCALE] = dur_scale[s]
    ct = np.zeros(3)
    f = np.empty(3)
    fs = forcing[which[s]]
    amp = st[S_AMP]
    r = rot[s]
    n = steps[s]
    for i in range(pos.shape[1]):
        if i <= n:  # past the end the state is frozen, and so is its coupling term
            _coupling(st, pts[s], meta[s], offsets, net_W, net_B, net_sizes, out_scale, out_shift, tanh_out, p, scratch,
                      feat, ct)
        if i < n:
            f[0], f[1], f[2] = fs[i, 0] * amp, fs[i, 1] * amp, fs[i, 2] * amp
            _dmp_step(st, ct, f, p, dt)
        y0, y1, y2 = st[S_Y], st[S_Y + 1], st[S_Y + 2]
        v0, v1, v2 = st[S_YD], st[S_YD + 1], st[S_YD + 2]
        a0, a1, a2 = st[S_YDD], st[S_YDD + 1], st[S_YDD + 2]
        for a in range(3):
            pos_l[s, i, a] = st[S_Y + a]
            cts[s, i, a] = ct[a]
            pos[s, i, a] = origin[s, a] + r[a, 0] * y0 + r[a, 1] * y1 + r[a, 2] * y2
            vel[s, i, a] = r[a, 0] * v0 + r[a, 1] * v1 + r[a, 2] * v2
            acc[s, i, a] = r[a, 0] * a0 + r[a, 1] * a1 + r[a, 2] * a2


@_jit()
def _unroll_serial(st0, steps, dur_scale, forcing, which, pts, meta, offsets, net_W, net_B, net_sizes, out_scale,
                   out_shift, tanh_out, p, dt, rot, origin, pos_l, pos, vel, acc, cts):
    for s in range(st0.shape[0]):
        _unroll_scene(s, st0, steps, dur_scale, forcing, which, pts, meta, offsets, net_W, net_B, net_sizes, out_scale,
                      out_shift, tanh_out, p, dt, rot, origin, pos_l, pos, vel, acc, cts)


@_jit(parallel=True)
def _unroll_parallel(st0, steps, dur_scale, forcing, which, pts, meta, offsets, net_W, net_B, net_sizes, out_scale,
                     out_shift, tanh_out, p, dt, rot, origin, pos_l, pos, vel, acc, cts):
    for s in prange(st0.shape[0]):
        _unroll_scene(s, st0, steps, dur_scale, forcing, which, pts, meta, offsets, net_W, net_B, net_sizes, out_scale,
                      out_shift, tanh_out, p, dt, rot, origin, pos_l, pos, vel, acc, cts)


PARALLEL_MIN_SCENES = 16  # below this, threads cost more than they save
_PARALLEL_LOCK = threading.Lock()


def unroll(st0: NDArray, steps: NDArray, dur_scale: NDArray, forcing: NDArray, which: NDArray, pts: NDArray,
           meta: NDArray, offsets: NDArray, net: PackedNet | None, post_p: NDArray, dt: float, rot: NDArray,
           origin: NDArray) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
    """Unroll S scenes; returns local positions and world positions, velocities, accelerations, and C_t
    (local frame), each (S, n_max, 3), n_max = ``forcing.shape[1]``.

    ``st0`` (S, N_STATE) initial states (local frame); ``steps`` (S,) DMP steps per scene (samples after
    them repeat the last state); ``forcing`` (U, n_max, 3) the forcing term per step of each distinct
    duration (before amplitude scaling), ``which`` (S,) each scene's row; ``pts`` (S, sum P, 3) and
    ``meta`` (S, M, 5) the scenes' obstacles; ``post_p`` a ``dmp_p`` vector from :func:`params`;
    ``rot`` (S, 3, 3) to world from local, ``origin`` (S, 3).
    """
    s, n_max = st0.shape[0], forcing.shape[1]
    out = [np.empty((s, n_max, 3)) for _ in range(5)]
    net = net or PackedNet.none()
    # numba's default (workqueue) threading layer must not run two parallel kernels at once: a call that
    # finds the parallel kernel busy runs serially instead
    parallel = HAVE_NUMBA and s >= PARALLEL_MIN_SCENES and _PARALLEL_LOCK.acquire(blocking=False)
    try:
        kernel = _unroll_parallel if parallel else _unroll_serial
        kernel(st0, steps, dur_scale, np.ascontiguousarray(forcing), which.astype(np.int64), pts, meta, offsets,
               net.W, net.B, net.sizes, net.out_scale, net.out_shift, net.tanh_out, post_p, dt,
               np.ascontiguousarray(rot), np.ascontiguousarray(origin), *out)
    finally:
        if parallel:
            _PARALLEL_LOCK.release()
    return tuple(out)


class PackedNet:
    """A :class:`reactive_dmp.coupling.MinMaxMLP` in the kernel's layout (built once per network)."""

    __slots__ = ("W", "B", "sizes", "out_scale", "out_shift", "tanh_out")

    def __init__(self, W: NDArray, B: NDArray, sizes: NDArray, out_scale: NDArray, out_shift: NDArray,  # noqa: N803
                 tanh_out: bool) -> None:
        self.W, self.B, self.sizes = W, B, sizes
        self.out_scale, self.out_shift, self.tanh_out = out_scale, out_shift, tanh_out

    @classmethod
    def from_mlp(cls, mlp) -> PackedNet | None:  # noqa: ANN001 - MinMaxMLP, imported lazily to avoid a cycle
        """The packed network, or None if a layer is wider than :data:`MAX_WIDTH` (use the numpy path)."""
        width = max(mlp.layer_sizes)
        if width > MAX_WIDTH:
            return None
        w0 = mlp.weights[0] * mlp.x_gain
        b0 = mlp.biases[0] + mlp.weights[0] @ (mlp.x_ymin - mlp.x_offset * mlp.x_gain)
        ws, bs = [w0, *mlp.weights[1:]], [b0, *mlp.biases[1:]]
        big_w, big_b = np.zeros((len(ws), width, width)), np.zeros((len(ws), width))
        for k, (w, b) in enumerate(zip(ws, bs, strict=True)):
            big_w[k, : w.shape[0], : w.shape[1]] = w
            big_b[k, : b.shape[0]] = b
        return cls(big_w, big_b, np.array(mlp.layer_sizes, dtype=np.int64), 1.0 / mlp.y_gain,
                   mlp.y_offset - mlp.y_ymin / mlp.y_gain, mlp.output_activation == "tanh")

    @classmethod
    def none(cls) -> PackedNet:
        """Placeholder for an uncoupled run (the kernel never reads it: ``P_COUPLED`` is 0)."""
        return cls(np.zeros((1, 17, 17)), np.zeros((1, 17)), np.array([17, 3], dtype=np.int64), np.ones(3),
                   np.zeros(3), True)


class PackedDMP:
    """A primitive's forcing-term weights and basis in the kernel's layout."""

    __slots__ = ("weights", "centers", "widths")

    def __init__(self, weights: NDArray, centers: NDArray, widths: NDArray) -> None:
        self.weights = np.ascontiguousarray(weights, dtype=np.float64)
        self.centers = np.ascontiguousarray(centers, dtype=np.float64)
        self.widths = np.ascontiguousarray(widths, dtype=np.float64)


def initial_states(start: NDArray, goal: NDArray, tau_r: NDArray, amplitude: NDArray) -> NDArray[np.float64]:
    """(S, N_STATE) states at rest at ``start`` (S, 3) heading for ``goal`` (S, 3), local frame."""
    st = np.zeros((start.shape[0], N_STATE))
    st[:, S_Y:S_Y + 3] = start
    st[:, S_YU:S_YU + 3] = start
    st[:, S_G:S_G + 3] = start
    st[:, S_GOAL:S_GOAL + 3] = goal
    st[:, S_X] = 1.0
    st[:, S_TAU] = tau_r
    st[:, S_AMP] = amplitude
    return st


def params(cfg, post, coupled: bool, duration_scale: float = 1.0,  # noqa: ANN001
           box: NDArray[np.float64] | None = None, dt: float | None = None) -> NDArray[np.float64]:
    """The ``dmp_p`` vector from a DMPConfig, a PostProcessing, the network's ``far_gate_box`` and the
    step ``dt`` (default the config's)."""
    from .postprocess import RETURN_SETTLE  # postprocess is the definition (a local import: no cycle at load)

    p = np.zeros(N_DMP_P)
    p[[P_AZ, P_BZ, P_AG, P_AV, P_BV, P_AS]] = (cfg.alpha_z, cfg.beta_z, cfg.alpha_g, cfg.alpha_v, cfg.beta_v,
                                               cfg.alpha_s)
    p[P_ORDER] = float(cfg.canonical_order)
    p[P_DUR_SCALE] = duration_scale
    p[P_ZERO_X], p[P_FADE], p[P_DROP], p[P_FINITE] = (float(post.zero_x), float(post.fade_past_obstacle),
                                                      float(post.drop_beyond_goal), float(post.finite_only))
    p[P_FADE_GAIN] = post.fade_gain
    p[P_COUPLED] = float(coupled)
    p[P_STRONGEST] = float(post.combine_obstacles == "strongest")
    p[P_RETURN] = post.return_speedup if post.return_past_obstacle else 0.0
    p[P_RETURN_RAMP] = post.return_ramp
    p[P_RETURN_SETTLE] = RETURN_SETTLE
    p[P_DT] = cfg.dt if dt is None else float(dt)
    if post.far_gate and box is not None:
        p[P_GATE], p[P_GATE_MARGIN] = 1.0, post.far_gate_margin
        p[P_BOX:P_BOX + 8] = np.asarray(box, dtype=float).reshape(8)
    return p


def pack_obstacles(points_local: list[NDArray], s: int) -> tuple[NDArray, NDArray, NDArray]:
    """``(pts (S, sum P, 3), meta (S, M, 5), offsets (M + 1,))`` from M obstacles of shape (S, P_k, 3)."""
    sizes = [o.shape[1] for o in points_local]
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    if not points_local:
        return np.zeros((s, 0, 3)), np.zeros((s, 0, 5)), offsets
    pts = np.ascontiguousarray(np.concatenate(points_local, axis=1), dtype=np.float64)
    meta = np.stack([np.concatenate([o.mean(axis=1), o[:, :, 0].min(axis=1, keepdims=True),
                                     o[:, :, 0].max(axis=1, keepdims=True)], axis=1) for o in points_local], axis=1)
    return pts, np.ascontiguousarray(meta), offsets
