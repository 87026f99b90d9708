"""The experiments harness on a reduced dataset: every table, the JSON and the figures are produced."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from reactive_dmp.experiments.paper import ExperimentConfig, run_experiments, score_unrolls
from tests.conftest import SHARED_DATA


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("exp")
    cfg = ExperimentConfig(n_settings=1, n_demos=3, n_baseline=4, train_options={"max_epochs": 60, "restarts": 1})
    results = run_experiments("all", out, cfg, real_data_dir=SHARED_DATA, progress=None, command="test")
    return out, results


def test_all_outputs_written(report):
    out, results = report
    for name in ("report.md", "results.json", "fig5_nmse_histograms.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert sorted(p.name for p in out.glob("unroll_*.png")) == [
        "unroll_cube_setting41.png", "unroll_cylinder_setting81.png", "unroll_sphere_setting1.png"]
    data = json.loads((out / "results.json").read_text())
    assert set(data) >= {"per_setting", "multi_setting", "unseen", "real_samples", "commit", "config"}
    # what the models trained with, the given options over each experiment's own (not just the latter)
    assert data["config"]["per_setting_training"] == {"candidates": 3, "race": False, "max_epochs": 60, "restarts": 1,
                                                      "lm_config": {"float32_cholesky": True}}
    assert data["config"]["multi_setting_training"] == {"restarts": 1, "max_epochs": 60}
    assert ExperimentConfig(train_options={"restarts": 4}).multi_setting_training()["restarts"] == 4
    md = (out / "report.md").read_text()
    for heading in ("Per setting (Table I)", "Multi setting (Table II)", "Unseen settings (Table III)",
                    "Far obstacles (not in the paper)", "823 real samples"):
        assert heading in md
    assert "(paper)" in md and "(ours)" in md
    assert "| sphere + plan check (ours) |" in md and "are not the paper's" in md
    # Table II shows the true-shape clearance beside the paper's virtual-sphere numbers, as Table I does
    table_ii = md.split("## Multi setting (Table II)")[1].split("##")[0]
    unrolled = results["multi_setting"]["shapes"]["cylinder"]["Unrolled"]
    row = next(line for line in table_ii.splitlines() if line.startswith("| cylinder | Unrolled (ours) |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert "true-shape clearance min (m)" in table_ii
    assert cells[-2:] == [f"{unrolled['clearance_min_m']:.3f}", f"{unrolled['true_shape_hits']} / {unrolled['n']}"]


def test_tables_are_consistent_with_scenarios(report):
    _, results = report
    ps = results["per_setting"]
    assert len(ps["scenarios"]) == 3
    table = ps["table"]
    assert set(table) == {"Initial", "Rai-2014", "Neural network", "Demonstrations"}
    nn_min = min(r["nn"]["min_distance"] for r in ps["scenarios"])
    assert table["Neural network"]["obstacle_distance_min"] == pytest.approx(nn_min)
    hits = sum(r["initial"]["min_distance"] <= 0 for r in ps["scenarios"])
    assert table["Initial"]["hits"] == hits
    # the demonstrations clear their obstacles' true surfaces by construction (the paper's virtual
    # sphere can be larger than a cube or cylinder, so its hits may not be 0)
    assert table["Demonstrations"]["true_shape_hits"] == 0
    assert table["Demonstrations"]["clearance_min_m"] > 0.01
    models = {"sphere", "cube", "cylinder", "all shapes"}
    assert set(results["unseen"]) == {"Initial", *models, *(m + " + plan check" for m in models)}
    assert results["unseen"]["Initial"]["n"] == 63
    for m in models:  # the check keeps a plan or swaps it for a clearer one, never a closer one
        plain, checked = results["unseen"][m], results["unseen"][m + " + plan check"]
        assert checked["hits"] <= plain["hits"]
        assert checked["obstacle_distance_min"] >= plain["obstacle_distance_min"]
        assert 0 <= checked["scaled_plans"] <= 63
    real = results["real_samples"]
    assert real["n"] == 823 and len(real["ours"]["nmse_test"]) == 3
    assert set(results["far_obstacles"]) == models
    for far in results["far_obstacles"].values():
        assert set(far["gated"]) == {"0.15", "0.3", "0.5", "1", "2"}
        # 2 m away is beyond any training obstacle: the gate leaves the plan exactly the uncoupled one
        assert far["gated"]["2"]["deviation_max"] < 1e-9
        assert far["ungated"]["2"]["deviation_max"] >= far["gated"]["2"]["deviation_max"]


def test_score_unrolls_measures_the_virtual_sphere(authors_primitive):
    from reactive_dmp.obstacles import Sphere

    c = 0.5 * (authors_primitive.start + authors_primitive.goal)
    s = score_unrolls(authors_primitive, None, Sphere(position=c, radius=0.05), [authors_primitive.duration])
    assert s["min_distance"][0] < 0  # the straight baseline runs through a sphere on its path
    assert s["min_clearance"][0] < 0
    far = score_unrolls(authors_primitive, None, Sphere(position=c + [0, 0.5, 0], radius=0.05), [1.6, 2.0])
    assert np.all(far["min_distance"] > 5) and far["positions"].shape[0] == 2
    # the virtual sphere of the 35-point cloud is 34/35 of the true radius
    assert far["min_clearance"][0] == pytest.approx(0.05 * (far["min_distance"][0] * 34 / 35 + 34 / 35) - 0.05,
                                                    abs=1e-3)


def test_unknown_experiment_is_refused(tmp_path):
    with pytest.raises(ValueError, match="per-setting"):
        run_experiments("everything", tmp_path)


def test_real_samples_with_a_single_row_are_refused_by_count(tmp_path) -> None:  # noqa: ANN001
    from reactive_dmp.experiments.paper import real_samples

    folder = tmp_path / "static_obs" / "neural_nets" / "pmnn" / "unroll_test_dataset"
    folder.mkdir(parents=True)
    np.savetxt(folder / "subsampled_test_unroll_prim_1_X_raw_obs_avoid.txt", np.ones((1, 17)))
    np.savetxt(folder / "subsampled_test_unroll_prim_1_Ct_target_obs_avoid.txt", np.ones((1, 3)))
    with pytest.raises(ValueError, match="need at least .* samples to train, got 1"):
        real_samples(tmp_path, ExperimentConfig())


@pytest.mark.parametrize("folder, hint", [("missing", None), ("static_obs", "not static_obs itself")])
def test_a_wrong_real_data_folder_fails_before_anything_runs(tmp_path, monkeypatch, folder, hint) -> None:  # noqa: ANN001
    import reactive_dmp.demos.synthetic as synthetic

    def never(**kw):  # noqa: ANN003, ANN202
        raise AssertionError("the experiments ran before the real-data folder was checked")

    monkeypatch.setattr(synthetic, "generate_dataset", never)
    data_dir = tmp_path / "nope" if folder == "missing" else SHARED_DATA / "static_obs"
    out = tmp_path / "out"
    with pytest.raises(ValueError, match="subsampled_test_unroll_prim_1_X_raw_obs_avoid.txt") as info:
        run_experiments("per-setting", out, real_data_dir=data_dir, progress=None)
    assert str(data_dir) in str(info.value)
    assert hint is None or hint in str(info.value)
    assert not out.exists()


def test_cli_reports_a_wrong_real_data_folder(tmp_path, capsys) -> None:  # noqa: ANN001
    from reactive_dmp.cli import main

    rc = main(["experiment", "per-setting", "--out", str(tmp_path / "out"), "--settings", "1", "--demos", "1",
               "--baseline", "1", "--real-data", str(tmp_path / "nope")])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("error: real data: ") and "unroll_test_dataset" in err


def test_a_per_setting_net_above_the_nmse_limit_is_trained_again(monkeypatch) -> None:  # noqa: ANN001
    """The per-setting target's retries (``ExperimentConfig.per_setting_nmse_limit``): the next candidate
    seeds, one at a time, until one passes its closed-loop check and meets the limit; else the first net."""
    from types import SimpleNamespace

    import reactive_dmp.experiments.paper as paper

    # seed -> (worst NMSE over the axes, closed-loop pass)
    nets = {0: (0.2, True), 1000: (0.05, False), 2000: (0.08, True), 3000: (0.01, True)}
    calls = []

    def fake_training(baseline, demos, *, seed, **options):  # noqa: ANN001, ANN202
        calls.append((seed, options.get("candidates")))
        worst, passed = nets[seed]
        return SimpleNamespace(seed=seed, metrics={"nmse_train": [worst / 2, worst, 0.0], "nmse_test": [0.0] * 3,
                                                   "closed_loop": {"passed": passed}})

    monkeypatch.setattr(paper, "train_from_demonstrations", fake_training)
    cfg = ExperimentConfig()
    art, retries = paper._per_setting_net([], None, cfg)
    assert art.seed == 2000  # 1000 meets the limit but fails its closed-loop check
    assert [(r["seed"], r["kept"], r["closed_loop_passed"]) for r in retries] == [(1000, False, False),
                                                                                  (2000, True, True)]
    assert calls == [(0, 3), (1000, 1), (2000, 1)]  # retries train one candidate each
    calls.clear()
    art, retries = paper._per_setting_net([], None, replace(cfg, per_setting_nmse_retries=1))
    assert art.seed == 0 and len(retries) == 1  # none met it: the first net
    art, retries = paper._per_setting_net([], None, replace(cfg, per_setting_nmse_limit=0.3))
    assert art.seed == 0 and retries == []
    art, retries = paper._per_setting_net([], None, replace(cfg, per_setting_nmse_limit=None))
    assert art.seed == 0 and retries == []
