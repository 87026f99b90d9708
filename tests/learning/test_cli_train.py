"""``reactive-dmp train DATASET --out MODEL.json`` on small generated datasets (both layouts)."""

from __future__ import annotations

import copy
import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from reactive_dmp.artifacts import ModelArtifact
from reactive_dmp.cli import main
from reactive_dmp.demos import load_dataset, save_dataset, select_training_demos
from reactive_dmp.obstacles import Box
from reactive_dmp.planning import rollout

# a few epochs, one training, no closed-loop rounds: about a second per training
FAST = ["--max-epochs", "5", "--restarts", "1", "--candidates", "1", "--closed-loop-rounds", "0", "--no-progress"]


@pytest.fixture(scope="module")
def generated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``demos generate --settings 2 --demos 3 --baseline 3`` (spheres and cubes): DIR and DIR/reference."""
    out = tmp_path_factory.mktemp("demos")
    assert main(["demos", "generate", "--out", str(out), "--settings", "2", "--demos", "3", "--baseline", "3",
                 "--shapes", "sphere", "cube"]) == 0
    return out


def train(capsys: pytest.CaptureFixture[str], dataset: Path, out: Path, *extra: str) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main(["train", str(dataset), "--out", str(out), *FAST, *extra])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


@pytest.mark.parametrize("layout", ["dataset", "reference"])
def test_trains_from_either_layout_and_writes_an_artifact_that_plans(generated: Path, tmp_path: Path, layout: str,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    folder = generated if layout == "dataset" else generated / "reference"
    out = tmp_path / "sub" / "model.json"
    rc, stdout, _ = train(capsys, folder, out)
    assert rc == 0
    art = ModelArtifact.load(out)
    assert art.kind == "nn" and art.training["dataset"]["layout"] == layout
    assert art.training["data"]["n_baseline_demos"] == 3 and art.training["data"]["n_demos"] == 12
    assert art.training["data"]["settings"] == ["1", "2", "41", "42"]
    assert art.training["skipped_multi_obstacle_demos"] == 0
    assert set(art.metrics["unseen"]) >= {"hits", "obstacle_distance_min"}
    base = load_dataset(generated).baseline()  # the primitive is fit to the baseline demos
    assert np.allclose(art.primitive.start, np.mean([d.start for d in base], axis=0), atol=1e-3)
    ball = Box(position=(art.primitive.start + art.primitive.goal) / 2, size=np.full(3, 0.05))
    plan = rollout(art.primitive, obstacle_points=[ball.points()], model=art.coupling_model(),
                   post=art.post_processing)
    assert np.isfinite(plan.positions).all()
    assert np.linalg.norm(plan.final_positions()[0] - art.primitive.goal) < 0.1
    for line in ("demos: 3 baseline, 12 avoidance (settings 1, 2, 41, 42; shapes cube, sphere), 0 skipped",
                 "primitive (fit to the 3 baseline demos): start [", "NMSE (x y z): train ",
                 "closed loop on the training settings: ", f"unseen spheres: {art.metrics['unseen']['hits']}/63 hits",
                 f"wrote {out}"):
        assert line in stdout, stdout


def test_the_same_seed_gives_the_same_weights(generated: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    weights = []
    for k, seed in enumerate(("3", "3", "4")):
        rc, _, _ = train(capsys, generated, tmp_path / f"m{k}.json", "--seed", seed, "--shapes", "sphere")
        assert rc == 0
        weights.append(ModelArtifact.load(tmp_path / f"m{k}.json").coupling)
    assert weights[0] == weights[1]
    assert weights[0] != weights[2]  # the seed is used


def test_shapes_settings_and_baseline_settings_select(generated: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    data = tmp_path / "data"
    shutil.copytree(generated, data, ignore=shutil.ignore_patterns("reference"))
    manifest = json.loads((data / "manifest.json").read_text())
    manifest["demos"][2]["setting"] = "second-session"  # the third baseline demo, recorded elsewhere
    (data / "manifest.json").write_text(json.dumps(manifest))

    rc, stdout, _ = train(capsys, data, tmp_path / "a.json", "--shapes", "sphere", "--baseline-settings", "baseline")
    assert rc == 0
    info = ModelArtifact.load(tmp_path / "a.json").training
    assert info["data"]["shapes"] == ["sphere"] and info["data"]["settings"] == ["1", "2"]
    assert info["data"]["n_baseline_demos"] == 2 and "demos: 2 baseline, 6 avoidance" in stdout

    rc, stdout, _ = train(capsys, data, tmp_path / "b.json", "--settings", "2", "41")
    assert rc == 0
    info = ModelArtifact.load(tmp_path / "b.json").training
    assert info["data"]["shapes"] == ["cube", "sphere"] and info["data"]["settings"] == ["2", "41"]
    assert info["data"]["n_baseline_demos"] == 3 and "demos: 3 baseline, 6 avoidance" in stdout


@pytest.mark.parametrize(("extra", "message"), [
    (["--shapes", "cylinder"], "no single-obstacle avoidance demonstrations match --shapes cylinder"),
    (["--shapes", "sphere", "--settings", "41"], "match --shapes sphere --settings 41"),
    (["--baseline-settings", "nowhere"], "no baseline (obstacle-free) demonstrations in settings ['nowhere']"),
])
def test_a_filter_matching_nothing_exits_2(generated: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                           extra: list[str], message: str) -> None:
    rc, _, err = train(capsys, generated, tmp_path / "m.json", *extra)
    assert rc == 2 and err.startswith(f"error: {generated}: ") and message in err, err
    assert not (tmp_path / "m.json").exists()


def test_bad_paths_exit_2_naming_the_path(generated: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    import reactive_dmp.learning as learning

    def refused(*args, **kw):  # noqa: ANN002, ANN003, ANN202 - each case is refused before any training
        raise AssertionError("trained")

    monkeypatch.setattr(learning, "train_from_demonstrations", refused)
    (tmp_path / "empty").mkdir()
    (tmp_path / "file.txt").write_text("x")
    for path, reason in ((tmp_path / "missing", "does not exist"), (tmp_path / "file.txt", "is not a folder"),
                         (tmp_path / "empty", "is neither a dataset folder")):
        rc, _, err = train(capsys, path, tmp_path / "m.json")
        assert rc == 2 and err.startswith(f"error: {path}: {reason}") and "endeff_trajs" in err, err
    rc, _, err = train(capsys, generated, tmp_path / "m.json", "--primitive", str(tmp_path / "none.json"))
    assert rc == 2 and f"error: --primitive {tmp_path / 'none.json'}: " in err, err
    rc, _, err = train(capsys, generated, tmp_path / "empty")  # --out a folder: refused before training
    assert rc == 2 and err.startswith(f"error: {tmp_path / 'empty'}: is a directory"), err
    rc, _, err = train(capsys, generated, tmp_path / "file.txt" / "sub" / "m.json")  # below a file: also before
    assert rc == 2 and err.startswith(f"error: {tmp_path / 'file.txt'}: is not a folder to write"), err
    assert not (tmp_path / "m.json").exists()


def test_a_malformed_demo_file_exits_2_naming_the_file(generated: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    data = tmp_path / "data"
    shutil.copytree(generated, data)
    bad_npz = data / "demos" / "41_2.npz"
    bad_npz.write_bytes(b"not an archive")
    rc, _, err = train(capsys, data, tmp_path / "m.json")
    assert rc == 2 and err.startswith(f"error: {bad_npz}: "), err
    bad_txt = data / "reference" / "2" / "endeff_trajs" / "3.txt"
    lines = bad_txt.read_text().splitlines()
    lines[10] = " ".join(["nan"] * 10)
    bad_txt.write_text("\n".join(lines) + "\n")
    rc, _, err = train(capsys, data / "reference", tmp_path / "m.json")
    assert rc == 2 and err.startswith(f"error: {bad_txt}: ") and "NaN" in err, err
    assert not (tmp_path / "m.json").exists()


def test_demos_among_several_obstacles_are_skipped_and_counted(generated: Path, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    ds = load_dataset(generated)
    crowded = copy.deepcopy(ds.with_obstacles()[0])
    crowded.name = "two-obstacles"
    crowded.obstacles = [crowded.obstacles[0], Box(position=np.array([0.3, 1.7, 1.3]), size=np.full(3, 0.05))]
    ds.demos.append(crowded)
    save_dataset(ds, tmp_path / "data")
    rc, stdout, _ = train(capsys, tmp_path / "data", tmp_path / "m.json")
    assert rc == 0 and "12 avoidance" in stdout and "1 skipped (several obstacles)" in stdout, stdout
    info = ModelArtifact.load(tmp_path / "m.json").training
    assert info["skipped_multi_obstacle_demos"] == 1 and info["data"]["n_demos"] == 12
    # the library's rule, which the server's training job applies too
    chosen = select_training_demos(ds, shapes=["mixed"])
    assert chosen.demos == [] and chosen.n_multi_obstacle == 1 and len(chosen.baseline) == 3


def test_primitive_from_a_model_artifact(generated: Path, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, _ = train(capsys, generated, tmp_path / "first.json", "--shapes", "cube")
    assert rc == 0
    first = ModelArtifact.load(tmp_path / "first.json")
    # told apart from a primitive fit again
    donor = dataclasses.replace(first.primitive, goal=first.primitive.goal + np.array([0.0, 0.0, 0.01]))
    first.primitive = donor
    first.save(tmp_path / "donor.json")
    # no baseline demos selected: the primitive comes from the artifact
    for extra in (["--baseline-settings", "nowhere"], []):  # with or without baseline demos: the artifact's
        rc, stdout, _ = train(capsys, generated, tmp_path / "m.json", "--primitive", str(tmp_path / "donor.json"),
                              "--shapes", "sphere", *extra)
        assert rc == 0 and "demos: 0 baseline, 6 avoidance" in stdout and f"primitive (from {tmp_path}" in stdout
        art = ModelArtifact.load(tmp_path / "m.json")
        assert np.array_equal(art.primitive.goal, donor.goal) and np.array_equal(art.primitive.weights, donor.weights)
        assert art.training["data"]["n_baseline_demos"] == 0


def test_training_warnings_are_printed(generated: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                       monkeypatch: pytest.MonkeyPatch) -> None:
    import reactive_dmp.learning as learning

    train_from_demonstrations = learning.train_from_demonstrations

    def warned(*args, **kw):  # noqa: ANN002, ANN003, ANN202
        art = train_from_demonstrations(*args, **kw)
        art.training["warnings"] = ["setting 41: demos disagree", "few baseline demos"]
        return art

    monkeypatch.setattr(learning, "train_from_demonstrations", warned)
    rc, stdout, _ = train(capsys, generated, tmp_path / "m.json", "--shapes", "cube")
    assert rc == 0
    assert stdout.rstrip().endswith("warning: setting 41: demos disagree\nwarning: few baseline demos"), stdout


def test_help_names_the_library_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    import inspect

    from reactive_dmp.learning import train_from_demonstrations

    defaults = inspect.signature(train_from_demonstrations).parameters
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for key in ("candidates", "closed_loop_rounds"):
        assert f"(default: the library's, {defaults[key].default})" in text, key
    assert defaults["fade_aware"].default is True and "--no-fade-aware" in text
    assert defaults["unroll_tuning"].default is True and "--no-unroll-tuning" in text


def test_train_names_fit_an_artifact(tmp_path) -> None:  # noqa: ANN001
    """The default name of a model trained from a folder with a long name is cut to what an artifact
    takes, and a --name that an artifact would refuse is refused before training."""
    import json

    import pytest

    from reactive_dmp.artifacts import MAX_NAME_CHARS, ModelArtifact
    from reactive_dmp.cli import main
    from reactive_dmp.demos.synthetic import demos_generate_main

    folder = tmp_path / ("d" * 120)
    demos_generate_main(folder, n_settings=1, n_demos=2, n_baseline=3, shapes=("sphere",), quiet=True,
                        reference_layout=False)
    with pytest.raises(SystemExit):
        main(["train", str(folder), "--out", str(tmp_path / "m.json"), "--name", "x" * (MAX_NAME_CHARS + 1)])
    assert not (tmp_path / "m.json").exists()
    assert main(["train", str(folder), "--out", str(tmp_path / "m.json"), "--max-epochs", "3", "--candidates", "1",
                 "--closed-loop-rounds", "0", "--no-progress"]) == 0
    name = ModelArtifact.load(tmp_path / "m.json").name
    assert len(name) <= MAX_NAME_CHARS and name.endswith("-nn-seed0") and name.startswith("ddd")
    long = json.loads((tmp_path / "m.json").read_text())
    long["name"] = "y" * 300
    assert ModelArtifact.loads(json.dumps(long), name="renamed").name == "renamed"  # an import may rename it


def test_train_preprocesses_raw_captures_when_asked(tmp_path, capsys) -> None:  # noqa: ANN001
    """Raw 1 kHz captures (marker noise, no filtering) fit a primitive that ends far from its goal:
    train refuses them and names --preprocess, which trains on them after the reference preprocessing."""
    import json

    import numpy as np

    from reactive_dmp.artifacts import ModelArtifact
    from reactive_dmp.cli import main
    from reactive_dmp.demos.synthetic import generate_baseline, generate_setting

    entries = []
    for i, d in enumerate(generate_baseline(n_demos=3) + generate_setting("sphere", 0, n_demos=2)):
        t = np.arange(0.0, d.t[-1], 0.001)
        p = np.column_stack([np.interp(t, d.t, d.positions[:, k]) for k in range(3)])
        p += np.random.default_rng(i).normal(0, 0.0003, p.shape)
        rows = ["t,x,y,z"] + [",".join(repr(float(v)) for v in (a, *xyz)) for a, xyz in zip(t, p, strict=True)]
        (tmp_path / f"{i}.csv").write_text("\n".join(rows))
        entry = {"file": f"{i}.csv", "setting": d.setting}
        if d.obstacles:
            entry["obstacles"] = [o.to_dict() for o in d.obstacles]
        entries.append(entry)
    (tmp_path / "manifest.json").write_text(json.dumps({"demos": entries}))
    quick = ["--max-epochs", "3", "--candidates", "1", "--closed-loop-rounds", "0", "--no-progress"]
    assert main(["train", str(tmp_path), "--out", str(tmp_path / "raw.json"), *quick]) != 0
    assert "reactive-dmp train --preprocess" in capsys.readouterr().err
    assert not (tmp_path / "raw.json").exists()
    assert main(["train", str(tmp_path), "--out", str(tmp_path / "m.json"), "--preprocess", *quick]) == 0
    art = ModelArtifact.load(tmp_path / "m.json")
    assert art.primitive.amplitude > 0.6


def test_the_report_warns_when_the_unseen_plans_miss_the_goal(tmp_path) -> None:
    """A model whose unseen-benchmark plans end far from the goal (a diverging Rai-2014 fit ended one
    25 m away) is written, but the report says so, by the rule that keeps if_better from activating it."""
    import copy

    from reactive_dmp.artifacts import ModelArtifact
    from reactive_dmp.cli_train import summary
    from tests.conftest import PROJECT_ROOT

    art = ModelArtifact.load(PROJECT_ROOT / "models" / "default.json")
    kw = {"layout": "dataset", "n_baseline": 21, "n_demos": 10, "n_skipped": 0, "primitive_from": None,
          "out": tmp_path / "m.json", "seconds": 1.0}
    assert "on the unseen spheres" not in summary(art, **kw)  # the shipped model's plans arrive
    bad = copy.deepcopy(art)
    bad.metrics["unseen"]["goal_distance_max"] = 25.5
    report = summary(bad, **kw)
    assert "warning: on the unseen spheres a plan ends 25.5 m from the goal" in report, report
    assert "would not activate this model" in report


def test_no_unroll_tuning_keeps_the_fitted_net(generated: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, _ = train(capsys, generated, tmp_path / "tuned.json")
    assert rc == 0
    tuned = ModelArtifact.load(tmp_path / "tuned.json").training
    assert tuned["unroll_tuning"]["steps"] == 60  # five epochs fail the closed-loop check: tuned
    rc, _, _ = train(capsys, generated, tmp_path / "plain.json", "--no-unroll-tuning")
    assert rc == 0
    assert "unroll_tuning" not in ModelArtifact.load(tmp_path / "plain.json").training


def test_unroll_tuning_options_reach_the_tuning(generated: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "short.json"
    rc, _, err = train(capsys, generated, out, "--unroll-tuning", "steps=7", "--unroll-tuning", "surface_margin=null")
    assert rc == 0, err
    record = ModelArtifact.load(out).training["unroll_tuning"]
    assert record["options"]["steps"] == 7 and record["options"]["surface_margin"] is None
    assert len(record["loss"]) == 7 and {step["surface"] for step in record["loss"]} == {0.0}
    for extra, message in ((["--unroll-tuning", "stepz=7"], "error: unroll_tuning takes ["),
                           (["--unroll-tuning", "steps=-1"], "error: unroll tuning steps must be an integer >= 0"),
                           (["--unroll-tuning", "steps"], "error: --unroll-tuning takes OPTION=VALUE, got 'steps'"),
                           (["--unroll-tuning", "steps=7", "--no-unroll-tuning"], "error: give --no-unroll-tuning or")):
        rc, _, err = train(capsys, generated, tmp_path / "bad.json", *extra)
        assert rc == 2 and err.startswith(message), (extra, err)
    assert not (tmp_path / "bad.json").exists()


def test_validation_warnings_about_the_demos_are_printed_before_training(
        generated: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """What a REST upload answers with (suspicious but usable data) the command prints on stderr."""
    ds = load_dataset(generated)
    demo = ds.with_obstacles()[0]
    keep = np.ones(demo.t.size, bool)
    keep[40:60:2] = False  # ten samples dropped: irregular sampling, still a valid demonstration
    for field in ("t", "positions", "velocities", "accelerations"):
        if getattr(demo, field) is not None:
            setattr(demo, field, getattr(demo, field)[keep])
    save_dataset(ds, tmp_path / "data")
    rc, stdout, err = train(capsys, tmp_path / "data", tmp_path / "m.json")
    assert rc == 0, err
    assert f"/{demo.name}.npz: t: sampling is irregular" in err and err.startswith("warning: "), err
    assert err.count("sampling is irregular") == 1, err  # the other demonstrations are regular
