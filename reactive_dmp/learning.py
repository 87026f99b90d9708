"""From demonstrations to a trained coupling model (REFERENCE §1, §3, §4, §5, §7).

The pipeline: baseline demonstrations -> baseline primitive (each demo in its own local frame);
avoidance demonstrations -> C_t targets in the baseline's local frame with each demo's own duration
-> features with the one-step shift (the features of sample i use the demo's state at sample i-1,
as the unroll computes C_t from the previous step's state) -> a coupling model (the neural network,
or the Rai-2014 baseline) -> a :class:`ModelArtifact`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .artifacts import ModelArtifact
from .demos.types import Demonstration
from .dmp import DMPConfig, Primitive, Trajectory, coupling_term_targets, fit_primitive
from .features import obstacle_features
from .frames import FrameRule

ProgressCallback = Callable[[float, dict[str, Any]], None]


def as_trajectory(demo: Demonstration) -> Trajectory:
    """The demonstration's samples as a DMP :class:`Trajectory` (world frame)."""
    return Trajectory(demo.t - demo.t[0], demo.positions, demo.velocities, demo.accelerations)


def baseline_primitive(baseline_demos: Sequence[Demonstration], *, config: DMPConfig | None = None,
                       frame_rule: FrameRule = "reference") -> Primitive:
    """Fit the baseline (obstacle-free) primitive; raises ValueError if a demo has an obstacle."""
    if not baseline_demos:
        raise ValueError("need at least one baseline (obstacle-free) demonstration")
    for d in baseline_demos:
        if d.obstacles:
            raise ValueError(f"baseline demonstration {d.name or d.setting!r} has obstacles")
    return fit_primitive([as_trajectory(d) for d in baseline_demos], config=config, frame_rule=frame_rule)


@dataclass
class TrainingData:
    """Stacked training samples of many avoidance demonstrations, all in the baseline's local frame.

    Attributes:
        features: (M, 17) features (state of the previous sample).
        targets: (M, 3) C_t targets.
        p, v: (M, 3) the states the features were computed from, m and m/s.
        clouds: each demonstration's obstacle points (P_k, 3), m; ``obstacle_points`` stacks them
            per row, which needs the same P in every demonstration (the Rai-2014 features need it).
        duration: (M,) each demo's duration, s.
        demo_index: (M,) which demonstration each row came from.
    """

    features: NDArray[np.float64]
    targets: NDArray[np.float64]
    p: NDArray[np.float64]
    v: NDArray[np.float64]
    clouds: list[NDArray[np.float64]]
    duration: NDArray[np.float64]
    demo_index: NDArray[np.int64]

    @property
    def n(self) -> int:
        return int(self.targets.shape[0])

    @property
    def obstacle_points(self) -> NDArray[np.float64]:
        """(M, P, 3) the obstacle points of every row; ValueError if P differs between demonstrations."""
        sizes = {c.shape[0] for c in self.clouds}
        if len(sizes) > 1:
            raise ValueError("the demonstrations describe their obstacles with different numbers of points "
                             f"({sorted(sizes)}); per-row obstacle points (Rai-2014 features) need one number")
        return np.stack(self.clouds)[self.demo_index]


def _single_obstacle_points(demo: Demonstration) -> NDArray[np.float64]:
    if len(demo.obstacles) != 1:
        raise ValueError(f"demonstration {demo.name or demo.setting!r}: training needs exactly one obstacle, "
                         f"got {len(demo.obstacles)}")
    return demo.obstacles[0].points()


def training_data(primitive: Primitive, demos: Sequence[Demonstration]) -> TrainingData:
    """C_t targets and one-step-shifted features of every avoidance demonstration."""
    if not demos:
        raise ValueError("need at least one avoidance demonstration")
    frame = primitive.frame
    rows: dict[str, list[NDArray]] = {k: [] for k in ("features", "targets", "p", "v", "o", "T", "idx")}
    for k, demo in enumerate(demos):
        pts_world = _single_obstacle_points(demo)
        traj = as_trajectory(demo)
        ct, (y, yd, _) = coupling_term_targets(primitive, traj, frame=frame)
        pts = frame.points_to_local(pts_world)
        p, v = y[:-1], yd[:-1]
        m = p.shape[0]
        rows["features"].append(obstacle_features(p, v, pts, traj.duration))
        rows["targets"].append(ct[1:])
        rows["p"].append(p)
        rows["v"].append(v)
        rows["o"].append(pts)
        rows["T"].append(np.full(m, traj.duration))
        rows["idx"].append(np.full(m, k))
    return TrainingData(
        features=np.concatenate(rows["features"]), targets=np.concatenate(rows["targets"]),
        p=np.concatenate(rows["p"]), v=np.concatenate(rows["v"]), clouds=rows["o"],
        duration=np.concatenate(rows["T"]), demo_index=np.concatenate(rows["idx"]).astype(np.int64),
    )


def _data_summary(baseline: Sequence[Demonstration], demos: Sequence[Demonstration], data: TrainingData) -> dict:
    return {
        "n_baseline_demos": len(baseline), "n_demos": len(demos), "n_samples": data.n,
        "settings": sorted({d.setting for d in demos}), "shapes": sorted({d.shape for d in demos}),
        "sources": sorted({d.source for d in demos}),
    }


def train_from_demonstrations(
    baseline_demos: Sequence[Demonstration],
    demos: Sequence[Demonstration],
    *,
    algorithm: str = "nn",
    seed: int = 0,
    name: str | None = None,
    progress: ProgressCallback | bool | None = None,
    cancel: Callable[[], bool] | None = None,
    primitive: Primitive | None = None,
    **train_options: Any,
) -> ModelArtifact:
    """Train a coupling model from demonstrations and wrap it as an artifact.

    Args:
        baseline_demos: obstacle-free demonstrations for the baseline primitive (ignored when
            ``primitive`` is given).
        demos: avoidance demonstrations, one obstacle each.
        algorithm: "nn" (Levenberg-Marquardt, the paper's), "nn-adam" (first-order) or "rai2014".
        seed: makes the training repeatable.
        progress: ``progress(fraction, info)`` called during training; True shows a terminal bar.
        cancel: polled during training; returning True raises ``TrainingCancelled``.
        train_options: passed to the trainer (e.g. ``max_epochs``, ``restarts``).
    """
    if algorithm not in ("nn", "nn-adam", "rai2014"):
        raise ValueError(f"algorithm must be 'nn', 'nn-adam' or 'rai2014', got {algorithm!r}")
    primitive = primitive or baseline_primitive(baseline_demos)
    data = training_data(primitive, demos)
    summary = _data_summary(baseline_demos, demos, data)
    if algorithm == "rai2014":
        from .training.rai2014 import fit_rai2014

        if callable(progress):
            progress(0.0, {"stage": "fitting rai2014"})
        model = fit_rai2014(data.p, data.v, data.obstacle_points, data.duration, data.targets)
        pred = model.coupling_term(data.p, data.v, data.obstacle_points, data.duration)
        from .metrics import nmse

        metrics = {"nmse_train": nmse(pred, data.targets).tolist()}
        training = {"algorithm": "rai2014", "seed": seed, "data": summary}
        if callable(progress):
            progress(1.0, {"stage": "done"})
    else:
        from .training.nn import train_coupling_network

        result = train_coupling_network(data.features, data.targets, seed=seed,
                                        algorithm="adam" if algorithm == "nn-adam" else "lm",
                                        progress=progress if progress is not None else False, cancel=cancel,
                                        **train_options)
        model = result.coupling()
        s = result.summary()
        metrics = {"nmse_train": s["nmse_train"], "nmse_test": s["nmse_test"], "accepted": s["accepted"]}
        training = {"algorithm": algorithm, "seed": seed, "data": summary, "result": s}
    return ModelArtifact.from_model(name or f"{algorithm}-seed{seed}", model, primitive, training=training,
                                    metrics=metrics)


def evaluate_unseen(artifact: ModelArtifact) -> dict[str, Any]:
    """The 63-sphere unseen-settings benchmark (REFERENCE §8) for an artifact: the summary dict."""
    from .experiments.unseen import run_unseen

    return run_unseen(artifact.primitive, artifact.coupling_model(), post=artifact.post_processing).summary()


def beats(candidate: dict[str, Any], incumbent: dict[str, Any] | None) -> bool:
    """Whether one unseen-benchmark summary beats another: fewer hits, then a larger closest approach."""
    if incumbent is None:
        return True
    if candidate["hits"] != incumbent["hits"]:
        return candidate["hits"] < incumbent["hits"]
    return candidate["obstacle_distance_min"] > incumbent["obstacle_distance_min"]
