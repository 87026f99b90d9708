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

import io
import json
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .features import N_FEATURES, obstacle_features

N_OUTPUTS = 3
#: The features ``far_gate`` reads (0-based): o_c - p (x, y, z) and |o_c - p|.
GATE_FEATURES = (0, 1, 2, 15)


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
        for name in ("x_ymin", "y_ymin"):
            # mapminmax's lower end (MATLAB's default -1); a huge one swamps the scaled values in rounding
            value = np.asarray(getattr(self, name), dtype=float)
            if value.size != 1 or not (np.isfinite(value.item()) and abs(value.item()) <= 1e3):
                raise ValueError(f"{name} must be one finite number of at most 1e3 in magnitude (mapminmax's lower "
                                 f"end, usually -1), got {getattr(self, name)!r}")
            setattr(self, name, float(value.item()))
        if self.output_activation not in ("tanh", "linear"):
            raise ValueError(f"output_activation must be 'tanh' or 'linear', got {self.output_activation!r}")

    @property
    def n_inputs(self) -> int:
        return int(self.weights[0].shape[1])

    def input_range(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(lo, hi)`` (n_in,) the inputs that the scaling maps onto [x_ymin, 1]: the training range."""
        return self.x_offset.copy(), self.x_offset + (1.0 - self.x_ymin) / self.x_gain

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

_AUTHORS_SCALING_FILES = ("x1_step1_xoffset", "x1_step1_gain", "x1_step1_ymin",
                          "y1_step1_xoffset", "y1_step1_gain", "y1_step1_ymin")
_AUTHORS_LAYER_FILE = re.compile(r"^(?:IW1_1|b[1-9][0-9]*|LW[1-9][0-9]*_[1-9][0-9]*)$")
#: Most layers an authors'-format network may have (a guard against absurd uploads, not a MATLAB limit).
MAX_AUTHORS_LAYERS = 16


def is_authors_network_file(file_name: str) -> bool:
    """Whether ``file_name`` (a base name) is one of the authors' exported network files: the
    mapminmax settings ``x1_step1_*`` / ``y1_step1_*``, ``IW1_1``, ``b<k>`` or ``LW<k>_<k-1>`` (``.txt``)."""
    stem, dot, ext = file_name.rpartition(".")
    return bool(dot) and ext == "txt" and (stem in _AUTHORS_SCALING_FILES or bool(_AUTHORS_LAYER_FILE.match(stem)))


def authors_network_from_texts(texts: Mapping[str, str | bytes], *, where: str = "network") -> MinMaxMLP:
    """Parse the authors' exported network from its text files, given as ``{base name: content}``.

    The layers are ``IW1_1`` (input weights, hidden_1 x 17) with bias ``b1``, then ``LW<k>_<k-1>``
    with ``b<k>`` for k = 2 .. n; n is the number of ``b<k>`` files, so any number of hidden layers
    and any widths load (MATLAB ``genFunction`` names them so). A layer file without its partner, or
    one beyond the chain, is an error naming it; ``where`` names the source in messages.
    """
    def table(name: str, matrix: bool) -> NDArray[np.float64]:
        key = f"{name}.txt"
        if key not in texts:
            raise ValueError(f"{where} lacks {key}")
        raw = texts[key]
        text = raw.decode("utf-8", errors="replace") if isinstance(raw, bytes) else raw
        try:
            # ndmin=2 keeps an N x 1 matrix (a layer fed by one unit) N x 1 instead of turning it into a row
            arr = np.loadtxt(io.StringIO(text), dtype=float, ndmin=2 if matrix else 1)
        except ValueError as exc:
            raise ValueError(f"{where}: {key} is not a numeric table ({exc})") from exc
        if arr.size == 0:
            raise ValueError(f"{where}: {key} is empty")
        return arr if matrix else arr.reshape(-1)

    stems = {k.rpartition(".")[0] for k in texts if is_authors_network_file(k)}
    n_layers = 0
    while f"b{n_layers + 1}" in stems:
        n_layers += 1
    if f"LW{n_layers + 1}_{n_layers}" in stems:  # the next layer's weights without their biases
        raise ValueError(f"{where} lacks b{n_layers + 1}.txt (for LW{n_layers + 1}_{n_layers}.txt)")
    if n_layers == 0:
        raise ValueError(f"{where} lacks b1.txt")
    if n_layers > MAX_AUTHORS_LAYERS:
        raise ValueError(f"{where} has {n_layers} layers, at most {MAX_AUTHORS_LAYERS} are supported")
    chain = {"IW1_1", *(f"b{k}" for k in range(1, n_layers + 1)), *(f"LW{k}_{k - 1}" for k in range(2, n_layers + 1))}
    stray = sorted(st for st in stems - chain - set(_AUTHORS_SCALING_FILES))
    if stray:
        verb = "does" if len(stray) == 1 else "do"
        raise ValueError(f"{where}: {', '.join(s + '.txt' for s in stray)} {verb} not fit the chain of layers "
                         f"IW1_1, LW2_1, ... with biases b1 .. b{n_layers}")
    missing = [f"{name}.txt" for name in ("IW1_1", *_AUTHORS_SCALING_FILES) if name not in stems]
    if missing:
        raise ValueError(f"{where} lacks {', '.join(missing)}")
    weights = [table("IW1_1", True), *(table(f"LW{k}_{k - 1}", True) for k in range(2, n_layers + 1))]
    biases = [table(f"b{k}", False) for k in range(1, n_layers + 1)]
    sc = {name: table(name, False) for name in _AUTHORS_SCALING_FILES}
    if biases[-1].size != sc["y1_step1_xoffset"].size:
        nxt = n_layers + 1
        raise ValueError(f"{where}: the last layer (b{n_layers}.txt) has {biases[-1].size} outputs but "
                         f"y1_step1_xoffset.txt scales {sc['y1_step1_xoffset'].size}: are LW{nxt}_{n_layers}.txt "
                         f"and b{nxt}.txt missing?")
    try:
        return MinMaxMLP(
            weights=weights, biases=biases,
            x_offset=sc["x1_step1_xoffset"], x_gain=sc["x1_step1_gain"], x_ymin=float(sc["x1_step1_ymin"][0]),
            y_offset=sc["y1_step1_xoffset"], y_gain=sc["y1_step1_gain"], y_ymin=float(sc["y1_step1_ymin"][0]),
            output_activation="tanh",
        )
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from exc


def load_authors_network(directory: str | Path) -> MinMaxMLP:
    """Load a network exported by MATLAB ``genFunction`` as in the authors' ``trained_NN_params``.

    The directory holds whitespace-separated text files ``IW1_1.txt`` (20x17), ``b1.txt``,
    ``LW2_1.txt`` (10x20), ``b2.txt``, ``LW3_2.txt`` (3x10), ``b3.txt`` and the mapminmax settings
    ``x1_step1_{xoffset,gain,ymin}.txt`` and ``y1_step1_{xoffset,gain,ymin}.txt``. The number of
    layers and their sizes are read from the files (:func:`authors_network_from_texts`). The output
    layer is evaluated with tanh (REFERENCE §5: the bounded output caps C_t at its training range).
    """
    d = Path(directory)
    if not d.is_dir():
        raise ValueError(f"network directory {str(d)!r} does not exist")
    texts: dict[str, str | bytes] = {}
    for path in d.iterdir():
        if path.is_file() and is_authors_network_file(path.name):
            texts[path.name] = path.read_bytes()
    params = authors_network_from_texts(texts, where=f"network directory {str(d)!r}")
    params.metadata = {"source": "authors_export", "path": str(d)}
    return params


class NeuralCoupling:
    """The learned coupling term: a :class:`MinMaxMLP` on the 17 features (local frame)."""

    name = "nn"
    accepts_prepared_obstacles = True  # coupling_term takes a features.ObstacleBatch as well as raw points

    def __init__(self, params: MinMaxMLP) -> None:
        if params.n_inputs != N_FEATURES or params.layer_sizes[-1] != N_OUTPUTS:
            raise ValueError(f"network must map {N_FEATURES} features to {N_OUTPUTS} outputs, "
                             f"got layer sizes {params.layer_sizes}")
        self.params = params

    @property
    def far_gate_box(self) -> NDArray[np.float64]:
        """(2, 4) the training minima and maxima of o_c - p (x, y, z; each range widened to include 0)
        and of its norm (features 1-3 and 16), for the post-processing's ``far_gate``: from
        ``params.metadata["feature_min"]`` / ``["feature_max"]`` where training recorded them over
        every row it used (held-out and closed-loop rows included), else from the input scaling
        (the authors' nets). Built once per ``params`` (the numpy unroll asks at every step)."""
        cached = self.__dict__.get("_gate_box")
        if cached is None or cached[0] is not self.params:
            cached = self.__dict__["_gate_box"] = (self.params, self._far_gate_box())
        return cached[1]

    def _far_gate_box(self) -> NDArray[np.float64]:
        p = self.params
        lo, hi = p.input_range()
        meta = p.metadata
        try:
            f_lo = np.asarray(meta["feature_min"], dtype=float).reshape(-1)
            f_hi = np.asarray(meta["feature_max"], dtype=float).reshape(-1)
        except (KeyError, TypeError, ValueError):
            f_lo = f_hi = None
        if f_lo is not None and f_hi is not None and f_lo.shape == f_hi.shape == lo.shape \
                and np.all(np.isfinite(f_lo)) and np.all(np.isfinite(f_hi)):
            lo, hi = np.minimum(lo, f_lo), np.maximum(hi, f_hi)  # never narrower than the scaling's range
        box = np.stack([lo[list(GATE_FEATURES)], hi[list(GATE_FEATURES)]])
        # Each axis's range is widened to include 0, so only an obstacle farther away along it than in
        # training is gated: a net trained with the obstacle always 10-16 cm above the hand (o_c - p,z
        # in [0.10, 0.16]) must not fade out when the hand comes closer below it (0.08).
        box[0, :3] = np.minimum(box[0, :3], 0.0)
        box[1, :3] = np.maximum(box[1, :3], 0.0)
        return box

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
    """Write JSON to ``path`` via a temporary file and ``os.replace`` so readers never see half a file.

    The file gets the mode ``open`` would give a new one (0666 less the umask), not the temporary
    file's 0600. Raises IsADirectoryError (naming ``path``) if ``path`` is a directory."""
    import errno
    import os
    import tempfile

    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a directory, not a file to write", str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "w") as fh:
            json.dump(data, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _umask() -> int:
    """The process's umask, read without changing it where Linux tells (``/proc/self/status``); else by
    setting and restoring it (a moment in which another thread's new file would get mode 0666 & ~0o022)."""
    import os

    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask
