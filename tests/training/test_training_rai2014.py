"""The Rai et al. 2014 baseline: features, pruning + ARD fit, JSON round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest

from reactive_dmp.coupling import CouplingModel
from reactive_dmp.training import Rai2014Coupling, fit_rai2014, rai2014_features
from reactive_dmp.training.rai2014 import prune_columns

TRUE_TERMS = [(5, 2.0), (37, -1.5), (104, 3.0)]  # (feature index, weight)


@pytest.fixture(scope="module")
def synthetic_fit(make_states):
    p, v, pts, T = make_states(1500, seed=0)
    phi = rai2014_features(p, v, pts, T)
    y = sum(w * phi[:, f, :] for f, w in TRUE_TERMS)
    y = y + 0.01 * y.std(axis=0) * np.random.default_rng(1).standard_normal(y.shape)
    model = fit_rai2014(p, v, pts, T, y, test_fraction=0.2, seed=0)
    return model, (p, v, pts, T, y)


def _reference_point_features(p, v, o, T, beta, k, k3):
    """Slow per-point reference: Rodrigues rotation by pi/2 about d x v, explicit."""
    out1, out3 = np.zeros(3), np.zeros(3)
    for oi in o:
        d = oi - p
        ax = np.cross(d, v)
        if np.linalg.norm(ax) < 1e-12 or np.linalg.norm(v) == 0:
            continue
        u = ax / np.linalg.norm(ax)
        K = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
        R = np.eye(3) + np.sin(np.pi / 2) * K + (1 - np.cos(np.pi / 2)) * K @ K
        th = abs(np.arccos(np.clip(d @ v / (np.linalg.norm(d) * np.linalg.norm(v)), -1, 1)))
        out1 += (T / 0.5) * R @ v * (np.pi - th) * th * np.exp(-beta * th) * np.exp(-k * d @ d)
        out3 += (T / 0.5) * R @ v * np.exp(-k3 * d @ d)
    return out1 / len(o), out3 / len(o)


def test_features_match_per_point_reference(make_states) -> None:
    p, v, pts, T = make_states(5, seed=2)
    phi = rai2014_features(p, v, pts, T)
    assert phi.shape == (5, 110, 3)
    betas = np.linspace(1 / np.pi, 21 / np.pi, 10)
    ks = 1 / np.linspace(0.05, 0.75, 10) ** 2
    for b in range(5):
        for ib, ik in [(0, 0), (3, 7), (9, 9)]:
            f1, f3 = _reference_point_features(p[b], v[b], pts, T, betas[ib], ks[ik], ks[ik])
            np.testing.assert_allclose(phi[b, 10 * ib + ik], f1, rtol=1e-10, atol=1e-14)
            np.testing.assert_allclose(phi[b, 100 + ik], f3, rtol=1e-10, atol=1e-14)


def test_features_degenerate_cases() -> None:
    p = np.zeros((2, 3))
    v = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    pts = np.array([[0.2, 0.0, 0.0], [0.3, 0.0, 0.0]])  # on the line of motion: d x v = 0
    assert np.all(rai2014_features(p, v, pts, 1.0) == 0.0)
    # (P, 3) and (B, P, 3) obstacle forms agree; duration (B,) broadcasts.
    p2 = np.array([[0.0, 0.05, 0.0], [0.1, -0.02, 0.01]])
    v2 = np.array([[0.4, 0.0, 0.1], [0.3, 0.1, 0.0]])
    a = rai2014_features(p2, v2, pts, np.array([1.0, 1.0]))
    b = rai2014_features(p2, v2, np.broadcast_to(pts, (2, 2, 3)), 1.0)
    assert np.array_equal(a, b) and np.any(a != 0)


def test_fit_recovers_sparse_synthetic_model(synthetic_fit) -> None:
    model, (p, v, pts, T, y) = synthetic_fit
    meta = model.metadata
    print(f"\nRai-2014 synthetic: NMSE train {np.round(meta['nmse_train'], 4)}, test {np.round(meta['nmse_test'], 4)}, "
          f"kept {meta['kept']}, non-zero {meta['nonzero']}, cond {np.round(meta['condition_number'], 1)}")
    assert np.all(np.asarray(meta["nmse_train"]) < 0.05) and np.all(np.asarray(meta["nmse_test"]) < 0.05)
    for ax in model.axes:
        assert ax.condition_number <= 100.0 and ax.kept.size > 0
    assert isinstance(model, CouplingModel) and model.name == "rai2014"
    ct = model.coupling_term(p[:7], v[:7], pts, T)
    assert ct.shape == (7, 3)


def test_pruning_bounds_condition_number(synthetic_fit) -> None:
    _, (p, v, pts, T, _) = synthetic_fit
    z = rai2014_features(p, v, pts, T)[:, :, 1]
    z = z / np.sqrt(np.mean(z * z, axis=0))
    assert np.linalg.cond(z) > 1e6  # the raw grid is badly conditioned
    kept, cond = prune_columns(z)
    assert cond <= 100.0 and np.isclose(np.linalg.cond(z[:, kept]), cond, rtol=1e-6)


def test_pruning_drops_the_columns_a_direct_vif_loop_drops() -> None:
    # Near-collinear groups (noise 1e-3: cond ~1e3, well within what inverting Z^T Z resolves), so the
    # textbook loop on the Gram matrix is exact enough to check the loop on the small R factor against.
    rng = np.random.default_rng(3)
    base = rng.standard_normal((600, 4))
    mix = np.column_stack([base, base[:, :2] @ [0.6, 0.8], base[:, 1:3] @ [1.0, -0.5], base @ [0.3, 0.3, 0.3, 0.9],
                           rng.standard_normal((600, 3))])
    z = mix + 1e-3 * rng.standard_normal(mix.shape)
    z = z / np.sqrt(np.mean(z * z, axis=0))
    kept, cond = prune_columns(z)
    idx = list(range(z.shape[1]))
    while np.linalg.cond(z[:, idx]) > 100.0:
        vif = z.shape[0] * np.diag(np.linalg.inv(z[:, idx].T @ z[:, idx]))
        del idx[int(np.argmax(vif))]
    assert len(idx) < z.shape[1] - 2  # the loop had work to do
    np.testing.assert_array_equal(kept, idx)
    assert np.isclose(cond, np.linalg.cond(z[:, idx]), rtol=1e-9)


def test_json_round_trip(synthetic_fit, tmp_path) -> None:
    model, (p, v, pts, T, _) = synthetic_fit
    back = Rai2014Coupling.from_json_dict(json.loads(json.dumps(model.to_json_dict())))
    assert np.array_equal(back.coupling_term(p, v, pts, T), model.coupling_term(p, v, pts, T))
    model.save(tmp_path / "rai.json")
    assert np.array_equal(Rai2014Coupling.load(tmp_path / "rai.json").coupling_term(p, v, pts, T),
                          model.coupling_term(p, v, pts, T))
    with pytest.raises(ValueError, match="rai2014/1"):
        Rai2014Coupling.from_json_dict({"format": "other"})
    bad = model.to_json_dict()
    del bad["grid"]
    with pytest.raises(ValueError, match="grid"):
        Rai2014Coupling.from_json_dict(bad)


def test_bad_inputs_raise(make_states) -> None:
    p, v, pts, T = make_states(30, seed=3)
    y = np.zeros((30, 3))
    with pytest.raises(ValueError, match="v must have"):
        fit_rai2014(p, v[:-1], pts, T, y)
    with pytest.raises(ValueError, match="Ct_target must have shape"):
        fit_rai2014(p, v, pts, T, y[:, :2])
    with pytest.raises(ValueError, match="p contains non-finite"):
        fit_rai2014(np.where(p > 0.5, np.nan, p), v, pts, T, y)
    with pytest.raises(ValueError, match="Ct_target contains non-finite"):
        fit_rai2014(p, v, pts, T, np.full((30, 3), np.nan))
    with pytest.raises(ValueError, match="at least 10"):
        fit_rai2014(p[:5], v[:5], pts, T, y[:5])
    with pytest.raises(ValueError, match="obstacle_points"):
        rai2014_features(p, v, pts[:, :2], T)
    with pytest.raises(ValueError, match="duration"):
        rai2014_features(p, v, pts, -1.0)


def test_columns_all_but_inactive_on_the_data_are_dropped(synthetic_fit) -> None:
    model, (p, v, pts, T, y) = synthetic_fit
    phi = rai2014_features(p, v, pts, T)
    assert model.metadata["min_relative_rms"] == 1e-3
    for a, ax in enumerate(model.axes):
        rms = np.sqrt(np.mean(phi[:, :, a] ** 2, axis=0))
        assert np.all(ax.col_scale >= 1e-3 * rms.max() * (1 - 1e-9))
    with pytest.raises(ValueError, match="min_relative_rms"):
        fit_rai2014(p, v, pts, T, y, min_relative_rms=1.5)


def test_the_floor_keeps_an_unroll_near_the_goal() -> None:
    # The synthetic cube below the path (template 3): without the raw-RMS floor the fit keeps columns
    # all but inactive on the data, with huge weights, and the unroll ends metres from the goal (18 m
    # when this test was written; before the QR-based pruning, the report's setting 107 did this).
    from reactive_dmp.demos.synthetic import generate_baseline, generate_setting
    from reactive_dmp.learning import baseline_primitive, training_data
    from reactive_dmp.planning import rollout
    from reactive_dmp.postprocess import PostProcessing

    prim = baseline_primitive(generate_baseline(seed=0, n_demos=21))
    demos = generate_setting("cube", 3, seed=0, n_demos=15)
    assert demos[0].meta["category"] == "below"
    data = training_data(prim, demos)
    # every row, as the report fits it: which fit blows up depends on its exact inputs
    rows = np.arange(data.n)
    durations = np.array([d.duration for d in demos])
    n = len(demos)

    def worst_goal_distance(min_relative_rms: float) -> float:
        model = fit_rai2014(data.p[rows], data.v[rows], data.obstacle_points[rows], data.duration[rows],
                            data.targets[rows], min_relative_rms=min_relative_rms)
        ro = rollout(prim, starts=np.broadcast_to(prim.start, (n, 3)), goals=np.broadcast_to(prim.goal, (n, 3)),
                     durations=durations, obstacle_points=[demos[0].obstacles[0].points()], model=model,
                     post=PostProcessing.paper())  # the return pull would hold even a diverging fit
        return float(np.max(np.linalg.norm(ro.final_positions() - prim.goal, axis=1)))

    assert worst_goal_distance(1e-3) < 0.05
    assert worst_goal_distance(0.0) > 1.0  # the rule is what keeps it bounded


@pytest.mark.parametrize("shape", ["sphere", "cube"])
def test_pruning_does_not_follow_rounding_noise(shape: str) -> None:
    """The kernel columns are nearly collinear: a relative change of 1e-15 in the design must not
    change which columns the pre-pruning keeps (with VIFs from the inverse of the Gram matrix it did,
    in 10 (sphere) and 11 (cube) of these 15 perturbations when this test was written)."""
    from reactive_dmp.demos.synthetic import generate_baseline, generate_setting
    from reactive_dmp.learning import baseline_primitive, training_data
    from reactive_dmp.training.rai2014 import prune_columns, rai2014_features

    prim = baseline_primitive(generate_baseline(seed=0, n_demos=5))
    demos = generate_setting(shape, 0, seed=0, n_demos=5)
    data = training_data(prim, demos)
    phi = rai2014_features(data.p, data.v, data.obstacle_points, data.duration)
    for axis in range(3):
        pa = phi[:, :, axis]
        rms = np.sqrt(np.mean(pa * pa, axis=0))
        z = (pa / np.where(rms > 0, rms, 1.0))[:, rms >= 1e-3 * rms.max()]
        kept, cond = prune_columns(z)
        assert cond <= 100.0 and kept.size > 0
        for k in range(5):
            noisy = z * (1.0 + 1e-15 * np.random.default_rng(k).standard_normal(z.shape))
            np.testing.assert_array_equal(prune_columns(noisy)[0], kept)


def test_training_data_features_per_obstacle_allow_different_point_counts() -> None:
    """Rai-2014 averages over an obstacle's points (REFERENCE §7), so obstacles described by different
    numbers of points train together; with equal counts the per-obstacle features are the stacked ones."""
    from reactive_dmp.demos.synthetic import generate_baseline, generate_setting
    from reactive_dmp.learning import baseline_primitive, train_from_demonstrations, training_data

    prim = baseline_primitive(generate_baseline(seed=0, n_demos=3))
    spheres = generate_setting("sphere", 0, seed=0, n_demos=2)
    cylinders = generate_setting("cylinder", 0, seed=0, n_demos=2)
    assert len(spheres[0].obstacles[0].points()) != len(cylinders[0].obstacles[0].points())
    same = training_data(prim, spheres)
    np.testing.assert_array_equal(same.rai2014_features(),
                                  rai2014_features(same.p, same.v, same.obstacle_points, same.duration))
    mixed = training_data(prim, spheres + cylinders)
    with pytest.raises(ValueError, match="different numbers of points"):
        mixed.obstacle_points  # noqa: B018 - the stacked form cannot exist
    phi = mixed.rai2014_features()
    rows = mixed.demo_index == mixed.demo_index.max()  # the last cylinder demo's rows, alone
    np.testing.assert_array_equal(phi[rows], rai2014_features(mixed.p[rows], mixed.v[rows],
                                                              mixed.clouds[-1], mixed.duration[rows]))
    art = train_from_demonstrations([], spheres + cylinders, algorithm="rai2014", primitive=prim)
    assert art.kind == "rai2014" and np.all(np.isfinite(art.metrics["nmse_train"]))
