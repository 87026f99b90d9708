"""The generalisation probe (``probe_check``) and the candidate choice it drives
(``train_from_demonstrations(probe_shifts=...)``)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import reactive_dmp.learning as learning
from reactive_dmp.demos.synthetic import generate_baseline, generate_setting, setting_templates
from reactive_dmp.learning import baseline_primitive, probe_check, train_from_demonstrations

OPTS = {"max_epochs": 20, "restarts": 1, "num_threads": 1}


@pytest.fixture(scope="module")
def primitive():
    return baseline_primitive(generate_baseline(seed=0, n_demos=5))


def _index(category: str) -> int:
    return next(i for i, t in enumerate(setting_templates("sphere")) if t.category == category)


def test_probe_counts_the_moved_obstacles_an_unroll_goes_through(primitive):
    on_path = generate_setting("sphere", _index("on_path"), seed=0, n_demos=3)
    far = generate_setting("sphere", _index("far"), seed=0, n_demos=3)
    # No coupling: the baseline goes straight through an on-path sphere moved by 1 cm either way,
    # and nowhere near a far one.
    hit = probe_check(primitive, on_path, None, shifts=(0.01,))
    assert hit["n"] == 4 and hit["hits"] == 4 and hit["d_n_min"] < 0.0
    miss = probe_check(primitive, far, None, shifts=(0.01, 0.03))
    assert miss["n"] == 8 and miss["hits"] == 0 and miss["d_n_min"] > 1.0
    both = probe_check(primitive, on_path + far, None, shifts=(0.01,))
    assert both["hits"] == 4 and sorted(both["per_setting"].values()) == [0, 4]


def test_probe_moves_the_obstacle_along_local_y_and_z(primitive):
    """The first far sphere sits 0.35 m to the side of the path (local +y): moved by 0.33 m only the
    -y probe lands on the path; moved by 0.05 m none does."""
    idx = _index("far")
    assert setting_templates("sphere")[idx].y == pytest.approx(0.35)
    demos = generate_setting("sphere", idx, seed=0, n_demos=3)
    moved = probe_check(primitive, demos, None, shifts=(0.33,))
    assert moved["hits"] == 1 and moved["d_n_min"] < 0.0
    assert probe_check(primitive, demos, None, shifts=(0.05,))["hits"] == 0


@pytest.mark.parametrize("shifts", [(0.0,), (-0.01,), (float("nan"),), ("far",)])
def test_probe_refuses_bad_shifts(primitive, shifts):
    demos = generate_setting("sphere", 0, seed=0, n_demos=2)
    with pytest.raises(ValueError, match="probe_shifts"):
        probe_check(primitive, demos, None, shifts=shifts)
    with pytest.raises(ValueError, match="probe_shifts"):
        train_from_demonstrations([], demos, primitive=primitive, probe_shifts=shifts, **OPTS)


@pytest.mark.parametrize("race", [False, True])
def test_probe_chooses_between_candidates_against_the_closed_loop_order(primitive, monkeypatch, race):
    """With probe_shifts every candidate seed is trained (raced: up to the racing round) and probed, and
    the one with the fewest probe hits is kept, whatever the closed-loop order says."""
    demos = generate_setting("sphere", 0, seed=0, n_demos=3)
    real = learning.probe_check

    def run(verdict: list[int]):
        calls: list[int] = []

        def fake_probe(primitive, demos, model, *, shifts, post=None):
            out = real(primitive, demos, model, shifts=shifts, post=post)
            calls.append(1)
            return {**out, "hits": verdict[min(len(calls), len(verdict)) - 1]}

        monkeypatch.setattr(learning, "probe_check", fake_probe)
        art = train_from_demonstrations([], demos, seed=0, primitive=primitive, candidates=2,
                                        probe_shifts=(0.015,), race=race, **OPTS)
        return art, len(calls)

    art, n_calls = run([5, 1])  # seed 0 looks worse than seed 1000
    probe = art.training["probe"]
    assert [c["seed"] for c in probe["candidates"]] == [0, 1000]
    assert probe["candidates"][0]["hits"] == 5
    assert art.training["kept_seed"] == 1000
    # raced: both screened, then the chosen one probed again after its remaining rounds
    assert probe["raced"] is race and n_calls == (3 if race else 2)
    # with the verdict reversed it keeps seed 0: between them the two runs show that the probe, not
    # the closed-loop order, made the choice
    art0, _ = run([0, 3])
    assert art0.training["kept_seed"] == 0


def test_probe_is_off_by_default_and_with_one_candidate(primitive):
    demos = generate_setting("sphere", 0, seed=0, n_demos=2)
    art = train_from_demonstrations([], demos, seed=0, primitive=primitive, candidates=1,
                                    probe_shifts=(0.015,), **OPTS)
    assert "probe" not in art.training
    art = train_from_demonstrations([], demos, seed=0, primitive=primitive, candidates=2, **OPTS)
    assert "probe" not in art.training


def test_kept_net_reproduces_its_recorded_probe(primitive):
    demos = generate_setting("sphere", 0, seed=0, n_demos=3)
    art = train_from_demonstrations([], demos, seed=0, primitive=primitive, candidates=2,
                                    probe_shifts=(0.015, 0.03), **OPTS)
    kept = next(c for c in art.training["probe"]["candidates"] if c["seed"] == art.training["kept_seed"])
    # training probes the net itself, without the far gate (a guard for obstacles beyond its training range)
    again = probe_check(primitive, demos, art.coupling_model(), shifts=(0.015, 0.03),
                        post=replace(art.post_processing, far_gate=False))
    assert again["hits"] == kept["hits"] and again["n"] == kept["n"] == 8
    assert np.isclose(again["d_n_min"], kept["d_n_min"])
    assert kept["hits"] == min(c["hits"] for c in art.training["probe"]["candidates"])
