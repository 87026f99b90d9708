"""The trained per-setting NN in closed loop: it clears the obstacle the uncoupled baseline hits and
converges to the goal (on-path settings, one per shape); training is repeatable with a seed.

Kept small for speed (5 demos per setting, few epochs); the full-size numbers are in
``python -m reactive_dmp.experiments.closed_loop_study``.
"""

from __future__ import annotations

import numpy as np
import pytest

from reactive_dmp.demos.synthetic import generate_baseline, generate_setting
from reactive_dmp.learning import baseline_primitive, closed_loop_check, train_from_demonstrations

N_DEMOS = 5
OPTS = {"max_epochs": 60, "num_threads": 1}


@pytest.fixture(scope="module")
def primitive():
    return baseline_primitive(generate_baseline(seed=0, n_demos=5))


@pytest.mark.parametrize("shape", ["sphere", "cube"])
def test_nn_clears_on_path_obstacle_the_baseline_hits(primitive, shape):
    demos = generate_setting(shape, 0, seed=0, n_demos=N_DEMOS)  # template 0: on_path
    assert demos[0].meta["category"] == "on_path"
    init = closed_loop_check(primitive, demos, None)
    assert init["clearance_min"] < 0.0  # the uncoupled baseline goes through the obstacle
    art = train_from_demonstrations([], demos, seed=0, primitive=primitive, **OPTS)
    check = closed_loop_check(primitive, demos, art.coupling_model())
    assert check["clearance_min"] > 0.0, check
    assert check["goal_max"] < 0.02, check


def test_training_is_repeatable_with_a_seed(primitive):
    demos = generate_setting("sphere", 0, seed=0, n_demos=2)
    kw = {"max_epochs": 5, "restarts": 1, "num_threads": 1, "select": "first"}
    a = train_from_demonstrations([], demos, seed=3, primitive=primitive, **kw)
    b = train_from_demonstrations([], demos, seed=3, primitive=primitive, **kw)
    c = train_from_demonstrations([], demos, seed=4, primitive=primitive, **kw)
    pa, pb, pc = (x.coupling_model().params for x in (a, b, c))
    for wa, wb in zip(pa.weights, pb.weights, strict=True):
        np.testing.assert_array_equal(wa, wb)
    assert not all(np.array_equal(wa, wc) for wa, wc in zip(pa.weights, pc.weights, strict=True))


def test_closed_loop_keeps_most_of_the_demonstrated_clearance(primitive):
    """With C_t targets that match the unroll's goal filter the net passes the obstacle nearly as far
    as the demonstrator did; the reference targets (the onset push booked to the goal) start the
    detour late and pass much closer (when this test was written: 3.8 cm, reference targets 1.3 cm,
    demonstrations 4.5 cm)."""
    demos = generate_setting("sphere", 0, seed=0, n_demos=N_DEMOS)
    demo_clear = min(d.min_clearance() for d in demos)
    art = train_from_demonstrations([], demos, seed=0, primitive=primitive, **OPTS)
    assert art.training["target_goal"] == "unroll"
    check = closed_loop_check(primitive, demos, art.coupling_model())
    assert check["clearance_min"] > 0.5 * demo_clear, (check, demo_clear)
