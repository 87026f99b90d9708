"""DMP equations: fitting, convergence, integration accuracy, temporal scaling, stepping."""

from __future__ import annotations

import numpy as np
import pytest

import reactive_dmp.dmp as dmp_module
from reactive_dmp.dmp import DMPConfig, Primitive, coupling_term_targets, fit_primitive, forcing_sequence, n_steps
from reactive_dmp.planning import DMPController, rollout
from tests.conftest import min_jerk_demo


@pytest.mark.parametrize("config", [DMPConfig(), DMPConfig.paper()], ids=["reference", "paper-1st-order"])
def test_fit_reproduces_a_smooth_demo_and_converges(config):
    demo = min_jerk_demo()
    prim = fit_primitive([demo], config=config)
    ro = rollout(prim)
    assert ro.positions.shape == (1, demo.t.size, 3)
    assert np.linalg.norm(ro.positions[0] - demo.positions, axis=1).max() < 0.005
    assert np.linalg.norm(ro.final_positions()[0] - demo.positions[-1]) < 0.005
    # well after T the system sits on the goal
    late = rollout(prim, durations=prim.duration, dt=prim.config.dt)
    longer = rollout(Primitive(prim.weights, prim.duration, prim.start, prim.goal, config=config),
                     durations=prim.duration)
    np.testing.assert_allclose(late.positions, longer.positions)


def test_fit_from_many_demos_averages_them():
    demos = [min_jerk_demo(duration=T, bump=b) for T, b in ((1.4, 0.06), (1.6, 0.08), (1.8, 0.10))]
    prim = fit_primitive(demos)
    assert prim.duration == pytest.approx(1.6)
    ro = rollout(prim)
    mid = ro.positions[0, ro.positions.shape[1] // 2]
    bump = mid[2] - 0.94
    assert 0.06 < bump < 0.10


def test_reference_scheme_first_sample_is_the_start(authors_primitive):
    ro = rollout(authors_primitive)
    np.testing.assert_array_equal(ro.positions[0, 0], authors_primitive.start)
    assert ro.positions.shape[1] == n_steps(authors_primitive.duration, 1 / 300)


def test_halving_dt_changes_the_path_by_under_3mm(authors_primitive):
    a = rollout(authors_primitive, dt=1 / 300)
    b = rollout(authors_primitive, dt=1 / 600)
    n = a.positions.shape[1]
    diff = np.linalg.norm(b.positions[0, ::2][:n] - a.positions[0, : b.positions[0, ::2].shape[0]], axis=1)
    assert diff.max() < 0.003
    assert diff.max() > 1e-5  # first-order scheme: it does change


def test_scaling_duration_keeps_the_path_shape(authors_primitive):
    base = rollout(authors_primitive)
    slow = rollout(authors_primitive, durations=2 * authors_primitive.duration)
    sub = slow.positions[0, ::2]
    n = min(sub.shape[0], base.positions.shape[1])
    np.testing.assert_allclose(sub[:n], base.positions[0, :n], atol=0.003)
    assert slow.t[-1] == pytest.approx(2 * base.t[-1], abs=2 / 300)


def test_controller_steps_equal_the_batched_rollout(authors_primitive, authors_network):
    obstacle = np.array([-0.4, 2.02, 0.94]) + 0.05 * np.eye(3)
    ro = rollout(authors_primitive, obstacle_points=[obstacle], model=authors_network)
    ctl = DMPController(authors_primitive, model=authors_network)
    ctl.set_obstacles([obstacle])
    path = np.array([ctl.step().position for _ in range(ro.positions.shape[1])])
    np.testing.assert_allclose(path, ro.positions[0], atol=1e-12)
    assert ctl.finished


def test_goal_change_during_a_run_converges_to_the_new_goal(authors_primitive):
    ctl = DMPController(authors_primitive)
    new_goal = authors_primitive.goal + np.array([0.0, 0.1, 0.05])
    for i in range(3 * n_steps(authors_primitive.duration, ctl.dt)):
        if i == 100:
            ctl.set_goal(new_goal)
        out = ctl.step()
    assert np.linalg.norm(out.position - new_goal) < 0.002
    assert np.all(np.isfinite(out.velocity))


def test_coupling_targets_of_the_unrolled_baseline_are_zero(authors_primitive):
    """A demo that is the baseline's own unroll implies no coupling (C_t ~ 0)."""
    from reactive_dmp.dmp import Trajectory

    ro = rollout(authors_primitive)
    demo = Trajectory(ro.t, ro.positions[0], ro.velocities[0], ro.accelerations[0])
    ct, _ = coupling_term_targets(authors_primitive, demo)
    # the unroll's discrete scheme differs from the continuous target by O(dt); compare to f's scale
    f_scale = np.abs(authors_primitive.weights).max()
    assert np.abs(ct[5:-5]).max() < 0.05 * f_scale


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"starts": [np.nan, 0, 0]}, "NaN"),
        ({"starts": [[0, 0]]}, "shape"),
        ({"durations": -1.0}, "duration"),
        ({"obstacle_points": [np.zeros((0, 3))]}, "no points"),
        ({"obstacle_points": [np.zeros((4, 2))]}, "shape"),
        ({"dt": 0.0}, "dt"),
    ],
)
def test_bad_rollout_input_is_refused(authors_primitive, kwargs, message):
    with pytest.raises(ValueError, match=message):
        rollout(authors_primitive, **kwargs)


def test_start_equal_to_goal_is_refused(authors_primitive):
    with pytest.raises(ValueError, match="coincide"):
        rollout(authors_primitive, starts=authors_primitive.start, goals=authors_primitive.start)


def test_bad_primitive_is_refused():
    with pytest.raises(ValueError, match="weights"):
        Primitive(np.zeros((3, 7)), 1.0, [0, 0, 0], [1, 0, 0])
    with pytest.raises(ValueError, match="duration"):
        Primitive(np.zeros((3, 25)), 0.0, [0, 0, 0], [1, 0, 0])
    with pytest.raises(ValueError, match="at least one"):
        fit_primitive([])


def test_primitive_json_round_trip(authors_primitive):
    again = Primitive.from_json_dict(authors_primitive.to_json_dict())
    np.testing.assert_array_equal(again.weights, authors_primitive.weights)
    np.testing.assert_array_equal(rollout(again).positions, rollout(authors_primitive).positions)
    with pytest.raises(ValueError, match="primitive"):
        Primitive.from_json_dict({"format": "something else"})


def test_forcing_sequences_are_cached_by_their_exact_arguments(monkeypatch):
    cfg = DMPConfig()
    weights = np.random.default_rng(0).normal(size=(3, cfg.n_basis)) * 50
    monkeypatch.setattr(dmp_module, "_forcing_cache", type(dmp_module._forcing_cache)())
    monkeypatch.setattr(dmp_module, "FORCING_CACHE_SIZE", 2)
    calls = []
    simulate = dmp_module._simulate_phase_goal
    monkeypatch.setattr(dmp_module, "_simulate_phase_goal", lambda *a: calls.append(a[1:4]) or simulate(*a))
    f = forcing_sequence(cfg, weights, 1.5, cfg.dt, 451)
    again = forcing_sequence(cfg, weights, 1.5, cfg.dt, 451)
    assert again is f and len(calls) == 1 and not f.flags.writeable
    # any other argument is another sequence, computed afresh
    other_weights = forcing_sequence(cfg, weights * 2, 1.5, cfg.dt, 451)
    np.testing.assert_allclose(other_weights, 2 * f)
    slower = forcing_sequence(cfg, weights, 3.0, cfg.dt, 451)
    assert len(calls) == 3 and not np.allclose(slower, f)
    # the least recently used entry goes when the cache is full: (weights, 1.5 s) is computed again
    assert np.array_equal(forcing_sequence(cfg, weights, 1.5, cfg.dt, 451), f) and len(calls) == 4
    x, v, _ = simulate(cfg, 451, cfg.dt, float(dmp_module.tau_reciprocal(1.5)), np.zeros(3), np.zeros(3))
    np.testing.assert_array_equal(f, dmp_module._phase_weights(cfg, x, v) @ weights.T)


def test_authors_primitive_with_a_stored_frame_that_disagrees_is_refused(tmp_path):
    import shutil

    from reactive_dmp.dmp import load_authors_primitive
    from tests.conftest import AUTHORS_PRIMITIVE_DIR

    folder = tmp_path / "prim"
    shutil.copytree(AUTHORS_PRIMITIVE_DIR, folder)  # a scratch copy under pytest's tmp_path only
    load_authors_primitive(folder)  # the authors' own transform agrees with the rebuilt frame
    h = np.loadtxt(folder / "T_local_to_global_H")
    turn = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # 90 degrees about local x
    h[:3, :3] = h[:3, :3] @ turn
    np.savetxt(folder / "T_local_to_global_H", h)
    with pytest.raises(ValueError, match="T_local_to_global_H differs from the local frame"):
        load_authors_primitive(folder)
    (folder / "T_local_to_global_H").unlink()  # without transforms the rule alone decides
    (folder / "T_global_to_local_H").unlink()
    assert load_authors_primitive(folder).frame_rule == "reference"


@pytest.mark.parametrize("backend", ["numpy", "compiled"])
def test_durations_too_short_for_explicit_euler_are_refused(authors_primitive, backend):
    cfg = authors_primitive.config
    t_min = dmp_module.min_duration(cfg)
    assert t_min == pytest.approx(0.5 * 25.0 / 300.0)  # tau_r * alpha_z * dt <= 1 at 300 Hz
    assert authors_primitive.duration > 30 * t_min  # the paper's reach is far from the bound
    for durations in (0.015, 0.04, [authors_primitive.duration, 0.02]):
        starts = np.broadcast_to(authors_primitive.start, (np.size(durations), 3))
        with pytest.raises(ValueError, match=r"too short .* T >= 0\.04167 s"):
            rollout(authors_primitive, starts, durations=durations, backend=backend)
    # at the bound the unroll is still sane: it ends near the goal without overshooting the reach
    ro = rollout(authors_primitive, durations=t_min, backend=backend)
    reach = np.linalg.norm(authors_primitive.goal - authors_primitive.start)
    assert np.all(np.isfinite(ro.positions))
    assert np.linalg.norm(ro.final_positions()[0] - authors_primitive.goal) < 0.02
    assert np.max(np.linalg.norm(ro.positions[0] - authors_primitive.start, axis=1)) < 1.1 * reach
    # the bound scales with dt
    with pytest.raises(ValueError, match=r"T >= 0\.125 s"):
        rollout(authors_primitive, durations=0.1, dt=0.01, backend=backend)


def test_controller_refuses_durations_too_short_for_its_dt(authors_primitive):
    ctl = DMPController(authors_primitive)
    with pytest.raises(ValueError, match=r"T >= 0\.04167 s"):
        ctl.reset(duration=0.015)
    with pytest.raises(ValueError, match="too short"):
        ctl.set_duration(0.03)
    ctl.set_duration(0.05)
    coarse = DMPController(authors_primitive, dt=0.02)  # the primitive's 1.6 s is fine at 50 Hz, 0.1 s is not
    with pytest.raises(ValueError, match=r"T >= 0\.25 s"):
        coarse.reset(duration=0.1)


@pytest.mark.parametrize("dt", [1e-7, 5e-5, 0.2, float("nan"), 0.0, -1 / 300])
def test_dt_out_of_range_is_refused(authors_primitive, dt):
    with pytest.raises(ValueError, match=r"dt must lie in \[0\.0001, 0\.1\] s"):
        DMPConfig(dt=dt)
    with pytest.raises(ValueError, match="dt must lie in"):
        rollout(authors_primitive, dt=dt)
    with pytest.raises(ValueError, match="dt must lie in"):
        DMPController(authors_primitive, dt=dt)
    data = authors_primitive.to_json_dict()
    data["config"]["dt"] = dt  # an artifact with dt = 1e-7 made one REST plan run 1.6e7 steps
    with pytest.raises(ValueError, match="dt must lie in"):
        Primitive.from_json_dict(data)


def test_obstacle_points_must_be_a_list_per_obstacle(authors_primitive, authors_network):
    from reactive_dmp.obstacles import Sphere

    mid = 0.5 * (authors_primitive.start + authors_primitive.goal)
    above, below = Sphere(mid + [0, 0, 0.02], radius=0.05), Sphere(mid + [0, 0, -0.02], radius=0.05)
    stacked = np.stack([above.points(), below.points()])  # (S=2, P, 3)
    starts = np.broadcast_to(authors_primitive.start, (2, 3))
    for bare in (stacked, above.points(), above):
        with pytest.raises(ValueError, match="must be a list with one entry per obstacle"):
            rollout(authors_primitive, starts, obstacle_points=bare, model=authors_network)
        with pytest.raises(ValueError, match="must be a list with one entry per obstacle"):
            DMPController(authors_primitive, model=authors_network).set_obstacles(bare)
    # Obstacle objects in the list stand for their points
    a = rollout(authors_primitive, starts, obstacle_points=[above, below], model=authors_network)
    b = rollout(authors_primitive, starts, obstacle_points=[above.points(), below.points()], model=authors_network)
    np.testing.assert_array_equal(a.positions, b.positions)
    ctl = DMPController(authors_primitive, model=authors_network)
    ctl.set_obstacles([above])
    c = DMPController(authors_primitive, model=authors_network)
    c.set_obstacles([above.points()])
    np.testing.assert_array_equal(ctl.step().position, c.step().position)
    # the intended per-scene form: scene 0 sees the upper sphere, scene 1 the lower one
    per_scene = rollout(authors_primitive, starts, obstacle_points=[stacked], model=authors_network)
    alone = rollout(authors_primitive, obstacle_points=[below], model=authors_network)
    np.testing.assert_allclose(per_scene.positions[1], alone.positions[0], atol=1e-9)


def test_uneven_time_stamps_are_refused_and_resampled_ones_pass():
    from reactive_dmp.demos.preprocess import preprocess_arrays
    from reactive_dmp.dmp import Trajectory

    demo = min_jerk_demo()
    t = demo.t.copy()
    t[1::2] += 0.4 / 300  # jittered by 40 % of a step, still increasing
    with pytest.raises(ValueError, match="evenly spaced.*resample step of reactive_dmp.demos.preprocess"):
        Trajectory.from_positions(t, demo.positions)
    t_small = demo.t + np.where(np.arange(t.size) % 2 == 1, 0.002 / 300, 0.0)  # 0.4 %: within the tolerance
    Trajectory.from_positions(t_small, demo.positions)
    # the preprocessing's resampling makes the jittered samples even again
    tt, p, v, a = preprocess_arrays(t, demo.positions, trim=False, smooth=False)
    fitted = fit_primitive([Trajectory(tt, p, v, a)])
    assert np.all(np.isfinite(fitted.weights))
