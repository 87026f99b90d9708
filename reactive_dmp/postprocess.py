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
- ``return_past_obstacle``: once the end effector is past every obstacle along x, the DMP's own
  spring back to its uncoupled path is made s times faster across the reach (local y and z), still
  critically damped: the term ``-(s^2 - 1) alpha_z beta_z e - (s - 1) alpha_z e_z`` is added, with e
  (e_z) the position (scaled velocity) of the movement minus that of the same DMP unrolled without
  coupling, blended in over ``return_ramp`` m past the obstacle (smoothstep). s is what settles the
  return by the movement's end T (:meth:`PostProcessing.return_pull`): 1 while there is time, up to
  ``return_speedup`` just before T. The paper's 17 features say nothing of the goal or of the time
  left, so a net cannot tell an obstacle just before the goal from one mid-reach: it makes the same
  wide detour, and the DMP's spring (critically damped, rate ``alpha_z / 2 tau``: about 0.26 s at the
  authors' T = 1.6 s) had not brought it back by T. Past the obstacle's largest x the DMP moves away
  from it (no coupling along x), so the pull cannot lead into it.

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

#: the return pull's rate times the time left (``PostProcessing.return_pull``). At a constant rate 3 / t
#: a critically damped return leaves (1 + 3) e^-3 = 20 % of a deviation after t; the rate grows as the
#: time runs out, so less is left at T. Chosen over 24 models (seed study, seeds 0-7): with 3 every unseen
#: plan ends within 0.7 cm of the goal and the median peak acceleration stays 2.1 m/s^2 (1.9 without the
#: pull); with 2 within 1.9 cm, with 4 the accelerations' 99th percentile grows from 11.5 to 17 m/s^2.
RETURN_SETTLE = 3.0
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
    return_past_obstacle: bool = True
    return_speedup: float = 8.0
    return_ramp: float = 0.03

    def __post_init__(self) -> None:
        # Checked here, as it is built from artifacts and request bodies: a string or NaN gain would
        # otherwise surface at the first unroll (or, NaN, silently zero every term).
        for name in ("zero_x", "fade_past_obstacle", "drop_beyond_goal", "finite_only", "far_gate",
                     "return_past_obstacle"):
            if not isinstance(getattr(self, name), bool | np.bool_):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")
        gain = self.fade_gain
        if isinstance(gain, bool) or not isinstance(gain, int | float) or not (np.isfinite(gain) and gain >= 0):
            raise ValueError(f"fade_gain must be a non-negative number (1/m^2), got {gain!r}")
        margin = self.far_gate_margin
        if isinstance(margin, bool) or not isinstance(margin, int | float) or not (np.isfinite(margin) and margin > 0):
            raise ValueError(f"far_gate_margin must be a positive number of metres, got {self.far_gate_margin!r}")
        speedup = self.return_speedup
        if isinstance(speedup, bool) or not isinstance(speedup, int | float) or not (np.isfinite(speedup)
                                                                                     and 1.0 <= speedup <= 20.0):
            raise ValueError(f"return_speedup must be a number from 1 to 20, got {speedup!r}")
        ramp = self.return_ramp
        if isinstance(ramp, bool) or not isinstance(ramp, int | float) or not (np.isfinite(ramp) and ramp > 0):
            raise ValueError(f"return_ramp must be a positive number of metres, got {ramp!r}")
        if self.combine_obstacles not in COMBINE_RULES:
            raise ValueError(f"combine_obstacles must be one of {list(COMBINE_RULES)}, got {self.combine_obstacles!r}")

    @classmethod
    def off(cls) -> PostProcessing:
        return cls(zero_x=False, fade_past_obstacle=False, drop_beyond_goal=False, finite_only=False, far_gate=False,
                   return_past_obstacle=False)

    @classmethod
    def paper(cls) -> PostProcessing:
        """The paper's steps, without the return pull (its far gate and finite guard leave the authors'
        reference numbers as they are): what ``reactive-dmp reproduce`` unrolls with."""
        return cls(return_past_obstacle=False)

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

    def return_weight(self, p_x: NDArray[np.float64], x_max: Sequence[NDArray[np.float64]],
                      x_min: Sequence[NDArray[np.float64]], goal_x: NDArray[np.float64]) -> NDArray[np.float64]:
        """The share (B,) of the return pull at local x positions ``p_x`` (B,): 0 before the last of the
        obstacles (each ``x_max`` / ``x_min`` (B,) its points' largest / smallest x), 1 from
        ``return_ramp`` past it on; an obstacle the post-processing drops (beyond the goal) does not count.
        Zero without obstacles or with the step off."""
        p_x = np.asarray(p_x, dtype=float)
        if not self.return_past_obstacle or not len(x_max):
            return np.zeros_like(p_x)
        past = np.full_like(p_x, np.inf)
        for hi, lo in zip(x_max, x_min, strict=True):
            counted = ~(np.asarray(goal_x) < lo) if self.drop_beyond_goal else np.ones_like(p_x, dtype=bool)
            past = np.where(counted, np.minimum(past, p_x - hi), past)
        u = np.clip(np.where(np.isfinite(past), past, -1.0) / self.return_ramp, 0.0, 1.0)
        return u * u * (3.0 - 2.0 * u)

    def return_term(self, p: NDArray[np.float64], deviation: NDArray[np.float64], deviation_z: NDArray[np.float64],
                    obstacles: Sequence[ObstacleBatch], goal_x: NDArray[np.float64], tau_r: NDArray[np.float64],
                    time_left: NDArray[np.float64], alpha_z: float, beta_z: float, dt: float) -> NDArray[np.float64]:
        """The return pull (B, 3) to add to the combined term at positions ``p`` (B, 3), local frame:
        :meth:`return_weight` of the ``obstacles`` times :meth:`return_pull` (the numpy paths' one call)."""
        w = self.return_weight(p[:, 0], [o.x_max for o in obstacles], [o.x_min for o in obstacles], goal_x)
        return self.return_pull(w, deviation, deviation_z, tau_r, time_left, alpha_z, beta_z, dt)

    def return_pull(self, weight: NDArray[np.float64], deviation: NDArray[np.float64],
                    deviation_z: NDArray[np.float64], tau_r: NDArray[np.float64], time_left: NDArray[np.float64],
                    alpha_z: float, beta_z: float, dt: float) -> NDArray[np.float64]:
        """The return term (B, 3), local frame (x component zero), for deviations from the uncoupled
        unroll in position ``deviation`` and scaled velocity ``deviation_z`` (B, 3), ``time_left`` (B,)
        s before the movement's end T.

        The speed-up s is what settles the return by T: the DMP's own rate ``tau_r alpha_z / 2`` times s
        is ``RETURN_SETTLE / time_left``, at least 1 (the DMP as it is), at most ``return_speedup``, and
        capped where explicit Euler would go unstable (``tau_r * s * alpha_z * dt <= 1``). So a detour
        passed early comes back at the DMP's own pace, one passed just before the goal fast.
        """
        tau_r = np.asarray(tau_r, dtype=float)
        rate = 0.5 * tau_r * alpha_z
        s = np.minimum(np.minimum(self.return_speedup, 1.0 / (tau_r * alpha_z * dt)),
                       RETURN_SETTLE / (rate * np.maximum(np.asarray(time_left, dtype=float), 1e-9)))
        s = np.maximum(s, 1.0)[:, None]
        pull = weight[:, None] * (-(s * s - 1.0) * alpha_z * beta_z * deviation - (s - 1.0) * alpha_z * deviation_z)
        pull[:, 0] = 0.0
        return pull
