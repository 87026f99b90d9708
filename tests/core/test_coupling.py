"""Coupling models: numpy and torch paths, the authors' format, the project's artifact, generalisation."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from reactive_dmp.coupling import MinMaxMLP, NeuralCoupling, load_authors_network
from reactive_dmp.obstacles import reference_sphere_points
from reactive_dmp.planning import rollout
from tests.conftest import AUTHORS_NETWORK_DIR


def test_numpy_and_torch_paths_agree(authors_network, real_samples):
    x, _ = real_samples
    module = authors_network.torch_module()
    with torch.no_grad():
        t_out = module(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(authors_network.predict(x), t_out, atol=1e-9, rtol=0)


def test_bounded_output_caps_coupling(authors_network):
    huge = np.full((4, 17), 1e6)
    out = authors_network.predict(huge)
    p = authors_network.params
    lo = p.y_offset
    hi = p.y_offset + 2 / p.y_gain
    assert np.all(out >= lo - 1e-9) and np.all(out <= hi + 1e-9)


def test_project_artifact_round_trip(tmp_path, authors_network, real_samples):
    path = tmp_path / "net.json"
    authors_network.save(path)
    again = NeuralCoupling.load(path)
    np.testing.assert_array_equal(again.predict(real_samples[0]), authors_network.predict(real_samples[0]))
    assert json.loads(path.read_text())["layer_sizes"] == [17, 20, 10, 3]


def test_artifact_refuses_garbage(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="cannot read"):
        NeuralCoupling.load(bad)
    bad.write_text(json.dumps({"format": "reactive_dmp.minmax_mlp/1", "weights": [[[1.0]]]}))
    with pytest.raises(ValueError, match="lacks field"):
        NeuralCoupling.load(bad)
    data = load_authors_network(AUTHORS_NETWORK_DIR).to_json_dict()
    data["weights"][0][0][0] = float("nan")
    bad.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="finite"):
        NeuralCoupling.load(bad)


def test_authors_loader_reads_other_widths(tmp_path):
    rng = np.random.default_rng(1)
    for name, shape in {"IW1_1": (8, 17), "b1": (8,), "LW2_1": (5, 8), "b2": (5,), "LW3_2": (3, 5), "b3": (3,),
                        "x1_step1_xoffset": (17,), "x1_step1_gain": (17,), "y1_step1_xoffset": (3,),
                        "y1_step1_gain": (3,)}.items():
        arr = rng.uniform(0.1, 1.0, size=shape)
        np.savetxt(tmp_path / f"{name}.txt", np.atleast_2d(arr) if len(shape) == 2 else arr)
    for name in ("x1_step1_ymin", "y1_step1_ymin"):
        (tmp_path / f"{name}.txt").write_text("-1\n")
    net = NeuralCoupling(load_authors_network(tmp_path))
    assert net.params.layer_sizes == [17, 8, 5, 3]
    assert net.predict(np.zeros((2, 17))).shape == (2, 3)
    (tmp_path / "LW2_1.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match="layer 1"):
        load_authors_network(tmp_path)


def _write_authors_network(folder, widths, rng) -> None:
    """Random weights in the authors' file layout for layer sizes 17 -> widths -> 3."""
    sizes = [17, *widths, 3]
    for k in range(1, len(sizes)):
        w = rng.uniform(-1.0, 1.0, size=(sizes[k], sizes[k - 1]))
        np.savetxt(folder / ("IW1_1.txt" if k == 1 else f"LW{k}_{k - 1}.txt"), w)
        np.savetxt(folder / f"b{k}.txt", rng.uniform(-1.0, 1.0, size=sizes[k]))
    for side, n in (("x", 17), ("y", 3)):
        np.savetxt(folder / f"{side}1_step1_xoffset.txt", rng.uniform(-1.0, 0.0, size=n))
        np.savetxt(folder / f"{side}1_step1_gain.txt", rng.uniform(0.5, 2.0, size=n))
        (folder / f"{side}1_step1_ymin.txt").write_text("-1\n")


@pytest.mark.parametrize("widths", [(30,), (15, 8), (20, 1), (1, 10), (12, 8, 5)])
def test_authors_loader_reads_any_chain_of_layers(tmp_path, widths):
    rng = np.random.default_rng(len(widths))
    _write_authors_network(tmp_path, widths, rng)
    net = NeuralCoupling(load_authors_network(tmp_path))
    assert net.params.layer_sizes == [17, *widths, 3]
    # the loaded net computes what its files say: a forward pass by hand from the same files
    x = rng.normal(size=(4, 17))
    a = (x - np.loadtxt(tmp_path / "x1_step1_xoffset.txt")) * np.loadtxt(tmp_path / "x1_step1_gain.txt") - 1
    n = len(widths) + 1
    for k in range(1, n + 1):
        w = np.loadtxt(tmp_path / ("IW1_1.txt" if k == 1 else f"LW{k}_{k - 1}.txt"), ndmin=2)
        a = a @ w.T + np.loadtxt(tmp_path / f"b{k}.txt", ndmin=1)
        a = np.tanh(a) if k == n else np.maximum(a, 0)
    expected = (a + 1) / np.loadtxt(tmp_path / "y1_step1_gain.txt") + np.loadtxt(tmp_path / "y1_step1_xoffset.txt")
    np.testing.assert_allclose(net.predict(x), expected, rtol=1e-12, atol=1e-12)


def test_authors_loader_names_the_file_that_breaks_the_chain(tmp_path):
    _write_authors_network(tmp_path, (20, 10), np.random.default_rng(0))
    np.savetxt(tmp_path / "LW4_3.txt", np.ones((3, 3)))  # a fourth layer's weights without b4
    with pytest.raises(ValueError, match=r"lacks b4.txt \(for LW4_3.txt\)"):
        load_authors_network(tmp_path)
    (tmp_path / "LW4_3.txt").unlink()
    (tmp_path / "b2.txt").unlink()  # the second layer's weights are there, its biases not
    with pytest.raises(ValueError, match=r"lacks b2.txt \(for LW2_1.txt\)"):
        load_authors_network(tmp_path)
    (tmp_path / "LW2_1.txt").unlink()  # now the chain ends at b1, so LW3_2 and b3 are strays
    with pytest.raises(ValueError, match="LW3_2.txt, b3.txt do not fit"):
        load_authors_network(tmp_path)
    (tmp_path / "b1.txt").unlink()
    with pytest.raises(ValueError, match="lacks b1.txt"):
        load_authors_network(tmp_path)


def test_wrong_feature_count_is_refused():
    p = MinMaxMLP.from_minmax([np.ones((3, 5))], [np.zeros(3)], np.zeros(5), np.ones(5), np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match="17 features"):
        NeuralCoupling(p)


def _rotate_about_vertical(points, pivot, angle):
    c, s = np.cos(angle), np.sin(angle)
    r = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    return (np.asarray(points) - pivot) @ r.T + pivot


@pytest.mark.parametrize("rule, horizontal", [("paper", False), ("reference", True)])
def test_local_frame_generalises_spatially(authors_primitive, authors_network, rule, horizontal):
    """Paper Fig. 3: rotate start, goal and obstacle about the vertical through the start."""
    from dataclasses import replace

    prim = replace(authors_primitive, frame_rule=rule)
    start, goal = prim.start.copy(), prim.goal.copy()
    if horizontal:  # the reference blend is exactly symmetric only for a level movement
        goal[2] = start[2]
    obstacle = reference_sphere_points(0.5 * (start + goal) + [0.0, 0.01, -0.01], 0.05)
    base = rollout(prim, start, goal, obstacle_points=[obstacle], model=authors_network)
    for angle in (np.pi, np.pi / 3):
        rot = rollout(prim, start, _rotate_about_vertical(goal, start, angle),
                      obstacle_points=[_rotate_about_vertical(obstacle, start, angle)], model=authors_network)
        np.testing.assert_allclose(rot.positions[0], _rotate_about_vertical(base.positions[0], start, angle),
                                   atol=1e-9, rtol=0)
        world = rollout(prim, start, _rotate_about_vertical(goal, start, angle), frame_rule="identity",
                        obstacle_points=[_rotate_about_vertical(obstacle, start, angle)], model=authors_network)
        gap = np.linalg.norm(world.positions[0] - _rotate_about_vertical(base.positions[0], start, angle), axis=1)
        assert gap.max() > 0.05  # without the local frame the plan does not turn with the scene
    assert np.abs(base.coupling).max() > 1.0  # the obstacle really coupled


def test_a_model_artifact_is_refused_where_its_plans_would_be_wrong(authors_network, authors_primitive) -> None:
    """An imported artifact is checked before it is registered: a primitive whose own unroll overflows
    or runs away, a negative gain, fields this version would drop, other features, an endless name."""
    from reactive_dmp.artifacts import MAX_NAME_CHARS, ModelArtifact

    good = ModelArtifact.from_model("authors", authors_network, authors_primitive).to_json_dict()
    assert ModelArtifact.from_json_dict(json.loads(json.dumps(good))).name == "authors"

    def refused(change, why: str) -> None:  # noqa: ANN001
        data = json.loads(json.dumps(good))
        change(data)
        with pytest.raises(ValueError, match=why):
            ModelArtifact.from_json_dict(data)

    refused(lambda d: d["primitive"].update(weights=(np.array(d["primitive"]["weights"]) * 1e306).tolist()),
            r"'primitive': its uncoupled unroll from start to goal is not finite")
    refused(lambda d: d["primitive"].update(weights=(np.array(d["primitive"]["weights"]) * 50).tolist()),
            r"'primitive': its uncoupled unroll from start to goal ends .* m from the goal, more than 30%")
    refused(lambda d: d["primitive"]["config"].update(alpha_z=-25.0), "alpha_z must be a positive finite number")
    refused(lambda d: d["primitive"]["config"].update(beta_z=0), "beta_z must be a positive finite number")
    refused(lambda d: d.update(comment="hi"), r"unknown field\(s\) 'comment'")
    refused(lambda d: d["features"].update(nearest_points=0), "'features' describes other inputs")
    refused(lambda d: d["features"]["names"].reverse(), "'features' describes other inputs")
    refused(lambda d: d.update(name="x" * (MAX_NAME_CHARS + 1)), f"longer than {MAX_NAME_CHARS} characters")
