"""A model that trains without error but on data that does not fit, or that fails its own training
settings in closed loop, says so in ``training["warnings"]`` (a REST job shows them in its info)."""

from __future__ import annotations

import numpy as np

from reactive_dmp.demos import Demonstration
from reactive_dmp.demos.synthetic import generate_baseline, generate_setting
from reactive_dmp.learning import baseline_primitive, train_from_demonstrations

KW = {"max_epochs": 5, "restarts": 1, "num_threads": 1, "closed_loop_rounds": 0}


def _shifted(demo: Demonstration, offset) -> Demonstration:
    o = np.asarray(offset, dtype=float)
    return Demonstration(demo.t, demo.positions + o, demo.velocities, demo.accelerations,
                         obstacles=[ob.moved(position=ob.center + o) for ob in demo.obstacles], setting=demo.setting,
                         source=demo.source, name=demo.name + "_shifted")


def test_demos_of_another_movement_are_named():
    base = generate_baseline(seed=0, n_demos=3)
    demos = generate_setting("sphere", 0, seed=0, n_demos=3)
    clean = train_from_demonstrations(base, demos, seed=0, select="first", **KW)
    assert not any("from the baseline primitive's start" in w for w in clean.training["warnings"])
    # one avoidance demo recorded 15 cm off
    moved = [*demos[:2], _shifted(demos[2], [0.0, 0.15, 0.0])]
    warnings = train_from_demonstrations(base, moved, seed=0, select="first", **KW).training["warnings"]
    assert len(warnings) == 1, warnings
    assert warnings[0].startswith("1 of 3 avoidance demonstrations start or end more than 10 cm"), warnings
    assert "_shifted: start:" in warnings[0] and "15.3 cm from the baseline start" in warnings[0], warnings
    # a baseline of another task (50 cm higher) mixed into the baseline: its mean is nobody's reach
    other_task = _shifted(base[0], [0.0, 0.0, 0.5])
    warnings = train_from_demonstrations([*base, other_task], demos, seed=0, select="first", **KW).training["warnings"]
    assert any(w.startswith("4 of 4 baseline demonstrations start or end more than 5 cm") for w in warnings), warnings
    # two tasks only 15 cm apart: each reach 7.5 cm from their mean, under the 10 cm for avoidance demos
    close = [*base[:2], *(_shifted(d, [0.0, 0.0, 0.15]) for d in base[:2])]
    warnings = train_from_demonstrations(close, demos, seed=0, select="first", **KW).training["warnings"]
    assert any(w.startswith("4 of 4 baseline demonstrations start or end more than 5 cm") for w in warnings), warnings


def test_a_failed_closed_loop_check_is_a_warning():
    primitive = baseline_primitive(generate_baseline(seed=0, n_demos=3))
    demos = generate_setting("sphere", 0, seed=0, n_demos=3)  # on the path: the untrained net hits it
    art = train_from_demonstrations([], demos, seed=0, primitive=primitive, select="closed_loop", candidates=1,
                                    max_epochs=1, restarts=1, num_threads=1, closed_loop_rounds=0)
    closed = art.metrics["closed_loop"]
    failing = [w for w in art.training["warnings"] if w.startswith("the closed-loop check fails")]
    assert closed["passed"] is False, closed
    assert len(failing) == 1 and f"fails on {closed['n_failed']} of 1 training settings" in failing[0], failing


def test_a_closed_loop_warning_names_the_worst_settings_and_counts_the_rest():
    from reactive_dmp.learning import training_warnings

    primitive = baseline_primitive(generate_baseline(seed=0, n_demos=3))
    per = {str(k): {"failed": k < 7, "shortfall": 0.01 * k, "clearance": 0.02, "d_n": 0.5, "goal": 0.02 + 0.001 * k}
           for k in range(10)}
    check = {"passed": False, "n_failed": 7, "per_setting": per}
    (warning,) = training_warnings(primitive, [], [], check)
    assert "fails on 7 of 10 training settings" in warning
    named = [part.split(":")[0].strip() for part in warning.split("setting ")[1:]]
    assert named == ["6", "5", "4", "3", "2"], warning  # the farthest from passing first
    assert warning.endswith("; and 2 more (all in the card's metrics.closed_loop.failed_settings)"), warning
