"""Benchmark: coupling-network training (LM) on a per-setting-size dataset and a Rai-2014 ARD fit.

Prints hardware and versions, then median (and min) wall times:

1. one LM training (one restart, full ``trainlm`` schedule) on ~7400 rows: the authors' 823 real
   samples repeated 9x with 1% noise (a per-setting dataset is ~15 demos x ~500 samples), with the
   Kronecker-factored ``J^T J`` (default: float32 products), with float32 Cholesky factors, the
   products in float64 and the explicit Jacobian (the two "before" paths);
2. the per-epoch cost pieces: ``J^T J`` kron vs explicit, Jacobian via ``torch.func.vmap(jacrev)``,
   one ``scipy.optimize.least_squares(method="lm")`` iteration (why LM is hand-written); and, in
   child processes side by side, the normal equations of a 30,000-row fit set with glibc's default
   malloc and with the freed memory retained (``reactive_dmp._memory``, what ``train_lm`` sets);
3. one Rai-2014 fit (features + pruning + ARD per axis) on 7500 synthetic states;
4. end to end, as ``reactive-dmp experiment`` trains (``reactive_dmp.learning.train_from_demonstrations``
   with the harness's options, synthetic demonstrations): one per-setting model (15 demos of one
   sphere setting; median over settings) and one multi-setting model per shape (all 40 settings);
   targets <= 2 s and <= 60 s (issue 3, the slowest shape). The per-setting figure is the median over
   three settings of each of the 7 categories (21); each setting is trained twice, side by side: as the
   experiment trains (float32 Cholesky factors in the LM) and with float64 factors (``*_chol64_*``).
   Each multi-setting model is timed twice, side by side:
   without the unroll tuning (``unroll_tuning=False``, ``*_untuned_s``, as before it) and with it (the
   default). (Raced candidate seeds were compared with sequential ones the same way at 302123c: 45-51 s
   against 65-70 s.)

Run: ``python bench/bench_training.py [--repeats 5]``, or through the suite (``python -m bench --only
training``: :func:`run` returns the figures, :data:`TARGETS` the goals). Timings on a shared 2-core VM
vary a lot; compare numbers from the same run.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import scipy
import sklearn
import torch

from reactive_dmp.training import LMConfig, TrainingResult, fit_rai2014, train_coupling_network
from reactive_dmp.training._mlp import Layout, gauss_newton, init_theta, jacobian_into

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "gsutanto_dmp_learn_obs_avoid" / "static_obs"
UNROLL = DATA / "neural_nets" / "pmnn" / "unroll_test_dataset"


#: Issue 3's training targets, end to end as the experiment trains. The 7,400-row LM micro-bench has
#: none: a per-setting training fits its setting's 7,000-8,000 samples thinned by the auto row stride
#: (3: ~2,500 rows, 80 % of them in the fit set, closed-loop rows added in later rounds), so the
#: per-setting target is ``per_setting_model_median_s``'s (until 0893670 the micro-bench carried it too).
TARGETS: dict[str, tuple[str, float]] = {
    "per_setting_model_median_s": ("<=", 2.0),
    "multi_setting_model_s": ("<=", 60.0),  # the slowest shape's
}
NOTES: list[str] = []


def _times(fn, repeats: int) -> tuple[float, float, object]:
    out, ts = None, []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), min(ts), out


def _dataset() -> tuple[np.ndarray, np.ndarray]:
    X = np.loadtxt(UNROLL / "subsampled_test_unroll_prim_1_X_raw_obs_avoid.txt")
    Y = np.loadtxt(UNROLL / "subsampled_test_unroll_prim_1_Ct_target_obs_avoid.txt")
    rng = np.random.default_rng(0)
    Xb = np.concatenate([X + 0.01 * X.std(0) * rng.standard_normal(X.shape) for _ in range(9)])
    Yb = np.concatenate([Y + 0.01 * Y.std(0) * rng.standard_normal(Y.shape) for _ in range(9)])
    return Xb, Yb


def run(quick: bool = False, repeats: int = 5) -> dict[str, float]:
    """All figures (suite convention). ``quick``: one repeat, no scipy / torch.func comparison."""
    figures: dict[str, float] = {}
    reps = 1 if quick else repeats
    NOTES.clear()
    print(f"python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
          f"torch {torch.__version__}, scikit-learn {sklearn.__version__}")
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, torch threads "
          f"{torch.get_num_threads()}")

    X, Y = _dataset()
    print(f"\n1. LM training, {X.shape[0]} rows (80% fit set, trainlm 70/15/15 of it), 1 restart, seed 0")
    # kron = the default (float32 J^T J products, float64 Cholesky factors, one thread per CPU over the
    # sample chunks); kron-chol32 = with float32 factors (the per-setting experiment's); kron-1t,
    # kron-f64 and explicit are the earlier paths ("before", one thread).
    variants = {"kron": LMConfig(), "kron-chol32": LMConfig(float32_cholesky=True), "kron-1t": LMConfig(threads=1),
                "kron-f64": LMConfig(float32_jtj=False, threads=1),
                "explicit": LMConfig(jacobian="explicit", threads=1)}
    if quick:
        variants = {"kron": variants["kron"]}
    # the variants' repeats interleaved (one of each in turn), so that every variant sees the same
    # stretch of this VM's drifting speed: run one after the other, the first ran 15-35 % slower
    times: dict[str, list[float]] = {jac: [] for jac in variants}
    results: dict[str, TrainingResult] = {}
    for _ in range(reps):
        for jac, lm_cfg in variants.items():
            t0 = time.perf_counter()
            results[jac] = train_coupling_network(X, Y, seed=0, restarts=1, lm_config=lm_cfg)
            times[jac].append(time.perf_counter() - t0)
    for jac, r in results.items():
        med, mn = statistics.median(times[jac]), min(times[jac])
        print(f"   jacobian={jac:8s}: median {med:.2f} s, min {mn:.2f} s; {r.epochs} epochs ({r.stop_reason}), "
              f"{med / max(r.epochs, 1) * 1e3:.0f} ms/epoch; NMSE train {np.round(r.nmse_train, 3)} "
              f"test {np.round(r.nmse_test, 3)}")
        figures[f"lm_train_7400rows_{jac}_median_s" if jac != "kron" else "lm_train_7400rows_median_s"] = med
        figures[f"lm_epoch_7400rows_{jac}_ms"] = med / max(r.epochs, 1) * 1e3
        NOTES.append(f"LM ({jac}) on {X.shape[0]} rows: {r.epochs} epochs, stop {r.stop_reason}")

    layout = Layout((17, 20, 10, 3))
    rng = np.random.default_rng(0)
    theta = init_theta(layout, rng)
    n = int(X.shape[0] * 0.8 * 0.7)
    xs, ys = rng.uniform(-1, 1, (n, 17)), rng.uniform(-1, 1, (n, 3))
    jbuf = np.empty((n, 3, layout.n_params))
    print(f"\n2. per-epoch pieces, {n} training rows, {layout.n_params} parameters")
    cache: dict = {}
    for label, kw in (("", {}), ("_cached", {"cache": cache})):  # the LM keeps a cache across its epochs
        med, mn, _ = _times(lambda kw=kw: gauss_newton(layout, theta, xs, ys, single=True, **kw), 3 * reps)
        name = "J^T J kron, float32 products" + (", epoch cache" if label else "") + ":"
        print(f"   {name:35s} median {med * 1e3:.1f} ms, min {mn * 1e3:.1f} ms")
        figures[f"jtj_kron{label}_ms"] = med * 1e3
    med, mn, _ = _times(lambda: gauss_newton(layout, theta, xs, ys), 3 * reps)
    print(f"   J^T J kron, float64:               median {med * 1e3:.1f} ms, min {mn * 1e3:.1f} ms")
    figures["jtj_kron_f64_ms"] = med * 1e3

    def explicit():
        jacobian_into(layout, theta, xs, jbuf)
        j2 = jbuf.reshape(-1, layout.n_params)
        return j2.T @ j2

    med, mn, _ = _times(explicit, 3 * reps)
    print(f"   explicit J + J^T J (syrk):         median {med * 1e3:.1f} ms, min {mn * 1e3:.1f} ms")
    figures["jtj_explicit_ms"] = med * 1e3
    med, mn, _ = _times(lambda: jacobian_into(layout, theta, xs, jbuf), 3 * reps)
    print(f"   explicit analytic J only:          median {med * 1e3:.1f} ms, min {mn * 1e3:.1f} ms")

    if not quick:
        _comparisons(layout, theta, xs, ys, jbuf, reps)
        _retained_memory(figures)
        _block_groups(figures)
        _float64_step(figures)
    _rai(figures, reps)
    _end_to_end(figures, quick)
    return figures


def _end_to_end(figures: dict[str, float], quick: bool) -> None:
    from reactive_dmp.demos.synthetic import generate_baseline, generate_setting
    from reactive_dmp.experiments.paper import ExperimentConfig
    from reactive_dmp.learning import baseline_primitive, train_from_demonstrations
    from reactive_dmp.training import TrainingCancelled

    cfg = ExperimentConfig()
    # 21 = three settings of each category (on path, beside, above, below, near start, near goal, far):
    # how many closed-loop rounds a setting needs (1-6 trainings) is a draw of its net, so 7 settings
    # gave medians that swapped the two variants below (2.40 against 2.20 s at 27cea3b, while over
    # 60 settings alternating they took 1.69 against 1.98 s, in 131 against 139 trainings).
    n_per, n_multi, n_demos = (2, 4, 5) if quick else (21, cfg.n_settings, cfg.n_demos)
    print(f"\n4. end to end (train_from_demonstrations, the experiment harness's options): per-setting models on "
          f"{n_per} sphere settings x {n_demos} demos; one multi-setting model per shape on {n_multi} settings; each "
          f"stopped at {PER_SETTING_CAP_S:g} s / {MULTI_SETTING_CAP_S:g} s (then reported as that, a lower bound)")
    prim = baseline_primitive(generate_baseline(cfg.seed, cfg.n_baseline))

    def timed(demos: list, cap: float, options: dict) -> tuple[float, int]:
        """Seconds, and the trainings run (closed-loop rounds over every candidate seed)."""
        t0 = time.perf_counter()
        try:
            art = train_from_demonstrations([], demos, primitive=prim, seed=cfg.seed, progress=False,
                                            cancel=lambda: time.perf_counter() - t0 > cap, **options)
        except TrainingCancelled:
            NOTES.append(f"a training of {len(demos)} demos was stopped at its {cap:g} s cap")
            return cap, 0
        return time.perf_counter() - t0, max(1, len(art.training.get("closed_loop_candidates", [])))

    # side by side, setting by setting: as the experiment trains (float32 Cholesky factors) and with
    # float64 factors (the default LMConfig; before 619c557 the only path)
    per_setting = {"": cfg.per_setting_training(),
                   "_chol64": {**cfg.per_setting_training(), "lm_config": {"float32_cholesky": False}}}
    times: dict[str, list[float]] = {label: [] for label in per_setting}
    trainings = dict.fromkeys(per_setting, 0)
    for k in range(n_per):
        demos = generate_setting("sphere", k, cfg.seed, n_demos)
        for label, options in per_setting.items():
            seconds, n_trained = timed(demos, PER_SETTING_CAP_S, options)
            times[label].append(seconds)
            trainings[label] += n_trained
    for label, ts in times.items():
        figures[f"per_setting_model{label}_median_s"] = float(np.median(ts))
        figures[f"per_setting_model{label}_max_s"] = float(np.max(ts))
        name = "per setting" + (" (float64 Cholesky)" if label else "")
        figures[f"per_setting_model{label}_trainings"] = float(trainings[label])
        # per training: the comparison that does not hang on how many rounds each variant's nets drew
        each = figures[f"per_setting_model{label}_s_per_training"] = sum(ts) / max(1, trainings[label])
        print(f"   {name}: median {np.median(ts):.2f} s, max {np.max(ts):.2f} s, {sum(ts):.1f} s in all, "
              f"{trainings[label]} trainings over {len(ts)} settings ({each:.2f} s each)")
    slowest = 0.0  # the target's figure: the slowest shape's model, on the default path
    for shape in ("sphere",) if quick else ("sphere", "cube", "cylinder"):
        demos = [d for k in range(n_multi) for d in generate_setting(shape, k, cfg.seed, n_demos)]
        # side by side: without the unroll tuning (as before it) and with it (the default)
        for label, tuning in (("untuned", False), ("", True)):
            t, _ = timed(demos, MULTI_SETTING_CAP_S, {**cfg.multi_setting_training(), "unroll_tuning": tuning})
            key = f"multi_setting_{shape}_{label}_s" if label else f"multi_setting_{shape}_s"
            figures[key] = t
            slowest = slowest if label else max(slowest, t)
            print(f"   multi setting, {shape} ({len(demos)} demos){' (' + label + ')' if label else ''}: {t:.1f} s")
    figures["multi_setting_model_s"] = slowest

PER_SETTING_CAP_S = 60.0
MULTI_SETTING_CAP_S = 180.0


def _comparisons(layout: Layout, theta: np.ndarray, xs: np.ndarray, ys: np.ndarray, jbuf: np.ndarray,
                 reps: int) -> None:
    ws, _ = layout.unpack(theta)
    tw = [torch.tensor(w) for w in ws]

    def net(flat: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        a, pos = x, 0
        for i, w in enumerate(tw):
            o, k = w.shape
            blk = flat[pos:pos + o * (k + 1)].reshape(o, k + 1)
            pos += o * (k + 1)
            a = a @ blk[:, :k].T + blk[:, k]
            a = torch.relu(a) if i < len(tw) - 1 else torch.tanh(a)
        return a

    tflat = torch.from_numpy(theta.copy())
    txs = torch.from_numpy(xs)
    jfn = torch.func.vmap(torch.func.jacrev(net), in_dims=(None, 0))
    med, mn, _ = _times(lambda: jfn(tflat, txs), reps)
    print(f"   torch.func vmap(jacrev) J only:    median {med * 1e3:.1f} ms, min {mn * 1e3:.1f} ms")

    from scipy.optimize import least_squares

    from reactive_dmp.training._mlp import forward

    def resid(th: np.ndarray) -> np.ndarray:
        return (forward(layout, th, xs) - ys).ravel()

    def jac(th: np.ndarray) -> np.ndarray:
        jacobian_into(layout, th, xs, jbuf)
        return jbuf.reshape(-1, layout.n_params)

    t = time.perf_counter()
    sol = least_squares(resid, theta, jac=jac, method="lm", max_nfev=4)
    dt = time.perf_counter() - t
    print(f"   scipy least_squares 'lm' (MINPACK): {dt / max(sol.njev, 1) * 1e3:.0f} ms per Jacobian evaluation "
          f"({sol.nfev} f-evals, {sol.njev} J-evals in {dt:.2f} s)")



#: One child process's run of the LM's normal equations as ``train_lm`` builds them (two threads over
#: 4,096-row chunks), with glibc's default malloc or with ``reactive_dmp._memory.retain_freed_memory``:
#: ``python -c NORMAL_EQUATIONS_CHILD default|retained ROWS CALLS`` prints one JSON line: ms and page faults
#: per call after two warm-up calls, and a hash of the last J^T J and J^T r (the same in both modes), or
#: ``{"unsupported": true}`` where the memory cannot be retained (not glibc).
NORMAL_EQUATIONS_CHILD = """
import hashlib, json, resource, sys, time
from concurrent.futures import ThreadPoolExecutor
import numpy as np
from reactive_dmp._memory import retain_freed_memory
from reactive_dmp.training._mlp import Layout, init_theta
from reactive_dmp.training.lm import _normal_equations
mode, rows, calls = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
if mode == "retained" and not retain_freed_memory():
    print(json.dumps({"unsupported": True}))
    sys.exit(0)
layout = Layout((17, 20, 10, 3))
rng = np.random.default_rng(0)
theta = init_theta(layout, rng)
x, y = rng.uniform(-1, 1, (rows, 17)), rng.uniform(-1, 1, (rows, 3))
caches = {}
with ThreadPoolExecutor(2) as pool:
    for _ in range(2):
        _normal_equations(layout, theta, x, y, "kron", True, pool, caches)
    f0, t0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.perf_counter()
    for _ in range(calls):
        jtj, jtr, _ = _normal_equations(layout, theta, x, y, "kron", True, pool, caches)
    ms = (time.perf_counter() - t0) / calls * 1e3
faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / calls
print(json.dumps({"ms": ms, "faults": faults, "sha256": hashlib.sha256(jtj.tobytes() + jtr.tobytes()).hexdigest()}))
"""


def normal_equations_in_child(mode: str, rows: int, calls: int) -> dict:
    """:data:`NORMAL_EQUATIONS_CHILD` in a fresh interpreter (malloc settings are per process), one BLAS thread."""
    import json
    import subprocess
    import sys

    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", NORMAL_EQUATIONS_CHILD, mode, str(rows), str(calls)],
                          capture_output=True, text=True, env=env, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def _retained_memory(figures: dict[str, float]) -> None:
    """Side by side, alternating child processes: the normal equations of 30,000 rows with glibc's
    default malloc (before) and with the freed memory retained (after)."""
    print("\n2b. normal equations, 30,000 rows, 2 threads: default malloc (before) vs retained freed memory")
    runs: dict[str, list[dict]] = {"default": [], "retained": []}
    for _ in range(3):
        for mode, out in runs.items():
            out.append(normal_equations_in_child(mode, 30000, 8))
    if any(r.get("unsupported") for r in runs["retained"]):
        print("   not glibc: the memory cannot be retained here")
        return
    for mode, out in runs.items():
        ms = statistics.median(r["ms"] for r in out)
        faults = statistics.median(r["faults"] for r in out)
        each = ", ".join(f"{r['ms']:.0f}" for r in out)
        print(f"   {mode:9s}: median {ms:.0f} ms per call ({each}), {faults:.0f} page faults per call")
        figures[f"normal_equations_30k_{mode}_ms"] = ms
        figures[f"normal_equations_30k_{mode}_faults"] = faults


def _block_groups(figures: dict[str, float]) -> None:
    """Side by side, alternating in one process: the pooled normal equations of the cube multi-setting
    model's fit sets (4-6 chunks) on two threads, with the J^T J blocks grouped for the threads by the
    cost model before (:data:`~reactive_dmp.training._mlp.FACTOR_COST` 8: the first two layers' cross
    block alone) and now. The same numbers either way (checked)."""
    from concurrent.futures import ThreadPoolExecutor

    from threadpoolctl import threadpool_limits

    import reactive_dmp.training._mlp as mlp
    from reactive_dmp.training.lm import _normal_equations

    print("\n2c. normal equations on two threads, the J^T J blocks grouped by the cost model before "
          "(FACTOR_COST 8) and now")
    now = Layout((17, 20, 10, 3))
    kept, mlp.FACTOR_COST = mlp.FACTOR_COST, 8.0
    try:
        before = Layout((17, 20, 10, 3))
        before.block_groups(2)  # cached on the layout
    finally:
        mlp.FACTOR_COST = kept
    print(f"   groups before {before.block_groups(2)}, now {now.block_groups(2)}")
    rng = np.random.default_rng(1)
    theta = init_theta(now, rng)
    with threadpool_limits(1), ThreadPoolExecutor(2) as pool:
        for rows in (13930, 17452, 24498):
            x, y = rng.uniform(-1, 1, (rows, 17)), rng.uniform(-1, 1, (rows, 3))
            caches: dict[str, dict] = {"before": {}, "now": {}}
            layouts = {"before": before, "now": now}
            out = {k: _normal_equations(lay, theta, x, y, "kron", True, pool, caches[k], 2)
                   for k, lay in layouts.items()}
            same = all(np.array_equal(a, b) for a, b in zip(out["before"], out["now"], strict=True))
            times: dict[str, list[float]] = {k: [] for k in layouts}
            for _ in range(10):
                for k, lay in layouts.items():
                    t0 = time.perf_counter()
                    _normal_equations(lay, theta, x, y, "kron", True, pool, caches[k], 2)
                    times[k].append(time.perf_counter() - t0)
            med = {k: statistics.median(v) * 1e3 for k, v in times.items()}
            print(f"   {rows} rows: before median {med['before']:.1f} ms (min {min(times['before']) * 1e3:.1f}), now "
                  f"{med['now']:.1f} ms (min {min(times['now']) * 1e3:.1f}); the same numbers: {same}")
            for k in layouts:
                figures[f"normal_equations_{rows}_groups_{k}_ms"] = med[k]


def _float64_step(figures: dict[str, float]) -> None:
    """Side by side, alternating: the LM's float64 step as before (``np.linalg.cholesky(jtj + mu * eye)``)
    and now (the system transposed, mu added in place: :class:`reactive_dmp.training.lm._Steps`), the
    same step bit for bit (checked), on a 603-parameter system, one BLAS thread."""
    import contextlib

    from scipy.linalg import solve_triangular
    from threadpoolctl import threadpool_limits

    from reactive_dmp.training.lm import _Steps

    layout = Layout((17, 20, 10, 3))
    rng = np.random.default_rng(2)
    x = rng.uniform(-1, 1, (4000, 17))
    jtj, jtr, _ = gauss_newton(layout, init_theta(layout, rng), x, np.tanh(x[:, :3] - x[:, 3:6] * x[:, 6:9]),
                               single=True)
    eye = np.eye(layout.n_params)

    def before(mu: float) -> np.ndarray:
        chol = np.linalg.cholesky(jtj + mu * eye)
        half = solve_triangular(chol, jtr, lower=True, check_finite=False)
        return solve_triangular(chol.T, half, lower=False, check_finite=False)

    steps = _Steps(jtj, jtr, False, contextlib.nullcontext)
    times: dict[str, list[float]] = {"before": [], "now": []}
    with threadpool_limits(1):
        same = all(np.array_equal(before(mu), steps(mu)) for mu in (1e-3, 1e-1, 10.0))
        for _ in range(30):
            for k, fn in (("before", before), ("now", steps)):
                t0 = time.perf_counter()
                fn(1e-2)
                times[k].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) * 1e3 for k, v in times.items()}
    print(f"\n2d. LM float64 step, {layout.n_params} parameters, one BLAS thread: before median "
          f"{med['before']:.2f} ms, now {med['now']:.2f} ms; the same step: {same}")
    for k, v in med.items():
        figures[f"lm_float64_step_{k}_ms"] = v


def _rai(figures: dict[str, float], reps: int) -> None:
    print("\n3. Rai-2014 fit (110 features, pruning to cond <= 100, ARD per axis), 7500 synthetic states")
    rng = np.random.default_rng(0)
    b = 7500
    p = np.column_stack([rng.uniform(0, 0.6, b), rng.uniform(-0.1, 0.1, b), rng.uniform(-0.1, 0.1, b)])
    v = np.column_stack([rng.uniform(0.2, 0.6, b), rng.normal(0, 0.1, b), rng.normal(0, 0.1, b)])
    az, el = rng.uniform(0, 2 * np.pi, 35), rng.uniform(-1, 1, 35)
    pts = np.array([0.3, 0.0, 0.02]) + 0.05 * np.column_stack(
        [np.sqrt(1 - el**2) * np.cos(az), np.sqrt(1 - el**2) * np.sin(az), el])
    from reactive_dmp.training import rai2014_features

    med, mn, phi = _times(lambda: rai2014_features(p, v, pts, 1.6), reps)
    print(f"   features alone: median {med:.3f} s, min {mn:.3f} s")
    figures["rai2014_features_7500_median_s"] = med
    # The features' last contraction, (kernel weights w, rotated velocities Rv) -> per-feature vectors,
    # side by side: np.einsum as it was (unoptimised) and the batched matmul it is now.
    w, rv = rng.random((1024, pts.shape[0], 110)), rng.random((1024, pts.shape[0], 3))
    before, _, a = _times(lambda: np.einsum("cpf,cpk->cfk", w, rv), reps)
    after, _, c = _times(lambda: np.matmul(w.transpose(0, 2, 1), rv), reps)
    assert np.allclose(a, c)
    print(f"   that contraction, 1024 states: einsum {before * 1e3:.1f} ms (before), matmul {after * 1e3:.1f} ms")
    figures["rai2014_contraction_einsum_ms"], figures["rai2014_contraction_matmul_ms"] = before * 1e3, after * 1e3
    y = 2.0 * phi[:, 5] - 1.5 * phi[:, 37] + 3.0 * phi[:, 104]
    fit_rai2014(p[:50], v[:50], pts, 1.6, y[:50])  # warm the sklearn import
    med, mn, m = _times(lambda: fit_rai2014(p, v, pts, 1.6, y, test_fraction=0.2), reps)
    print(f"   median {med:.2f} s, min {mn:.2f} s; NMSE test {np.round(m.metadata['nmse_test'], 4)}, "
          f"kept {m.metadata['kept']}")
    figures["rai2014_fit_7500_median_s"] = med


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    figures = run(quick=args.quick, repeats=args.repeats)
    print("\n" + "\n".join(f"{k}: {v:.4g}" for k, v in figures.items()))


if __name__ == "__main__":
    main()
