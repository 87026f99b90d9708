"""The compiled coupled step (reactive_dmp._fused) against the numpy definition.

The numpy modules (features, MinMaxMLP.forward, PostProcessing.apply, dmp_step) define the numbers;
the kernel must reproduce them for any network widths, obstacle layouts, durations and switches.
"""

from __future__ import annotations

import numpy as np
import pytest

from reactive_dmp import _fused
from reactive_dmp.coupling import MinMaxMLP, NeuralCoupling
from reactive_dmp.dmp import DMPConfig, DMPState, Primitive, dmp_step
from reactive_dmp.obstacles import Box, Sphere
from reactive_dmp.planning import DMPController, NonFiniteCoupling, rollout
from reactive_dmp.postprocess import PostProcessing

pytestmark = pytest.mark.skipif(not _fused.enabled(), reason="numba is not installed or its JIT is disabled")


def _both(primitive, **kw):
    return rollout(primitive, backend="numpy", **kw), rollout(primitive, backend="compiled", **kw)


def _assert_same(a, b, atol=1e-9):
    np.testing.assert_array_equal(a.n_steps, b.n_steps)
    for name in ("positions", "velocities", "accelerations", "positions_local"):
        np.testing.assert_allclose(getattr(b, name), getattr(a, name), atol=atol, rtol=0, err_msg=name)
    scale = max(1.0, float(np.abs(a.coupling).max()))
    np.testing.assert_allclose(b.coupling, a.coupling, atol=atol * scale, rtol=0, err_msg="coupling")


def _random_net(sizes, seed, activation="tanh"):
    rng = np.random.default_rng(seed)
    ws = [rng.normal(size=(o, i)) / np.sqrt(i) for i, o in zip(sizes[:-1], sizes[1:], strict=True)]
    bs = [rng.normal(size=o) * 0.1 for o in sizes[1:]]
    return NeuralCoupling(MinMaxMLP.from_minmax(ws, bs, -np.ones(17) * 0.5, np.ones(17) * 0.5, -np.ones(3) * 40,
                                                np.ones(3) * 40, output_activation=activation))


def test_sixty_three_sphere_settings_match_the_numpy_unroll(authors_primitive, authors_network):
    rng = np.random.default_rng(0)
    s = 63
    centres = authors_primitive.start + (authors_primitive.goal - authors_primitive.start) * rng.uniform(
        0.1, 0.9, (s, 1)) + rng.normal(size=(s, 3)) * 0.05
    pts = np.stack([Sphere(c, radius=rng.uniform(0.03, 0.08)).points() for c in centres])
    a, b = _both(authors_primitive, starts=np.broadcast_to(authors_primitive.start, (s, 3)), obstacle_points=[pts],
                 model=authors_network)
    _assert_same(a, b)
    assert np.abs(a.coupling).max() > 1.0  # the comparison is not between two zero terms


@pytest.mark.parametrize("post", [PostProcessing(), PostProcessing.off(),
                                  PostProcessing(zero_x=False, fade_gain=3.0),
                                  PostProcessing(fade_past_obstacle=False, drop_beyond_goal=False),
                                  PostProcessing(combine_obstacles="strongest")])
def test_mixed_obstacles_durations_and_switches_match(authors_primitive, authors_network, post):
    """Two obstacles of different point counts (1 and 2 points: fewer than the 3 nearest; a box), scenes of
    different durations (so some freeze before others), goals beyond some obstacles."""
    rng = np.random.default_rng(1)
    s = 20
    start = authors_primitive.start
    goals = authors_primitive.goal + rng.normal(size=(s, 3)) * 0.05
    durations = rng.uniform(0.8, 2.4, s)
    mid = (start + authors_primitive.goal) / 2
    few = (mid + rng.normal(size=(s, 2, 3)) * 0.05)
    one = (mid + rng.normal(size=(s, 1, 3)) * 0.05)
    box = np.stack([Box(mid + rng.normal(size=3) * 0.05, size=(0.05, 0.08, 0.1)).points() for _ in range(s)])
    beyond = np.broadcast_to(Sphere(authors_primitive.goal + [0.3, 0, 0], radius=0.05).points(), (s, 35, 3))
    a, b = _both(authors_primitive, starts=np.broadcast_to(start, (s, 3)), goals=goals, durations=durations,
                 obstacle_points=[few, one, box, beyond], model=authors_network, post=post)
    _assert_same(a, b)
    assert len(set(a.n_steps.tolist())) > 1


def test_equidistant_points_pick_the_lowest_indices_like_a_stable_sort(authors_primitive, authors_network):
    """A point on a ring's axis sees every ring point at the same distance: the kernel must pick the same
    three (the lowest indices) as the numpy path's stable sort."""
    start, goal = authors_primitive.start, authors_primitive.goal
    axis = (goal - start) / np.linalg.norm(goal - start)
    centre = start + 0.4 * (goal - start)
    u = np.cross(axis, [0, 0, 1.0])
    u /= np.linalg.norm(u)
    w = np.cross(axis, u)
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    ring = centre + 0.06 * (np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * w)
    a, b = _both(authors_primitive, obstacle_points=[ring], model=authors_network,
                 post=PostProcessing(zero_x=False))
    _assert_same(a, b)


def test_a_sphere_centred_on_the_start_gives_both_backends_the_same_nearest_points(authors_primitive,
                                                                                   authors_network):
    """At the start the hand sits on the sphere's centre point: its shell points are equidistant up to
    the last bit of the squared distances, so a tie break only agrees if both backends round those sums
    alike (x*x + y*y + z*z in one order; numpy's einsum rounded some differently)."""
    pts = Sphere(authors_primitive.start, radius=0.05).points()
    a, b = _both(authors_primitive, obstacle_points=[pts], model=authors_network)
    _assert_same(a, b)
    assert np.abs(a.coupling[0, 0]).max() > 1.0  # the first, tied step has a term to disagree on


@pytest.mark.parametrize("sizes,activation", [((17, 64, 32, 16, 3), "tanh"), ((17, 5, 3), "linear"),
                                              ((17, 3), "tanh")])
def test_any_network_widths_and_output_activation(authors_primitive, sizes, activation):
    net = _random_net(sizes, seed=len(sizes), activation=activation)
    rng = np.random.default_rng(2)
    s = 18
    mid = (authors_primitive.start + authors_primitive.goal) / 2
    pts = np.stack([Sphere(mid + rng.normal(size=3) * 0.05, radius=0.05).points() for _ in range(s)])
    a, b = _both(authors_primitive, starts=np.broadcast_to(authors_primitive.start, (s, 3)), obstacle_points=[pts],
                 model=net)
    _assert_same(a, b)


def test_paper_variant_and_identity_frame(authors_primitive, authors_network):
    prim = Primitive(authors_primitive.weights, authors_primitive.duration, authors_primitive.start,
                     authors_primitive.goal, frame_rule="paper", config=DMPConfig.paper())
    rng = np.random.default_rng(3)
    goals = prim.goal + rng.normal(size=(8, 3)) * 0.1  # amplitude scaling differs per scene
    mid = (prim.start + prim.goal) / 2
    pts = Sphere(mid, radius=0.06).points()
    _assert_same(*_both(prim, starts=np.broadcast_to(prim.start, (8, 3)), goals=goals, obstacle_points=[pts],
                        model=authors_network))
    _assert_same(*_both(authors_primitive, obstacle_points=[pts], model=authors_network, frame_rule="identity"))


def test_uncoupled_and_obstacle_free_runs(authors_primitive, authors_network):
    _assert_same(*_both(authors_primitive))
    _assert_same(*_both(authors_primitive, model=authors_network))  # a network but no obstacle


def test_compiled_backend_refuses_a_model_it_cannot_run(authors_primitive):
    class Other:
        name = "other"

        def coupling_term(self, p, v, pts, duration):  # noqa: ANN001, ARG002
            return np.zeros((len(p), 3))

    with pytest.raises(ValueError, match="compiled"):
        rollout(authors_primitive, obstacle_points=[np.zeros((3, 3))], model=Other(), backend="compiled")
    with pytest.raises(ValueError, match="backend"):
        rollout(authors_primitive, backend="fast")
    ro = rollout(authors_primitive, obstacle_points=[np.zeros((3, 3))], model=Other())  # auto: numpy
    assert np.all(ro.coupling == 0)


def test_controller_step_equals_dmp_step_with_changing_dt_goal_and_duration(authors_primitive):
    """The controller's compiled step against ``dmp_step``, with the coupling given, dt varied (the loop's
    pause ramp), the goal moved and the duration changed mid-movement."""
    cfg, w = authors_primitive.config, authors_primitive.weights
    ctl = DMPController(authors_primitive)
    ctl.reset(duration=1.6)
    rot, org = ctl.frame.rotation, ctl.frame.origin
    y0, _, g0 = ctl.local_state()
    batch = DMPState.initial(np.array([y0]), np.array([g0]), 1.6)
    rng = np.random.default_rng(0)
    for k in range(600):
        ct = rng.normal(size=3) * 5
        dt = 1 / 300 if k < 300 else rng.uniform(0.001, 0.004)
        ctl.dt = dt
        out = ctl.step(ct)
        dmp_step(cfg, w, batch, ct[None], dt)
        np.testing.assert_allclose(out.position, rot @ batch.y[0] + org, atol=1e-10)
        np.testing.assert_allclose(out.velocity, rot @ batch.yd[0], atol=1e-10)
        np.testing.assert_allclose(out.acceleration, rot @ batch.ydd[0], atol=1e-9)
        if k == 200:
            goal = authors_primitive.goal + [0.0, 0.1, 0.0]
            ctl.set_goal(goal)
            batch.goal = ctl.frame.points_to_local(goal)[None]
        if k == 400:
            ctl.set_duration(2.0)
            batch.tau_r = np.array([0.25])
    state = ctl.state
    for name in ("y", "yd", "ydd", "z", "g", "goal", "x", "v", "tau_r"):
        np.testing.assert_allclose(getattr(state, name), getattr(batch, name), atol=1e-10, err_msg=name)


def test_controller_flags_a_non_finite_network_output(authors_primitive):
    net = _random_net((17, 4, 3), seed=0)
    net.params.biases[-1][:] = np.nan  # a corrupt network (the loader would refuse it; memory can rot)
    net.__dict__.pop("_packed", None)
    ctl = DMPController(authors_primitive, model=net)
    mid = (authors_primitive.start + authors_primitive.goal) / 2
    ctl.set_obstacles([Sphere(mid, radius=0.05).points()])
    with pytest.raises(NonFiniteCoupling):
        ctl.coupling(check_finite=True)
    np.testing.assert_array_equal(ctl.coupling(), np.zeros(3))  # finite_only post-processing zeroes it
    out = ctl.step()
    assert np.all(np.isfinite(out.position))


def test_controller_switches_coupling_and_post_processing_mid_movement(authors_primitive, authors_network):
    mid = (authors_primitive.start + authors_primitive.goal) / 2
    pts = Sphere(mid + [0, 0, 0.02], radius=0.05).points()
    ctl = DMPController(authors_primitive, model=authors_network)
    ctl.set_obstacles([pts])
    for _ in range(100):
        ctl.step()
    assert np.abs(ctl.coupling()).max() > 0
    ctl.set_coupling(None)
    np.testing.assert_array_equal(ctl.coupling(), np.zeros(3))
    ctl.set_coupling(authors_network, PostProcessing(zero_x=False))
    raw = ctl.coupling()
    ctl.set_coupling(authors_network, PostProcessing())
    assert raw[0] != 0 and ctl.coupling()[0] == 0


def test_compile_command_fills_the_kernel_cache(capsys):
    from reactive_dmp.cli import main

    assert main(["compile"]) == 0
    assert "compiled kernels ready" in capsys.readouterr().out
