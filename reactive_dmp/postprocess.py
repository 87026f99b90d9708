"""Safety post-processing of the coupling term (REFERENCE §6, the paper's operator P), local frame.

Three independent steps, each switchable:

1. ``zero_x``: no coupling along the local x-axis (start -> goal), so the coupling never pushes the
   movement backwards or forwards along its direction of travel.
2. ``fade_past_obstacle``: once the end effector is past the obstacle along x
   (``p_x > max_k o_k,x``), the coupling decays as ``exp(-fade_gain * (p_x - max_k o_k,x)^2)``.
3. ``drop_beyond_goal``: an obstacle entirely beyond the goal (``goal_x < min_k o_k,x``) gives no
   coupling.

Two guards that are not the paper's, each switchable:

- ``far_gate``: a network is trusted only on the obstacle positions it was trained on. Where the
  obstacle's centroid lies farther from the end effector than in any training row (along a local
  axis, whose training range is widened to include 0, or in distance), the coupling term fades out
  over ``far_gate_margin`` (m, smoothstep) and is zero beyond. A net extrapolates there (a ReLU net
  linearly, up to its bounded output): without the gate a sphere 1-2 m from the path bent our
  models' paths by 12-27 cm (median; the report's "Far obstacles" table). Only models that know
  their training range (``far_gate_box``: the network, from the range its training recorded, else
  its input scaling) are gated; obstacles nearer than in training are never gated.
- ``finite_only`` replaces non-finite outputs by zero (the control loop also stops on them).

Several obstacles (``combine_obstacles``, not the paper's, which has one obstacle per scene): each
obstacle's term is computed and post-processed on its own, then ``"sum"`` (the default) adds them, as
a potential field would, and ``"strongest"`` keeps per local axis the strongest push each way (the
largest positive term plus the most negative one): pushes the same way do not pile up, pushes
opposite ways still balance. Neither is better on both counts (``python -m
reactive_dmp.experiments.several_obstacles --model models/default.json``: 7 families x 100 scenes).
Summed, touching obstacles add up their detours: the shipped model's plans end up to 46 cm from the
goal, against 14 cm with the strongest push; but they hit 1 obstacle in the 700 scenes against 6,
as the extra push of a sum also covers a net's own shortfalls (6 models of the seed study, seeds 0-1:
73 hits in 4,200 scenes against 156). So the safer rule is the default. With the plan check
(``--plan-check``, ``POST /plan``'s ``plan_check``) the seven models hit 11 against 13 times, and the
worst goal distance stays 68 cm against 22 cm.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from .features import ObstacleBatch

#: how the terms of several obstacles make one (``PostProcessing.combine_obstacles``)
COMBINE_RULES = ("sum", "strongest")


@dataclass(frozen=True)
class PostProcessing:
    """Which post-processing steps to apply; all on by default."""

    zero_x: bool = True
    fade_past_obstacle: bool = True
    drop_beyond_goal: bool = True
    finite_only: bool = True
    fade_gain: float = 10.0
    far_gate: bool = True
    far_gate_margin: float = 0.1
    combine_obstacles: str = "sum"

    def __post_init__(self) -> None:
        # Checked here, as it is built from artifacts and request bodies: a string or NaN gain would
        # otherwise surface at the first unroll (or, NaN, silently zero every term).
        for name in ("zero_x", "fade_past_obstacle", "drop_beyond_goal", "finite_only", "far_gate"):
            if not isinstance(getattr(self, name), bool | np.bool_):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")
        gain = self.fade_gain
        if isinstance(gain, bool) or not isinstance(gain, int | float) or not (np.isfinite(gain) and gain >= 0):
            raise ValueError(f"fade_gain must be a non-negative number (1/m^2), got {gain!r}")
        margin = self.far_gate_margin
        if isinstance(margin, bool) or not isinstance(margin, int | float) or not (np.isfinite(margin) and margin > 0):
            raise ValueError(f"far_gate_margin must be a positive number of metres, got {self.far_gate_margin!r}")
        if self.combine_obstacles not in COMBINE_RULES:
            raise ValueError(f"combine_obstacles must be one of {list(COMBINE_RULES)}, got {self.combine_obstacles!r}")

    @classmethod
    def off(cls) -> PostProcessing:
        return cls(zero_x=False, fade_past_obstacle=False, drop_beyond_goal=False, finite_only=False, far_gate=False)

    def to_dict(self) -> dict:
        return asdict(self)

    def combine(self, terms: Sequence[NDArray[np.float64]]) -> NDArray[np.float64]:
        """One term (B, 3) from each obstacle's post-processed term (K of them, each (B, 3)), by the rule
        ``combine_obstacles`` (module docstring). A non-finite term makes the result non-finite."""
        if len(terms) == 1:
            return terms[0]
        stacked = np.stack(terms)
        if self.combine_obstacles == "sum":
            return stacked.sum(axis=0)
        return np.clip(stacked, 0.0, None).max(axis=0) + np.clip(stacked, None, 0.0).min(axis=0)

    def fade(self, p_x: NDArray[np.float64], o_max: NDArray[np.float64] | float) -> NDArray[np.float64]:
        """The factor step 2 multiplies the coupling term by at local x positions ``p_x`` (1 before the
        obstacle's largest x ``o_max``; all ones when the step is off)."""
        p_x = np.asarray(p_x, dtype=float)
        if not self.fade_past_obstacle:
            return np.ones_like(p_x)
        past = np.maximum(p_x - o_max, 0.0)
        return np.exp(-self.fade_gain * past * past)

    def gate(self, relative: NDArray[np.float64], box: NDArray[np.float64] | None) -> NDArray[np.float64]:
        """The factor ``far_gate`` multiplies the term by, for centroid-minus-position vectors
        ``relative`` (B, 3) and a model's ``box`` (2, 4): the training minima and maxima of the three
        components and of the distance (all ones when the step is off or the model has no box)."""
        rel = np.asarray(relative, dtype=float)
        if not self.far_gate or box is None:
            return np.ones(rel.shape[:-1])
        lo, hi = np.asarray(box, dtype=float)
        dist = np.linalg.norm(rel, axis=-1)
        excess = np.maximum(np.max(np.maximum(rel - hi[:3], lo[:3] - rel), axis=-1), dist - hi[3])
        u = np.clip(excess / self.far_gate_margin, 0.0, 1.0)
        return 1.0 - u * u * (3.0 - 2.0 * u)

    def apply(self, ct: NDArray[np.float64], p: NDArray[np.float64], obstacle_points: NDArray[np.float64],
              goal: NDArray[np.float64], box: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """Post-process coupling terms in place and return them.

        Args:
            ct: (B, 3) raw coupling terms, local frame.
            p: (B, 3) end-effector positions the terms were computed at, local frame, m.
            obstacle_points: (B, P, 3) or (P, 3) obstacle points, or an ObstacleBatch, local frame, m.
            goal: (B, 3) or (3,) goal positions, local frame, m.
            box: the model's ``far_gate_box`` (see :meth:`gate`), or None (no gate).
        """
        if isinstance(obstacle_points, ObstacleBatch):
            o_max, o_min, centroid = obstacle_points.x_max, obstacle_points.x_min, obstacle_points.centroid
        else:
            arr = np.asarray(obstacle_points)
            ox = arr[..., 0]
            o_max, o_min, centroid = ox.max(axis=-1), ox.min(axis=-1), arr.mean(axis=-2)
        if self.far_gate and box is not None:
            g = np.broadcast_to(self.gate(centroid - p, box), ct.shape[:1])
            ct[g == 0.0] = 0.0  # a gated term is zero even where the net gave inf (as the compiled kernel)
            ct *= g[:, None]
        if self.zero_x:
            ct[:, 0] = 0.0
        if self.fade_past_obstacle:
            ct *= self.fade(p[:, 0], o_max)[:, None]
        if self.drop_beyond_goal:
            gx = np.asarray(goal)[..., 0]
            ct[np.broadcast_to(gx < o_min, (ct.shape[0],))] = 0.0
        if self.finite_only:
            ct[~np.isfinite(ct)] = 0.0
        return ct
