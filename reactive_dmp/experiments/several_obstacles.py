"""Several obstacles at once (not in the paper): how ``PostProcessing.combine_obstacles`` rules compare.

The paper's scenes hold one obstacle each, and so do the demonstrations the nets learn from. With
several, each obstacle's term is computed on its own and the terms are combined. This study places
spheres of radius 5 cm (and a box beside a cylinder) around the primitive's start-goal segment in
seven families of seeded random scenes:

* ``chain2``, ``chain3``, ``chain4``: 2-4 spheres near the middle of the path, each centre 3-10 cm
  from the previous one (they touch or overlap);
* ``straddle``: two spheres either side of the path, centres 3-5.5 cm from it (they overlap on it, or
  leave at most 1 cm between them);
* ``gap``: two spheres either side of the path, centres 11-16 cm from it (a passable gap);
* ``sequential``: two spheres on or near the path, one after the other;
* ``box+cylinder``: a 10 cm cube with a cylinder whose centre is within 8 cm of the cube's along each
  axis.

For each rule it reports hits (a plan that reaches an obstacle's true surface), the smallest and
the median clearance, and the median and largest distance from the goal at the end.

``python -m reactive_dmp.experiments.several_obstacles --model models/default.json``
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..coupling import CouplingModel
from ..dmp import Primitive
from ..frames import local_axes
from ..obstacles import Box, Cylinder, Obstacle, Sphere
from ..planning import PlanCheck, checked_rollout, rollout
from ..postprocess import COMBINE_RULES, PostProcessing

FAMILIES = ("chain2", "chain3", "chain4", "straddle", "gap", "sequential", "box+cylinder")
RADIUS = 0.05


def _unit(rng: np.random.Generator) -> NDArray[np.float64]:
    d = rng.normal(size=3)
    return d / np.linalg.norm(d)


def family_scenes(primitive: Primitive, family: str, n: int, seed: int = 0) -> list[list[Obstacle]]:
    """``n`` scenes of ``family`` (module docstring) around ``primitive``'s start-goal segment; each scene
    of a family holds the same number of obstacles of the same kinds, in the same order."""
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {list(FAMILIES)}, got {family!r}")
    rng = np.random.default_rng([seed, FAMILIES.index(family)])
    start, goal = np.asarray(primitive.start, dtype=float), np.asarray(primitive.goal, dtype=float)
    axes = local_axes(start, goal, "reference")
    length = float(np.linalg.norm(goal - start))

    def at(along: float, across_y: float = 0.0, across_z: float = 0.0) -> NDArray[np.float64]:
        return start + along * length * axes[:, 0] + across_y * axes[:, 1] + across_z * axes[:, 2]

    scenes: list[list[Obstacle]] = []
    for k in range(n):
        if family.startswith("chain"):
            centres = [at(rng.uniform(0.2, 0.8), rng.uniform(-0.06, 0.06), rng.uniform(-0.06, 0.06))]
            for _ in range(int(family[-1]) - 1):
                centres.append(centres[-1] + _unit(rng) * rng.uniform(0.03, 0.1))
            scenes.append([Sphere(position=c, radius=RADIUS) for c in centres])
        elif family in ("straddle", "gap"):
            centre = at(rng.uniform(0.3, 0.7), 0.0, rng.uniform(-0.01, 0.01))
            across = axes[:, 1] if k % 2 == 0 else axes[:, 2]
            half = rng.uniform(0.03, 0.055) if family == "straddle" else rng.uniform(0.11, 0.16)
            scenes.append([Sphere(position=centre + s * half * across, radius=RADIUS) for s in (1.0, -1.0)])
        elif family == "sequential":
            first = rng.uniform(0.2, 0.45)
            scenes.append([Sphere(position=at(f) + rng.uniform(-0.03, 0.03, 3), radius=RADIUS)
                           for f in (first, first + rng.uniform(0.2, 0.35))])
        else:
            box = Box(position=at(0.5) + rng.uniform(-0.05, 0.05, 3), size=(0.1, 0.1, 0.1))
            scenes.append([box, Cylinder(position=box.position + rng.uniform(-0.08, 0.08, 3), radius=0.04,
                                         height=0.2)])
    return scenes


def run_rules(primitive: Primitive, model: CouplingModel, *, n: int = 30, seed: int = 0,
              post: PostProcessing | None = None, rules: tuple[str, ...] = COMBINE_RULES,
              check: PlanCheck | None = None) -> dict[str, Any]:
    """Per rule and family: hits, clearance (min, median; m, to the true surfaces), goal distance
    (median, max; m), over ``n`` scenes (all of a family in one batched rollout). With ``check`` the
    plans are :func:`~reactive_dmp.planning.checked_rollout`'s, as ``POST /plan`` with ``plan_check``."""
    post = post or PostProcessing()
    out: dict[str, Any] = {}
    for family in FAMILIES:
        scenes = family_scenes(primitive, family, n, seed)
        points = [np.stack([scene[j].points() for scene in scenes]) for j in range(len(scenes[0]))]
        for rule in rules:
            kw = {"starts": np.broadcast_to(primitive.start, (n, 3)), "obstacle_points": points, "model": model,
                  "post": replace(post, combine_obstacles=rule)}
            ro = rollout(primitive, **kw) if check is None else checked_rollout(primitive, check=check, **kw).rollout
            clearance = np.array([min(float(ob.signed_distance(ro.positions[i, :ro.n_steps[i]]).min())
                                      for ob in scene) for i, scene in enumerate(scenes)])
            goal = np.linalg.norm(ro.final_positions() - np.asarray(primitive.goal), axis=1)
            out.setdefault(rule, {})[family] = {
                "hits": int(np.sum(clearance <= 0.0)), "n": n, "clearance_min": float(clearance.min()),
                "clearance_median": float(np.median(clearance)), "goal_median": float(np.median(goal)),
                "goal_max": float(goal.max())}
    return out


def rules_markdown(results: dict[str, Any], name: str = "model") -> str:
    """One row per family and rule: hits, clearance min / median (cm), goal median / max (cm)."""
    lines = ["| model | family | rule | hits | clearance min / median (cm) | goal median / max (cm) |",
             "|---|---|---|---|---|---|"]
    for family in FAMILIES:
        for rule, per_family in results.items():
            r = per_family[family]
            lines.append(f"| {name} | {family} | {rule} | {r['hits']} / {r['n']} | "
                         f"{100 * r['clearance_min']:.1f} / {100 * r['clearance_median']:.1f} | "
                         f"{100 * r['goal_median']:.1f} / {100 * r['goal_max']:.1f} |")
    for rule, per_family in results.items():
        rows = per_family.values()
        lines.append(f"| {name} | all | {rule} | {sum(r['hits'] for r in rows)} / {sum(r['n'] for r in rows)} | "
                     f"{100 * min(r['clearance_min'] for r in rows):.1f} / - | "
                     f"- / {100 * max(r['goal_max'] for r in rows):.1f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    from ..artifacts import ModelArtifact

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", action="append", required=True, help="a model artifact (JSON); repeat for more")
    ap.add_argument("--scenes", type=int, default=30, help="scenes per family")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plan-check", action="store_true", help="plan with the plan check's defaults (POST /plan's)")
    a = ap.parse_args(argv)
    if a.scenes < 1:
        ap.error("--scenes must be at least 1")
    for path in a.model:
        art = ModelArtifact.load(path)
        print(rules_markdown(run_rules(art.primitive, art.coupling_model(), n=a.scenes, seed=a.seed,
                                       post=art.post_processing, check=PlanCheck() if a.plan_check else None),
                             name=art.name + (" (plan check)" if a.plan_check else "")), flush=True)


if __name__ == "__main__":
    main()
