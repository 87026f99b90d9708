"""Levenberg-Marquardt training of the min-max scaled MLP, after MATLAB's ``trainlm``.

One epoch: build the Gauss-Newton system ``J^T J`` and ``J^T r`` on the training split (the analytic
Jacobian of :mod:`._mlp`, accumulated in chunks so memory stays bounded for any N), then try
``dtheta = -(J^T J + mu I)^-1 J^T r`` (Cholesky) with growing ``mu`` (x ``mu_inc``) until the training MSE falls;
on success ``mu`` shrinks (x ``mu_dec``). After each epoch the validation MSE is checked; ``max_fail``
consecutive epochs without a new best stop training and the best-validation parameters are returned.
Training also stops at ``max_epochs``, when the gradient norm falls below ``min_grad`` or when ``mu``
exceeds ``mu_max``. Defaults are ``trainlm``'s: mu 1e-3, mu_dec 0.1, mu_inc 10, mu_max 1e10,
1000 epochs, 6 validation failures, min_grad 1e-7 (here on the gradient of the MSE loss).

Why this is written by hand: no well-kept library offers LM with validation-based early stopping
for torch / numpy networks (torch.optim has none; ``scipy.optimize.least_squares(method="lm")`` is
MINPACK's ``lmder`` with no hook to stop on a validation set or return the best-validation iterate,
and it QR-factorises the full (3N x 603) Jacobian every iteration). Measured with
``bench/bench_training.py`` on this shared 2-core VM, 4147 training rows, 603 parameters: one
``least_squares`` 'lm' iteration with the same analytic Jacobian took ~4.4 s against ~0.3 s for a
whole epoch here (same contended run; ~0.1 s when the machine is quiet), and building the Jacobian
with ``torch.func.vmap(jacrev(...))`` took ~0.8 s against ~0.06 s for the analytic backprop
(``_mlp.jacobian_into``). The normal equations default to the Kronecker-factored ``J^T J`` of
:func:`._mlp.gauss_newton` (~2x faster than explicit J + BLAS syrk; ``LMConfig(jacobian="explicit")``
keeps the other path). The loop itself is ~40 lines.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import cho_factor, solve_triangular
from threadpoolctl import ThreadpoolController

from .._memory import retain_freed_memory
from ._mlp import (
    GaussNewtonTerms,
    Layout,
    forward,
    gauss_newton,
    gauss_newton_blocks,
    gauss_newton_terms,
    jacobian_into,
)


def _available_cpus() -> int:
    """The CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - macOS, Windows
        return os.cpu_count() or 1


#: Largest sample chunk for the normal equations (bounds memory: the explicit Jacobian of a chunk
#: is chunk * n_outputs * P floats, ~60 MB for 603 parameters).
JACOBIAN_CHUNK = 4096


@dataclass
class LMConfig:
    """``trainlm`` settings (MATLAB names)."""

    max_epochs: int = 1000
    mu: float = 1e-3
    mu_dec: float = 0.1
    mu_inc: float = 10.0
    mu_max: float = 1e10
    max_fail: int = 6
    min_grad: float = 1e-7
    goal: float = 0.0
    #: ``"kron"`` (Kronecker-factored J^T J, default) or ``"explicit"`` (build J, then J^T J).
    jacobian: str = "kron"
    #: Form the Kronecker-factored J^T J in float32 (~1.7x faster; steps are still accepted on the
    #: float64 loss, so it only changes which steps are proposed, by ~1e-6 relative).
    float32_jtj: bool = True
    #: Solve for the step with a float32 Cholesky factor and one float64 refinement step (the residual of
    #: the float64 system, solved with the same factor): ~2.5x faster than the float64 factorisation
    #: (scipy's LAPACK ``spotrf``: 2.2-2.5 against numpy's 6-12 ms for 603 parameters here). That pays
    #: where the fit set is small: at ~1,400 rows (a per-setting training) the factorisations were
    #: ~45 % of an epoch, at 35,000 (a multi-setting one) under 10 %. Where the float32 factor fails
    #: (``J^T J + mu I`` not positive definite in float32, mu ~ 0) or its refined residual exceeds
    #: :data:`REFINED_RESIDUAL`, the float64 one is used. Like ``float32_jtj`` it only changes which steps
    #: are proposed (each is accepted on the float64 loss), but from the first epoch on in the last
    #: bits, so the trained nets are other draws. Off by default: the committed report and shipped
    #: model were trained with float64 factors; the per-setting experiment turns it on.
    float32_cholesky: bool = False
    #: Threads that build the normal equations, one sample chunk each (numpy releases the GIL in its
    #: products); 0 = one per CPU. Meant with single-threaded BLAS, as ``train_coupling_network``'s
    #: default ``num_threads=1`` sets it. The chunks and the order of their sum do not depend on it,
    #: so neither do the results, bit for bit.
    threads: int = 0


@dataclass
class FitHistory:
    """Per-epoch curves (index 0 = the initial parameters) and why training stopped."""

    train_mse: list[float] = field(default_factory=list)
    val_mse: list[float] = field(default_factory=list)
    test_mse: list[float] = field(default_factory=list)
    best_epoch: int = 0
    epochs: int = 0
    stop_reason: str = ""


EpochCallback = Callable[[int, dict[str, Any]], None]


def _chunk_bounds(n: int) -> list[tuple[int, int]]:
    """The sample chunks of an ``n``-row set: at most :data:`JACOBIAN_CHUNK` rows, all of one size
    (4148 rows -> 2 x 2074, not 4096 + 52)."""
    if n == 0:
        return []
    size = -(-n // -(-n // JACOBIAN_CHUNK))
    return [(s, min(n, s + size)) for s in range(0, n, size)]


def _mse(layout: Layout, theta: NDArray, x: NDArray, y: NDArray, pool: ThreadPoolExecutor | None = None) -> float:
    """The MSE of the net on (x, y), its forward pass chunk by chunk (:func:`_chunk_bounds`), on ``pool``'s
    threads where given: the same chunks either way, so the MSE does not depend on the threads. (It is
    also the one-pass forward's, bit for bit, wherever a row's output does not depend on the rows beside
    it in BLAS's product, as on this machine in every split tried: 4,097-35,011 rows in 2-9 chunks.)"""
    if x.shape[0] == 0:
        return float("nan")
    bounds = _chunk_bounds(x.shape[0])
    if len(bounds) == 1:
        d = forward(layout, theta, x) - y
    else:
        out = np.empty(y.shape)

        def part(se: tuple[int, int]) -> None:
            out[se[0]:se[1]] = forward(layout, theta, x[se[0]:se[1]])

        list(pool.map(part, bounds) if pool is not None else map(part, bounds))
        d = out - y
    return float(np.mean(d * d))


def _normal_equations(layout: Layout, theta: NDArray, x: NDArray, y: NDArray,
                      jacobian: str, single: bool = False, pool: ThreadPoolExecutor | None = None,
                      caches: dict[tuple[int, int], dict] | None = None,
                      workers: int = 1) -> tuple[NDArray, NDArray, float]:
    """``J^T J`` (P, P), ``J^T r`` (P,) and the MSE on (x, y), accumulated over sample chunks (the sum
    runs in chunk order either way). ``caches``: kept across calls on the same (x, y), one
    :func:`._mlp.gauss_newton` cache per chunk.

    ``pool`` (``workers`` threads): the chunks' forward and backward passes, then their ``J^T J`` blocks
    in ``workers`` groups of about equal cost (:meth:`._mlp.Layout.block_groups`), run on its threads,
    so that an odd number of chunks keeps both threads busy to the end (5 and 9 chunks of 4,096 rows
    on two threads: 117 against 140 and 166 against 192 ms; 6 chunks 131 against 136 ms). Each block
    is computed as :func:`._mlp.gauss_newton` computes it: the same numbers, bit for bit."""
    p = layout.n_params
    n = x.shape[0]
    bounds = _chunk_bounds(n)

    def cache_of(se: tuple[int, int]) -> dict | None:
        return None if caches is None else caches.setdefault(se, {})

    def chunk(se: tuple[int, int]) -> tuple[NDArray, NDArray, float]:
        s, e = se
        if jacobian != "explicit":
            return gauss_newton(layout, theta, x[s:e], y[s:e], single=single, cache=cache_of(se))
        jb = np.empty((e - s, y.shape[1], p))
        r = (jacobian_into(layout, theta, x[s:e], jb) - y[s:e]).reshape(-1)
        j2 = jb.reshape(-1, p)
        return j2.T @ j2, j2.T @ r, float(r @ r)  # numpy sends A.T @ A to BLAS syrk

    if pool is not None and jacobian != "explicit":
        def terms(se: tuple[int, int]) -> GaussNewtonTerms:
            s, e = se
            return gauss_newton_terms(layout, theta, x[s:e], y[s:e], single=single, cache=cache_of(se))

        chunk_terms = list(pool.map(terms, bounds))
        jtjs = [np.empty((p, p)) for _ in bounds]
        jobs = [(c, group) for c in range(len(bounds)) for group in layout.block_groups(workers)]
        list(pool.map(lambda job: gauss_newton_blocks(layout, chunk_terms[job[0]], job[1], jtjs[job[0]]), jobs))
        parts = ((jtjs[c], t.jtr, t.sse) for c, t in enumerate(chunk_terms))
    else:
        parts = pool.map(chunk, bounds) if pool is not None and len(bounds) > 1 else map(chunk, bounds)
    jtj = np.zeros((p, p))
    jtr = np.zeros(p)
    sse = 0.0
    for a, b, c in parts:
        jtj += a
        jtr += b
        sse += c
    return jtj, jtr, sse / (n * y.shape[1])


#: A float32-factored step is used only where its float64 residual is at most this fraction of ``J^T r``
#: (after one refinement step 8e-9 median, 4e-7 at the 90th percentile on per-setting systems);
#: otherwise float64's factor.
REFINED_RESIDUAL = 1e-6


def _one_blas_thread() -> Callable[[], Any]:
    """A context factory that runs BLAS / LAPACK on one thread (a no-op where that is already so).

    The float32 factorisation is scipy's LAPACK, the normal equations' products numpy's: with both
    OpenBLAS pools on several threads, their busy-waiting threads contend and an LM training took
    2.5x as long on 2 cores (30 against 12 s for 10 trainings). A factorisation this size gains
    little from threads anyway. Switching costs ~25 us a call."""
    blas = ThreadpoolController().select(user_api="blas")
    if all(lib.num_threads <= 1 for lib in blas.lib_controllers):
        return contextlib.nullcontext
    return lambda: blas.limit(limits=1)


class _Steps:
    """The LM steps of one epoch's normal equations: ``steps(mu)`` solves ``(J^T J + mu I) d = J^T r`` by
    Cholesky. ``single``: the factor in float32 and one refinement step against the float64 system
    (:class:`LMConfig`, ``float32_cholesky``), float64's factor where that is not accurate."""

    def __init__(self, jtj: NDArray, jtr: NDArray, single: bool, one_thread: Callable[[], Any]) -> None:
        self.jtj, self.jtr, self.one_thread = jtj, jtr, one_thread
        self.jtj32 = jtj.astype(np.float32) if single else None  # one cast an epoch, not one per mu tried
        self.limit = REFINED_RESIDUAL * float(np.linalg.norm(jtr))

    def _residual(self, step: NDArray, mu: float) -> NDArray:
        """``J^T r - (J^T J + mu I) step`` in float64."""
        return self.jtr - (self.jtj @ step + mu * step)

    def _solve32(self, chol: NDArray, rhs: NDArray) -> NDArray:
        half = solve_triangular(chol, rhs.astype(np.float32), lower=True, check_finite=False)
        return solve_triangular(chol, half, lower=True, trans=1, check_finite=False).astype(np.float64)

    def __call__(self, mu: float) -> NDArray:
        """The step for ``mu``; raises ``LinAlgError`` where the system is not positive definite in float64."""
        if self.jtj32 is not None:
            a = self.jtj32.copy()
            a.flat[:: a.shape[0] + 1] += np.float32(mu)
            with self.one_thread():
                try:
                    chol, _ = cho_factor(a, lower=True, overwrite_a=True, check_finite=False)
                except np.linalg.LinAlgError:  # not positive definite in float32 (mu ~ 0): float64's
                    chol = None
                if chol is not None:
                    step = self._solve32(chol, self.jtr)
                    step += self._solve32(chol, self._residual(step, mu))
                    # an ill-conditioned system (cond >~ 1e6) leaves the refined step inaccurate: float64's
                    if np.linalg.norm(self._residual(step, mu)) <= self.limit:
                        return step
        # J^T J + mu I is symmetric positive definite: Cholesky, half the flops of the LU in
        # np.linalg.solve. The float64 factorisation is numpy's LAPACK, not scipy's: scipy's (3 against
        # 6 ms single-threaded) gives other last bits, and so would every net trained with float64 steps.
        # (Factorising the next mu beside this one on a second thread, the same numbers, was 10 % slower
        # when this VM was quiet; again no faster at e9f6f61, though two factorisations side by side take
        # the time of one: the one not used holds a CPU from the trial MSE and the next normal equations.)
        # The system is given transposed, an F-ordered view of the same (exactly symmetric) numbers: numpy
        # copies it for LAPACK column by column, contiguous reads instead of strided ones (~1 ms of ~6 here;
        # the same factor bit for bit). mu on the diagonal in place: jtj + mu * eye without the temporaries.
        a = self.jtj.copy()
        a.flat[:: a.shape[0] + 1] += mu
        chol = np.linalg.cholesky(a.T)
        step = solve_triangular(chol, self.jtr, lower=True, check_finite=False)
        return solve_triangular(chol.T, step, lower=False, check_finite=False)


def train_lm(
    layout: Layout,
    theta0: NDArray[np.float64],
    x_train: NDArray[np.float64], y_train: NDArray[np.float64],
    x_val: NDArray[np.float64], y_val: NDArray[np.float64],
    x_test: NDArray[np.float64] | None = None, y_test: NDArray[np.float64] | None = None,
    *,
    config: LMConfig | None = None,
    on_epoch: EpochCallback | None = None,
) -> tuple[NDArray[np.float64], FitHistory]:
    """Levenberg-Marquardt on scaled data; returns the best-validation parameters and the history.

    Args:
        layout: network layer sizes and output activation.
        theta0: (P,) initial parameters (not modified).
        x_train, y_train: (N_tr, n_in), (N_tr, n_out) scaled training data (the LM fit set).
        x_val, y_val: validation data for early stopping (N_val >= 1).
        x_test, y_test: optional data whose MSE is only recorded (``trainlm``'s test split).
        config: settings; defaults to ``trainlm``'s.
        on_epoch: called after each epoch as ``on_epoch(epoch, info)``; it may raise to abort.

    Loss: MSE over all N_tr * n_out scaled residuals.
    """
    cfg = config or LMConfig()
    retain_freed_memory()  # the epochs' large temporaries are reused, not faulted in afresh (see _memory)
    theta = np.array(theta0, dtype=float, copy=True)
    has_test = x_test is not None and y_test is not None and x_test.shape[0] > 0
    if cfg.jacobian not in ("kron", "explicit"):
        raise ValueError(f"jacobian must be 'kron' or 'explicit', got {cfg.jacobian!r}")
    hist = FitHistory()
    mu = cfg.mu
    # no more threads than chunks: one chunk's blocks on two threads took 16.9 against 14.9 ms (1,400
    # rows; this VM's two vCPUs gain little from a second thread on work that size)
    n_threads = min(cfg.threads or _available_cpus(), max(1, len(_chunk_bounds(x_train.shape[0]))))
    pooled = ThreadPoolExecutor(n_threads, thread_name_prefix="lm") if n_threads > 1 else contextlib.nullcontext()
    caches: dict[tuple[int, int], dict] = {}  # the fit set is fixed: its chunks' first-layer terms once
    one_thread = _one_blas_thread() if cfg.float32_cholesky else contextlib.nullcontext
    with pooled as pool:
        jtj, jtr, perf = _normal_equations(layout, theta, x_train, y_train, cfg.jacobian, cfg.float32_jtj, pool,
                                           caches, n_threads)
        vperf = _mse(layout, theta, x_val, y_val, pool)
        best_theta, best_vperf, val_fail = theta.copy(), vperf, 0
        hist.train_mse.append(perf)
        hist.val_mse.append(vperf)
        hist.test_mse.append(_mse(layout, theta, x_test, y_test, pool) if has_test else float("nan"))
        n_res = x_train.shape[0] * y_train.shape[1]
        epoch = 0
        while True:
            grad_norm = float(np.linalg.norm(jtr)) * 2.0 / n_res  # |d MSE / d theta|
            if perf <= cfg.goal:
                hist.stop_reason = "goal"
            elif grad_norm < cfg.min_grad:
                hist.stop_reason = "min_grad"
            elif mu > cfg.mu_max:
                hist.stop_reason = "mu_max"
            elif val_fail >= cfg.max_fail:
                hist.stop_reason = "max_fail"
            elif epoch >= cfg.max_epochs:
                hist.stop_reason = "max_epochs"
            if hist.stop_reason:
                break
            epoch += 1
            accepted = False
            steps = _Steps(jtj, jtr, cfg.float32_cholesky, one_thread)
            while mu <= cfg.mu_max:
                # Where rounding leaves it not positive definite (mu ~ 0), mu grows as for a failed step.
                try:
                    step = steps(mu)
                except np.linalg.LinAlgError:
                    mu *= cfg.mu_inc
                    continue
                theta2 = theta - step
                perf2 = _mse(layout, theta2, x_train, y_train, pool)
                if perf2 < perf:
                    theta = theta2
                    mu = max(mu * cfg.mu_dec, 1e-20)
                    accepted = True
                    break
                mu *= cfg.mu_inc
            if accepted:
                jtj, jtr, perf = _normal_equations(layout, theta, x_train, y_train, cfg.jacobian, cfg.float32_jtj,
                                                   pool, caches, n_threads)
                vperf = _mse(layout, theta, x_val, y_val, pool)
            if vperf < best_vperf:
                best_theta, best_vperf, val_fail, hist.best_epoch = theta.copy(), vperf, 0, epoch
            elif vperf > best_vperf:
                val_fail += 1
            hist.train_mse.append(perf)
            hist.val_mse.append(vperf)
            hist.test_mse.append(_mse(layout, theta, x_test, y_test, pool) if has_test else float("nan"))
            if on_epoch is not None:
                on_epoch(epoch, {"train_mse": perf, "val_mse": vperf, "mu": mu, "val_fail": val_fail,
                                 "grad_norm": grad_norm})
        hist.epochs = epoch
    return best_theta, hist
