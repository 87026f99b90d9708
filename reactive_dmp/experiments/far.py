"""Far obstacles (not in the paper): how much a sphere well away from the path bends the plan.

The demonstrator makes no detour for an obstacle far from its path, and the paper's experiments
place every obstacle on or near it, so they never show what a net does with one farther away than
its training data: it extrapolates. Here spheres of radius 5 cm lie ``gap`` (surface to the
start-goal segment) from the path, 8 directions around it at a quarter, half and three quarters of
the way; each model's plan is compared with the uncoupled one, with the post-processing's
``far_gate`` (the default) and without it.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from ..coupling import CouplingModel
from ..dmp import Primitive
from ..frames import local_axes
from ..obstacles import Sphere
from ..planning import rollout
from ..postprocess import PostProcessing

GAPS = (0.15, 0.3, 0.5, 1.0, 2.0)  # m, sphere surface to the start-goal segment
RADIUS = 0.05
N_DIRECTIONS = 8
ALONG = (0.25, 0.5, 0.75)


def far_sphere_centers(primitive: Primitive, gap: float) -> NDArray[np.float64]:
    """(24, 3) world-frame centres of the spheres ``gap`` m (surface) from the start-goal segment
    (whatever the primitive's local-frame rule)."""
    start, goal = primitive.start, primitive.goal
    axes = local_axes(start, goal, "reference")  # columns: along the segment, then two across it
    length = float(np.linalg.norm(goal - start))
    r = gap + RADIUS
    return np.array([start + f * length * axes[:, 0] + r * (np.cos(a) * axes[:, 1] + np.sin(a) * axes[:, 2])
                     for f in ALONG for a in np.linspace(0.0, 2.0 * np.pi, N_DIRECTIONS, endpoint=False)])


def run_far(primitive: Primitive, model: CouplingModel, post: PostProcessing | None = None) -> dict[str, dict]:
    """Per gap: the plans' largest deviation from the uncoupled path (m; median and max over the 24
    spheres) and the largest final distance to the goal, with ``far_gate`` on and off."""
    post = post or PostProcessing()
    bare = rollout(primitive).positions[0]
    out: dict[str, dict] = {}
    for label, pp in (("gated", replace(post, far_gate=True)), ("ungated", replace(post, far_gate=False))):
        rows = {}
        for gap in GAPS:
            centres = far_sphere_centers(primitive, gap)
            pts = np.stack([Sphere(position=c, radius=RADIUS).points() for c in centres])
            ro = rollout(primitive, starts=np.broadcast_to(primitive.start, centres.shape),
                         goals=np.broadcast_to(primitive.goal, centres.shape), obstacle_points=[pts], model=model,
                         post=pp)
            dev = np.linalg.norm(ro.positions - bare[None], axis=2).max(axis=1)
            goal = np.linalg.norm(ro.final_positions() - primitive.goal, axis=1)
            rows[f"{gap:g}"] = {"deviation_median": float(np.median(dev)), "deviation_max": float(dev.max()),
                                "goal_distance_max": float(goal.max())}
        out[label] = rows
    return out


def far_markdown(results: dict[str, dict]) -> str:
    """One row per model and gate setting: median / max deviation (cm) per gap."""
    head = "| model | far_gate | " + " | ".join(f"{g:g} m" for g in GAPS) + " |"
    lines = [head, "|" + "---|" * (len(GAPS) + 2)]
    for name, res in results.items():
        for label in ("ungated", "gated"):
            cells = [f"{100 * res[label][f'{g:g}']['deviation_median']:.1f} / "
                     f"{100 * res[label][f'{g:g}']['deviation_max']:.1f}" for g in GAPS]
            lines.append(f"| {name} | {'on' if label == 'gated' else 'off'} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
