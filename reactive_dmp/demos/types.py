"""Demonstration containers.

A :class:`Demonstration` is one recorded (or synthesised) end-effector reach: time stamps, Cartesian
positions in the world frame and, optionally, velocities and accelerations, together with the
obstacles present while it was recorded. A :class:`Dataset` is an ordered list of demonstrations
plus free-form metadata; its :meth:`Dataset.manifest` is the JSON index written next to the files.

Units are SI (s, m, m/s, m/s^2) and every array is in the world frame.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..obstacles import Box, Obstacle

__all__ = ["Dataset", "Demonstration", "DemonstrationError", "finite_difference"]


class DemonstrationError(ValueError):
    """A demonstration (or a file holding one) is malformed or implausible.

    The message names the file (when known), the field and the reason, e.g.
    ``"demo.csv: positions: contains NaN at sample 17"``.
    """

    def __init__(self, reason: str, *, name: str | None = None, field: str | None = None) -> None:
        self.reason = reason
        self.name = name
        self.field = field
        prefix = "".join(f"{p}: " for p in (name, field) if p)
        super().__init__(prefix + reason)


def finite_difference(values: ArrayLike, t: ArrayLike) -> NDArray[np.float64]:
    """Time derivative by second-order central differences (``numpy.gradient``).

    Args:
        values: (N, D) samples.
        t: (N,) time stamps, s, strictly increasing.

    Returns:
        (N, D) derivative per second; zeros when N < 2.
    """
    v = np.asarray(values, dtype=float)
    tt = np.asarray(t, dtype=float)
    if v.shape[0] < 2:
        return np.zeros_like(v)
    with np.errstate(all="ignore"):
        return np.gradient(v, tt, axis=0, edge_order=1)


def _as_samples(value: ArrayLike, n: int | None, name: str, demo: str | None) -> NDArray[np.float64]:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise DemonstrationError(f"must be numeric ({exc})", name=demo, field=name) from exc
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise DemonstrationError(f"must have shape (N, 3), got {arr.shape}", name=demo, field=name)
    if n is not None and arr.shape[0] != n:
        raise DemonstrationError(f"has {arr.shape[0]} samples but t has {n}", name=demo, field=name)
    return arr


@dataclass
class Demonstration:
    """One demonstrated reach, world frame, SI units.

    Attributes:
        t: (N,) time stamps, s (strictly increasing for a valid demo).
        positions: (N, 3) end-effector positions, world frame, m.
        velocities: (N, 3) m/s; computed from ``positions`` by finite differences when not given.
        accelerations: (N, 3) m/s^2; computed from ``velocities`` by finite differences when not given.
        obstacles: the obstacles present (world frame); empty for a baseline (obstacle-free) demo.
        setting: the setting the demo belongs to (``"baseline"`` or e.g. ``"17"``).
        source: where it came from: ``"synthetic"``, ``"upload"``, ``"teleop"``, ``"reference"``, ...
        name: an identifier used in messages and as the file stem when saved (e.g. ``"17_03"``).
        meta: free-form JSON-ready metadata (e.g. the generator's per-demo parameters).

    Shapes are checked on construction (``DemonstrationError``); values (NaN, timing, speed, units)
    are checked by :func:`reactive_dmp.demos.validate.validate_demonstration`.
    """

    t: NDArray[np.float64]
    positions: NDArray[np.float64]
    velocities: NDArray[np.float64] | None = None
    accelerations: NDArray[np.float64] | None = None
    obstacles: list[Obstacle] = field(default_factory=list)
    setting: str = "baseline"
    source: str = "synthetic"
    name: str = ""
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        demo = self.name or None
        try:
            t = np.asarray(self.t, dtype=float)
        except (TypeError, ValueError) as exc:
            raise DemonstrationError(f"must be numeric ({exc})", name=demo, field="t") from exc
        if t.ndim != 1:
            raise DemonstrationError(f"must have shape (N,), got {t.shape}", name=demo, field="t")
        self.t = t
        self.positions = _as_samples(self.positions, t.shape[0], "positions", demo)
        if self.velocities is None:
            self.velocities = finite_difference(self.positions, t)
        else:
            self.velocities = _as_samples(self.velocities, t.shape[0], "velocities", demo)
        if self.accelerations is None:
            self.accelerations = finite_difference(self.velocities, t)
        else:
            self.accelerations = _as_samples(self.accelerations, t.shape[0], "accelerations", demo)
        obstacles = list(self.obstacles)
        for i, obs in enumerate(obstacles):
            if not isinstance(obs, Obstacle):
                raise DemonstrationError(
                    f"must be an Obstacle, got {type(obs).__name__}", name=demo, field=f"obstacles[{i}]")
        self.obstacles = obstacles
        self.setting = str(self.setting)
        self.source = str(self.source)

    @property
    def n_samples(self) -> int:
        """Number of samples N."""
        return int(self.t.shape[0])

    @property
    def duration(self) -> float:
        """t[-1] - t[0], s."""
        return float(self.t[-1] - self.t[0]) if self.n_samples else 0.0

    @property
    def start(self) -> NDArray[np.float64]:
        """(3,) first position, world frame, m."""
        return self.positions[0].copy()

    @property
    def goal(self) -> NDArray[np.float64]:
        """(3,) last position, world frame, m."""
        return self.positions[-1].copy()

    @property
    def shape(self) -> str:
        """The obstacle kind: ``"none"`` (baseline), ``"sphere"``, ``"cube"`` (a Box with equal
        edges; a ``"box"`` filter takes it too, see ``training_set.matching_shapes``), ``"box"``, ``"cylinder"``,
        ``"points"``; ``"mixed"`` when several kinds are present."""
        kinds = {_shape_name(o) for o in self.obstacles}
        if not kinds:
            return "none"
        return kinds.pop() if len(kinds) == 1 else "mixed"

    @property
    def obstacle_points(self) -> NDArray[np.float64]:
        """(P, 3) all obstacles' feature points stacked, world frame, m ((0, 3) for a baseline)."""
        if not self.obstacles:
            return np.zeros((0, 3))
        return np.vstack([o.points() for o in self.obstacles])

    def path_length(self) -> float:
        """Length of the position polyline, m."""
        return float(np.sum(np.linalg.norm(np.diff(self.positions, axis=0), axis=1)))

    def min_clearance(self) -> float:
        """Smallest signed distance (m) from any sample to any obstacle surface; +inf without obstacles."""
        if not self.obstacles:
            return float("inf")
        return float(min(np.min(o.signed_distance(self.positions)) for o in self.obstacles))

    def manifest_entry(self, file: str | None = None) -> dict[str, Any]:
        """The JSON-ready manifest record of this demo (``file`` is its path relative to the dataset)."""
        entry: dict[str, Any] = {
            "name": self.name,
            "setting": self.setting,
            "shape": self.shape,
            "source": self.source,
            "n_samples": self.n_samples,
            "duration_s": self.duration,
            "obstacles": [o.to_dict() for o in self.obstacles],
        }
        if file is not None:
            entry = {"file": file, **entry}
        if self.meta:
            entry["meta"] = self.meta
        return entry


def _shape_name(obstacle: Obstacle) -> str:
    if isinstance(obstacle, Box):
        return "cube" if np.allclose(obstacle.size, obstacle.size[0], rtol=0, atol=1e-9) else "box"
    return obstacle.kind


@dataclass
class Dataset:
    """An ordered collection of demonstrations plus JSON-ready metadata.

    Attributes:
        demos: the demonstrations, baseline demos first by convention.
        meta: dataset-level metadata (e.g. generator seed, start/goal, rates).
    """

    demos: list[Demonstration] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.demos)

    def __iter__(self) -> Iterator[Demonstration]:
        return iter(self.demos)

    def __getitem__(self, index: int) -> Demonstration:
        return self.demos[index]

    def settings(self) -> list[str]:
        """Setting names in order of first appearance."""
        return list(dict.fromkeys(d.setting for d in self.demos))

    def by_setting(self) -> dict[str, list[Demonstration]]:
        """Demonstrations grouped by setting, in order of first appearance."""
        groups: dict[str, list[Demonstration]] = {}
        for d in self.demos:
            groups.setdefault(d.setting, []).append(d)
        return groups

    def baseline(self) -> list[Demonstration]:
        """The obstacle-free demonstrations."""
        return [d for d in self.demos if not d.obstacles]

    def with_obstacles(self) -> list[Demonstration]:
        """The demonstrations recorded with an obstacle."""
        return [d for d in self.demos if d.obstacles]

    def filter(self, *, shape: str | None = None, setting: str | None = None,
               source: str | None = None) -> Dataset:
        """A new dataset holding the demos that match every given field (same objects, same meta)."""
        keep = [d for d in self.demos
                if (shape is None or d.shape == shape) and (setting is None or d.setting == setting)
                and (source is None or d.source == source)]
        return Dataset(keep, dict(self.meta))

    def manifest(self, files: list[str] | None = None) -> dict[str, Any]:
        """JSON-ready index: dataset meta and one record per demo (file, setting, shape, source,
        obstacle dicts, sample count, duration, per-demo meta)."""
        if files is not None and len(files) != len(self.demos):
            raise ValueError(f"files has {len(files)} entries for {len(self.demos)} demos")
        return {
            "format": "reactive_dmp.demos/1",
            "meta": self.meta,
            "demos": [d.manifest_entry(None if files is None else files[i]) for i, d in enumerate(self.demos)],
        }
