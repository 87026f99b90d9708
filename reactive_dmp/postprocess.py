"""Safety post-processing of the coupling term (REFERENCE §6, the paper's operator P), local frame.

Three independent steps, each switchable:

1. ``zero_x``: no coupling along the local x-axis (start -> goal), so the coupling never pushes the
   movement backwards or forwards along its direction of travel.
2. ``fade_past_obstacle``: once the end effector is past the obstacle along x
   (``p_x > max_k o_k,x``), the coupling decays as ``exp(-fade_gain * (p_x - max_k o_k,x)^2)``.
3. ``drop_beyond_goal``: an obstacle entirely beyond the goal (``goal_x < min_k o_k,x``) gives no
   coupling.

A last guard, ``finite_only``, replaces non-finite outputs by zero (the control loop also stops on
them); it is not part of the paper and can be switched off.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from .features import ObstacleBatch


@dataclass(frozen=True)
class PostProcessing:
    """Which post-processing steps to apply; all on by default."""

    zero_x: bool = True
    fade_past_obstacle: bool = True
    drop_beyond_goal: bool = True
    finite_only: bool = True
    fade_gain: float = 10.0

    @classmethod
    def off(cls) -> PostProcessing:
        return cls(zero_x=False, fade_past_obstacle=False, drop_beyond_goal=False, finite_only=False)

    def to_dict(self) -> dict:
        return asdict(self)

    def fade(self, p_x: NDArray[np.float64], o_max: NDArray[np.float64] | float) -> NDArray[np.float64]:
        """The factor step 2 multiplies the coupling term by at local x positions ``p_x`` (1 before the
        obstacle's largest x ``o_max``; all ones when the step is off)."""
        p_x = np.asarray(p_x, dtype=float)
        if not self.fade_past_obstacle:
            return np.ones_like(p_x)
        past = np.maximum(p_x - o_max, 0.0)
        return np.exp(-self.fade_gain * past * past)

    def apply(self, ct: NDArray[np.float64], p: NDArray[np.float64], obstacle_points: NDArray[np.float64],
              goal: NDArray[np.float64]) -> NDArray[np.float64]:
        """Post-process coupling terms in place and return them.

        Args:
            ct: (B, 3) raw coupling terms, local frame.
            p: (B, 3) end-effector positions the terms were computed at, local frame, m.
            obstacle_points: (B, P, 3) or (P, 3) obstacle points, or an ObstacleBatch, local frame, m.
            goal: (B, 3) or (3,) goal positions, local frame, m.
        """
        if isinstance(obstacle_points, ObstacleBatch):
            o_max, o_min = obstacle_points.x_max, obstacle_points.x_min
        else:
            ox = np.asarray(obstacle_points)[..., 0]
            o_max, o_min = ox.max(axis=-1), ox.min(axis=-1)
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
