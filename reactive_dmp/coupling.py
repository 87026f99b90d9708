"""Coupling-term models: ``(state, obstacle) -> C_t (B, 3)``, local frame.

Every model implements :class:`CouplingModel`: it takes end-effector positions and velocities and
the obstacle's points (all in the DMP's local frame) and the movement duration, computes its own
features and returns the coupling term, before post-processing. The learned one is :class:`NeuralCoupling`, a
17 -> 20 -> 10 -> 3 network with ReLU hidden layers, a tanh (bounded) output and MATLAB
``mapminmax``-style min-max scaling of inputs and outputs to [-1, 1] (REFERENCE §5). It has a numpy
inference path for the control loop and an equivalent torch module for training.

Parameter format (:class:`MinMaxMLP`): weight matrices ``W[l]`` of shape (out, in) and biases
``b[l]`` of shape (out,), input scaling ``x~ = (x - x_offset) * x_gain + x_ymin`` and output
unscaling ``y = (a - y_ymin) / y_gain + y_offset``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .features import N_FEATURES, obstacle_features

N_OUTPUTS = 3


@runtime_checkable
class CouplingModel(Protocol):
    """A coupling term C_t for a batch of DMP states against one obstacle each.

    ``coupling_term(p (B, 3), v (B, 3), obstacle_points (B, P, 3) or (P, 3), duration (B,) or scalar)``
    returns (B, 3) in the local frame and in the units of the transformation system's ``f``.
    """

    name: str

    def coupling_term(
        self, p: NDArray[np.float64], v: NDArray[np.float64], obstacle_points: NDArray[np.float64],
        duration: ArrayLike,
    ) -> NDArray[np.float64]: ...


class NoCoupling:
    """The uncoupled baseline: C_t = 0."""

    name = "none"

    def coupling_term(self, p, v, obstacle_points, duration) -> NDArray[np.float64]:  # noqa: ANN001
        return np.zeros((np.asarray(p).shape[0], N_OUTPUTS))


@dataclass
class MinMaxMLP:
    """Parameters of a min-max scaled MLP with ReLU hidden layers and a tanh output layer.

    Attributes:
        weights: list of (out_l, in_l) arrays; ``weights[0]`` has in = 17, the last has out = 3.
        biases: list of (out_l,) arrays.
        x_offset, x_gain: (17,) input scaling; x_ymin scalar (usually -1).
        y_offset, y_gain: (3,) output scaling; y_ymin scalar (usually -1).
        output_activation: ``"tanh"`` (bounded, the default) or ``"linear"`` (MATLAB fitnet's purelin).
    """

    weights: list[NDArray[np.float64]]
    biases: list[NDArray[np.float64]]
    x_offset: NDArray[np.float64]
    x_gain: NDArray[np.float64]
    y_offset: NDArray[np.float64]
    y_gain: NDArray[np.float64]
    x_ymin: float = -1.0
    y_ymin: float = -1.0
    output_activation: str = "tanh"
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.weights = [np.asarray(w, dtype=float) for w in self.weights]
        self.biases = [np.asarray(b, dtype=float).reshape(-1) for b in self.biases]
        if not self.weights or len(self.weights) != len(self.biases):
            raise ValueError("weights and biases must be non-empty lists of the same length")
        prev = None
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if w.ndim != 2 or b.shape != (w.shape[0],):
                raise ValueError(f"layer {i}: weight {w.shape} and bias {b.shape} do not match")
            if prev is not None and w.shape[1] != prev:
                raise ValueError(f"layer {i}: expects {w.shape[1]} inputs, previous layer gives {prev}")
            prev = w.shape[0]
        n_in, n_out = self.weights[0].shape[1], self.weights[-1].shape[0]
        for name, n in (("x_offset", n_in), ("x_gain", n_in), ("y_offset", n_out), ("y_gain", n_out)):
            arr = np.asarray(getattr(self, name), dtype=float).reshape(-1)
            if arr.shape != (n,):
                raise ValueError(f"{name} must have {n} entries, got {arr.shape[0]}")
            setattr(self, name, arr)
        arrays = [*self.weights, *self.biases, self.x_offset, self.x_gain, self.y_offset, self.y_gain]
        if not all(np.all(np.isfinite(a)) for a in arrays):
            raise ValueError("network parameters must be finite")
        if np.any(self.x_gain <= 0) or np.any(self.y_gain <= 0):
            raise ValueError("scaling gains must be positive")
        if self.output_activation not in ("tanh", "linear"):
            raise ValueError(f"output_activation must be 'tanh' or 'linear', got {self.output_activation!r}")

    @property
    def n_inputs(self) -> int:
        return int(self.weights[0].shape[1])

    @property
    def layer_sizes(self) -> list[int]:
        return [self.n_inputs, *[int(w.shape[0]) for w in self.weights]]

    @classmethod
    def from_minmax(
        cls, weights: list[ArrayLike], biases: list[ArrayLike], x_min: ArrayLike, x_max: ArrayLike,
        y_min: ArrayLike, y_max: ArrayLike, **kw: Any,
    ) -> MinMaxMLP:
        """From data ranges, as ``mapminmax`` does (a constant column gets gain 1)."""
        x_min, x_max = np.asarray(x_min, float), np.asarray(x_max, float)
        y_min, y_max = np.asarray(y_min, float), np.asarray(y_max, float)
        return cls(weights=list(weights), biases=list(biases), x_offset=x_min, x_gain=_minmax_gain(x_min, x_max),
                   y_offset=y_min, y_gain=_minmax_gain(y_min, y_max), **kw)

    def forward(self, features: ArrayLike) -> NDArray[np.float64]:
        """Numpy inference: features (B, n_in) -> outputs (B, n_out), unscaled."""
        x = np.asarray(features, dtype=float)
        a = (x - self.x_offset) * self.x_gain + self.x_ymin
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            a = a @ w.T + b
            if i < last:
                np.maximum(a, 0.0, out=a)
            elif self.output_activation == "tanh":
                np.tanh(a, out=a)
        return (a - self.y_ymin) / self.y_gain + self.y_offset

    # --- serialisation: plain JSON, never pickle --------------------------------------------------

    def to_json_dict(self) -> dict[str, Any]:
        return {
            "format": "reactive_dmp.minmax_mlp/1",
            "layer_sizes": self.layer_sizes,
            "weights": [w.tolist() for w in self.weights],
            "biases": [b.tolist() for b in self.biases],
            "x_offset": self.x_offset.tolist(), "x_gain": self.x_gain.tolist(), "x_ymin": self.x_ymin,
            "y_offset": self.y_offset.tolist(), "y_gain": self.y_gain.tolist(), "y_ymin": self.y_ymin,
            "output_activation": self.output_activation,
            "metadata": self.metadata,
        }

    @classmethod
    def from_json_dict(cls, data: dict[str, Any]) -> MinMaxMLP:
        if not isinstance(data, dict) or data.get("format") != "reactive_dmp.minmax_mlp/1":
            raise ValueError("not a reactive_dmp.minmax_mlp/1 network description")
        try:
            return cls(
                weights=[np.asarray(w, dtype=float) for w in data["weights"]],
                biases=[np.asarray(b, dtype=float) for b in data["biases"]],
                x_offset=data["x_offset"], x_gain=data["x_gain"], x_ymin=float(data.get("x_ymin", -1.0)),
                y_offset=data["y_offset"], y_gain=data["y_gain"], y_ymin=float(data.get("y_ymin", -1.0)),
                output_activation=str(data.get("output_activation", "tanh")),
                metadata=dict(data.get("metadata", {})),
            )
        except KeyError as exc:
            raise ValueError(f"network description lacks field {exc.args[0]!r}") from exc
        except (TypeError, ValueError) as exc:
            raise ValueError(f"invalid network description: {exc}") from exc


def _minmax_gain(lo: NDArray[np.float64], hi: NDArray[np.float64]) -> NDArray[np.float64]:
    span = hi - lo
    return np.where(span > 1e-12, 2.0 / np.where(span > 1e-12, span, 1.0), 1.0)


# --- the authors' exported format -------------------------------------------------------------------

_AUTHORS_FILES = ("IW1_1", "b1", "LW2_1", "b2", "LW3_2", "b3", "x1_step1_xoffset", "x1_step1_gain",
                  "x1_step1_ymin", "y1_step1_xoffset", "y1_step1_gain", "y1_step1_ymin")


def load_authors_network(directory: str | Path) -> MinMaxMLP:
    """Load a network exported by MATLAB ``genFunction`` as in the authors' ``trained_NN_params``.

    The directory holds whitespace-separated text files ``IW1_1.txt`` (20x17), ``b1.txt``,
    ``LW2_1.txt`` (10x20), ``b2.txt``, ``LW3_2.txt`` (3x10), ``b3.txt`` and the mapminmax settings
    ``x1_step1_{xoffset,gain,ymin}.txt`` and ``y1_step1_{xoffset,gain,ymin}.txt``. Layer sizes are
    read from the files, so any hidden widths load. The output layer is evaluated with tanh (REFERENCE
    §5: the bounded output caps C_t at its training range).
    """
    d = Path(directory)
    if not d.is_dir():
        raise ValueError(f"network directory {str(d)!r} does not exist")
    arrays: dict[str, NDArray[np.float64]] = {}
    for name in _AUTHORS_FILES:
        path = d / f"{name}.txt"
        if not path.is_file():
            raise ValueError(f"network directory {str(d)!r} lacks {path.name}")
        try:
            arrays[name] = np.atleast_1d(np.loadtxt(path, dtype=float))
        except ValueError as exc:
            raise ValueError(f"{path.name}: not a numeric table ({exc})") from exc
    as2d = {k: np.atleast_2d(arrays[k]) for k in ("IW1_1", "LW2_1", "LW3_2")}
    try:
        return MinMaxMLP(
            weights=[as2d["IW1_1"], as2d["LW2_1"], as2d["LW3_2"]],
            biases=[arrays["b1"], arrays["b2"], arrays["b3"]],
            x_offset=arrays["x1_step1_xoffset"], x_gain=arrays["x1_step1_gain"],
            x_ymin=float(arrays["x1_step1_ymin"].reshape(-1)[0]),
            y_offset=arrays["y1_step1_xoffset"], y_gain=arrays["y1_step1_gain"],
            y_ymin=float(arrays["y1_step1_ymin"].reshape(-1)[0]),
            output_activation="tanh",
            metadata={"source": "authors_export", "path": str(d)},
        )
    except ValueError as exc:
        raise ValueError(f"network in {str(d)!r}: {exc}") from exc


class NeuralCoupling:
    """The learned coupling term: a :class:`MinMaxMLP` on the 17 features (local frame)."""

    name = "nn"
    accepts_prepared_obstacles = True  # coupling_term takes a features.ObstacleBatch as well as raw points

    def __init__(self, params: MinMaxMLP) -> None:
        if params.n_inputs != N_FEATURES or params.layer_sizes[-1] != N_OUTPUTS:
            raise ValueError(f"network must map {N_FEATURES} features to {N_OUTPUTS} outputs, "
                             f"got layer sizes {params.layer_sizes}")
        self.params = params

    def predict(self, features: ArrayLike) -> NDArray[np.float64]:
        """C_t (B, 3) from precomputed features (B, 17)."""
        return self.params.forward(features)

    def coupling_term(self, p, v, obstacle_points, duration) -> NDArray[np.float64]:  # noqa: ANN001
        """``obstacle_points`` may also be a prepared :class:`reactive_dmp.features.ObstacleBatch`."""
        return self.params.forward(obstacle_features(p, v, obstacle_points, duration))

    def scaled(self, gain: float) -> NeuralCoupling:
        """The same network with its output multiplied by ``gain`` (folded into the output scaling, so
        the compiled unroll still applies)."""
        gain = _positive_gain(gain)
        p = self.params
        return NeuralCoupling(replace(p, y_gain=p.y_gain / gain, y_offset=p.y_offset * gain))

    def packed_network(self):  # noqa: ANN201 - reactive_dmp._fused.PackedNet
        """The network in the compiled kernel's layout (:mod:`reactive_dmp._fused`), built once; None if
        it is too wide for that path."""
        cached = self.__dict__.get("_packed")
        if cached is None or cached[0] is not self.params:
            from ._fused import PackedNet

            cached = self.__dict__["_packed"] = (self.params, PackedNet.from_mlp(self.params))
        return cached[1]

    def torch_module(self):  # noqa: ANN201 - torch is imported lazily
        """An equivalent ``torch.nn.Module`` (float64), e.g. for training or GPU inference."""
        from .torch_nets import MinMaxMLPModule

        return MinMaxMLPModule.from_params(self.params)

    def save(self, path: str | Path) -> None:
        """Write the network as JSON (atomic replace)."""
        write_json_atomic(path, self.params.to_json_dict())

    @classmethod
    def load(cls, path: str | Path) -> NeuralCoupling:
        """Read a network written by :meth:`save`; JSON only, so safe on untrusted files."""
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"cannot read network file {str(path)!r}: {exc}") from exc
        return cls(MinMaxMLP.from_json_dict(data))


def _positive_gain(gain: float) -> float:
    g = float(gain)
    if not (np.isfinite(g) and g > 0):
        raise ValueError(f"coupling gain must be positive, got {gain}")
    return g


class ScaledCoupling:
    """Any coupling model with its output multiplied by a constant gain."""

    def __init__(self, model: CouplingModel, gain: float) -> None:
        self.model, self.gain = model, _positive_gain(gain)
        self.name = getattr(model, "name", "model")

    def coupling_term(self, p, v, obstacle_points, duration) -> NDArray[np.float64]:  # noqa: ANN001
        return self.gain * np.asarray(self.model.coupling_term(p, v, obstacle_points, duration), dtype=float)


def scaled_coupling(model: CouplingModel, gain: float) -> CouplingModel:
    """``model`` with its coupling term multiplied by ``gain`` > 0 (the model itself for gain 1 or no
    coupling; a learned network stays one, so it keeps the compiled unroll)."""
    if _positive_gain(gain) == 1.0 or isinstance(model, NoCoupling):
        return model
    if isinstance(model, NeuralCoupling):
        return model.scaled(gain)
    return ScaledCoupling(model, gain)


def write_json_atomic(path: str | Path, data: Any) -> None:
    """Write JSON to ``path`` via a temporary file and ``os.replace`` so readers never see half a file."""
    import os
    import tempfile

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(data, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
