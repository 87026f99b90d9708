"""C_t targets and the unroll's goal filter (learning.coupling_targets).

The unroll starts its goal filter at g0 = y0. A trimmed demonstration starts moving, so the reference
target (g0 chosen for continuity at t = 0) books the onset push alpha_z*beta_z*(g0 - y0) to the goal:
replayed with the unroll's g0 = y0 it does not reproduce the demonstration. The ``"unroll"`` targets do.
"""

from __future__ import annotations

import numpy as np
import pytest

from reactive_dmp.demos.synthetic import generate_baseline, generate_setting
from reactive_dmp.dmp import DMPState, dmp_step, forcing_sequence, tau_reciprocal
from reactive_dmp.learning import as_trajectory, baseline_primitive, coupling_targets, training_data


@pytest.fixture(scope="module")
def setup():
    prim = baseline_primitive(generate_baseline(seed=0, n_demos=5))
    demo = generate_setting("sphere", 0, seed=0, n_demos=1)[0]  # on the path: passed over at once
    return prim, demo


def _replay(prim, demo, ct):
    """Open-loop replay of ``ct`` from the demo's first state (position, velocity), g0 = y0 as the unroll."""
    frame, cfg = prim.frame, prim.config
    traj = as_trajectory(demo)
    y = frame.points_to_local(traj.positions)
    yd = frame.vectors_to_local(traj.velocities)
    st = DMPState.initial(y[:1], frame.points_to_local(prim.goal)[None], traj.duration)
    st.yd, st.z = yd[:1].copy(), yd[:1] / float(tau_reciprocal(traj.duration))
    fs = forcing_sequence(cfg, prim.weights, traj.duration, cfg.dt, y.shape[0])
    out = np.empty_like(y)
    for i in range(y.shape[0]):
        out[i] = st.y[0]
        dmp_step(cfg, prim.weights, st, ct[i][None], cfg.dt, forcing=fs[i][None])
    return out, y


def test_unroll_targets_replay_the_demo(setup):
    prim, demo = setup
    ct, _ = coupling_targets(prim, as_trajectory(demo), goal_init="unroll")
    replay, y = _replay(prim, demo, ct)
    err = np.abs(replay - y).max(axis=0)  # m, per local axis
    assert err[1:].max() < 2e-3  # across the path (what the coupling acts on)
    assert err[0] < 5e-3  # along it: the drift of integrating numerical derivatives open loop


def test_reference_targets_miss_the_onset_push(setup):
    prim, demo = setup
    ct_ref, _ = coupling_targets(prim, as_trajectory(demo), goal_init="reference")
    replay, y = _replay(prim, demo, ct_ref)
    # the demo leaves its start already moving (1.5 cm trim): without the onset push the replay falls
    # centimetres short across the path (here: below the over-the-top detour)
    assert np.abs(replay[:, 1:] - y[:, 1:]).max() > 0.01


def test_training_data_uses_the_unroll_targets_by_default(setup):
    prim, demo = setup
    ct, _ = coupling_targets(prim, as_trajectory(demo), goal_init="unroll")
    np.testing.assert_allclose(training_data(prim, [demo]).targets, ct[1:])
    ct_ref, _ = coupling_targets(prim, as_trajectory(demo), goal_init="reference")
    np.testing.assert_allclose(training_data(prim, [demo], goal_init="reference").targets, ct_ref[1:])
    with pytest.raises(ValueError, match="goal_init"):
        coupling_targets(prim, as_trajectory(demo), goal_init="nope")


def test_demo_end_targets_bring_the_replay_to_the_baseline_goal(setup):
    """``end="baseline"`` (the reference's G) books the demo's end offset to C_t: the replay ends where
    the demo ends, off the baseline goal. ``end="demo"`` leaves it to the spring: the replay ends on
    the baseline goal, the demonstrated path shifted by no more than that offset."""
    prim, demo = setup
    goal = prim.frame.points_to_local(prim.goal)
    ct_base, _ = coupling_targets(prim, as_trajectory(demo), end="baseline")
    ct_demo, _ = coupling_targets(prim, as_trajectory(demo), end="demo")
    replay_base, y = _replay(prim, demo, ct_base)
    replay_demo, _ = _replay(prim, demo, ct_demo)
    offset = np.linalg.norm(y[-1] - goal)
    assert offset > 0.01  # a detour trimmed 1.5 cm short of its oblique arrival
    assert np.linalg.norm(replay_base[-1] - y[-1]) < 2e-3
    assert np.linalg.norm(replay_demo[-1] - goal) < 3e-3
    assert np.abs(replay_demo - y)[:, 1:].max() < offset + 2e-3


def test_bad_target_end_is_refused(setup):
    prim, demo = setup
    with pytest.raises(ValueError, match="target end"):
        coupling_targets(prim, as_trajectory(demo), end="goal")
    from reactive_dmp.learning import train_from_demonstrations

    with pytest.raises(ValueError, match="target_end"):
        train_from_demonstrations([], [demo], primitive=prim, target_end="start")
