"""Flat-parameter maths of the min-max scaled MLP: initialisation, forward pass, Jacobian, ``J^T J``.

Everything here works on *scaled* data (inputs and outputs mapped to [-1, 1] by ``mapminmax``), in
float64 numpy. The parameter vector ``theta`` is the concatenation, layer by layer, of the
augmented matrix ``[W_l | b_l]`` (shape (out_l, in_l + 1), row-major: each unit's input weights
followed by its bias); for the 17 -> 20 -> 10 -> 3 network that is 20*18 + 10*21 + 3*11 = 603 numbers.

Hidden layers are ReLU, the output layer tanh (bounded) or linear.

Gauss-Newton matrix without forming the Jacobian
-------------------------------------------------
Row (n, j) of the Jacobian (output j of sample n), restricted to layer l, is the Kronecker product
``g_l[n, j] (x) a_l[n]`` of the backpropagated sensitivity ``g_l[n, j] = d y_j / d z_l`` (out_l,)
and the augmented layer input ``a_l[n] = [h_{l-1}[n], 1]`` (in_l + 1,). Hence the (l, m) block of
``J^T J`` is ``sum_n kron(S_n, T_n)`` with ``S_n = g_l[n]^T g_m[n]`` (out_l, out_m; summed over the
outputs j) and ``T_n = a_l[n] a_m[n]^T``: one matrix product of an (N, out_l*out_m) by an
(N, (in_l+1)(in_m+1)) array, using only the upper triangles of the symmetric ``S_n``, ``T_n`` on the
diagonal blocks. For the 603-parameter net that is ~4x fewer flops than ``J^T J`` from the explicit
(3N x 603) Jacobian, and no Jacobian is stored (:func:`jacobian_into` still builds it, for tests).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .._jit import enabled as jit_enabled
from .._jit import jit

INIT_METHODS = ("nguyen_widrow", "torch")


#: What one element of a ``J^T J`` block's factors S and T costs to build (their batched products,
#: gathers and casts), in multiply-adds of the block's float32 GEMM (~110 GFlop/s here, the factors far
#: below): fitted to the six blocks of the 603-parameter net timed one by one (3,500 rows, one thread;
#: 0.7-9.6 ms, the fit within 0.6 ms of each). With 8, the value before, the cross block of the first two
#: layers went alone to one of two threads: 9.6 against 17.2 ms of blocks a chunk.
FACTOR_COST = 150.0


@dataclass(frozen=True)
class Layout:
    """Where each layer's ``[W | b]`` lives in the flat parameter vector."""

    layer_sizes: tuple[int, ...]
    output_activation: str = "tanh"
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def n_layers(self) -> int:
        return len(self.layer_sizes) - 1

    @property
    def offsets(self) -> list[tuple[int, int]]:
        """Per layer: (start, end) of its ``[W | b]`` block in ``theta``."""
        out, pos = [], 0
        for n_in, n_out in zip(self.layer_sizes[:-1], self.layer_sizes[1:], strict=True):
            out.append((pos, pos + n_out * (n_in + 1)))
            pos = out[-1][1]
        return out

    @property
    def n_params(self) -> int:
        return self.offsets[-1][1]

    def unpack(self, theta: NDArray[np.float64]) -> tuple[list[NDArray], list[NDArray]]:
        """Views ``(weights (out, in), biases (out,))`` into ``theta`` (no copies)."""
        ws, bs = [], []
        for (s, e), n_in, n_out in zip(self.offsets, self.layer_sizes[:-1], self.layer_sizes[1:], strict=True):
            blk = theta[s:e].reshape(n_out, n_in + 1)
            ws.append(blk[:, :n_in])
            bs.append(blk[:, n_in])
        return ws, bs

    def pack(self, weights: list[NDArray], biases: list[NDArray]) -> NDArray[np.float64]:
        return np.concatenate([np.hstack([np.asarray(w, float), np.asarray(b, float).reshape(-1, 1)]).ravel()
                               for w, b in zip(weights, biases, strict=True)])

    def tri_index(self, n: int) -> tuple[NDArray, NDArray, NDArray]:
        """Upper-triangle indices (iu, ju) of an n x n matrix and the (n, n) map to their position."""
        key = ("tri", n)
        if key not in self._cache:
            iu, ju = np.triu_indices(n)
            pos = np.empty((n, n), dtype=np.intp)
            pos[iu, ju] = np.arange(iu.size)
            pos[ju, iu] = np.arange(iu.size)
            self._cache[key] = (iu, ju, pos)
        return self._cache[key]

    def diagonal_block_index(self, o: int, c: int) -> NDArray[np.intp]:
        """(o c, o c) flat indices into the (o(o+1)/2, c(c+1)/2) product of upper triangles that lay it
        out as a layer's diagonal ``J^T J`` block: entry (a c + k, b c + l) is the product's
        (tri(a, b), tri(k, l)). Cached: one gather per epoch instead of building a 4-D index."""
        key = ("diag", o, c)
        if key not in self._cache:
            pos_o, pos_c = self.tri_index(o)[2], self.tri_index(c)[2]
            idx = pos_o[:, :, None, None] * (c * (c + 1) // 2) + pos_c[None, None, :, :]  # (a, b, k, l)
            self._cache[key] = np.ascontiguousarray(idx.transpose(0, 2, 1, 3).reshape(o * c, o * c))
        return self._cache[key]

    @property
    def block_pairs(self) -> list[tuple[int, int]]:
        """The layer pairs (l, m), l <= m, of the ``J^T J`` blocks, row by row."""
        return [(li, mi) for li in range(self.n_layers) for mi in range(li, self.n_layers)]

    def block_cost(self, pair: tuple[int, int]) -> float:
        """The modelled time per row to build the (l, m) block of ``J^T J`` (l <= m), in multiply-adds of
        its GEMM: the GEMM's products plus :data:`FACTOR_COST` per element of its factors S (for a
        diagonal block the full o x o product, before its triangle is taken) and T."""
        sizes = [(o, i + 1) for i, o in zip(self.layer_sizes[:-1], self.layer_sizes[1:], strict=True)]
        (ol, cl), (om, cm) = sizes[pair[0]], sizes[pair[1]]
        if pair[0] == pair[1]:  # upper triangles only
            s, t, s_built = ol * (ol + 1) // 2, cl * (cl + 1) // 2, ol * ol
        else:
            s, t = ol * om, cl * cm
            s_built = s
        return s * t + FACTOR_COST * (s_built + t)

    def block_groups(self, workers: int) -> list[list[tuple[int, int]]]:
        """The layer pairs (l <= m) of the ``J^T J`` blocks in at most ``workers`` groups of about equal
        cost (:meth:`block_cost`; largest first, each to the lightest group), for threads to build side
        by side."""
        key = ("groups", int(workers))
        if key not in self._cache:
            pairs = self.block_pairs
            groups: list[list[tuple[int, int]]] = [[] for _ in range(max(1, min(int(workers), len(pairs))))]
            loads = [0.0] * len(groups)
            for pair in sorted(pairs, key=self.block_cost, reverse=True):
                k = loads.index(min(loads))
                groups[k].append(pair)
                loads[k] += self.block_cost(pair)
            self._cache[key] = [sorted(g) for g in groups]
        return self._cache[key]


def init_theta(layout: Layout, rng: np.random.Generator, method: str = "nguyen_widrow") -> NDArray[np.float64]:
    """Random initial parameters.

    ``"nguyen_widrow"``: per layer with ``S`` units and ``R`` inputs, weight rows drawn uniformly in
    [-1, 1] and rescaled to norm ``beta = 0.7 * S**(1/R)``, biases uniform in [-beta, beta] (the
    Nguyen-Widrow rule MATLAB's ``initnw`` follows, applied to every layer as if its inputs lay in
    [-1, 1]). ``"torch"``: PyTorch's ``nn.Linear`` default, weights and biases uniform in
    +-1/sqrt(R). Both draw only from ``rng``, so a seed fixes them bitwise.
    """
    if method not in INIT_METHODS:
        raise ValueError(f"init must be one of {INIT_METHODS}, got {method!r}")
    ws, bs = [], []
    for n_in, n_out in zip(layout.layer_sizes[:-1], layout.layer_sizes[1:], strict=True):
        if method == "nguyen_widrow":
            beta = 0.7 * n_out ** (1.0 / n_in)
            w = rng.uniform(-1.0, 1.0, size=(n_out, n_in))
            w *= beta / np.maximum(np.linalg.norm(w, axis=1, keepdims=True), 1e-12)
            b = rng.uniform(-beta, beta, size=n_out)
        else:
            bound = 1.0 / np.sqrt(n_in)
            w = rng.uniform(-bound, bound, size=(n_out, n_in))
            b = rng.uniform(-bound, bound, size=n_out)
        ws.append(w)
        bs.append(b)
    return layout.pack(ws, bs)


def forward(layout: Layout, theta: NDArray[np.float64], x: NDArray[np.float64]) -> NDArray[np.float64]:
    """Scaled inputs (N, n_in) -> scaled outputs (N, n_out)."""
    ws, bs = layout.unpack(theta)
    a = x
    last = layout.n_layers - 1
    for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
        a = a @ w.T + b
        if i < last:
            np.maximum(a, 0.0, out=a)
        elif layout.output_activation == "tanh":
            np.tanh(a, out=a)
    return a


def _sensitivities(layout: Layout, theta: NDArray[np.float64], x: NDArray[np.float64],
                   x_aug: NDArray[np.float64] | None = None) -> tuple[NDArray, list[NDArray], list[NDArray]]:
    """Forward + backward: outputs (N, m), augmented layer inputs ``a_l`` (N, in_l + 1) and
    sensitivities ``g_l`` (N, m, out_l) = d y / d z_l, per layer. ``x_aug``: ``[x, 1]`` if already built."""
    ws, bs = layout.unpack(theta)
    n = x.shape[0]
    ones = np.ones((n, 1))
    acts = [np.hstack([x, ones]) if x_aug is None else x_aug]
    masks = []
    a = x
    for w, b in zip(ws[:-1], bs[:-1], strict=True):
        z = a @ w.T + b
        masks.append(z > 0.0)
        a = np.maximum(z, 0.0)
        acts.append(np.hstack([a, ones]))
    y = a @ ws[-1].T + bs[-1]
    m = y.shape[1]
    if layout.output_activation == "tanh":
        np.tanh(y, out=y)
        s = 1.0 - y * y  # d tanh / d z
    else:
        s = np.ones_like(y)
    gs: list[NDArray] = [None] * layout.n_layers  # type: ignore[list-item]
    g = np.zeros((n, m, m))
    g[:, np.arange(m), np.arange(m)] = s
    gs[-1] = g
    for li in range(layout.n_layers - 2, -1, -1):
        g = (g @ ws[li + 1]) * masks[li][:, None, :]
        gs[li] = g
    return y, acts, gs


def jacobian_into(layout: Layout, theta: NDArray[np.float64], x: NDArray[np.float64],
                  out: NDArray[np.float64]) -> NDArray[np.float64]:
    """Explicit Jacobian of the scaled outputs w.r.t. ``theta``, written into ``out``.

    Args:
        x: (N, n_in) scaled inputs.
        out: (N, n_out, n_params) float64 C-contiguous buffer, overwritten.

    Returns:
        The scaled outputs (N, n_out) at ``theta``.
    """
    y, acts, gs = _sensitivities(layout, theta, x)
    n, m = y.shape
    for (s, e), a, g in zip(layout.offsets, acts, gs, strict=True):
        blk = np.reshape(out[:, :, s:e], (n, m, g.shape[2], a.shape[1]), copy=False)
        np.multiply(g[:, :, :, None], a[:, None, None, :], out=blk)
    return y


@jit()
def _outer_rows(al: NDArray, am: NDArray, out: NDArray) -> None:  # pragma: no cover - compiled
    """``out[n, c * cm + d] = al[n, c] * am[n, d]``: each row's outer product ``a_l[n] a_m[n]^T``, flat."""
    cm = am.shape[1]
    for n in range(al.shape[0]):
        for c in range(al.shape[1]):
            v = al[n, c]
            for d in range(cm):
                out[n, c * cm + d] = v * am[n, d]


@jit()
def _outer_tri_rows(a: NDArray, out: NDArray) -> None:  # pragma: no cover - compiled
    """``out[n, :]``: the upper triangle of ``a[n] a[n]^T``, row by row (``np.triu_indices`` order)."""
    c = a.shape[1]
    for n in range(a.shape[0]):
        k = 0
        for i in range(c):
            v = a[n, i]
            for j in range(i, c):
                out[n, k] = v * a[n, j]
                k += 1


def _tri_products(layout: Layout, a: NDArray) -> NDArray:
    """(N, c(c+1)/2): the upper triangle of ``a[n] a[n]^T`` per row, for ``a`` (N, c), in ``a``'s dtype.

    One product per entry, as ``a.take(iu, axis=1) * a.take(ju, axis=1)`` gives, bit for bit (a single
    IEEE multiplication), without its two gathered copies: ~2x faster, compiled (:mod:`.._jit`)."""
    if not jit_enabled():  # interpreted, the loops would take minutes an epoch: numpy's two gathers
        ic, jc, _ = layout.tri_index(a.shape[1])
        return a.take(ic, axis=1) * a.take(jc, axis=1)
    c = a.shape[1]
    out = np.empty((a.shape[0], c * (c + 1) // 2), dtype=a.dtype)
    _outer_tri_rows(np.ascontiguousarray(a), out)
    return out


def _outer_products(al: NDArray, am: NDArray) -> NDArray:
    """(N, cl cm): each row's outer product ``al[n] am[n]^T``, flat, as ``al[:, :, None] * am[:, None, :]``
    gives it, bit for bit, ~3x faster compiled."""
    if not jit_enabled():
        return (al[:, :, None] * am[:, None, :]).reshape(al.shape[0], -1)
    out = np.empty((al.shape[0], al.shape[1] * am.shape[1]), dtype=np.result_type(al, am))
    _outer_rows(al, am, out)
    return out


@dataclass
class GaussNewtonTerms:
    """One sample chunk's Kronecker factors at ``theta`` (:func:`gauss_newton_terms`), in the products'
    dtype: per layer the sensitivities ``g_l`` (N, m, out_l), their transposes (N, out_l, m) and the
    augmented inputs ``a_l`` (N, in_l + 1), the first layer's input products; and the chunk's ``J^T r``
    and sum of squares."""

    n: int
    gs: list[NDArray]
    gts: list[NDArray]
    acts: list[NDArray]
    t_tri0: NDArray
    jtr: NDArray
    sse: float


def gauss_newton_terms(layout: Layout, theta: NDArray[np.float64], x: NDArray[np.float64], y: NDArray[np.float64],
                       *, single: bool = False, cache: dict | None = None) -> GaussNewtonTerms:
    """The forward and backward pass of :func:`gauss_newton` and its ``J^T r``; the blocks of ``J^T J``
    follow from them (:func:`gauss_newton_blocks`), in any grouping, the same numbers."""
    dtype = np.float32 if single else np.float64
    first = cache if cache is not None else {}
    if "x_aug" not in first:  # the first layer's input terms: they depend on x only
        x_aug = np.hstack([x, np.ones((x.shape[0], 1))])
        x_aug_k = x_aug.astype(dtype, copy=False)
        first.update(x_aug=x_aug, x_aug_k=x_aug_k, t_tri=_tri_products(layout, x_aug_k))
    yhat, acts, gs = _sensitivities(layout, theta, x, first["x_aug"])
    r = yhat - y
    jtr = np.empty(layout.n_params)
    gts = [np.ascontiguousarray(g.transpose(0, 2, 1)) for g in gs]  # (N, out_l, m)
    for li, (s0, e0) in enumerate(layout.offsets):
        # J^T r block: sum_n kron(sum_j r_nj g_l[n, j], a_l[n]).
        jtr[s0:e0] = (np.matmul(gts[li], r[:, :, None])[:, :, 0].T @ acts[li]).ravel()
    return GaussNewtonTerms(n=x.shape[0], gs=[g.astype(dtype, copy=False) for g in gs],
                            gts=[g.astype(dtype, copy=False) for g in gts],
                            acts=[first["x_aug_k"], *(a.astype(dtype, copy=False) for a in acts[1:])],
                            t_tri0=first["t_tri"], jtr=jtr, sse=float(np.sum(r * r)))


def gauss_newton_blocks(layout: Layout, terms: GaussNewtonTerms, pairs: list[tuple[int, int]],
                        jtj: NDArray[np.float64]) -> None:
    """Write the ``J^T J`` blocks of the layer ``pairs`` (l <= m; the (m, l) block too) into ``jtj``."""
    n, offs = terms.n, layout.offsets
    for li, mi in pairs:
        s0, e0 = offs[li]
        gtl, al = terms.gts[li], terms.acts[li]
        ol, cl = gtl.shape[1], al.shape[1]
        if li == mi:  # from the upper triangles of S_n and T_n
            iu, ju, _ = layout.tri_index(ol)
            s_tri = np.matmul(gtl, terms.gs[li]).reshape(n, ol * ol).take(iu * ol + ju, axis=1)
            t_tri = terms.t_tri0 if li == 0 else _tri_products(layout, al)
            jtj[s0:e0, s0:e0] = (s_tri.T @ t_tri).take(layout.diagonal_block_index(ol, cl))
            continue
        s1, e1 = offs[mi]
        am = terms.acts[mi]
        om, cm = terms.gts[mi].shape[1], am.shape[1]
        s_full = np.matmul(gtl, terms.gs[mi]).reshape(n, ol * om)
        t_full = _outer_products(al, am)
        rr = (s_full.T @ t_full).reshape(ol, om, cl, cm).transpose(0, 2, 1, 3).reshape(ol * cl, om * cm)
        jtj[s0:e0, s1:e1] = rr
        jtj[s1:e1, s0:e0] = rr.T


def gauss_newton(layout: Layout, theta: NDArray[np.float64], x: NDArray[np.float64], y: NDArray[np.float64],
                 *, single: bool = False, cache: dict | None = None
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """``J^T J`` (P, P), ``J^T r`` (P,) and the sum of squared residuals ``r = y_hat - y`` on (x, y).

    Computed block by block from Kronecker factors (module docstring), never forming J. (Batched
    ``matmul`` and ``take`` are used over einsum / fancy indexing: 3-10x faster here.) ``single``:
    the ``J^T J`` products run in float32 (relative error ~1e-7 in ``J^T J``, which LM only uses to
    propose steps: each step is still accepted on the float64 loss); ``J^T r`` stays float64.

    ``cache``: a dict kept by the caller for one fixed ``x`` (and ``single``) across calls (LM epochs):
    the first layer's input terms, which do not depend on ``theta``, are built once and reused (the
    same numbers, bit for bit).
    """
    terms = gauss_newton_terms(layout, theta, x, y, single=single, cache=cache)
    jtj = np.empty((layout.n_params, layout.n_params))
    gauss_newton_blocks(layout, terms, layout.block_pairs, jtj)
    return jtj, terms.jtr, terms.sse
