"""Closed-loop study: why a per-setting NN that fits C_t well can still hit the obstacle when unrolled.

For a sample of synthetic settings (by default the first setting of each category on_path, beside,
above, below, near_start, near_goal, for every shape: 18 settings) each *variant* below trains one
network per setting on that setting's demos and unrolls it in closed loop (the DMP's own state feeds
the features), once per demo duration, from the baseline start to its goal - as the per-setting
experiment does (:func:`reactive_dmp.learning.closed_loop_check`). Columns:

* ``hits``: settings whose unroll reaches d_n <= 0 (the paper's normalised distance to the virtual
  sphere); ``surf``: settings whose unroll touches the true surface (signed distance <= 0);
* ``clr``: the smallest true-surface clearance over the sample (m); ``clr_mean``: mean of the per-setting minima;
* ``goal``: the largest final distance to the goal (m);
* ``nmse``: mean test NMSE over y and z (median over the sample); ``t``: median training time (s).

Also an *oracle* check that the C_t targets and the unroll agree: replaying a demo's own C_t target
open loop from the demo's initial position and velocity, with the unroll's goal filter (g0 = y0), must
reproduce the demo. The reference targets (g0 chosen for continuity) do not - they leave the onset
push of a demo that starts moving to the goal filter; the ``"unroll"`` targets (the default) do
(:func:`reactive_dmp.learning.coupling_targets`). From rest it deviates by the lag the demo's
initial velocity causes.

Run: ``python -m reactive_dmp.experiments.closed_loop_study [--variants a,b] [--demos 15] [--round 0]``
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..demos.synthetic import DemonstratorConfig, generate_baseline, generate_setting, setting_templates
from ..dmp import DMPState, dmp_step, forcing_sequence, tau_reciprocal
from ..learning import as_trajectory, baseline_primitive, closed_loop_check, coupling_targets, train_from_demonstrations

CATEGORIES = ("on_path", "beside", "above", "below", "near_start", "near_goal")
SHAPES = ("sphere", "cube", "cylinder")


@dataclass
class Variant:
    """One configuration of demonstrator + training to compare."""

    description: str
    demonstrator: dict[str, Any] = field(default_factory=dict)
    train: dict[str, Any] = field(default_factory=dict)


# the trainer called once, no augmentation, the reference targets (before this study)
_OLD = {"select": "first", "augment": 0, "target_goal": "reference"}
VARIANTS: dict[str, Variant] = {
    "paper-trim15": Variant("reference preprocessing (1.5 cm trim), one LM training, paper's acceptance",
                            {"trim_threshold": 0.015}, dict(_OLD)),
    "trim2": Variant("demos trimmed at 2 mm (start near rest), one LM training",
                     {"trim_threshold": 0.002}, dict(_OLD)),
    "trim15-cl": Variant("1.5 cm trim + closed-loop selection among 5 seeds", {"trim_threshold": 0.015},
                         {"select": "closed_loop", "candidates": 5, "augment": 0}),
    "trim15-aug": Variant("1.5 cm trim + 2 input-noise copies (1 cm, 5 cm/s)", {"trim_threshold": 0.015},
                          {"select": "first", "augment": 2}),
    "trim2-aug": Variant("2 mm trim + 2 input-noise copies (1 cm, 5 cm/s)", {"trim_threshold": 0.002},
                         {"select": "first", "augment": 2}),
    "default": Variant("the defaults now: 1.5 cm trim, 2 noise copies, closed-loop selection among 3 seeds, "
                       "unroll-consistent targets"),
    "reference-targets": Variant("the defaults with the reference targets (g0 for continuity)", {},
                                 {"target_goal": "reference"}),
    "trim2-default": Variant("2 mm trim + the training defaults (2 noise copies, closed-loop selection)",
                             {"trim_threshold": 0.002}),
}


def sample_settings(shapes: tuple[str, ...] = SHAPES, rounds: tuple[int, ...] = (0,),
                    categories: tuple[str, ...] = CATEGORIES) -> list[tuple[str, int, str]]:
    """(shape, template index, category): the ``r``-th setting of each category, for each round r."""
    out = []
    for shape in shapes:
        temps = setting_templates(shape)
        for cat in categories:
            idx = [i for i, t in enumerate(temps) if t.category == cat]
            out += [(shape, idx[r], cat) for r in rounds if r < len(idx)]
    return out


def oracle_check(primitive, demos, n: int = 3, goal_init: str = "unroll") -> list[dict[str, float]]:
    """Replay each demo's C_t target (:func:`coupling_targets` with ``goal_init``) open loop with the
    unroll's goal filter (g0 = y0): from the demo's own initial position and velocity, and from rest
    at the baseline start (how the unroll starts)."""
    frame, cfg = primitive.frame, primitive.config
    out = []
    for d in demos[:n]:
        traj = as_trajectory(d)
        ct, (y, yd, _) = coupling_targets(primitive, traj, goal_init=goal_init)
        tr = float(tau_reciprocal(traj.duration))
        row = {"v0": float(np.linalg.norm(yd[0]))}
        for mode in ("demo_state", "rest"):
            st = DMPState.initial(y[:1] if mode == "demo_state" else frame.points_to_local(primitive.start)[None],
                                  frame.points_to_local(primitive.goal)[None], traj.duration)
            if mode == "demo_state":
                st.yd, st.z = yd[:1].copy(), yd[:1] / tr
            fs = forcing_sequence(cfg, primitive.weights, traj.duration, cfg.dt, y.shape[0])
            ys = np.empty_like(y)
            for i in range(y.shape[0]):
                ys[i] = st.y[0]
                dmp_step(cfg, primitive.weights, st, ct[i][None], cfg.dt, forcing=fs[i][None])
            row[f"dev_{mode}"] = float(np.abs(ys - y).max())
        out.append(row)
    return out


def evaluate_setting(primitive, demos, artifact) -> dict[str, Any]:
    """One unroll per demo duration from the baseline start to its goal (as the per-setting experiment)."""
    c = closed_loop_check(primitive, demos, artifact.coupling_model() if artifact is not None else None)
    return {"d_n": c["d_n_min"], "surface": c["clearance_min"], "goal": c["goal_max"]}


def run_variant(name: str, variant: Variant, settings, n_demos: int, seed: int = 0, verbose: bool = True
                ) -> dict[str, Any]:
    dcfg = DemonstratorConfig(**variant.demonstrator)
    base = generate_baseline(seed=seed, config=dcfg)
    prim = baseline_primitive(base)
    rows = []
    for shape, idx, cat in settings:
        demos = generate_setting(shape, idx, seed=seed, n_demos=n_demos, config=dcfg)
        t0 = time.perf_counter()
        art = train_from_demonstrations(base, demos, seed=seed, primitive=prim, num_threads=1, **variant.train)
        t_train = time.perf_counter() - t0
        ev = evaluate_setting(prim, demos, art)
        init = evaluate_setting(prim, demos, None)
        nm = float(np.mean(art.metrics["nmse_test"][1:]))
        row = {"shape": shape, "index": idx, "category": cat, **ev, "init_surface": init["surface"],
               "init_d_n": init["d_n"], "nmse_test": nm, "train_s": t_train,
               "demo_clear": float(min(d.min_clearance() for d in demos))}
        rows.append(row)
        if verbose:
            print(f"  [{name}] {shape:8s} #{idx:2d} {cat:10s} surf {ev['surface']:+.3f} d_n {ev['d_n']:+.2f} "
                  f"goal {ev['goal']:.3f} nmse {nm:.3f} (init surf {init['surface']:+.3f}, demos "
                  f"{row['demo_clear']:.3f}) {t_train:.1f}s", flush=True)
    return {"name": name, "rows": rows, **summarise(rows)}


def summarise(rows) -> dict[str, Any]:
    surf = np.array([r["surface"] for r in rows])
    return {"hits": int(np.sum(np.array([r["d_n"] for r in rows]) <= 0)), "surf_hits": int(np.sum(surf <= 0)),
            "clr_min": float(surf.min()), "clr_mean": float(surf.mean()),
            "goal_max": float(max(r["goal"] for r in rows)),
            "nmse_median": float(np.median([r["nmse_test"] for r in rows])),
            "train_s_median": float(np.median([r["train_s"] for r in rows])), "n": len(rows)}


def print_table(results) -> None:
    print(f"{'variant':14s} {'n':>3s} {'hits':>4s} {'surf':>4s} {'clr':>7s} {'clr_mean':>8s} {'goal':>6s} "
          f"{'nmse':>6s} {'t':>5s}")
    for r in results:
        print(f"{r['name']:14s} {r['n']:3d} {r['hits']:4d} {r['surf_hits']:4d} {r['clr_min']:+7.3f} "
              f"{r['clr_mean']:8.3f} {r['goal_max']:6.3f} {r['nmse_median']:6.3f} {r['train_s_median']:5.1f}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", default="paper-trim15,default",
                    help=f"comma-separated, from {sorted(VARIANTS)}")
    ap.add_argument("--demos", type=int, default=15)
    ap.add_argument("--rounds", default="0", help="which setting of each category, e.g. 0,1")
    ap.add_argument("--shapes", default=",".join(SHAPES))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--oracle", action="store_true", help="also print the open-loop replay check")
    a = ap.parse_args(argv)
    settings = sample_settings(tuple(a.shapes.split(",")), tuple(int(r) for r in a.rounds.split(",")))
    if a.oracle:
        prim = baseline_primitive(generate_baseline(seed=a.seed))
        demos = generate_setting("sphere", 0, seed=a.seed, n_demos=3)
        for goal_init in ("reference", "unroll"):
            for r in oracle_check(prim, demos, goal_init=goal_init):
                print(f"oracle, {goal_init} targets: demo v0 {r['v0']:.3f} m/s, replay from the demo's state "
                      f"max dev {r['dev_demo_state'] * 1000:.2f} mm, from rest {r['dev_rest'] * 1000:.1f} mm")
    results = []
    for name in a.variants.split(","):
        print(f"variant {name}: {VARIANTS[name].description}", flush=True)
        results.append(run_variant(name, VARIANTS[name], settings, a.demos, a.seed))
    print_table(results)


if __name__ == "__main__":
    main()
