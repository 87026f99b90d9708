"""The paper's experiments on a demonstration dataset: per setting (Table I, Fig. 5), multi setting
(Table II), unseen settings (Table III), plus NMSE on the authors' real samples.

Everything is in the world frame at the boundary; unrolls start at the baseline's start and goal
(REFERENCE §8). Obstacle distance is the paper's normalised distance to the obstacle's virtual
sphere (centre = mean of its points, radius = mean distance to the centre); a hit is d_n <= 0.
"""

from __future__ import annotations

import errno
import json
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..coupling import CouplingModel, NeuralCoupling, NoCoupling, write_json_atomic
from ..demos.types import Dataset, Demonstration
from ..dmp import Primitive
from ..learning import baseline_primitive, train_from_demonstrations, training_data
from ..metrics import goal_distance, nmse, normalized_distance, virtual_sphere
from ..obstacles import Obstacle
from ..planning import PlanCheck, rollout
from ..postprocess import PostProcessing
from .far import far_markdown, run_far
from .unseen import PAPER_TABLE_III, run_unseen

SHAPES = ("sphere", "cube", "cylinder")
PAPER_TABLE_I = {  # per setting, 120 scenarios (goal max, goal mean, obstacle min, obstacle mean, hits)
    "Initial": (0.017, 0.017, -0.451, 4.992, 4), "Rai-2014": (1.218, 0.072, -0.520, 5.038, 2),
    "Neural network": (0.113, 0.016, 0.083, 5.241, 0), "Demonstrations": (0.075, 0.028, 1.409, 5.461, 0),
}
PAPER_TABLE_II = {  # shape -> (row -> (nmse train, nmse test, goal max, goal mean, obst mean, obst min, hits))
    "sphere": {"Baseline": (None, None, 0.017, 0.017, 4.739, -0.025, 1),
               "Unrolled": (0.155, 0.152, 0.152, 0.018, 5.063, 0.433, 0)},
    "cube": {"Baseline": (None, None, 0.017, 0.017, 5.722, -0.451, 1),
             "Unrolled": (0.164, 0.159, 0.145, 0.015, 5.964, 1.045, 0)},
    "cylinder": {"Baseline": (None, None, 0.017, 0.017, 4.514, -0.280, 2),
                 "Unrolled": (0.195, 0.195, 0.078, 0.014, 5.117, 0.750, 0)},
}

Progress = Callable[[str], None]


@dataclass
class ExperimentConfig:
    """What to run. The defaults are the paper's sizes."""

    seed: int = 0
    shapes: tuple[str, ...] = SHAPES
    n_settings: int = 40
    n_demos: int = 15
    n_baseline: int = 21
    train_options: dict[str, Any] = field(default_factory=dict)
    # Multi-setting sets are 40x larger and the paper reports NMSE 0.15-0.2 there, so its per-setting
    # acceptance rule (NMSE < 0.1, up to 5 restarts) would only burn restarts: one training (the
    # learning defaults thin the rows to ~25,000, see reactive_dmp.learning.auto_row_stride).
    multi_setting_options: dict[str, Any] = field(default_factory=lambda: {"restarts": 1})
    # A per-setting set trains in ~1.5 s, and a third candidate seed runs only where the first two fail
    # the closed-loop check (1 of 120 settings in the report run at cc3cc18, none at cf68d47): a cheap
    # last try there. The multi-setting models keep the learning default (2): theirs would cost ~20 s
    # each. No racing per setting: with one setting a seed either passes or not, and most first seeds
    # that fail after round 1 pass after round 2 or 3 (19 of 20 at cc3cc18, 23 of 26 at cf68d47);
    # racing would train the other seeds first. Options in ``train_options`` (the CLI's) take precedence.
    # The per-setting nets also take their LM steps from a float32 Cholesky factor (LMConfig's
    # float32_cholesky): the factorisations were ~45 % of a per-setting epoch (1.06 against 1.18 s a
    # training, alternating over 60 settings), and the report at 619c557 met every per-setting target
    # with it. Not the multi-setting models: there it saves under 10 % of an epoch, and that report's
    # draw of them hit 8 and 4 unseen spheres (cube, cylinder) against the float64 steps' 0 and 0.
    per_setting_options: dict[str, Any] = field(default_factory=lambda: {
        "candidates": 3, "race": False, "lm_config": {"float32_cholesky": True}})
    # The per-setting target (NMSE <= 0.1 on every axis, train and test): a kept net above it on an axis
    # (2 of 120 at da88c3a, y at 0.106-0.115 on test) is trained again with the next candidate seeds,
    # seed + 1000 j, one at a time, and the first that passes its closed-loop check and meets the limit
    # is kept; if none of ``per_setting_nmse_retries`` does, the first net. None: no retries.
    per_setting_nmse_limit: float | None = 0.1
    per_setting_nmse_retries: int = 4
    rai2014: bool = True
    all_shapes_model: bool = True
    # Table III once more with the plan-time clearance check (reactive_dmp.planning.checked_rollout);
    # None = the paper's rows only.
    plan_check: PlanCheck | None = field(default_factory=PlanCheck)

    def per_setting_training(self) -> dict[str, Any]:
        """The options every per-setting model trains with: ``train_options`` over the per-setting ones."""
        return {**self.per_setting_options, **self.train_options}

    def multi_setting_training(self) -> dict[str, Any]:
        """The options every multi-setting model (and the all-shapes one) trains with: ``train_options``
        over the multi-setting ones, so a CLI option reaches every model as its help says."""
        return {**self.multi_setting_options, **self.train_options}


# --- scoring ---------------------------------------------------------------------------------------


def score_unrolls(primitive: Primitive, model: CouplingModel | None, obstacle: Obstacle,
                  durations: Sequence[float], post: PostProcessing | None = None) -> dict[str, NDArray]:
    """Unroll from the baseline start to its goal, once per duration, against one obstacle.

    Returns per-unroll ``min_distance`` (normalised, virtual sphere: the paper's metric),
    ``min_clearance`` (m, to the obstacle's true surface), ``goal_distance`` (m) and the rollout's
    ``positions`` (S, N, 3), world frame.
    """
    obstacle_points = obstacle.points()
    dur = np.asarray(durations, dtype=float)
    s = dur.size
    ro = rollout(primitive, starts=np.broadcast_to(primitive.start, (s, 3)),
                 goals=np.broadcast_to(primitive.goal, (s, 3)), durations=dur,
                 obstacle_points=[obstacle_points], model=model, post=post)
    c, r = virtual_sphere(obstacle_points)
    d = normalized_distance(ro.positions, c, r)
    mask = np.arange(d.shape[1])[None, :] < ro.n_steps[:, None]
    d = np.where(mask, d, np.inf)
    clearance = np.where(mask, obstacle.signed_distance(ro.positions), np.inf)
    return {"min_distance": d.min(axis=1), "min_clearance": clearance.min(axis=1),
            "goal_distance": goal_distance(ro.final_positions(), primitive.goal),
            "positions": ro.positions, "n_steps": ro.n_steps}


def score_demos(primitive: Primitive, demos: Sequence[Demonstration]) -> dict[str, NDArray]:
    """The demonstrations' own numbers, scored like the unrolls (goal = the baseline's goal)."""
    mins, clear, goals = [], [], []
    for d in demos:
        c, r = virtual_sphere(d.obstacles[0].points())
        mins.append(normalized_distance(d.positions, c, r).min())
        clear.append(d.obstacles[0].signed_distance(d.positions).min())
        goals.append(goal_distance(d.positions[-1], primitive.goal))
    return {"min_distance": np.asarray(mins), "min_clearance": np.asarray(clear), "goal_distance": np.asarray(goals)}


def _table_row(scores: Sequence[dict[str, NDArray]]) -> dict[str, float | int]:
    """Aggregate over scenarios: goal (max, mean), obstacle (min, mean of per-scenario minima), hits."""
    goals = np.concatenate([s["goal_distance"] for s in scores])
    minima = np.array([float(np.min(s["min_distance"])) for s in scores])
    clearance = np.array([float(np.min(s["min_clearance"])) for s in scores])
    return {"goal_distance_max": float(goals.max()), "goal_distance_mean": float(goals.mean()),
            "obstacle_distance_min": float(minima.min()), "obstacle_distance_mean": float(minima.mean()),
            "hits": int(np.sum(minima <= 0.0)), "n": int(minima.size),
            "clearance_min_m": float(clearance.min()), "true_shape_hits": int(np.sum(clearance <= 0.0))}


def _training_summary(art: Any) -> dict[str, Any]:
    """How a network was trained: row stride, kept seed, each closed-loop round's check and what the
    unroll tuning did (its scores before and after, the step kept, its seconds)."""
    t = art.training
    tuning = t.get("unroll_tuning")
    return {"row_stride": t.get("data", {}).get("row_stride"), "kept_seed": t.get("kept_seed"),
            "rounds": [{k: c[k] for k in ("seed", "round", "n_failed", "clearance_min", "d_n_min", "goal_max",
                                          "raced_out") if k in c}
                       for c in t.get("closed_loop_candidates", [])],
            "unroll_tuning": None if tuning is None else {k: tuning.get(k) for k in ("score_before", "score_kept",
                                                                                     "kept_step", "seconds")}}


def _dominant_axis(targets: NDArray[np.float64], demos: Sequence[Demonstration]) -> int | None:
    """The local axis (1 = y, 2 = z) the demonstrations avoid along, or None when they make no detour."""
    detours = [float(d.meta.get("detour_m", d.meta.get("detour", 0.0)) or 0.0) for d in demos]
    if detours and max(detours) <= 0.0:
        return None
    var = targets[:, 1:].var(axis=0)
    return int(np.argmax(var)) + 1


# --- the experiments -------------------------------------------------------------------------------


def _demo_durations(demos: Sequence[Demonstration]) -> list[float]:
    return [float(d.duration) for d in demos]


def _nmse_max(art: Any) -> float:
    return float(max(*art.metrics["nmse_train"], *art.metrics["nmse_test"]))


def _per_setting_net(demos: Sequence[Demonstration], primitive: Primitive, cfg: ExperimentConfig
                     ) -> tuple[Any, list[dict[str, Any]]]:
    """One setting's NN, with ``cfg.per_setting_nmse_limit``'s retries; returns the kept artifact and
    the retries made (seed, worst NMSE over the axes, closed-loop pass, kept)."""
    options = cfg.per_setting_training()
    art = train_from_demonstrations([], demos, seed=cfg.seed, primitive=primitive, progress=False, **options)
    limit = cfg.per_setting_nmse_limit
    retries: list[dict[str, Any]] = []
    if limit is None or _nmse_max(art) <= limit:
        return art, retries
    for j in range(1, cfg.per_setting_nmse_retries + 1):
        seed = cfg.seed + 1000 * j
        other = train_from_demonstrations([], demos, seed=seed, primitive=primitive, progress=False,
                                          **{**options, "candidates": 1})
        passed = bool(other.metrics.get("closed_loop", {}).get("passed", True))  # select="first": no check
        worst = _nmse_max(other)
        ok = passed and worst <= limit
        retries.append({"seed": seed, "nmse_max": worst, "closed_loop_passed": passed, "kept": ok})
        if ok:
            return other, retries
    return art, retries


def per_setting(dataset: Dataset, primitive: Primitive, cfg: ExperimentConfig, progress: Progress | None = None
                ) -> dict[str, Any]:
    """Train NN (and Rai-2014) on each setting alone and unroll on that setting (Table I, Fig. 5)."""
    from ..training.rai2014 import fit_rai2014

    groups = {k: v for k, v in dataset.by_setting().items() if k != "baseline"}
    scenarios = []
    scores: dict[str, list] = {"Initial": [], "Rai-2014": [], "Neural network": [], "Demonstrations": []}
    for i, (setting, demos) in enumerate(groups.items()):
        t0 = time.perf_counter()
        art, retries = _per_setting_net(demos, primitive, cfg)
        t_nn = time.perf_counter() - t0
        data = training_data(primitive, demos, goal_init=cfg.train_options.get("target_goal", "unroll"),
                             end=cfg.train_options.get("target_end", "baseline"))  # the NN's targets
        obstacle = demos[0].obstacles[0]
        durations = _demo_durations(demos)
        row: dict[str, Any] = {"setting": setting, "shape": demos[0].shape,
                               "category": demos[0].meta.get("category"), "n_samples": data.n,
                               "nn": {"nmse_train": art.metrics["nmse_train"], "nmse_test": art.metrics["nmse_test"],
                                      "train_s": t_nn, "training": _training_summary(art),
                                      **({"nmse_retries": retries} if retries else {})}}
        s_init = score_unrolls(primitive, None, obstacle, durations)
        s_nn = score_unrolls(primitive, art.coupling_model(), obstacle, durations)
        s_demo = score_demos(primitive, demos)
        scores["Initial"].append(s_init)
        scores["Neural network"].append(s_nn)
        scores["Demonstrations"].append(s_demo)
        if cfg.rai2014:
            t0 = time.perf_counter()
            rai = fit_rai2014(data.p, data.v, data.obstacle_points, data.duration, data.targets,
                              test_fraction=0.2, seed=cfg.seed)
            s_rai = score_unrolls(primitive, rai, obstacle, durations)
            scores["Rai-2014"].append(s_rai)
            row["rai2014"] = {"nmse_train": list(map(float, rai.metadata["nmse_train"])),
                              "nmse_test": list(map(float, rai.metadata.get("nmse_test", [np.nan] * 3))),
                              "train_s": time.perf_counter() - t0, "min_distance": float(s_rai["min_distance"].min()),
                              "min_clearance_m": float(s_rai["min_clearance"].min()),
                              "goal_distance_max": float(s_rai["goal_distance"].max())}
        row["dominant_axis"] = _dominant_axis(data.targets, demos)
        for name, s in (("initial", s_init), ("nn", s_nn), ("demos", s_demo)):
            row.setdefault(name, {}).update(min_distance=float(s["min_distance"].min()),
                                            min_clearance_m=float(s["min_clearance"].min()),
                                            goal_distance_max=float(s["goal_distance"].max()))
        scenarios.append(row)
        if progress:
            progress(f"per-setting {i + 1}/{len(groups)}: setting {setting} ({row['shape']}) "
                     f"NN d_min {row['nn']['min_distance']:.3f} (initial {row['initial']['min_distance']:.3f}), "
                     f"{t_nn:.1f} s")
    table = {name: _table_row(s) for name, s in scores.items() if s}
    nn_times = [r["nn"]["train_s"] for r in scenarios]
    return {"table": table, "scenarios": scenarios, "nn_train_s_median": float(np.median(nn_times))}


def multi_setting(dataset: Dataset, primitive: Primitive, cfg: ExperimentConfig, progress: Progress | None = None
                  ) -> dict[str, Any]:
    """One NN per shape over all its settings; unrolled on each of them (Table II)."""
    out: dict[str, Any] = {"shapes": {}, "models": {}}
    groups = {k: v for k, v in dataset.by_setting().items() if k != "baseline"}
    for shape in cfg.shapes:
        settings = {k: v for k, v in groups.items() if v[0].shape == shape}
        if not settings:
            continue
        demos = [d for v in settings.values() for d in v]
        t0 = time.perf_counter()
        art = train_from_demonstrations([], demos, seed=cfg.seed, primitive=primitive, progress=False,
                                        name=f"multi-{shape}", **cfg.multi_setting_training())
        elapsed = time.perf_counter() - t0
        base_scores, nn_scores = [], []
        for v in settings.values():
            ob = v[0].obstacles[0]
            base_scores.append(score_unrolls(primitive, None, ob, _demo_durations(v)))
            nn_scores.append(score_unrolls(primitive, art.coupling_model(), ob, _demo_durations(v)))
        out["shapes"][shape] = {
            "Baseline": _table_row(base_scores),
            "Unrolled": {**_table_row(nn_scores), "nmse_train": art.metrics["nmse_train"],
                         "nmse_test": art.metrics["nmse_test"]},
            "train_s": elapsed, "n_settings": len(settings), "n_demos": len(demos),
            "training": _training_summary(art),
        }
        out["models"][shape] = art
        if progress:
            rows = out["shapes"][shape]
            progress(f"multi-setting {shape}: {len(settings)} settings, hits {rows['Unrolled']['hits']} "
                     f"(baseline {rows['Baseline']['hits']}), {elapsed:.1f} s")
    return out


#: Table III's extra rows: each model again with the plan-time clearance check (not the paper's).
PLAN_CHECK_SUFFIX = " + plan check"


def unseen_settings(primitive: Primitive, models: dict[str, CouplingModel], check: PlanCheck | None = None
                    ) -> dict[str, Any]:
    """The 63 unseen spheres with each model (Table III); with ``check``, every model once more with
    :func:`reactive_dmp.planning.checked_rollout` (rows named ``name + PLAN_CHECK_SUFFIX``)."""
    rows = {"Initial": run_unseen(primitive, NoCoupling()).summary()}
    for name, model in models.items():
        rows[name] = run_unseen(primitive, model).summary()
    if check is not None:
        for name, model in models.items():
            rows[name + PLAN_CHECK_SUFFIX] = run_unseen(primitive, model, check=check).summary()
    return rows


REAL_SAMPLES_SUBDIR = Path("static_obs") / "neural_nets" / "pmnn" / "unroll_test_dataset"
REAL_SAMPLES_FILES = ("subsampled_test_unroll_prim_1_X_raw_obs_avoid.txt",
                      "subsampled_test_unroll_prim_1_Ct_target_obs_avoid.txt")


def real_sample_paths(data_dir: str | Path) -> tuple[Path, Path]:
    """The (features, targets) files of the authors' 823 real samples under ``data_dir`` (the
    ``gsutanto_dmp_learn_obs_avoid`` folder); raises ValueError naming the first one that is missing."""
    base = Path(data_dir)
    paths = tuple(base / REAL_SAMPLES_SUBDIR / name for name in REAL_SAMPLES_FILES)
    for path in paths:
        if not path.is_file():
            hint = ""
            if base.name == "static_obs" or (base / "neural_nets").is_dir():
                hint = f"; pass the folder that holds static_obs/ ({base.parent}), not static_obs itself"
            raise ValueError(f"real data: {path} not found (the authors' data folder "
                             f"gsutanto_dmp_learn_obs_avoid is expected){hint}")
    return paths[0], paths[1]


def real_samples(data_dir: Path | None, cfg: ExperimentConfig) -> dict[str, Any] | None:
    """NN trained on the authors' 823 real samples (80/20) and the authors' own net on them; None without
    ``data_dir``. Raises ValueError if ``data_dir`` lacks the samples (:func:`real_sample_paths`)."""
    if data_dir is None:
        return None
    static = Path(data_dir) / "static_obs"
    x_path, y_path = real_sample_paths(data_dir)
    from ..coupling import load_authors_network
    from ..training.nn import train_coupling_network

    x, y = np.loadtxt(x_path, ndmin=2), np.loadtxt(y_path, ndmin=2)  # one row stays a (1, 17) table
    # Only the trainer's own options apply: these are bare feature/target rows, no demonstrations.
    trainer_keys = ("max_epochs", "restarts", "hidden", "algorithm", "num_threads", "nmse_threshold")
    result = train_coupling_network(x, y, seed=cfg.seed, **{k: v for k, v in cfg.train_options.items()
                                                            if k in trainer_keys})
    out = {"n": int(x.shape[0]), "ours": {"nmse_train": result.nmse_train.tolist(),
                                          "nmse_test": result.nmse_test.tolist()}}
    net_dir = static / "data_multi_demo_vicon_static" / "trained_NN_params" / "cyl_multi_settings"
    if net_dir.is_dir():
        authors = NeuralCoupling(load_authors_network(net_dir))
        out["authors_cyl_multi_settings"] = {"nmse_all": nmse(authors.predict(x), y).tolist()}
    return out


# --- reporting -------------------------------------------------------------------------------------


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None:
        return "—"
    if isinstance(v, int | np.integer):
        return str(int(v))
    return f"{float(v):.{digits}f}"


def table_i_markdown(table: dict[str, dict]) -> str:
    lines = ["| | goal max (m) | goal mean (m) | obstacle min | obstacle mean | hits | true-shape clearance min (m)"
             " | true-shape hits |", "|---|---|---|---|---|---|---|---|"]
    for name, r in table.items():
        lines.append(f"| {name} (ours) | {_fmt(r['goal_distance_max'])} | {_fmt(r['goal_distance_mean'])} | "
                     f"{_fmt(r['obstacle_distance_min'])} | {_fmt(r['obstacle_distance_mean'])} | "
                     f"{r['hits']} / {r['n']} | {_fmt(r['clearance_min_m'])} | {r['true_shape_hits']} / {r['n']} |")
        if name in PAPER_TABLE_I:
            p = PAPER_TABLE_I[name]
            lines.append(f"| {name} (paper) | {p[0]} | {p[1]} | {p[2]} | {p[3]} | {p[4]} / 120 | — | — |")
    return "\n".join(lines)


def table_ii_markdown(shapes: dict[str, dict]) -> str:
    # the true-shape columns (not the paper's): a tall cylinder's ends lie outside its virtual sphere, so a
    # path can clip one and still read as clear in the paper's measure
    lines = ["| shape | | NMSE train | NMSE test | goal max (m) | goal mean (m) | obstacle mean | obstacle min "
             "| hits | true-shape clearance min (m) | true-shape hits |", "|" + "---|" * 11]
    for shape, rows in shapes.items():
        for name in ("Baseline", "Unrolled"):
            r = rows[name]
            tr = np.mean(r["nmse_train"]) if "nmse_train" in r else None
            te = np.mean(r["nmse_test"]) if "nmse_test" in r else None
            lines.append(f"| {shape} | {name} (ours) | {_fmt(tr)} | {_fmt(te)} | {_fmt(r['goal_distance_max'])} | "
                         f"{_fmt(r['goal_distance_mean'])} | {_fmt(r['obstacle_distance_mean'])} | "
                         f"{_fmt(r['obstacle_distance_min'])} | {r['hits']} / {r['n']} | "
                         f"{_fmt(r['clearance_min_m'])} | {r['true_shape_hits']} / {r['n']} |")
            p = PAPER_TABLE_II.get(shape, {}).get(name)
            if p:
                lines.append(f"| {shape} | {name} (paper) | {_fmt(p[0])} | {_fmt(p[1])} | {p[2]} | {p[3]} | {p[4]} | "
                             f"{p[5]} | {p[6]} / 40 | — | — |")
    return "\n".join(lines)


def table_iii_markdown(rows: dict[str, dict]) -> str:
    lines = ["| | goal mean (m) | goal max (m) | obstacle mean | obstacle min | hits |", "|---|---|---|---|---|---|"]
    paper_names = {"Initial": "initial", "sphere": "sphere", "cube": "cube", "cylinder": "cylinder"}
    for name, r in rows.items():
        lines.append(f"| {name} (ours) | {_fmt(r['goal_distance_mean'])} | {_fmt(r['goal_distance_max'])} | "
                     f"{_fmt(r['obstacle_distance_mean'])} | {_fmt(r['obstacle_distance_min'])} | {r['hits']} / 63 |")
        key = paper_names.get(name)
        if key in PAPER_TABLE_III:
            p = PAPER_TABLE_III[key]
            lines.append(f"| {name} (paper) | {p['goal_distance_mean']} | {p['goal_distance_max']} | "
                         f"{p['obstacle_distance_mean']} | {p['obstacle_distance_min']} | {p['hits']} / 63 |")
    return "\n".join(lines)


def nmse_histograms(scenarios: list[dict], path: Path) -> None:
    """Fig. 5: NMSE histograms, all scenarios (mean over axes) and the dominant-axis subset."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(9, 6.5))
    bins = np.linspace(0, 1.0, 21)
    for col, key, title in ((0, "nn", "Neural network"), (1, "rai2014", "Rai et al. 2014")):
        rows = [r for r in scenarios if key in r]
        if not rows:
            axes[0, col].set_visible(False)
            axes[1, col].set_visible(False)
            continue
        for row_i, subset in ((0, rows), (1, [r for r in rows if r.get("dominant_axis")])):
            ax = axes[row_i, col]
            if row_i == 0:
                tr = [np.mean(r[key]["nmse_train"]) for r in subset]
                te = [np.mean(r[key]["nmse_test"]) for r in subset]
                label = "mean over axes, all scenarios"
            else:
                tr = [r[key]["nmse_train"][r["dominant_axis"]] for r in subset]
                te = [r[key]["nmse_test"][r["dominant_axis"]] for r in subset]
                label = f"dominant axis ({len(subset)} scenarios)"
            ax.hist(np.clip(tr, 0, 1), bins=bins, alpha=0.6, label="train")
            ax.hist(np.clip(te, 0, 1), bins=bins, alpha=0.6, label="test")
            ax.set_title(f"{title}: {label}", fontsize=9)
            ax.set_xlabel("NMSE (clipped at 1)")
            ax.set_ylabel("scenarios")
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def unroll_figure(primitive: Primitive, demos: Sequence[Demonstration], model: CouplingModel, path: Path,
                  title: str) -> None:
    """3-D plot of the baseline, the demonstrations and the coupled unroll for one setting."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    obstacle = demos[0].obstacles[0]
    pts = obstacle.points()
    T = float(np.mean(_demo_durations(demos)))
    base = score_unrolls(primitive, None, obstacle, [T])["positions"][0]
    coupled = score_unrolls(primitive, model, obstacle, [T])["positions"][0]
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    for i, d in enumerate(demos):
        ax.plot(*d.positions.T, color="0.6", lw=0.8, label="demonstrations" if i == 0 else None)
    ax.plot(*base.T, "b--", lw=1.5, label="baseline (no coupling)")
    ax.plot(*coupled.T, "r", lw=2, label="NN-coupled unroll")
    ax.scatter(*pts.T, color="k", s=6, label="obstacle points")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parent, timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def run_experiments(which: str, out_dir: str | Path, cfg: ExperimentConfig | None = None, *,
                    dataset: Dataset | None = None, real_data_dir: Path | None = None,
                    progress: Progress | None = print, command: str = "") -> dict[str, Any]:
    """Run ``which`` in {"per-setting", "multi-setting", "unseen", "all"} and write the report to ``out_dir``.

    Writes ``results.json`` (every number), ``report.md`` (the paper's tables, ours beside the
    paper's) and PNG figures. Returns the results dict. ``real_data_dir`` (the authors'
    ``gsutanto_dmp_learn_obs_avoid`` folder) adds the NMSE on their 823 real samples; a folder without
    them raises ValueError before anything runs.
    """
    if which not in ("per-setting", "multi-setting", "unseen", "all"):
        raise ValueError(f"experiment must be per-setting, multi-setting, unseen or all, got {which!r}")
    cfg = cfg or ExperimentConfig()
    if real_data_dir is not None:
        real_sample_paths(real_data_dir)  # a wrong folder fails now, not after the experiments
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, "exists and is not a directory", str(out))
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    if dataset is None:
        from ..demos.synthetic import generate_dataset

        dataset = generate_dataset(seed=cfg.seed, shapes=cfg.shapes, n_settings=cfg.n_settings,
                                   n_demos=cfg.n_demos, n_baseline=cfg.n_baseline)
    primitive = baseline_primitive(dataset.baseline())
    check = None if cfg.plan_check is None else {"gains": list(cfg.plan_check.gains), "margin": cfg.plan_check.margin}
    results: dict[str, Any] = {"config": {**cfg.__dict__, "shapes": list(cfg.shapes), "plan_check": check,
                                          # what the models trained with, after the CLI's options
                                          "per_setting_training": cfg.per_setting_training(),
                                          "multi_setting_training": cfg.multi_setting_training()},
                               "commit": _git_commit(), "command": command, "n_demos": len(dataset.demos)}
    figures: list[str] = []
    md = [f"# Experiments report\n\nCommand: `{command or 'run_experiments(' + repr(which) + ')'}`  \n"
          f"Commit: `{results['commit']}`  \nDataset: {len(dataset.demos)} demonstrations "
          f"(seed {cfg.seed}, {cfg.n_settings} settings per shape, {cfg.n_demos} demos each, "
          f"{cfg.n_baseline} baseline)\n"]
    if which in ("per-setting", "all"):
        ps = per_setting(dataset, primitive, cfg, progress)
        results["per_setting"] = ps
        nmse_histograms(ps["scenarios"], out / "fig5_nmse_histograms.png")
        figures.append("fig5_nmse_histograms.png")
        md.append("## Per setting (Table I)\n\n" + table_i_markdown(ps["table"]) +
                  f"\n\nMedian NN training time per setting: {ps['nn_train_s_median']:.2f} s\n\n"
                  "![NMSE histograms](fig5_nmse_histograms.png)\n")
    models: dict[str, CouplingModel] = {}
    if which in ("multi-setting", "unseen", "all"):
        ms = multi_setting(dataset, primitive, cfg, progress)
        models = {shape: art.coupling_model() for shape, art in ms["models"].items()}
        results["multi_setting"] = {"shapes": ms["shapes"]}
        groups = {k: v for k, v in dataset.by_setting().items() if k != "baseline"}
        for shape, model in models.items():
            setting, demos = next((k, v) for k, v in groups.items() if v[0].shape == shape)
            name = f"unroll_{shape}_setting{setting}.png"
            unroll_figure(primitive, demos, model, out / name, f"{shape} setting {setting}: multi-setting NN")
            figures.append(name)
        if which != "unseen":
            md.append("## Multi setting (Table II)\n\n" + table_ii_markdown(ms["shapes"]) + "\n\n" +
                      "\n".join(f"![{f}]({f})" for f in figures if f.startswith("unroll_")) + "\n")
    if which in ("unseen", "all"):
        if cfg.all_shapes_model and len(cfg.shapes) > 1:
            groups = {k: v for k, v in dataset.by_setting().items() if k != "baseline"}
            demos = [d for v in groups.values() for d in v]
            art = train_from_demonstrations([], demos, seed=cfg.seed, primitive=primitive, progress=False,
                                            name="multi-all", **cfg.multi_setting_training())
            models["all shapes"] = art.coupling_model()
        un = unseen_settings(primitive, models, cfg.plan_check)
        results["unseen"] = un
        checked = ""
        if cfg.plan_check is not None:
            pc = cfg.plan_check
            checked = (f" Rows marked \"{PLAN_CHECK_SUFFIX.strip()}\" are not the paper's: each plan is "
                       f"unrolled first and, where it comes within d_n = {pc.margin:g} of the sphere, again "
                       f"with the coupling term scaled by {', '.join(f'{g:g}' for g in pc.gains[1:])} in turn "
                       "(the first that passes, else the clearest; `reactive_dmp.planning.checked_rollout`).")
        md.append("## Unseen settings (Table III)\n\n63 spheres (r = 5 cm) around the baseline path, each shape's "
                  "multi-setting model (and one trained on all shapes)." + checked + "\n\n" + table_iii_markdown(un)
                  + "\n")
        far = {name: run_far(primitive, model) for name, model in models.items()}
        results["far_obstacles"] = far
        md.append("## Far obstacles (not in the paper)\n\nSpheres (r = 5 cm) whose surface lies 0.15-2 m from the "
                  "start-goal segment, 24 per distance (8 directions at a quarter, half and three quarters of the "
                  "way): the largest deviation of each plan from the uncoupled path, median / max over the 24, in "
                  "cm, with the post-processing's `far_gate` (no coupling beyond the network's training range; "
                  "on by default) and without (`reactive_dmp.experiments.far`).\n\n" + far_markdown(far) + "\n")
    real = real_samples(real_data_dir, cfg)
    if real is not None:
        results["real_samples"] = real
        md.append("## The authors' 823 real samples\n\n"
                  f"Our NN trained on them (80/20): NMSE train {np.round(real['ours']['nmse_train'], 3).tolist()}, "
                  f"test {np.round(real['ours']['nmse_test'], 3).tolist()} (x, y, z).  \n" +
                  (f"The authors' `cyl_multi_settings` net on all of them: NMSE "
                   f"{np.round(real['authors_cyl_multi_settings']['nmse_all'], 3).tolist()}.\n"
                   if "authors_cyl_multi_settings" in real else ""))
    results["elapsed_s"] = time.perf_counter() - t_start
    md.append(f"\nTotal time: {results['elapsed_s']:.0f} s\n")
    write_json_atomic(out / "results.json", json.loads(json.dumps(results, default=_jsonable)))
    (out / "report.md").write_text("\n".join(md))
    return results


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return str(o)
