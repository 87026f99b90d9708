"""Our DMP side by side with two peer libraries: movement_primitives (DFKI) and pydmps (DeWolf).

All three run 3-D position DMPs for the same duration (T of the authors' primitive, 1.6089 s) and step
(dt = 1/300 s), with 25 basis functions, from the same start to the same goal. The peers are trained
by their own imitation APIs on our primitive's plain rollout, so they follow the same path (the
deviation is reported as ``*_path_max_dev_mm``).

Figures (all medians over repeated movements, interleaved between libraries so load drifts hit all
alike; spreads are the 25th-75th percentile over repeats):

* ``*_coupled_step_{median,p5,p95}_us``: one DMP step with obstacle coupling, per step.
  - ours: ``DMPController.step()`` with the authors' network (17 features from a 35-point sphere,
    MLP, post-processing, DMP step);
  - movement_primitives: ``DMP.step(y, yd, coupling_term=CouplingTermObstacleAvoidance3D(centre))``,
    its built-in (Hoffmann-style) point-obstacle term at the sphere centre, its default integrator
    (``rk4-cython``, which evaluates the coupling term 5 times per step); ``mp_euler_...`` is the same
    with its ``euler-cython`` integrator and ``int_dt = dt`` (one Euler step per step, like ours);
  - pydmps has no obstacle coupling: ``pydmps_handcoupled_step_us`` is its ``step(external_force=...)``
    with movement_primitives' ``obstacle_avoidance_acceleration_3d`` wired in by hand (this bench).
* ``*_plain_step_*_us``: one DMP step without coupling.
* ``*_rollout_steps_per_s`` / ``*_open_loop_steps_per_s``: open-loop rollout throughput (ours ``rollout``,
  movement_primitives ``open_loop``, pydmps ``rollout``), plain and with the obstacle coupling for one
  scene, and ours batched with coupling over 63 and 1000 scenes (steps/s counts scene-steps).
* ``ratio_*``: ours / theirs per-step cost, from the same run (target: <= 0.2, i.e. >= 5x lower than
  movement_primitives' step with its obstacle coupling).

Run alone: ``python -m bench.peers [--quick]``.
"""

from __future__ import annotations

import argparse
import gc
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from reactive_dmp.coupling import NeuralCoupling, load_authors_network
from reactive_dmp.dmp import Primitive, load_authors_primitive, n_steps
from reactive_dmp.obstacles import reference_sphere_points
from reactive_dmp.planning import DMPController, rollout

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "gsutanto_dmp_learn_obs_avoid" / "static_obs"
PRIM = DATA / "learned_prims_params" / "position" / "prim1"
NET = DATA / "data_multi_demo_vicon_static" / "trained_NN_params" / "cyl_multi_settings"
SPHERE_RADIUS = 0.05  # m

TARGETS: dict[str, tuple[str, float]] = {
    "ratio_coupled_step_ours_over_mp": ("<=", 0.2),
}

#: peer -> reason it was skipped, filled by :func:`run` (the suite reports these; nothing is faked).
SKIPPED: dict[str, str] = {}
#: free-text remarks about the last :func:`run`, shown by the suite.
NOTES: list[str] = []

StepRun = Callable[[], np.ndarray]  # one movement -> (n_steps,) seconds of each step call
BlockRun = Callable[[], tuple[float, int]]  # one rollout -> (seconds, steps)


def _quantiles(samples: np.ndarray, qs: tuple[float, ...] = (50, 25, 75)) -> list[float]:
    return [float(x) for x in np.percentile(np.asarray(samples, dtype=float), qs)]


def _interleaved(cases: dict[str, Callable[[], Any]], repeats: int, warmup: int = 1) -> dict[str, list[Any]]:
    """Run each case ``repeats`` times in round-robin order (load drifts hit all cases alike)."""
    for _ in range(warmup):
        for fn in cases.values():
            fn()
    out: dict[str, list[Any]] = {k: [] for k in cases}
    for _ in range(repeats):
        for name, fn in cases.items():
            out[name].append(fn())
    return out


def _no_gc(fn: Callable[[], Any]) -> Any:
    """Call ``fn`` with the garbage collector off, as timeit does."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        return fn()
    finally:
        if enabled:
            gc.enable()


def _timed(fn: Callable[[], int]) -> tuple[float, int]:
    """Time ``fn`` (which returns its step count) as one block."""
    def go() -> tuple[float, int]:
        t0 = time.perf_counter()
        steps = fn()
        return time.perf_counter() - t0, steps

    return _no_gc(go)


def _per_call(n: int, step: Callable[[], Any]) -> np.ndarray:
    """Call ``step`` n times, timing each call (s); the median over calls resists preemption by other load."""
    def go() -> np.ndarray:
        out = np.empty(n)
        clock = time.perf_counter
        for i in range(n):
            t0 = clock()
            step()
            out[i] = clock() - t0
        return out

    return _no_gc(go)


def _add(fig: dict[str, float], name: str, movements: list[np.ndarray]) -> None:
    """Per-call step times pooled over all movements: median, p5 and p95, us."""
    med, p5, p95 = _quantiles(np.concatenate(movements) * 1e6, (50, 5, 95))
    fig[f"{name}_median_us"] = med
    fig[f"{name}_p5_us"] = p5
    fig[f"{name}_p95_us"] = p95


def _add_rate(fig: dict[str, float], name: str, blocks: list[tuple[float, int]]) -> None:
    """Throughput over repeated rollouts: median and p25/p75 of steps/s."""
    med, p25, p75 = _quantiles(np.array([steps / seconds for seconds, steps in blocks]))
    fig[f"{name}_steps_per_s_median"] = med
    fig[f"{name}_steps_per_s_p25"] = p25
    fig[f"{name}_steps_per_s_p75"] = p75


def _max_dev_mm(ours_t: np.ndarray, ours_y: np.ndarray, t: np.ndarray, y: np.ndarray) -> float:
    """Largest distance (mm) between a peer path (t, y) and ours, ours interpolated at the peer's t."""
    t = np.clip(t, ours_t[0], ours_t[-1])
    ref = np.stack([np.interp(t, ours_t, ours_y[:, k]) for k in range(3)], axis=1)
    return float(np.max(np.linalg.norm(y - ref, axis=1)) * 1e3)


# --- ours ------------------------------------------------------------------------------------------------


def _ours_cases(prim: Primitive, net: NeuralCoupling, obstacle: np.ndarray) -> dict[str, StepRun]:
    coupled = DMPController(prim, model=net)
    coupled.set_obstacles([obstacle])
    plain = DMPController(prim)

    n = n_steps(prim.duration, prim.config.dt)

    def movement(ctl: DMPController) -> StepRun:
        def go() -> np.ndarray:
            ctl.reset()
            return _per_call(n, ctl.step)

        return go

    return {"ours_coupled_step": movement(coupled), "ours_plain_step": movement(plain)}


# --- movement_primitives ---------------------------------------------------------------------------------


def _mp_setup(prim: Primitive, t_demo: np.ndarray, y_demo: np.ndarray):  # noqa: ANN202
    from movement_primitives.dmp import DMP

    dmp = DMP(n_dims=3, execution_time=prim.duration, dt=prim.config.dt, n_weights_per_dim=prim.config.n_basis)
    dmp.imitate(t_demo, y_demo)
    dmp.configure(start_y=prim.start.copy(), goal_y=prim.goal.copy())  # the same start and goal as ours
    return dmp


def _mp_cases(dmp, centre: np.ndarray, n: int) -> dict[str, StepRun]:  # noqa: ANN001
    from movement_primitives.dmp import CouplingTermObstacleAvoidance3D

    term = CouplingTermObstacleAvoidance3D(centre)

    def movement(coupling, step_function: str, int_dt: float) -> StepRun:  # noqa: ANN001
        def go() -> np.ndarray:
            dmp.int_dt = int_dt
            dmp.reset()
            state = [dmp.start_y.copy(), dmp.start_yd.copy()]
            step = dmp.step

            def one() -> None:
                state[0], state[1] = step(state[0], state[1], coupling_term=coupling, step_function=step_function)

            out = _per_call(n, one)
            if not np.all(np.isfinite(state[0])):
                raise RuntimeError("movement_primitives produced a non-finite state")
            return out

        return go

    default_int_dt = dmp.int_dt
    return {
        "mp_coupled_step": movement(term, "rk4-cython", default_int_dt),
        "mp_plain_step": movement(None, "rk4-cython", default_int_dt),
        "mp_euler_coupled_step": movement(term, "euler-cython", dmp.dt_),
        "mp_euler_plain_step": movement(None, "euler-cython", dmp.dt_),
    }


# --- pydmps ----------------------------------------------------------------------------------------------


def _pydmps_setup(prim: Primitive, y_demo: np.ndarray):  # noqa: ANN202
    from pydmps.dmp_discrete import DMPs_discrete

    # pydmps runs a normalised time of 1 (tau = 1): one step of dt / T normalised is dt of real time.
    dmp = DMPs_discrete(n_dmps=3, n_bfs=prim.config.n_basis, dt=prim.config.dt / prim.duration)
    dmp.imitate_path(y_des=y_demo.T.copy())
    dmp.y0, dmp.goal = prim.start.copy(), prim.goal.copy()  # the same start and goal as ours
    dmp.reset_state()
    return dmp


def _pydmps_cases(dmp, centre: np.ndarray, hand_coupled: bool) -> dict[str, StepRun]:  # noqa: ANN001
    """pydmps' plain step, and (if ``hand_coupled``) its step with movement_primitives' obstacle term."""
    n = dmp.timesteps

    def plain() -> np.ndarray:
        dmp.reset_state()
        return _per_call(n, dmp.step)

    if not hand_coupled:
        return {"pydmps_plain_step": plain}
    from movement_primitives.dmp import obstacle_avoidance_acceleration_3d

    def coupled() -> np.ndarray:
        dmp.reset_state()
        step = dmp.step
        return _per_call(n, lambda: step(external_force=obstacle_avoidance_acceleration_3d(dmp.y, dmp.dy, centre)))

    return {"pydmps_plain_step": plain, "pydmps_handcoupled_step": coupled}


# --- rollouts --------------------------------------------------------------------------------------------


def _scenes(prim: Primitive, n: int, seed: int = 0) -> np.ndarray:
    """(n, 35, 3) sphere obstacles scattered around the middle of the movement, world frame."""
    rng = np.random.default_rng(seed)
    mid = 0.5 * (prim.start + prim.goal)
    centres = mid + rng.uniform([-0.2, -0.08, -0.08], [0.2, 0.08, 0.08], size=(n, 3))
    return np.stack([reference_sphere_points(c, SPHERE_RADIUS) for c in centres])


def _rollout_cases(prim: Primitive, net: NeuralCoupling, mp, pyd, obstacle: np.ndarray,  # noqa: ANN001
                   scenes: dict[int, np.ndarray]) -> dict[str, BlockRun]:
    cases: dict[str, BlockRun] = {}

    def ours_plain() -> int:
        return rollout(prim).positions.shape[1]

    def ours_coupled() -> int:
        return rollout(prim, obstacle_points=[obstacle], model=net).positions.shape[1]

    cases["ours_rollout"] = lambda: _timed(ours_plain)
    cases["ours_coupled_rollout"] = lambda: _timed(ours_coupled)
    for s, pts in scenes.items():
        starts = np.broadcast_to(prim.start, (s, 3))

        def ours_batch(pts: np.ndarray = pts, starts: np.ndarray = starts) -> int:
            ro = rollout(prim, starts=starts, obstacle_points=[pts], model=net)
            return ro.positions.shape[0] * ro.positions.shape[1]

        cases[f"ours_batched{s}_coupled_rollout"] = lambda f=ours_batch: _timed(f)
    if mp is not None:
        from movement_primitives.dmp import CouplingTermObstacleAvoidance3D

        term = CouplingTermObstacleAvoidance3D(obstacle.mean(axis=0))
        cases["mp_open_loop"] = lambda: _timed(lambda: len(mp.open_loop()[0]) - 1)
        cases["mp_coupled_open_loop"] = lambda: _timed(lambda: len(mp.open_loop(coupling_term=term)[0]) - 1)
    if pyd is not None:
        cases["pydmps_rollout"] = lambda: _timed(lambda: len(pyd.rollout()[0]))
    return cases


# --- entry -----------------------------------------------------------------------------------------------


def run(quick: bool = False) -> dict[str, float]:
    """Measure everything; figure name -> value. Peers that cannot be imported are listed in ``SKIPPED``."""
    SKIPPED.clear()
    NOTES.clear()
    prim = load_authors_primitive(PRIM)
    net = NeuralCoupling(load_authors_network(NET))
    centre = 0.5 * (prim.start + prim.goal)
    obstacle = reference_sphere_points(centre, SPHERE_RADIUS)
    ref = rollout(prim)
    t_ref, y_ref = ref.t, ref.positions[0]
    n = len(t_ref)
    t_demo = np.linspace(0.0, prim.duration, n)  # the peers' demo spans exactly T

    fig: dict[str, float] = {}
    step_cases = _ours_cases(prim, net, obstacle)
    mp = pyd = None
    try:
        mp = _mp_setup(prim, t_demo, y_ref)
    except Exception as exc:  # noqa: BLE001 - any import/setup failure is reported, not hidden
        SKIPPED["movement_primitives"] = f"{type(exc).__name__}: {exc}"
    if mp is not None:
        step_cases.update(_mp_cases(mp, centre, n - 1))
        t_mp, y_mp = mp.open_loop()
        fig["mp_path_max_dev_mm"] = _max_dev_mm(t_ref, y_ref, t_mp, y_mp)
    try:
        pyd = _pydmps_setup(prim, y_ref)
    except Exception as exc:  # noqa: BLE001
        SKIPPED["pydmps"] = f"{type(exc).__name__}: {exc}"
    if pyd is not None:
        step_cases.update(_pydmps_cases(pyd, centre, hand_coupled=mp is not None))
        if mp is None:
            NOTES.append("pydmps hand-coupled step skipped: it borrows movement_primitives' obstacle term")
        y_pd = pyd.rollout()[0]
        t_pd = np.arange(1, len(y_pd) + 1) * prim.config.dt
        fig["pydmps_path_max_dev_mm"] = _max_dev_mm(t_ref, y_ref, t_pd, y_pd)

    repeats = 3 if quick else 30
    per_step = _interleaved(step_cases, repeats)
    for name, samples in per_step.items():
        _add(fig, name, samples)

    scenes = {63: _scenes(prim, 63)} if quick else {63: _scenes(prim, 63), 1000: _scenes(prim, 1000)}
    rates = _interleaved(_rollout_cases(prim, net, mp, pyd, obstacle, scenes), 2 if quick else 7, warmup=1)
    for name, samples in rates.items():
        _add_rate(fig, name, samples)

    ours_c, ours_p = fig["ours_coupled_step_median_us"], fig["ours_plain_step_median_us"]
    if mp is not None:
        fig["ratio_coupled_step_ours_over_mp"] = ours_c / fig["mp_coupled_step_median_us"]
        fig["ratio_coupled_step_ours_over_mp_euler"] = ours_c / fig["mp_euler_coupled_step_median_us"]
        fig["ratio_plain_step_ours_over_mp"] = ours_p / fig["mp_plain_step_median_us"]
        fig["ratio_plain_step_ours_over_mp_euler"] = ours_p / fig["mp_euler_plain_step_median_us"]
        fig["ratio_rollout_rate_ours_over_mp"] = (fig["ours_rollout_steps_per_s_median"]
                                                  / fig["mp_open_loop_steps_per_s_median"])
        fig["ratio_coupled_rollout_rate_ours_over_mp"] = (fig["ours_coupled_rollout_steps_per_s_median"]
                                                          / fig["mp_coupled_open_loop_steps_per_s_median"])
    if pyd is not None:
        if "pydmps_handcoupled_step_median_us" in fig:
            fig["ratio_coupled_step_ours_over_pydmps_handcoupled"] = ours_c / fig["pydmps_handcoupled_step_median_us"]
        fig["ratio_plain_step_ours_over_pydmps"] = ours_p / fig["pydmps_plain_step_median_us"]
        fig["ratio_rollout_rate_ours_over_pydmps"] = (fig["ours_rollout_steps_per_s_median"]
                                                      / fig["pydmps_rollout_steps_per_s_median"])
    NOTES.append(f"step figures: each step call timed, pooled over {repeats} interleaved movements of "
                 f"{n - 1}-{n} steps per library (median, p5, p95); rollout figures: median and p25/p75 "
                 "of steps/s over repeated rollouts")
    NOTES.append("movement_primitives' coupling is its point-obstacle term at the sphere centre (1 point); "
                 "ours uses all 35 sphere points")
    return fig


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="few repeats, smoke run")
    args = parser.parse_args(argv)
    fig = run(args.quick)
    for name, reason in SKIPPED.items():
        print(f"SKIPPED {name}: {reason}")
    for k, v in fig.items():
        print(f"{k:48s} {v:14.4g}")


if __name__ == "__main__":
    main()
