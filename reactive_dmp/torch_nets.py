"""Torch twin of :class:`reactive_dmp.coupling.MinMaxMLP` (float64), for training and batched inference."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .coupling import MinMaxMLP


class MinMaxMLPModule(nn.Module):
    """Min-max scaled MLP: ReLU hidden layers, tanh (or linear) output, fixed scalers as buffers."""

    def __init__(self, layer_sizes: list[int], *, output_activation: str = "tanh") -> None:
        super().__init__()
        if len(layer_sizes) < 2:
            raise ValueError("layer_sizes needs at least an input and an output size")
        self.layers = nn.ModuleList(
            nn.Linear(a, b, dtype=torch.float64) for a, b in zip(layer_sizes[:-1], layer_sizes[1:], strict=True)
        )
        self.output_activation = output_activation
        n_in, n_out = layer_sizes[0], layer_sizes[-1]
        for name, n in (("x_offset", n_in), ("x_gain", n_in), ("y_offset", n_out), ("y_gain", n_out)):
            self.register_buffer(name, torch.zeros(n, dtype=torch.float64) if "offset" in name
                                 else torch.ones(n, dtype=torch.float64))
        self.x_ymin = -1.0
        self.y_ymin = -1.0

    def forward_scaled(self, a: torch.Tensor) -> torch.Tensor:
        """Network on scaled inputs -> scaled outputs in [-1, 1] (what the loss is taken on)."""
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            a = layer(a)
            if i < last:
                a = torch.relu(a)
            elif self.output_activation == "tanh":
                a = torch.tanh(a)
        return a

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a = (x - self.x_offset) * self.x_gain + self.x_ymin
        return (self.forward_scaled(a) - self.y_ymin) / self.y_gain + self.y_offset

    @classmethod
    def from_params(cls, p: MinMaxMLP) -> MinMaxMLPModule:
        m = cls(p.layer_sizes, output_activation=p.output_activation)
        with torch.no_grad():
            for layer, w, b in zip(m.layers, p.weights, p.biases, strict=True):
                layer.weight.copy_(torch.from_numpy(w))
                layer.bias.copy_(torch.from_numpy(b))
            for name in ("x_offset", "x_gain", "y_offset", "y_gain"):
                getattr(m, name).copy_(torch.from_numpy(np.asarray(getattr(p, name), dtype=float)))
        m.x_ymin, m.y_ymin = p.x_ymin, p.y_ymin
        return m

    def to_params(self, metadata: dict | None = None) -> MinMaxMLP:
        return MinMaxMLP(
            weights=[layer.weight.detach().cpu().numpy().copy() for layer in self.layers],
            biases=[layer.bias.detach().cpu().numpy().copy() for layer in self.layers],
            x_offset=self.x_offset.cpu().numpy().copy(), x_gain=self.x_gain.cpu().numpy().copy(),
            y_offset=self.y_offset.cpu().numpy().copy(), y_gain=self.y_gain.cpu().numpy().copy(),
            x_ymin=self.x_ymin, y_ymin=self.y_ymin, output_activation=self.output_activation,
            metadata=dict(metadata or {}),
        )
