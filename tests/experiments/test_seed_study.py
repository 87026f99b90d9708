"""The seed study: one dataset, several training seeds, Table II and III numbers per seed."""

from __future__ import annotations

import json

import numpy as np
import pytest

from reactive_dmp.artifacts import ModelArtifact
from reactive_dmp.demos.synthetic import generate_dataset
from reactive_dmp.experiments.paper import ExperimentConfig
from reactive_dmp.experiments.seed_study import COLUMNS, main, seed_study, study_markdown
from reactive_dmp.experiments.unseen import run_unseen
from reactive_dmp.learning import baseline_primitive, train_from_demonstrations
from reactive_dmp.planning import PlanCheck


def _small() -> ExperimentConfig:
    cfg = ExperimentConfig(shapes=("sphere",), n_settings=2, n_demos=3, n_baseline=5)
    cfg.train_options.update(max_epochs=5, closed_loop_rounds=1, candidates=1)
    return cfg


def test_each_row_is_the_model_that_seed_trains(tmp_path):
    cfg = _small()
    study = seed_study([0, 7], cfg, progress=None, models_dir=tmp_path / "models")
    assert [(r["shape"], r["seed"]) for r in study["rows"]] == [("sphere", 0), ("sphere", 7)]
    # seed 7's row: the same training done directly, scored on the 63 unseen spheres
    ds = generate_dataset(seed=cfg.seed, shapes=cfg.shapes, n_settings=2, n_demos=3, n_baseline=5)
    prim = baseline_primitive(ds.baseline())
    art = train_from_demonstrations([], ds.with_obstacles(), seed=7, primitive=prim, progress=False,
                                    **{**cfg.train_options, **cfg.multi_setting_options})
    direct = run_unseen(prim, art.coupling_model()).summary()
    row = study["rows"][1]
    assert row["unseen_hits"] == direct["hits"]
    assert row["unseen_d_n_min"] == direct["obstacle_distance_min"]
    checked = run_unseen(prim, art.coupling_model(), check=PlanCheck()).summary()
    assert row["checked_unseen_hits"] == checked["hits"] <= row["unseen_hits"]
    assert row["checked_unseen_goal_max_m"] == checked["goal_distance_max"]
    from reactive_dmp.postprocess import PostProcessing

    bare = run_unseen(prim, art.coupling_model(), post=PostProcessing.paper()).summary()
    assert row["unseen_goal_max_without_pull_m"] == bare["goal_distance_max"]
    assert row["unseen_hits_without_pull"] == bare["hits"]
    hits = run_unseen(prim, art.coupling_model()).hits
    assert row["unseen_hit_settings"] == (np.flatnonzero(hits) + 1).tolist()
    # the saved model is that one
    assert sorted(p.name for p in (tmp_path / "models").iterdir()) == ["sphere-seed0.json", "sphere-seed7.json"]
    saved = ModelArtifact.load(tmp_path / "models" / "sphere-seed7.json")
    assert saved.coupling == art.coupling
    assert run_unseen(prim, saved.coupling_model()).summary() == direct
    s = study["summary"]["sphere"]
    for c in COLUMNS:
        values = [r[c] for r in study["rows"]]
        assert s[c]["min"] == min(values) and s[c]["max"] == max(values)
        assert s[c]["median"] == np.median(values)
    md = study_markdown(study)
    assert md.count("\n| sphere |") == 3  # two seeds and the summary line
    # the true-shape columns: the model's closest approach to its training obstacles' true surfaces
    from reactive_dmp.experiments.paper import score_unrolls

    per_setting = [float(score_unrolls(prim, art.coupling_model(), v[0].obstacles[0],
                                       [float(d.duration) for d in v])["min_clearance"].min())
                   for k, v in ds.by_setting().items() if k != "baseline"]
    clearance = min(per_setting)
    assert row["multi_clearance_min_m"] == pytest.approx(clearance, abs=1e-12)
    assert row["multi_true_shape_hits"] == sum(c <= 0.0 for c in per_setting)
    assert f"| {row['multi_true_shape_hits']} | {clearance:.3f} |" in md
    # a study written before those columns still renders, with dashes
    old = {**study, "rows": [{k: v for k, v in r.items() if not k.startswith("multi_true") and
                              k != "multi_clearance_min_m"} for r in study["rows"]],
           "summary": {"sphere": {c: v for c, v in s.items() if c in COLUMNS[:8]}}}
    assert study_markdown(old).count("| — | — |") == 3


def test_cli_rejects_bad_seeds(capsys):
    with pytest.raises(SystemExit):
        main(["--seeds", "0,x"])
    assert "--seeds must be comma-separated integers" in capsys.readouterr().err


def test_cli_passes_set_options_to_the_multi_setting_training(tmp_path, capsys):
    out = tmp_path / "study.json"
    assert main(["--seeds", "3", "--settings", "1", "--demos", "3", "--shapes", "sphere", "--set", "max_epochs=4",
                 "--set", "closed_loop_rounds=1", "--set", "candidates=1", "--set", "closed_loop_stiffness=2",
                 "--json", str(out), "--save-models", str(tmp_path / "m")]) == 0
    study = json.loads(out.read_text())
    assert ModelArtifact.load(tmp_path / "m" / "sphere-seed3.json").kind == "nn"
    assert study["multi_setting_options"] == {"restarts": 1, "max_epochs": 4, "closed_loop_rounds": 1,
                                              "candidates": 1, "closed_loop_stiffness": 2}
    assert [r["seed"] for r in study["rows"]] == [3]
    assert "closed_loop_stiffness" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["--seeds", "0", "--set", "closed_loop_stiffness"])
    assert "--set takes OPTION=VALUE" in capsys.readouterr().err


def test_cli_passes_demonstrator_options_to_the_dataset(tmp_path, capsys, monkeypatch):
    import reactive_dmp.experiments.seed_study as study_module

    configs = []

    def recording(*args, **kwargs):
        configs.append(kwargs.get("config"))
        return generate_dataset(*args, **kwargs)

    monkeypatch.setattr(study_module, "generate_dataset", recording)
    out = tmp_path / "study.json"
    assert main(["--seeds", "0", "--settings", "1", "--demos", "3", "--shapes", "sphere", "--set", "max_epochs=3",
                 "--set", "closed_loop_rounds=0", "--set", "candidates=1",
                 "--demonstrator", "detour_profile=submovement", "--json", str(out)]) == 0
    study = json.loads(out.read_text())
    assert [c.detour_profile for c in configs] == ["submovement"]  # the dataset was made with it
    assert study["demonstrator_options"] == {"detour_profile": "submovement"}
    assert "Demonstrator options: `{\"detour_profile\": \"submovement\"}`" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["--seeds", "0", "--demonstrator", "detour_profile=zigzag"])
    assert "--demonstrator: DemonstratorConfig.detour_profile" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--seeds", "0", "--demonstrator", "no_such_option=1"])
    assert "--demonstrator:" in capsys.readouterr().err
