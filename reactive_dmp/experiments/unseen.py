"""The unseen-settings experiment (paper Table III; REFERENCE §8).

63 spheres of radius 5 cm on a grid around the primitive's straight path (world axes, as the
reference, for a reach along a world axis; else the reach's own frame); each is
unrolled with the primitive's own start, goal and duration, and scored by the normalised distance to
the true sphere and the final distance to the goal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..coupling import CouplingModel
from ..dmp import Primitive
from ..metrics import goal_distance, normalized_distance, summarize
from ..obstacles import reference_sphere_points
from ..planning import PlanCheck, Rollout, checked_rollout, rollout
from ..postprocess import PostProcessing

SPHERE_RADIUS = 0.05  # m
LATERAL_OFFSETS = (-0.025, 0.0, 0.025)  # m, around the start-goal midpoint in world y and z
N_ALONG = 7

# Paper, Table III. Its two goal columns are labelled (max, mean) but read (mean, max) (REFERENCE §8).
def _row(goal_mean: float, goal_max: float, obst_mean: float, obst_min: float, hits: int) -> dict:
    return {"goal_distance_mean": goal_mean, "goal_distance_max": goal_max,
            "obstacle_distance_mean": obst_mean, "obstacle_distance_min": obst_min, "hits": hits, "n": 63}


PAPER_TABLE_III = {
    "initial": _row(0.017, 0.017, 0.095, -0.918, 35),
    "sphere": _row(0.011, 0.034, 0.933, -0.918, 2),
    "cube": _row(0.021, 0.119, 2.235, 1.172, 0),
    "cylinder": _row(0.033, 0.120, 1.704, -0.103, 1),
}


#: deg; a reach this close to a world axis gets the reference's world-axis grid (the authors' is 3.2 deg
#: off world x), any other the same grid in its own start-goal frame
AXIS_ALIGNED_DEG = 10.0


def unseen_sphere_centers(start: NDArray[np.float64], goal: NDArray[np.float64]) -> NDArray[np.float64]:
    """(63, 3) sphere centres, world frame, in the reference order ``iy + 3*ix + 21*iz``.

    REFERENCE §8 lays the grid along world x, the axis the authors' reach runs along: 7 steps from the
    start to the goal with both ends pushed out by one step, and the start-goal midpoint +-2.5 cm in
    world y and z. For a reach within :data:`AXIS_ALIGNED_DEG` of a world axis, "x" is that axis and
    "y", "z" the other two in order (for the authors' primitive: the reference grid itself). A reach
    oblique to every axis gets the same grid in its local frame (x from start to goal, y and z across
    it): on a world-axis grid most of its spheres would lie off the path.
    """
    start, goal = np.asarray(start, dtype=float), np.asarray(goal, dtype=float)
    reach = goal - start
    along = int(np.argmax(np.abs(reach)))
    lateral = [k for k in range(3) if k != along]
    aligned = np.degrees(np.arccos(min(1.0, abs(reach[along]) / float(np.linalg.norm(reach))))) <= AXIS_ALIGNED_DEG
    if aligned:
        lo, hi, mid = start[along], goal[along], 0.5 * (start + goal)
        y0, z0 = mid[lateral[0]], mid[lateral[1]]
    else:
        lo, hi, y0, z0 = 0.0, float(np.linalg.norm(reach)), 0.0, 0.0
    xs = np.linspace(lo, hi, N_ALONG)
    spacing = xs[1] - xs[0]
    xs[0] -= spacing
    xs[-1] += spacing
    ys = y0 + np.asarray(LATERAL_OFFSETS)
    zs = z0 + np.asarray(LATERAL_OFFSETS)
    grid = np.array([(xs[ix], ys[iy], zs[iz]) for iz in range(3) for ix in range(N_ALONG) for iy in range(3)])
    if not aligned:
        from ..frames import LocalFrame

        return LocalFrame.from_start_goal(start, goal, "reference").points_to_world(grid)
    centers = np.empty_like(grid)
    centers[:, along], centers[:, lateral[0]], centers[:, lateral[1]] = grid[:, 0], grid[:, 1], grid[:, 2]
    return centers


@dataclass
class UnseenResult:
    centers: NDArray[np.float64]
    min_distance: NDArray[np.float64]
    min_step: NDArray[np.int64]
    goal_distance: NDArray[np.float64]
    rollout: Rollout
    gains: NDArray[np.float64] | None = None  # with a plan check: each scene's coupling gain

    @property
    def hits(self) -> NDArray[np.bool_]:
        return self.min_distance <= 0.0

    def summary(self) -> dict[str, float | int]:
        out = summarize(self.min_distance, self.goal_distance)
        if self.gains is not None:  # how many plans the check changed
            out["scaled_plans"] = int(np.sum(self.gains != 1.0))
        return out

    def to_json_dict(self) -> dict:
        return {
            "summary": self.summary(),
            "settings": [
                {"index": i + 1, "center": c.tolist(), "min_distance": float(d), "min_step": int(k),
                 "goal_distance": float(g), "hit": bool(d <= 0.0),
                 **({} if self.gains is None else {"coupling_gain": float(self.gains[i])})}
                for i, (c, d, k, g) in enumerate(
                    zip(self.centers, self.min_distance, self.min_step, self.goal_distance, strict=True))
            ],
        }


def run_unseen(primitive: Primitive, model: CouplingModel | None = None, *,
               post: PostProcessing | None = None, check: PlanCheck | None = None) -> UnseenResult:
    """Unroll the primitive against the 63 unseen spheres (batched) and score each; with ``check``,
    each plan goes through :func:`reactive_dmp.planning.checked_rollout` first."""
    centers = unseen_sphere_centers(primitive.start, primitive.goal)
    points = np.stack([reference_sphere_points(c, SPHERE_RADIUS) for c in centers])
    kw = {"obstacle_points": [points], "model": model, "post": post,
          "starts": np.broadcast_to(primitive.start, centers.shape),
          "goals": np.broadcast_to(primitive.goal, centers.shape)}
    gains = None
    if check is None:
        ro = rollout(primitive, **kw)
    else:
        checked = checked_rollout(primitive, check=check, **kw)
        ro, gains = checked.rollout, checked.gains
    d = normalized_distance(ro.positions, centers[:, None, :], SPHERE_RADIUS)
    return UnseenResult(centers=centers, min_distance=d.min(axis=1), min_step=d.argmin(axis=1),
                        goal_distance=goal_distance(ro.final_positions(), primitive.goal), rollout=ro, gains=gains)
