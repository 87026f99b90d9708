"""Training the coupling-term network (REFERENCE §5): data split, scaling, restarts, acceptance rule.

:func:`train_coupling_network` takes features ``X`` (N, 17) and coupling-term targets ``Y`` (N, 3)
(both in the DMP's local frame; ``Y`` in the units of the forcing term ``f``) and returns a
:class:`TrainingResult` holding a :class:`reactive_dmp.coupling.MinMaxMLP`.

Procedure, as the authors ran MATLAB:

1. A seeded permutation holds out ``test_fraction`` (20%) of the samples as the test set.
2. Inputs and outputs are min-max scaled to [-1, 1] over the remaining fit set (``mapminmax``).
3. Up to ``restarts`` (5) times: a fresh seeded initialisation and a fresh 70/15/15
   train/validation/test division of the fit set (``dividerand``), then Levenberg-Marquardt
   (:mod:`.lm`, ``trainlm``) or Adam (:mod:`.adam`) on the MSE of the scaled outputs, early-stopped
   on the validation part.
4. The first net whose NMSE on the y and z axes (indices 1 and 2) is below ``nmse_threshold`` (0.1)
   on both the fit set ("train") and the held-out test set is kept; if none is, the one with the
   lowest mean test NMSE over those axes.

NMSE per axis = mean((pred - target)^2) / var(target), on unscaled outputs.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..coupling import MinMaxMLP, NeuralCoupling
from ..metrics import nmse
from ._mlp import INIT_METHODS, Layout, init_theta
from .adam import AdamConfig, train_adam
from .lm import LMConfig, train_lm

ALGORITHMS = ("lm", "adam")
MIN_SAMPLES = 10

ProgressCallback = Callable[[float, dict[str, Any]], None]


class TrainingCancelled(Exception):
    """Raised by :func:`train_coupling_network` when its ``cancel()`` callable returns True."""


@dataclass
class TrainingResult:
    """The outcome of :func:`train_coupling_network`.

    Attributes:
        params: the kept network (unscaled in/out; ``params.metadata`` records algorithm, seed,
            epochs, restarts used, NMSE).
        nmse_train: (3,) NMSE per axis on the fit set (all non-held-out samples).
        nmse_test: (3,) NMSE per axis on the held-out test set.
        accepted: whether the kept net met the threshold on axes y and z (train and test).
        restarts_used: number of trainings run (1..restarts).
        kept_restart: index (0-based) of the kept one.
        epochs: epochs the kept one ran.
        stop_reason: why the kept one stopped (``max_fail``, ``mu_max``, ``min_grad``, ``max_epochs``...).
        train_mse, val_mse: per-epoch MSE of the scaled outputs for the kept run (index 0 = initial).
        attempts: one summary dict per restart (NMSE, epochs, stop reason, seconds).
        elapsed_s: wall time of the whole call, s.
        algorithm, seed: as requested.
        train_index, test_index: sample indices of the fit set and of the held-out test set.
    """

    params: MinMaxMLP
    nmse_train: NDArray[np.float64]
    nmse_test: NDArray[np.float64]
    accepted: bool
    restarts_used: int
    kept_restart: int
    epochs: int
    stop_reason: str
    train_mse: list[float]
    val_mse: list[float]
    attempts: list[dict[str, Any]]
    elapsed_s: float
    algorithm: str
    seed: int
    train_index: NDArray[np.int64] = field(repr=False)
    test_index: NDArray[np.int64] = field(repr=False)

    def coupling(self) -> NeuralCoupling:
        """The trained network as a :class:`reactive_dmp.coupling.NeuralCoupling`."""
        return NeuralCoupling(self.params)

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary (no weights; those are ``params.to_json_dict()``)."""
        return {
            "algorithm": self.algorithm, "seed": self.seed, "accepted": self.accepted,
            "restarts_used": self.restarts_used, "kept_restart": self.kept_restart,
            "epochs": self.epochs, "stop_reason": self.stop_reason,
            "nmse_train": self.nmse_train.tolist(), "nmse_test": self.nmse_test.tolist(),
            "train_mse": list(self.train_mse), "val_mse": list(self.val_mse),
            "attempts": self.attempts, "elapsed_s": self.elapsed_s,
            "n_train": int(self.train_index.size), "n_test": int(self.test_index.size),
        }


def _check_data(X: ArrayLike, Y: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    X, Y = np.asarray(X, dtype=float), np.asarray(Y, dtype=float)
    if X.ndim != 2:
        raise ValueError(f"X must have shape (N, n_features), got {X.shape}")
    if Y.ndim != 2:
        raise ValueError(f"Y must have shape (N, n_outputs), got {Y.shape}")
    if X.shape[0] != Y.shape[0]:
        raise ValueError(f"X and Y must have the same number of rows, got {X.shape[0]} and {Y.shape[0]}")
    if X.shape[0] < MIN_SAMPLES:
        raise ValueError(f"need at least {MIN_SAMPLES} samples to train, got {X.shape[0]}")
    for name, a in (("X", X), ("Y", Y)):
        bad = ~np.isfinite(a)
        if bad.any():
            r, c = np.argwhere(bad)[0]
            raise ValueError(f"{name} has {int(bad.sum())} non-finite values (first at row {r}, column {c})")
    return X, Y


def split_indices(n: int, fractions: tuple[float, ...], rng: np.random.Generator) -> list[NDArray[np.int64]]:
    """A seeded random division of ``range(n)`` into parts of the given fractions (each part >= 1
    sample while n allows; the first part takes the remainder)."""
    perm = rng.permutation(n)
    sizes = [max(1, int(round(f * n))) for f in fractions[1:]]
    first = n - sum(sizes)
    if first < 1:
        raise ValueError(f"cannot divide {n} samples into {len(fractions)} non-empty parts")
    parts, pos = [], 0
    for s in [first, *sizes]:
        parts.append(np.sort(perm[pos:pos + s]))
        pos += s
    return parts


@contextlib.contextmanager
def _threads(n: int | None, torch_too: bool) -> Iterator[None]:
    """BLAS (and, for Adam, torch) limited to ``n`` threads; torch is not imported for LM (~1.5 s)."""
    if n is None:
        yield
        return
    from threadpoolctl import threadpool_limits

    if torch_too:
        import torch

        old = torch.get_num_threads()
        torch.set_num_threads(int(n))
    try:
        with threadpool_limits(limits=int(n)):
            yield
    finally:
        if torch_too:
            torch.set_num_threads(old)


def _lm_options(lm_config: LMConfig | dict[str, Any] | None) -> dict[str, Any]:
    """``lm_config`` as a dict of :class:`LMConfig` fields; ValueError naming unknown ones."""
    if lm_config is None:
        return {}
    if isinstance(lm_config, LMConfig):
        return dict(lm_config.__dict__)
    if not isinstance(lm_config, dict):
        raise ValueError(f"lm_config must be an LMConfig or a dict of its fields, got {type(lm_config).__name__}")
    known = [f.name for f in fields(LMConfig)]
    unknown = sorted(set(lm_config) - set(known))
    if unknown:
        raise ValueError(f"lm_config has no option {', '.join(map(repr, unknown))}; its options: {', '.join(known)}")
    return dict(lm_config)


def train_coupling_network(
    X: ArrayLike,
    Y: ArrayLike,
    *,
    seed: int = 0,
    hidden: tuple[int, ...] = (20, 10),
    algorithm: str = "lm",
    max_epochs: int = 1000,
    restarts: int = 5,
    test_fraction: float = 0.2,
    nmse_threshold: float = 0.1,
    accept_axes: tuple[int, ...] = (1, 2),
    progress: bool | ProgressCallback = False,
    cancel: Callable[[], bool] | None = None,
    init: str = "nguyen_widrow",
    output_activation: str = "tanh",
    num_threads: int | None = 1,
    lm_config: LMConfig | dict[str, Any] | None = None,
    adam_config: AdamConfig | None = None,
    initial: MinMaxMLP | None = None,
    test_index: ArrayLike | None = None,
) -> TrainingResult:
    """Train the coupling network on features ``X`` and targets ``Y`` (module docstring: procedure).

    Args:
        X: (N, n_in) features (17 for :class:`NeuralCoupling`), local frame, SI units.
        Y: (N, n_out) coupling-term targets C_t, local frame.
        seed: seeds the hold-out split, each restart's division and initialisation (bitwise
            repeatable for a fixed thread count).
        hidden: hidden layer widths (ReLU).
        algorithm: ``"lm"`` (Levenberg-Marquardt, as MATLAB ``trainlm``) or ``"adam"``.
        max_epochs: epoch limit per restart (overrides the configs' ``max_epochs``).
        restarts: maximum number of trainings.
        test_fraction: share of samples held out as test set, in (0, 1).
        nmse_threshold: acceptance threshold on train and test NMSE of ``accept_axes``.
        accept_axes: output axes checked by the acceptance rule (y and z).
        progress: ``True`` for a tqdm bar on stderr, or ``progress(fraction, info)`` called after
            every epoch with a non-decreasing fraction in [0, 1] (1.0 once at the end).
        cancel: polled every epoch; when it returns True, :class:`TrainingCancelled` is raised.
        init: ``"nguyen_widrow"`` or ``"torch"`` (see :func:`._mlp.init_theta`).
        output_activation: ``"tanh"`` (bounded, the paper's) or ``"linear"``.
        num_threads: BLAS (threadpoolctl) and torch threads during the call (restored after;
            process-wide while it runs); ``None`` leaves them alone. Default 1: on the shared 2-core
            machine one thread was as fast as two when idle and ~7x faster under load (4.5 s vs
            32 s for one 7400-row LM training), and keeps results independent of the core count.
        lm_config, adam_config: optimiser settings beyond the defaults (``lm_config`` also as a dict of
            :class:`LMConfig` fields, as JSON options give it).
        initial: a network to continue from (warm start): its scalings are kept (inputs outside its
            range simply map beyond [-1, 1]; targets beyond its output range are clipped to it, as a
            bounded output cannot reach them) and the first restart starts from its weights; later
            restarts draw fresh weights. Its layer sizes must match ``hidden`` and the data.
        test_index: the rows to hold out as the test set, instead of the seeded ``test_fraction``
            split (so a caller that trains in rounds on growing data keeps one test set).

    Raises:
        ValueError: bad shapes, non-finite values, fewer than 10 samples, bad options.
        TrainingCancelled: ``cancel()`` returned True.
    """
    t_start = time.perf_counter()
    X, Y = _check_data(X, Y)
    if algorithm not in ALGORITHMS:
        raise ValueError(f"algorithm must be one of {ALGORITHMS}, got {algorithm!r}")
    if init not in INIT_METHODS:
        raise ValueError(f"init must be one of {INIT_METHODS}, got {init!r}")
    if not hidden or any(int(h) < 1 for h in hidden):
        raise ValueError(f"hidden must be a non-empty tuple of positive widths, got {hidden!r}")
    if int(restarts) < 1:
        raise ValueError(f"restarts must be >= 1, got {restarts}")
    if int(max_epochs) < 1:
        raise ValueError(f"max_epochs must be >= 1, got {max_epochs}")
    if not 0.0 < float(test_fraction) < 1.0:
        raise ValueError(f"test_fraction must lie in (0, 1), got {test_fraction}")
    n_out = Y.shape[1]
    if any(not 0 <= a < n_out for a in accept_axes):
        raise ValueError(f"accept_axes {accept_axes} out of range for {n_out} outputs")
    restarts, max_epochs = int(restarts), int(max_epochs)
    lm_options = _lm_options(lm_config)
    layout = Layout((X.shape[1], *[int(h) for h in hidden], n_out), output_activation)

    if test_index is None:
        fit_idx, test_idx = split_indices(X.shape[0], (1.0 - test_fraction, test_fraction),
                                          np.random.default_rng([seed, 0]))
    else:
        test_idx = np.unique(np.asarray(test_index, dtype=np.int64))
        if test_idx.size == 0 or test_idx[0] < 0 or test_idx[-1] >= X.shape[0]:
            raise ValueError(f"test_index must name 1 or more rows in [0, {X.shape[0]}), got {test_idx.size} rows "
                             f"in [{test_idx.min(initial=0)}, {test_idx.max(initial=0)}]")
        fit_idx = np.setdiff1d(np.arange(X.shape[0]), test_idx)
    x_fit, y_fit = X[fit_idx], Y[fit_idx]
    x_test, y_test = X[test_idx], Y[test_idx]
    if x_fit.shape[0] < 3:
        raise ValueError(f"only {x_fit.shape[0]} samples left for training after the hold-out")
    if initial is not None:
        if tuple(initial.layer_sizes) != layout.layer_sizes or initial.output_activation != output_activation:
            raise ValueError(f"initial network {tuple(initial.layer_sizes)} ({initial.output_activation}) does not "
                             f"match the requested {layout.layer_sizes} ({output_activation})")
        scaler = initial
    else:
        scaler = MinMaxMLP.from_minmax(
            [np.zeros((h2, h1)) for h1, h2 in zip(layout.layer_sizes[:-1], layout.layer_sizes[1:], strict=True)],
            [np.zeros(h) for h in layout.layer_sizes[1:]],
            x_fit.min(axis=0), x_fit.max(axis=0), y_fit.min(axis=0), y_fit.max(axis=0),
            output_activation=output_activation,
        )
    xs_fit = (x_fit - scaler.x_offset) * scaler.x_gain + scaler.x_ymin
    ys_fit = (y_fit - scaler.y_offset) * scaler.y_gain + scaler.y_ymin
    if initial is not None and output_activation == "tanh":
        ys_fit = np.clip(ys_fit, -1.0, 1.0)

    bar = None
    callback: ProgressCallback | None = None
    if progress is True:
        from tqdm.auto import tqdm

        bar = tqdm(total=restarts * max_epochs, unit="epoch", desc=f"train {algorithm}", leave=False)
    elif callable(progress):
        callback = progress
    elif progress not in (False, None):
        raise ValueError("progress must be a bool or a callable progress(fraction, info)")

    attempts: list[dict[str, Any]] = []
    runs: list[tuple[MinMaxMLP, Any, NDArray, NDArray]] = []
    kept: int | None = None
    try:
        with _threads(num_threads, torch_too=algorithm == "adam"):
            for r in range(restarts):
                if cancel is not None and cancel():
                    raise TrainingCancelled(f"training cancelled before restart {r}")
                t_r = time.perf_counter()
                rng = np.random.default_rng([seed, 1, r])
                tr, va, te = split_indices(xs_fit.shape[0], (0.70, 0.15, 0.15), rng)
                theta0 = init_theta(layout, rng, init)
                if r == 0 and initial is not None:
                    theta0 = layout.pack(initial.weights, initial.biases)

                def on_epoch(epoch: int, info: dict[str, Any], r: int = r) -> None:
                    if cancel is not None and cancel():
                        raise TrainingCancelled(f"training cancelled at restart {r}, epoch {epoch}")
                    frac = min(1.0, (r + epoch / max_epochs) / restarts)
                    if bar is not None:
                        bar.n = r * max_epochs + epoch
                        bar.set_postfix(restart=r, train=f"{info['train_mse']:.3g}", val=f"{info['val_mse']:.3g}",
                                        refresh=False)
                        bar.refresh()
                    if callback is not None:
                        callback(frac, {"restart": r, "epoch": epoch, "algorithm": algorithm, **info})

                args = (layout, theta0, xs_fit[tr], ys_fit[tr], xs_fit[va], ys_fit[va], xs_fit[te], ys_fit[te])
                if algorithm == "lm":
                    cfg = LMConfig(**{**lm_options, "max_epochs": max_epochs})
                    theta, hist = train_lm(*args, config=cfg, on_epoch=on_epoch)
                else:
                    cfg_a = AdamConfig(**{**(adam_config.__dict__ if adam_config else {}), "max_epochs": max_epochs})
                    theta, hist = train_adam(*args, config=cfg_a, rng=rng, on_epoch=on_epoch)
                ws, bs = layout.unpack(theta)
                params = MinMaxMLP(weights=[w.copy() for w in ws], biases=[b.copy() for b in bs],
                                   x_offset=scaler.x_offset, x_gain=scaler.x_gain, y_offset=scaler.y_offset,
                                   y_gain=scaler.y_gain, x_ymin=scaler.x_ymin, y_ymin=scaler.y_ymin,
                                   output_activation=output_activation)
                nm_tr = nmse(params.forward(x_fit), y_fit)
                nm_te = nmse(params.forward(x_test), y_test)
                attempts.append({"restart": r, "epochs": hist.epochs, "best_epoch": hist.best_epoch,
                                 "stop_reason": hist.stop_reason, "nmse_train": nm_tr.tolist(),
                                 "nmse_test": nm_te.tolist(), "seconds": time.perf_counter() - t_r})
                runs.append((params, hist, nm_tr, nm_te))
                ax = list(accept_axes)
                if np.all(nm_tr[ax] < nmse_threshold) and np.all(nm_te[ax] < nmse_threshold):
                    kept = r
                    break
    finally:
        if bar is not None:
            bar.close()

    accepted = kept is not None
    if kept is None:
        kept = int(np.argmin([np.mean(run[3][list(accept_axes)]) for run in runs]))
    params, hist, nm_tr, nm_te = runs[kept]
    params.metadata = {
        "algorithm": algorithm, "seed": int(seed), "epochs": int(hist.epochs), "restarts_used": len(runs),
        "kept_restart": int(kept), "accepted": accepted, "hidden": [int(h) for h in hidden], "init": init,
        "nmse_train": nm_tr.tolist(), "nmse_test": nm_te.tolist(),
        "n_train": int(fit_idx.size), "n_test": int(test_idx.size), "stop_reason": hist.stop_reason,
    }
    result = TrainingResult(
        params=params, nmse_train=nm_tr, nmse_test=nm_te, accepted=accepted, restarts_used=len(runs),
        kept_restart=int(kept), epochs=int(hist.epochs), stop_reason=hist.stop_reason,
        train_mse=list(hist.train_mse), val_mse=list(hist.val_mse), attempts=attempts,
        elapsed_s=time.perf_counter() - t_start, algorithm=algorithm, seed=int(seed),
        train_index=fit_idx, test_index=test_idx,
    )
    if callback is not None:
        callback(1.0, {"done": True, "accepted": accepted, "restarts_used": len(runs), "algorithm": algorithm})
    return result
