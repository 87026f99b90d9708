"""The command line's help texts say what the commands do by default."""

from __future__ import annotations

import inspect

import pytest

from reactive_dmp.cli import main


def _help(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    with pytest.raises(SystemExit) as info:
        main([*argv, "--help"])
    assert info.value.code == 0
    return " ".join(capsys.readouterr().out.split())  # argparse wraps lines


def test_experiment_candidates_names_both_defaults(capsys) -> None:  # noqa: ANN001
    from reactive_dmp.experiments.paper import ExperimentConfig
    from reactive_dmp.learning import train_from_demonstrations

    per_setting = ExperimentConfig().per_setting_options["candidates"]
    multi = inspect.signature(train_from_demonstrations).parameters["candidates"].default
    assert "candidates" not in ExperimentConfig().multi_setting_options  # the learning default applies there
    text = _help(capsys, ["experiment"])
    assert f"default {per_setting} for the per-setting models, {multi} for the multi-setting ones" in text


def test_sim_primitive_says_it_runs_without_coupling_alone(capsys) -> None:  # noqa: ANN001
    text = _help(capsys, ["sim"])
    assert "without --network it runs with no coupling term" in text
