"""The far gate (post-processing, not the paper's): no coupling for an obstacle beyond the network's
training range, so a sphere metres away no longer bends the path."""

from __future__ import annotations

import numpy as np
import pytest

from reactive_dmp.obstacles import Sphere
from reactive_dmp.planning import DMPController, rollout
from reactive_dmp.postprocess import PostProcessing

BOX = np.array([[-0.5, -0.3, -0.2, 0.1], [1.0, 0.35, 0.4, 0.8]])  # lo, hi of o_c - p (x, y, z) and |o_c - p|
_U = (np.linalg.norm([0.7, 0.3, 0.35]) - 0.8) / 0.1


@pytest.mark.parametrize(("relative", "factor"), [
    ([0.2, 0.1, 0.1], 1.0),  # inside the training range
    ([0.2, 0.40, 0.0], 0.5),  # 5 cm beyond y's maximum: half way through the 10 cm margin (smoothstep)
    ([0.2, -0.45, 0.0], 0.0),  # 15 cm beyond y's minimum
    ([0.2, 0.0, -0.25], 0.5),  # below z's minimum counts too (farther below than in training)
    ([0.02, 0.01, 0.0], 1.0),  # nearer than the training's closest distance: never gated
    ([0.7, 0.3, 0.35], 1.0 - _U**2 * (3 - 2 * _U)),  # each axis inside, the distance 3.8 cm beyond
])
def test_gate_factor(relative, factor):
    rel = np.array([relative], dtype=float)
    post = PostProcessing()
    np.testing.assert_allclose(post.gate(rel, BOX), [factor], atol=1e-12)
    assert PostProcessing(far_gate=False).gate(rel, BOX)[0] == 1.0
    assert post.gate(rel, None)[0] == 1.0  # a model without a training range is not gated


@pytest.mark.parametrize("margin", [0.0, -0.1, float("nan"), True])
def test_a_margin_must_be_a_positive_number(margin):
    with pytest.raises(ValueError, match="far_gate_margin"):
        PostProcessing(far_gate_margin=margin)


def test_a_fully_gated_term_is_zero_even_where_the_net_gave_inf():
    post = PostProcessing(finite_only=False)
    far = np.array([[2.0, 0.0, 0.0], [2.1, 0.0, 0.0]])  # 2 m ahead: beyond the box's 0.8 m distance
    ct = post.apply(np.array([[np.inf, 1.0, -np.inf]]), np.zeros((1, 3)), far, np.array([3.0, 0, 0]), BOX)
    np.testing.assert_array_equal(ct, [[0.0, 0.0, 0.0]])


def test_a_far_sphere_no_longer_bends_the_authors_plan(authors_primitive, authors_network):
    p = authors_primitive
    mid = (p.start + p.goal) / 2
    far = Sphere(position=mid + [0.0, 0.0, -1.0], radius=0.05).points()  # a metre below the path
    near = Sphere(position=mid + [0.0, 0.01, 0.0], radius=0.05).points()  # on it: inside the training range
    bare = rollout(p).positions[0]
    gated = rollout(p, obstacle_points=[far], model=authors_network)
    ungated = rollout(p, obstacle_points=[far], model=authors_network, post=PostProcessing(far_gate=False))
    np.testing.assert_array_equal(gated.coupling, 0.0)
    np.testing.assert_allclose(gated.positions[0], bare, atol=1e-12)
    assert np.linalg.norm(ungated.positions[0] - bare, axis=1).max() > 0.2  # what the net does out there
    for backend in ("numpy", "compiled"):  # on the path the gate changes nothing
        on = rollout(p, obstacle_points=[near], model=authors_network, backend=backend)
        off = rollout(p, obstacle_points=[near], model=authors_network, backend=backend,
                      post=PostProcessing(far_gate=False))
        np.testing.assert_array_equal(on.positions, off.positions)


def test_compiled_numpy_and_controller_agree_inside_the_margin(authors_primitive, authors_network):
    """Spheres whose centroid passes through the margin during the movement (partly gated terms)."""
    p = authors_primitive
    lo, hi = authors_network.far_gate_box
    mid = (p.start + p.goal) / 2
    frame = p.frame
    offsets = np.array([[0.0, 0.0, z] for z in np.linspace(hi[2] - 0.02, hi[2] + 0.12, 8)])  # local z, above
    pts = np.stack([Sphere(position=mid + frame.vectors_to_world(o), radius=0.05).points() for o in offsets])
    kw = {"starts": np.broadcast_to(p.start, (8, 3)), "obstacle_points": [pts], "model": authors_network}
    a, b = rollout(p, backend="numpy", **kw), rollout(p, backend="compiled", **kw)
    np.testing.assert_allclose(b.positions, a.positions, atol=1e-9, rtol=0)
    np.testing.assert_allclose(b.coupling, a.coupling, atol=1e-7, rtol=0)
    ungated = rollout(p, backend="compiled", post=PostProcessing(far_gate=False), **kw)
    partly = np.abs(ungated.coupling - b.coupling).max(axis=(1, 2)) > 1e-6
    assert partly.any() and np.abs(b.coupling).max() > 1.0  # gated somewhere, yet not all zero
    # the step-wise controller (the control loop's path) applies the same gate
    k = int(np.argmax(partly))
    ctl = DMPController(p, model=authors_network)
    ctl.set_obstacles([pts[k]])
    path = np.array([ctl.step().position for _ in range(int(b.n_steps[k]))])
    np.testing.assert_allclose(path, b.positions[k, :len(path)], atol=1e-9)


@pytest.mark.parametrize(("gap", "rule"), [(0.15, "reference"), (1.0, "reference"), (0.5, "identity")])
def test_far_spheres_lie_the_given_gap_from_the_path(authors_primitive, gap, rule):
    from dataclasses import replace

    from reactive_dmp.experiments.far import RADIUS, far_sphere_centers

    p = replace(authors_primitive, frame_rule=rule)  # "identity": no local frame, the origin not at the start
    c = far_sphere_centers(p, gap)
    axis = (p.goal - p.start) / np.linalg.norm(p.goal - p.start)
    along = (c - p.start) @ axis
    assert c.shape == (24, 3) and np.all((along > 0) & (along < np.linalg.norm(p.goal - p.start)))
    to_segment = np.linalg.norm(c - p.start - along[:, None] * axis, axis=1)
    np.testing.assert_allclose(to_segment - RADIUS, gap, atol=1e-9)


def test_the_box_covers_every_training_row_and_zero(authors_network):
    """Training records the range of every row it used (the input scaling saw only round 0's fit
    rows); each axis's range includes 0, so a hand nearer the obstacle than in training is not gated."""
    from dataclasses import replace

    from reactive_dmp.coupling import NeuralCoupling
    from reactive_dmp.demos.synthetic import generate_baseline, generate_setting
    from reactive_dmp.learning import auto_row_stride, baseline_primitive, train_from_demonstrations, training_data

    params = authors_network.params
    lo, hi = params.input_range()
    narrow_lo, narrow_hi = lo.copy(), hi.copy()
    narrow_lo[2], narrow_hi[2] = 0.10, 0.16
    recorded = NeuralCoupling(replace(params, metadata={"feature_min": (narrow_lo - 0.5).tolist(),
                                                        "feature_max": narrow_hi.tolist()}))
    only_above = NeuralCoupling(replace(params, x_offset=narrow_lo, x_gain=2.0 / (narrow_hi - narrow_lo)))
    assert only_above.far_gate_box[0, 2] == 0.0  # trained with the obstacle always 10-16 cm above the hand
    box = recorded.far_gate_box
    idx = [0, 1, 2, 15]
    want_lo = np.minimum(lo, narrow_lo - 0.5)[idx]  # the wider of the scaling's and the recorded range
    want_hi = np.maximum(hi, narrow_hi)[idx]
    want_lo[:3], want_hi[:3] = np.minimum(want_lo[:3], 0.0), np.maximum(want_hi[:3], 0.0)  # and 0 on each axis
    np.testing.assert_array_equal(box, [want_lo, want_hi])
    assert PostProcessing().gate(np.array([[0.0, 0.0, 0.02]]), only_above.far_gate_box)[0] == 1.0  # nearer: kept

    primitive = baseline_primitive(generate_baseline(seed=0, n_demos=3))
    demos = generate_setting("cube", 30, seed=0, n_demos=3)
    art = train_from_demonstrations([], demos, seed=0, primitive=primitive, max_epochs=20, closed_loop_rounds=1,
                                    candidates=1)
    data = training_data(primitive, demos)
    rows = data.features[::auto_row_stride(data.n)]  # the demonstrated rows training used
    meta = art.coupling_model().params.metadata
    scaling_lo, scaling_hi = art.coupling_model().params.input_range()
    assert np.all(np.array(meta["feature_min"]) <= np.minimum(rows.min(axis=0), scaling_lo) + 1e-12)
    assert np.all(np.array(meta["feature_max"]) >= np.maximum(rows.max(axis=0), scaling_hi) - 1e-12)
