"""First-order alternative to LM: Adam (torch, float64) with validation early stopping.

Same network, scaled data, loss (MSE on scaled outputs) and early-stopping rule as :mod:`.lm`
(keep the best-validation parameters, stop after ``max_fail`` epochs without a new best), so the
two are interchangeable in :func:`reactive_dmp.training.train_coupling_network`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from ._mlp import Layout
from .lm import EpochCallback, FitHistory

if TYPE_CHECKING:
    from ..torch_nets import MinMaxMLPModule

# torch is imported where Adam runs, not with this module: ``reactive_dmp.training`` imports it, and
# every LM training (a service's retraining worker, a CLI run) would wait ~1.5 s for torch it never uses.


@dataclass
class AdamConfig:
    max_epochs: int = 1000
    lr: float = 1e-2
    batch_size: int | None = None  # None: full batch
    max_fail: int = 50


def _module_from_theta(layout: Layout, theta: NDArray[np.float64]) -> MinMaxMLPModule:
    import torch

    from ..torch_nets import MinMaxMLPModule

    m = MinMaxMLPModule(list(layout.layer_sizes), output_activation=layout.output_activation)
    ws, bs = layout.unpack(theta)
    with torch.no_grad():
        for layer, w, b in zip(m.layers, ws, bs, strict=True):
            layer.weight.copy_(torch.from_numpy(np.ascontiguousarray(w)))
            layer.bias.copy_(torch.from_numpy(np.ascontiguousarray(b)))
    return m


def _theta_from_module(layout: Layout, m: MinMaxMLPModule) -> NDArray[np.float64]:
    return layout.pack([la.weight.detach().numpy() for la in m.layers], [la.bias.detach().numpy() for la in m.layers])


def train_adam(
    layout: Layout,
    theta0: NDArray[np.float64],
    x_train: NDArray[np.float64], y_train: NDArray[np.float64],
    x_val: NDArray[np.float64], y_val: NDArray[np.float64],
    x_test: NDArray[np.float64] | None = None, y_test: NDArray[np.float64] | None = None,
    *,
    config: AdamConfig | None = None,
    rng: np.random.Generator | None = None,
    on_epoch: EpochCallback | None = None,
) -> tuple[NDArray[np.float64], FitHistory]:
    """Adam on scaled data; arguments and return as :func:`reactive_dmp.training.lm.train_lm`.

    ``rng`` shuffles the minibatches (unused for full batch), so a seed fixes the result.
    """
    import torch

    cfg = config or AdamConfig()
    rng = rng if rng is not None else np.random.default_rng(0)
    m = _module_from_theta(layout, theta0)
    opt = torch.optim.Adam(m.parameters(), lr=cfg.lr)
    xt, yt = torch.from_numpy(np.ascontiguousarray(x_train)), torch.from_numpy(np.ascontiguousarray(y_train))
    xv, yv = torch.from_numpy(np.ascontiguousarray(x_val)), torch.from_numpy(np.ascontiguousarray(y_val))
    has_test = x_test is not None and y_test is not None and x_test.shape[0] > 0
    if has_test:
        xs, ys = torch.from_numpy(np.ascontiguousarray(x_test)), torch.from_numpy(np.ascontiguousarray(y_test))
    n = xt.shape[0]
    bs = n if cfg.batch_size is None else max(1, min(int(cfg.batch_size), n))
    hist = FitHistory()

    def evaluate() -> tuple[float, float, float]:
        with torch.no_grad():
            tr = float(torch.mean((m.forward_scaled(xt) - yt) ** 2))
            va = float(torch.mean((m.forward_scaled(xv) - yv) ** 2))
            te = float(torch.mean((m.forward_scaled(xs) - ys) ** 2)) if has_test else float("nan")
        return tr, va, te

    tr, va, te = evaluate()
    hist.train_mse.append(tr)
    hist.val_mse.append(va)
    hist.test_mse.append(te)
    best_theta, best_v, fails = np.array(theta0, dtype=float, copy=True), va, 0
    epoch = 0
    while True:
        if fails >= cfg.max_fail:
            hist.stop_reason = "max_fail"
        elif epoch >= cfg.max_epochs:
            hist.stop_reason = "max_epochs"
        if hist.stop_reason:
            break
        epoch += 1
        order = torch.from_numpy(rng.permutation(n)) if bs < n else None
        for s in range(0, n, bs):
            idx = order[s:s + bs] if order is not None else slice(None)
            opt.zero_grad(set_to_none=True)
            loss = torch.mean((m.forward_scaled(xt[idx]) - yt[idx]) ** 2)
            loss.backward()
            opt.step()
        tr, va, te = evaluate()
        if va < best_v:
            best_theta, best_v, fails, hist.best_epoch = _theta_from_module(layout, m), va, 0, epoch
        elif va > best_v:
            fails += 1
        hist.train_mse.append(tr)
        hist.val_mse.append(va)
        hist.test_mse.append(te)
        if on_epoch is not None:
            on_epoch(epoch, {"train_mse": tr, "val_mse": va, "val_fail": fails})
    hist.epochs = epoch
    return best_theta, hist
