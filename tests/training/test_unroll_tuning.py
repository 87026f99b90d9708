"""Tuning a net through its own unroll (reactive_dmp.training.unroll_tuning).

The torch unroll must be the library's unroll (else the gradient tunes something else), and the
tuning must bring plans that miss the goal nearer to it without touching the obstacle, or give the
net back unchanged.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from reactive_dmp.coupling import NeuralCoupling
from reactive_dmp.experiments.unseen import unseen_sphere_centers
from reactive_dmp.frames import matrix_to_quat_wxyz
from reactive_dmp.metrics import normalized_distance, virtual_sphere
from reactive_dmp.obstacles import Box, Cylinder, PointCloud, Sphere
from reactive_dmp.planning import rollout
from reactive_dmp.postprocess import PostProcessing
from reactive_dmp.training.unroll_tuning import UnrollBatch, UnrollTuning, tune_through_unroll, unroll_loss


def _library_unroll(primitive, model, clouds_world, durations, post):
    """Final positions (local frame) and smallest d_n of planning.rollout, one scene per cloud."""
    finals, d_n = [], []
    for pts, t in zip(clouds_world, durations, strict=True):
        ro = rollout(primitive, durations=[t], obstacle_points=[pts], model=model, post=post, backend="numpy")
        c, r = virtual_sphere(pts)
        finals.append(primitive.frame.points_to_local(ro.final_positions()[0]))
        d_n.append(normalized_distance(ro.positions[0, : ro.n_steps[0]], c, r).min())
    return np.array(finals), np.array(d_n)


def _spheres(primitive, which, radius=0.05):
    centers = unseen_sphere_centers(primitive.start, primitive.goal)
    return [Sphere(position=centers[k], radius=radius).points() for k in which]


def _torch_signed_distance(obstacle, frame, y_local):
    """``obstacle.signed_distance`` (obstacles.py's formulas) in torch, of (3,) local-frame positions."""
    world = y_local @ torch.from_numpy(frame.rotation).T + torch.from_numpy(frame.origin)
    if isinstance(obstacle, PointCloud):
        return (torch.from_numpy(obstacle.cloud) - world).norm(dim=1).min()
    rel = world - torch.from_numpy(obstacle.position)
    if isinstance(obstacle, Sphere):
        return rel.norm() - obstacle.radius
    q = rel @ torch.from_numpy(obstacle.rotation)
    if isinstance(obstacle, Box):
        d = q.abs() - torch.from_numpy(0.5 * obstacle.size)
    else:  # a cylinder: radial, then axial; the tiny offsets keep sqrt's gradient finite at 0
        rho = torch.sqrt(q[0] ** 2 + q[1] ** 2 + 1e-300)
        d = torch.stack([rho - obstacle.radius, q[2].abs() - 0.5 * obstacle.height])
    return torch.sqrt((torch.relu(d) ** 2).sum() + 1e-300) + torch.clamp(d.max(), max=0.0)


def _torch_unroll_terms(params, batch, post, goal_margin, clearance_margin, goal_weight, clearance_weight,
                        obstacles=None, surface_margin=None):
    """The oracle: the same unroll in torch, differentiated by autograd (the goal, clearance and surface
    terms)."""
    from reactive_dmp.torch_nets import MinMaxMLPModule
    from reactive_dmp.training.unroll_tuning import GOAL_SCALE_M

    net = MinMaxMLPModule.from_params(params)
    cfg = batch.primitive.config
    dt, s = cfg.dt, len(batch)
    pts = torch.from_numpy(batch.points.copy())
    for i, n in enumerate(batch.n_points):
        pts[i, n:] = 1e3  # padding: never among the nearest three
    centroid, x_max = torch.from_numpy(batch.centroid), torch.from_numpy(batch.x_max)
    dur = torch.from_numpy(batch.duration)
    forcing = torch.from_numpy(batch.forcing)
    goal = torch.from_numpy(batch.goal).expand(s, 3)
    y = torch.from_numpy(batch.start).expand(s, 3).clone()
    g = y.clone()
    z = torch.zeros(s, 3, dtype=torch.float64)
    yd = torch.zeros_like(z)
    tr, vscale = (0.5 / dur)[:, None], (dur / 0.5)[:, None]
    d_n_min = torch.full((s,), float("inf"), dtype=torch.float64)
    sd_min = [torch.tensor(float("inf"), dtype=torch.float64) for _ in range(s)]
    keep = torch.tensor([0.0 if post.zero_x else 1.0, 1.0, 1.0], dtype=torch.float64)
    for i in range(forcing.shape[1]):
        rel = pts - y[:, None, :]
        idx = (rel * rel).sum(-1).topk(3, dim=1, largest=False, sorted=True).indices
        near = torch.gather(rel, 1, idx[..., None].expand(s, 3, 3))
        oc, n1 = centroid - y, near[:, 0, :]
        denom = n1.norm(dim=1) * yd.norm(dim=1)
        moving = denom > 0
        cos = torch.where(moving, (n1 * yd).sum(1) / torch.where(moving, denom, 1.0), -1.0)
        feats = torch.cat([oc, near.transpose(1, 2).reshape(s, 9), yd * vscale, oc.norm(dim=1, keepdim=True),
                           cos[:, None]], 1)
        ct = net(feats) * keep
        if post.fade_past_obstacle:
            past = torch.relu(y[:, 0] - x_max)
            ct = ct * torch.exp(-post.fade_gain * past * past)[:, None]
        if post.drop_beyond_goal:
            ct = torch.where(torch.from_numpy(batch.beyond_goal)[:, None], 0.0, ct)
        y_new = y + yd * dt
        zd = tr * (cfg.alpha_z * (cfg.beta_z * (g - y_new) - z) + forcing[:, i] + ct)
        act = torch.from_numpy(i < batch.steps)[:, None]
        yd, z = torch.where(act, tr * z, yd), torch.where(act, z + zd * dt, z)
        g = torch.where(act, g + tr * cfg.alpha_g * (goal - g) * dt, g)
        y = torch.where(act, y_new, y)
        d_n = ((y - torch.from_numpy(batch.sphere_center)).norm(dim=1) - torch.from_numpy(batch.sphere_radius)) \
            / torch.from_numpy(batch.sphere_radius)
        d_n_min = torch.where(act[:, 0], torch.minimum(d_n_min, d_n), d_n_min)
        if obstacles is not None:
            for k in range(s):
                if i < batch.steps[k]:
                    sd = _torch_signed_distance(obstacles[k], batch.primitive.frame, y[k])
                    sd_min[k] = torch.minimum(sd_min[k], sd)
    goal_term = (torch.from_numpy(goal_weight) * torch.relu((y - goal).norm(dim=1) - goal_margin) ** 2).mean() \
        / GOAL_SCALE_M**2
    clear_term = (torch.from_numpy(clearance_weight) * torch.relu(clearance_margin - d_n_min) ** 2).mean()
    surface_term = torch.zeros((), dtype=torch.float64)
    if obstacles is not None:
        inside = torch.relu(surface_margin - torch.stack(sd_min)) / torch.from_numpy(batch.sphere_radius)
        surface_term = (torch.from_numpy(clearance_weight) * inside**2).mean()
    (goal_term + clear_term + surface_term).backward()
    return {"goal": goal_term.item(), "clearance": clear_term.item(), "surface": surface_term.item(),
            "final": y.detach().numpy(),
            "d_n_min": d_n_min.detach().numpy(), "grad_weights": [lay.weight.grad.numpy() for lay in net.layers],
            "grad_biases": [lay.bias.grad.numpy() for lay in net.layers]}


#: the post-processing the tuning models: the paper's steps (the far gate and the return pull are guards
#: it leaves out)
NET_ONLY = PostProcessing(far_gate=False, return_past_obstacle=False)
POSTS = [NET_ONLY, replace(NET_ONLY, zero_x=False, fade_past_obstacle=False)]


def _scenes(prim):
    clouds = _spheres(prim, [7, 24, 31, 45, 59])
    clouds[1] = clouds[1][::7]  # fewer points than the others
    clouds.append(clouds[0][:2])  # fewer than three points: the farthest one repeats
    far = prim.goal + np.array([0.4, 0.0, 0.0])  # beyond the goal along the path: no coupling (step 3)
    clouds.append(Sphere(position=far, radius=0.05).points())
    return clouds, [prim.duration, 1.2, 2.0, 1.7, 1.5, 1.6, 1.5]


def _shaped_scenes(prim):
    """Obstacles of every kind near the path, two of them turned, one past the goal; their durations."""
    centers = unseen_sphere_centers(prim.start, prim.goal)
    turn = np.array([0.9, 0.2, -0.3, 0.25]) / np.linalg.norm([0.9, 0.2, -0.3, 0.25])
    ring = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    obstacles = [Sphere(position=centers[24], radius=0.05),
                 Box(position=centers[31], size=[0.08, 0.1, 0.12], wxyz=turn),
                 Cylinder(position=centers[45], radius=0.03, height=0.2, wxyz=turn),
                 Cylinder(position=centers[7], radius=0.025, height=0.19),
                 PointCloud(Sphere(position=centers[59], radius=0.05).points()[::3]),
                 Box(position=prim.goal + np.array([0.4, 0.0, 0.0]), size=[0.1, 0.1, 0.1]),
                 # markers on a ring around the goal, across the path: nearest at the plans' last position (off
                 # the path's axis, else every marker is as near as every other and the oracle picks others)
                 PointCloud(prim.goal + (np.stack([0.3 * np.cos(ring), 0.3 * np.sin(ring) + 0.04, 0 * ring - 1e-4], 1)
                                         @ prim.frame.rotation[:, [1, 2, 0]].T)),
                 # too large to pass: the paths go through them
                 Box(position=0.5 * (prim.start + prim.goal), size=[0.2, 0.25, 0.3], wxyz=turn),
                 Cylinder(position=0.4 * prim.start + 0.6 * prim.goal, radius=0.1, height=0.8,
                          wxyz=[0.7071, 0.7071, 0.0, 0.0]),
                 # a disc across the path: its paths go through its faces
                 Cylinder(position=0.7 * prim.start + 0.3 * prim.goal, radius=0.2, height=0.04,
                          wxyz=matrix_to_quat_wxyz(prim.frame.rotation[:, [1, 2, 0]]))]
    return obstacles, [prim.duration, 1.2, 1.6, 1.4, 1.5, 1.5, 1.6, 1.3, 1.7, 1.5]


def test_the_tuning_measures_the_true_surfaces_as_the_obstacles_do(authors_primitive, authors_network):
    prim = authors_primitive
    obstacles, durations = _shaped_scenes(prim)
    post = NET_ONLY
    batch = UnrollBatch(prim, [prim.frame.points_to_local(o.points()) for o in obstacles], durations, obstacles)
    out = unroll_loss(authors_network.params, batch, post, goal_margin=0.01, clearance_margin=0.3, surface_margin=0.02)
    expected = []
    for ob, t in zip(obstacles, durations, strict=True):
        ro = rollout(prim, durations=[t], obstacle_points=[ob.points()], model=authors_network, post=post,
                     backend="numpy")
        expected.append(ob.signed_distance(ro.positions[0, 1: ro.n_steps[0]]).min())
    np.testing.assert_allclose(out["surface_min"], expected, atol=1e-9, rtol=0)
    ring = obstacles[6]  # the ring's nearest approach is the last position
    ro = rollout(prim, durations=[durations[6]], obstacle_points=[ring.points()], model=authors_network, post=post)
    assert np.argmin(ring.signed_distance(ro.positions[0, : ro.n_steps[0]])) == ro.n_steps[0] - 1
    assert max(expected[-3:]) < 0 < min(expected[:-3])  # paths through the last three, clear of the others
    assert out["surface"] > 0
    # no obstacles, or no margin: no surface term
    plain = UnrollBatch(prim, [prim.frame.points_to_local(o.points()) for o in obstacles], durations)
    assert unroll_loss(authors_network.params, plain, post, goal_margin=0.01, clearance_margin=0.3,
                       surface_margin=0.02)["surface"] == 0.0
    assert unroll_loss(authors_network.params, batch, post, goal_margin=0.01, clearance_margin=0.3)["surface"] == 0.0


@pytest.mark.parametrize("post", POSTS, ids=["paper", "zero_x and fade off"])
def test_the_compiled_surface_gradient_is_autograds(authors_primitive, authors_network, post):
    prim = authors_primitive
    obstacles, durations = _shaped_scenes(prim)
    batch = UnrollBatch(prim, [prim.frame.points_to_local(o.points()) for o in obstacles], durations, obstacles)
    # a margin that every scene's surface term is active at, clearance and goal terms off
    w_clear = np.array([1.0, 2.0, 1.0, 0.5, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    kw = {"goal_weight": np.zeros(10), "clearance_weight": w_clear}
    mine = unroll_loss(authors_network.params, batch, post, goal_margin=0.001, clearance_margin=-1.0,
                       surface_margin=0.5, **kw)
    oracle = _torch_unroll_terms(authors_network.params, batch, post, 0.001, -1.0, kw["goal_weight"], w_clear,
                                 obstacles=obstacles, surface_margin=0.5)
    assert mine["surface"] > 0 and mine["clearance"] == 0.0
    assert mine["surface"] == pytest.approx(oracle["surface"], rel=1e-10)
    for mine_g, oracle_g in zip(mine["grad_weights"] + mine["grad_biases"],
                                oracle["grad_weights"] + oracle["grad_biases"], strict=True):
        scale = np.abs(oracle_g).max()
        assert scale > 0
        np.testing.assert_allclose(mine_g, oracle_g, atol=1e-8 * scale, rtol=0)


@pytest.mark.parametrize("post", POSTS, ids=["paper", "zero_x and fade off"])
def test_the_tuning_unroll_is_the_library_unroll(authors_primitive, authors_network, post):
    prim = authors_primitive
    clouds, durations = _scenes(prim)
    expected_final, expected_dn = _library_unroll(prim, authors_network, clouds, durations, post)
    batch = UnrollBatch(prim, [prim.frame.points_to_local(c) for c in clouds], durations)
    out = unroll_loss(authors_network.params, batch, post, goal_margin=0.01, clearance_margin=0.3)
    np.testing.assert_allclose(out["final"], expected_final, atol=1e-11, rtol=0)
    # d_n: the library measures in the world frame, the tuning in the local one (a rotation)
    np.testing.assert_allclose(out["d_n_min"], expected_dn, atol=1e-9, rtol=0)
    # the cases are not trivial: the coupling moved the plans, and by different amounts
    uncoupled, _ = _library_unroll(prim, None, clouds, durations, post)
    moved = np.linalg.norm(expected_final - uncoupled, axis=1)
    assert moved[:5].min() > 1e-3 and moved[-1] == 0.0


@pytest.mark.parametrize("post", POSTS, ids=["paper", "zero_x and fade off"])
def test_the_compiled_gradient_is_autograds(authors_primitive, authors_network, post):
    prim = authors_primitive
    clouds, durations = _scenes(prim)
    # not the two-point cloud: the oracle's padding would count as its third point (the forward test
    # holds that case to the library)
    del clouds[5], durations[5]
    batch = UnrollBatch(prim, [prim.frame.points_to_local(c) for c in clouds], durations)
    # margins that every scene's goal and clearance terms are active at; per-scene weights, some zero
    w_goal = np.array([1.0, 0.0, 2.0, 1.0, 0.5, 1.0])
    w_clear = np.array([1.0, 1.0, 0.0, 3.0, 1.0, 1.0])
    mine = unroll_loss(authors_network.params, batch, post, goal_margin=0.001, clearance_margin=3.0,
                       goal_weight=w_goal, clearance_weight=w_clear)
    oracle = _torch_unroll_terms(authors_network.params, batch, post, 0.001, 3.0, w_goal, w_clear)
    assert mine["goal"] > 0 and mine["clearance"] > 0
    np.testing.assert_allclose([mine["goal"], mine["clearance"]], [oracle["goal"], oracle["clearance"]], rtol=1e-10)
    for mine_g, oracle_g in zip(mine["grad_weights"] + mine["grad_biases"],
                                oracle["grad_weights"] + oracle["grad_biases"], strict=True):
        scale = np.abs(oracle_g).max()
        assert scale > 0
        np.testing.assert_allclose(mine_g, oracle_g, atol=1e-8 * scale, rtol=0)


def _worst_goal_score(primitive, clouds_world, durations):
    def score(params):
        model = NeuralCoupling(params)
        worst, hits = 0.0, 0
        for pts, t in zip(clouds_world, durations, strict=True):
            ro = rollout(primitive, durations=[t], obstacle_points=[pts], model=model,
                         post=NET_ONLY)
            c, r = virtual_sphere(pts)
            hits += int(normalized_distance(ro.positions[0, : ro.n_steps[0]], c, r).min() <= 0)
            worst = max(worst, float(np.linalg.norm(ro.final_positions()[0] - primitive.goal)))
        return (hits, round(worst, 5))
    return score


def test_tuning_brings_the_plans_nearer_the_goal_without_a_hit(authors_primitive, authors_network, real_samples):
    prim = authors_primitive
    # spheres just before the goal, where the authors' net ends its plans centimetres away
    clouds = _spheres(prim, [31, 56, 59])
    durations = [prim.duration]
    score = _worst_goal_score(prim, clouds, durations * len(clouds))
    before = score(authors_network.params)
    assert before[0] == 0 and before[1] > 0.02
    settings = [(prim.frame.points_to_local(c), durations) for c in clouds]
    tuned, summary = tune_through_unroll(authors_network.params, prim, settings, real_samples[0], score,
                                         options=UnrollTuning(steps=10, check_every=2),
                                         post=NET_ONLY)
    after = score(tuned)
    assert after[0] == 0 and after[1] < before[1] - 0.005
    assert summary["kept_step"] >= 0 and summary["score_kept"] == list(after)
    assert tuned.layer_sizes == authors_network.params.layer_sizes
    # the input scaling is the fitted one; only weights and biases moved
    np.testing.assert_array_equal(tuned.x_gain, authors_network.params.x_gain)
    again, _ = tune_through_unroll(authors_network.params, prim, settings, real_samples[0], score,
                                   options=UnrollTuning(steps=10, check_every=2), post=NET_ONLY)
    for a, b in zip(tuned.weights, again.weights, strict=True):  # repeatable
        np.testing.assert_array_equal(a, b)


def test_the_surface_term_lifts_a_path_out_of_an_end_the_virtual_sphere_misses(authors_primitive, authors_network,
                                                                                real_samples):
    from dataclasses import replace

    prim, post = authors_primitive, NET_ONLY
    p = authors_network.params  # weakened: its plan passes the post below 7 mm from it, the real net's 6 cm
    weak = replace(p, weights=[*p.weights[:-1], 0.1 * p.weights[-1]], biases=[*p.biases[:-1], 0.1 * p.biases[-1]])
    # a 30 cm post standing under the middle of the reach, its top 1 cm above the baseline's straight line
    # (the uncoupled plan passes it 3 mm away)
    up = prim.frame.rotation[:, 2]
    post_top = Cylinder(position=0.5 * (prim.start + prim.goal) - 0.14 * up, radius=0.02, height=0.3)
    c, r = virtual_sphere(post_top.points())

    def measure(params):
        ro = rollout(prim, durations=[prim.duration], obstacle_points=[post_top.points()], model=NeuralCoupling(params),
                     post=post)
        path = ro.positions[0, : ro.n_steps[0]]
        return float(post_top.signed_distance(path).min()), float(normalized_distance(path, c, r).min())

    def score(params):
        return (round(-measure(params)[0], 6),)

    clear, d_n = measure(weak)
    assert 0 < clear < 0.01 and d_n > 0.5  # close to its top, far outside its virtual sphere
    settings = [(prim.frame.points_to_local(post_top.points()), [prim.duration], post_top)]
    found = {}
    for margin in (None, 0.03):  # the goal term off: only the clearance terms and the anchor act
        options = UnrollTuning(steps=10, check_every=2, shifts=(), goal_margin=1.0, surface_margin=margin)
        found[margin] = tune_through_unroll(weak, prim, settings, real_samples[0], score, options=options, post=post)
    assert found[None][0] is weak and found[None][1]["kept_step"] == -1  # d_n > 0.3: no gradient to follow
    assert measure(found[0.03][0])[0] > clear + 0.005
    assert found[0.03][1]["loss"][0]["surface"] > found[0.03][1]["loss"][-1]["surface"]


def test_the_input_comes_back_when_no_step_scores_better(authors_primitive, authors_network, real_samples):
    prim = authors_primitive
    clouds = _spheres(prim, [59])
    settings = [(prim.frame.points_to_local(clouds[0]), [prim.duration])]
    tuned, summary = tune_through_unroll(authors_network.params, prim, settings, real_samples[0][:50],
                                         lambda params: (0,), options=UnrollTuning(steps=2, check_every=1))
    assert tuned is authors_network.params
    assert summary["kept_step"] == -1 and len(summary["loss"]) == 2


def test_the_tuning_stops_once_a_passing_net_stops_improving(authors_primitive, authors_network, real_samples):
    prim = authors_primitive
    clouds = _spheres(prim, [59])
    settings = [(prim.frame.points_to_local(clouds[0]), [prim.duration])]

    def tune(patience, good_enough):
        """The summary of a tuning whose checks score, in turn, the input and then each step as below."""
        scores = iter([(1, 0.5), (0, 0.3), (0, 0.4), (0, 0.2), (0, 0.9), (0, 0.9), (0, 0.1)] + [(0, 0.0)] * 20)
        return tune_through_unroll(authors_network.params, prim, settings, real_samples[0][:50],
                                   lambda params: next(scores), good_enough=good_enough,
                                   options=UnrollTuning(steps=12, check_every=1, patience=patience))[1]

    passing = lambda key: key[0] == 0  # noqa: E731
    # best at the third check (0, 0.2), then two checks that do not beat it: stop after step 5 of 12
    summary = tune(2, passing)
    assert summary["steps"] == 5 and len(summary["loss"]) == 5 and summary["kept_step"] == 2
    assert summary["score_kept"] == [0, 0.2]
    # no early stop without patience, without a pass test, or while the best does not pass
    assert tune(0, passing)["steps"] == 12 and tune(2, None)["steps"] == 12
    assert tune(2, lambda key: False)["steps"] == 12


@pytest.mark.parametrize(("options", "message"), [
    ({"steps": -1}, "steps must be an integer >= 0"),
    ({"steps": 2.5}, "steps must be an integer"),
    ({"learning_rate": 0.0}, "learning_rate must be a positive number"),
    ({"goal_margin": float("nan")}, "goal_margin must be a non-negative number"),
    ({"durations_per_setting": 0}, "durations_per_setting must be an integer >= 1"),
    ({"surface_margin": -0.01}, "surface_margin must be a non-negative distance in m or None"),
    ({"patience": -1}, "patience must be an integer >= 0"),
    ({"surface_margin": "3 cm"}, "surface_margin must be a non-negative distance"),
])
def test_bad_options_are_refused(options, message):
    with pytest.raises(ValueError, match=message):
        UnrollTuning(**options)


@pytest.fixture(scope="module")
def small_cylinder_set():
    from reactive_dmp.demos.synthetic import generate_baseline, generate_setting
    from reactive_dmp.learning import baseline_primitive

    primitive = baseline_primitive(generate_baseline(seed=0, n_demos=3))
    # on the path, beside it, below it, near the start (not the one 8 cm above it, passed over by a detour
    # of 23 cm, that a training this short does not learn)
    demos = [d for k in (0, 1, 3, 4) for d in generate_setting("cylinder", k, seed=0, n_demos=3)]
    return primitive, demos


SMALL = {"seed": 0, "candidates": 1, "max_epochs": 40, "restarts": 1, "num_threads": 1, "closed_loop_rounds": 1}


def test_training_tunes_a_net_that_misses_the_goal(small_cylinder_set):
    from reactive_dmp.learning import closed_loop_check, train_from_demonstrations

    primitive, demos = small_cylinder_set
    plain = train_from_demonstrations([], demos, primitive=primitive, unroll_tuning=False, **SMALL)
    assert "unroll_tuning" not in plain.training
    before = plain.metrics["closed_loop"]
    assert not before["passed"] and before["goal_max"] > 0.02, before  # a short training: a goal miss
    tuned = train_from_demonstrations([], demos, primitive=primitive, **SMALL)  # on by default
    record = tuned.training["unroll_tuning"]
    # it started from the plain training's net, and what it recorded is what the kept net does
    assert record["score_before"][1] == before["n_failed"]
    assert record["score_before"][3] == pytest.approx(before["goal_max"], abs=1e-5)
    assert record["score_kept"][0] <= record["score_before"][0]  # no more settings touching their obstacle
    again = closed_loop_check(primitive, demos, tuned.coupling_model(), post=NET_ONLY)
    assert again["passed"] and again["goal_max"] < 0.02, again
    assert tuned.metrics["closed_loop"]["goal_max"] == pytest.approx(again["goal_max"], abs=1e-9)
    assert record["kept_step"] >= 0 and record["options"]["shifts"] == (0.02, 0.04)
    # the training settings' obstacles reach the surface term (a net this short comes within its 3 cm)
    assert record["options"]["surface_margin"] == 0.03 and record["loss"][0]["surface"] > 0
    short = train_from_demonstrations([], demos, primitive=primitive, unroll_tuning={"steps": 5, "shifts": []},
                                      **SMALL)
    record = short.training["unroll_tuning"]
    assert record["options"]["steps"] == 5 and len(record["loss"]) == 5
    # the NMSE the card reports is the tuned net's (the tuning moves it, a little)
    assert tuned.metrics["nmse_train"] != plain.metrics["nmse_train"]
    assert max(tuned.metrics["nmse_train"]) < 2 * max(plain.metrics["nmse_train"]) + 0.05


def test_tuning_can_be_cancelled(small_cylinder_set):
    from reactive_dmp.learning import train_from_demonstrations
    from reactive_dmp.training import TrainingCancelled

    primitive, demos = small_cylinder_set
    stages = []

    def progress(frac, info):
        stages.append(info.get("stage"))

    def cancel():
        return "unroll tuning" in stages

    with pytest.raises(TrainingCancelled):
        train_from_demonstrations([], demos, primitive=primitive, unroll_tuning=20, progress=progress, cancel=cancel,
                                  **SMALL)
    assert stages.count("unroll tuning") == 1  # the first step's report, then the cancel


@pytest.mark.parametrize(("value", "message"), [
    ({"step": 3}, r"unroll_tuning takes \[.*\], not \['step'\]"),
    ("many", "unroll_tuning must be true, false, a number of steps or a dict"),
    (2.5, "unroll_tuning must be true, false, a number of steps or a dict"),
    ({"shifts": [0.02, -0.01]}, "shifts must be positive distances"),
])
def test_bad_training_options_are_refused_before_training(small_cylinder_set, value, message):
    from reactive_dmp.learning import train_from_demonstrations

    primitive, demos = small_cylinder_set
    with pytest.raises(ValueError, match=message):
        train_from_demonstrations([], demos, primitive=primitive, unroll_tuning=value, **SMALL)


def test_the_anchor_gradient_is_the_finite_difference(authors_network, real_samples):
    from reactive_dmp.training._mlp import Layout
    from reactive_dmp.training.unroll_tuning import _anchor_term

    p = authors_network.params
    layout = Layout(tuple(p.layer_sizes), p.output_activation)
    theta = layout.pack(p.weights, p.biases)
    rows = (real_samples[0][:200] - p.x_offset) * p.x_gain + p.x_ymin
    anchor = np.random.default_rng(0).uniform(-0.5, 0.5, size=(200, 3))
    value, grad = _anchor_term(layout, theta, rows, anchor)
    assert value > 0
    for k in np.random.default_rng(1).choice(theta.size, 12, replace=False):
        step = np.zeros_like(theta)
        step[k] = 1e-6
        numeric = (_anchor_term(layout, theta + step, rows, anchor)[0]
                   - _anchor_term(layout, theta - step, rows, anchor)[0]) / 2e-6
        assert numeric == pytest.approx(grad[k], rel=1e-5, abs=1e-9)


def test_the_threaded_and_the_serial_kernel_agree(authors_primitive, authors_network):
    prim = authors_primitive
    clouds, durations = _scenes(prim)
    clouds, durations = clouds * 3, durations * 3  # enough scenes for the threaded kernel
    batch = UnrollBatch(prim, [prim.frame.points_to_local(c) for c in clouds], durations)
    kw = {"goal_margin": 0.001, "clearance_margin": 3.0}
    post = NET_ONLY
    threaded = unroll_loss(authors_network.params, batch, post, **kw)
    again = unroll_loss(authors_network.params, batch, post, **kw)
    serial = unroll_loss(authors_network.params, batch, post, parallel=False, **kw)
    np.testing.assert_array_equal(threaded["final"], serial["final"])
    for t, a, s in zip(threaded["grad_weights"], again["grad_weights"], serial["grad_weights"], strict=True):
        np.testing.assert_array_equal(t, a)  # the threaded kernel repeats itself bit for bit
        # the two compilations of the adjoint may vectorise its sums differently (fastmath)
        np.testing.assert_allclose(t, s, rtol=0, atol=1e-12 * np.abs(s).max())
    assert np.abs(threaded["grad_weights"][0]).max() > 0


def test_the_compile_command_warms_the_training_kernels_too():
    """``reactive-dmp compile`` (run when the Docker image is built) compiles the training's kernels
    beside the planning's: in a fresh process it leaves the normal equations' products and the tuning's
    threaded and serial kernels compiled, so that the first retraining of an install compiles nothing
    (~16 s otherwise)."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    from reactive_dmp._jit import HAVE_NUMBA

    if not HAVE_NUMBA:
        pytest.skip("numba is not installed: nothing is compiled")
    code = ("import contextlib, io, json\n"
            "from reactive_dmp.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    assert main(['compile']) == 0\n"
            "from reactive_dmp.training import _mlp, unroll_tuning as ut\n"
            "kernels = (_mlp._outer_rows, _mlp._outer_tri_rows, ut._loss_and_gradient_parallel,\n"
            "           ut._loss_and_gradient_serial)\n"
            "print(json.dumps([len(k.signatures) for k in kernels]))\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                          cwd=Path(__file__).resolve().parents[2])
    counts = json.loads(done.stdout.strip().splitlines()[-1])
    assert counts[0] >= 1 and counts[1] >= 2  # float32 and float64 products
    assert counts[2] >= 1 and counts[3] >= 1
