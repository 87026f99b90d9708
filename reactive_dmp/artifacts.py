"""Model artifacts: one JSON file with everything needed to plan with a trained coupling model.

An artifact holds the coupling model's parameters (network weights and scalers, or the Rai-2014
weights), the feature specification, the baseline primitive it was trained against, the default
post-processing, a summary of the training data and the metrics. It is plain JSON, so loading an
untrusted artifact can never run code; it is written atomically.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import jsonio
from .coupling import CouplingModel, MinMaxMLP, NeuralCoupling, NoCoupling, write_json_atomic
from .dmp import Primitive
from .features import FEATURE_NAMES, REFERENCE_DURATION
from .postprocess import PostProcessing

ARTIFACT_FORMAT = "reactive_dmp.model/1"
MAX_ARTIFACT_BYTES = 20 * 1024 * 1024
#: longest model name (an upload form and a job take names of at most this many characters too)
MAX_NAME_CHARS = 100
_ARTIFACT_KEYS = frozenset({"format", "name", "kind", "coupling", "primitive", "post_processing", "features",
                            "training", "metrics", "created_at"})
FEATURE_SPEC = {"names": list(FEATURE_NAMES), "frame": "local", "velocity_scale": f"T / {REFERENCE_DURATION}",
                "nearest_points": 3}


@dataclass
class ModelArtifact:
    """A trained (or imported) coupling model with its baseline primitive.

    Attributes:
        name: human-readable name.
        kind: "nn", "rai2014" or "none".
        coupling: the model's own JSON description (see the model classes), empty for "none".
        primitive: the baseline primitive it plans with.
        post_processing: default post-processing steps.
        training: training data summary and settings (free-form JSON).
        metrics: evaluation numbers (free-form JSON), e.g. {"unseen": {...}, "nmse_test": [...]}.
    """

    name: str
    kind: str
    coupling: dict[str, Any]
    primitive: Primitive
    post_processing: PostProcessing = field(default_factory=PostProcessing)
    training: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    created_at: float = field(default_factory=time.time)

    def __post_init__(self) -> None:
        if self.kind not in ("nn", "rai2014", "none"):
            raise ValueError(f"model kind must be 'nn', 'rai2014' or 'none', got {self.kind!r}")
        self._model: CouplingModel | None = None

    def coupling_model(self) -> CouplingModel:
        """The coupling model (built once, then cached)."""
        if self._model is None:
            if self.kind == "nn":
                self._model = NeuralCoupling(MinMaxMLP.from_json_dict(self.coupling))
            elif self.kind == "rai2014":
                from .training.rai2014 import Rai2014Coupling

                self._model = Rai2014Coupling.from_json_dict(self.coupling)
            else:
                self._model = NoCoupling()
        return self._model

    @classmethod
    def from_model(cls, name: str, model: CouplingModel, primitive: Primitive, **kw: Any) -> ModelArtifact:
        if isinstance(model, NeuralCoupling):
            kind, desc = "nn", model.params.to_json_dict()
        elif isinstance(model, NoCoupling):
            kind, desc = "none", {}
        elif getattr(model, "name", None) == "rai2014":
            kind, desc = "rai2014", model.to_json_dict()  # type: ignore[attr-defined]
        else:
            raise ValueError(f"cannot store a coupling model of type {type(model).__name__}")
        art = cls(name=name, kind=kind, coupling=desc, primitive=primitive, **kw)
        art._model = model
        return art

    def card(self) -> dict[str, Any]:
        """The model card: everything but the weights."""
        arch: dict[str, Any] = {"kind": self.kind}
        if self.kind == "nn":
            net = self.coupling_model()
            assert isinstance(net, NeuralCoupling)
            params = net.params  # the network's own sizes, not a stored "layer_sizes" field
            arch.update(layer_sizes=params.layer_sizes, hidden_activation="relu",
                        output_activation=params.output_activation,
                        scaling="min-max to [-1, 1]")
        return {
            "name": self.name, "kind": self.kind, "architecture": arch, "features": FEATURE_SPEC,
            "post_processing": self.post_processing.to_dict(),
            "primitive": {"duration": self.primitive.duration, "start": self.primitive.start.tolist(),
                          "goal": self.primitive.goal.tolist(), "frame_rule": self.primitive.frame_rule,
                          "n_basis": self.primitive.config.n_basis},
            "training": self.training, "metrics": self.metrics, "created_at": self.created_at,
        }

    def to_json_dict(self) -> dict[str, Any]:
        return {"format": ARTIFACT_FORMAT, "name": self.name, "kind": self.kind, "coupling": self.coupling,
                "primitive": self.primitive.to_json_dict(), "post_processing": self.post_processing.to_dict(),
                "features": FEATURE_SPEC, "training": self.training, "metrics": self.metrics,
                "created_at": self.created_at}

    @classmethod
    def from_json_dict(cls, data: Any) -> ModelArtifact:
        """Validate and build; every problem is a ValueError naming the field."""
        if not isinstance(data, dict):
            raise ValueError("model artifact must be a JSON object")
        if data.get("format") != ARTIFACT_FORMAT:
            raise ValueError(f"model artifact format must be {ARTIFACT_FORMAT!r}, got {data.get('format')!r}")
        for key in ("name", "kind", "coupling", "primitive"):
            if key not in data:
                raise ValueError(f"model artifact lacks field {key!r}")
        if not isinstance(data["name"], str) or not data["name"].strip():
            raise ValueError("model artifact field 'name' must be a non-empty string")
        if len(data["name"]) > MAX_NAME_CHARS:
            raise ValueError(f"model artifact field 'name' is longer than {MAX_NAME_CHARS} characters")
        unknown = sorted(set(data) - _ARTIFACT_KEYS)
        if unknown:  # a newer format's field would be dropped without a word
            raise ValueError(f"model artifact has unknown field(s) {', '.join(map(repr, unknown))}; the fields are "
                             + ", ".join(sorted(_ARTIFACT_KEYS)))
        if "features" in data and data["features"] != FEATURE_SPEC:
            # the coupling model is evaluated on the paper's 17 features, whatever the file says
            raise ValueError(f"model artifact field 'features' describes other inputs than the ones this version "
                             f"computes ({FEATURE_SPEC['nearest_points']} nearest points, {len(FEATURE_NAMES)} "
                             "features in the order of reactive_dmp.features.FEATURE_NAMES)")
        for key in ("post_processing", "training", "metrics"):
            if not isinstance(data.get(key, {}), dict):
                raise ValueError(f"model artifact field {key!r} must be a JSON object")
        try:
            post = PostProcessing(**data.get("post_processing", {}))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"model artifact field 'post_processing': {exc}") from exc
        created = data.get("created_at", time.time())
        if isinstance(created, bool) or not isinstance(created, int | float) or not math.isfinite(created):
            raise ValueError(f"model artifact field 'created_at' must be a time in seconds, got {created!r}")
        art = cls(name=data["name"], kind=data["kind"], coupling=data["coupling"] or {},
                  primitive=Primitive.from_json_dict(data["primitive"]), post_processing=post,
                  training=dict(data.get("training", {})), metrics=dict(data.get("metrics", {})),
                  created_at=float(created))
        art.coupling_model()  # validates the parameters now, not at first use
        from .planning import check_primitive

        try:
            check_primitive(art.primitive)
        except ValueError as exc:
            raise ValueError(f"model artifact field 'primitive': {exc}") from exc
        return art

    def save(self, path: str | Path) -> None:
        write_json_atomic(path, self.to_json_dict())

    @classmethod
    def load(cls, path: str | Path) -> ModelArtifact:
        path = Path(path)
        try:
            if path.stat().st_size > MAX_ARTIFACT_BYTES:
                raise ValueError(f"model artifact {path.name} is larger than {MAX_ARTIFACT_BYTES} bytes")
            data = jsonio.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"cannot read model artifact {path.name}: {exc}") from exc
        return cls.from_json_dict(data)

    @classmethod
    def loads(cls, raw: bytes | str, *, name: str | None = None) -> ModelArtifact:
        """From the bytes of an uploaded artifact; ``name`` replaces the file's before it is checked
        (so an import can rename a model whose stored name is too long)."""
        if len(raw) > MAX_ARTIFACT_BYTES:
            raise ValueError(f"model artifact is larger than {MAX_ARTIFACT_BYTES} bytes")
        try:
            data = jsonio.loads(raw)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"model artifact is not valid JSON: {exc}") from exc
        if name and isinstance(data, dict):
            data["name"] = name
        return cls.from_json_dict(data)
