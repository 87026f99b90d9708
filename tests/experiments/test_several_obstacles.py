"""The several-obstacles study: its scenes are what it says, and its counts come from the plans."""

from __future__ import annotations

import numpy as np
import pytest

from reactive_dmp.coupling import NoCoupling
from reactive_dmp.experiments.several_obstacles import FAMILIES, family_scenes, main, rules_markdown, run_rules
from reactive_dmp.frames import local_axes


def _across(primitive, point) -> float:  # noqa: ANN001
    """Distance (m) of ``point`` from the primitive's start-goal line."""
    axis = local_axes(primitive.start, primitive.goal, "reference")[:, 0]
    rel = np.asarray(point) - primitive.start
    return float(np.linalg.norm(rel - (rel @ axis) * axis))


def test_the_scenes_touch_straddle_or_leave_a_gap_as_named(authors_primitive) -> None:
    chains = family_scenes(authors_primitive, "chain4", 20, seed=3)
    assert len(chains) == 20 and all(len(s) == 4 for s in chains)
    for scene in chains:  # each sphere overlaps the one before it
        for a, b in zip(scene, scene[1:], strict=False):
            assert np.linalg.norm(a.position - b.position) < a.radius + b.radius
    for scene in family_scenes(authors_primitive, "straddle", 20):
        a, b = scene
        assert np.linalg.norm(a.position - b.position) < a.radius + b.radius + 0.011  # they (nearly) meet
        assert all(_across(authors_primitive, s.position) < 0.056 + 0.011 for s in scene)
    for scene in family_scenes(authors_primitive, "gap", 20):
        a, b = scene
        assert np.linalg.norm(a.position - b.position) - a.radius - b.radius > 0.1  # a passable gap
    again = family_scenes(authors_primitive, "chain4", 20, seed=3)
    assert all(np.array_equal(x.position, y.position) for s, t in zip(chains, again, strict=True)
               for x, y in zip(s, t, strict=True))
    with pytest.raises(ValueError, match="family must be one of"):
        family_scenes(authors_primitive, "wall", 3)


def test_uncoupled_plans_hit_the_spheres_that_meet_on_the_path(authors_primitive, authors_network) -> None:
    bare = run_rules(authors_primitive, NoCoupling(), n=6, rules=("sum",))["sum"]
    assert bare["straddle"]["hits"] == 6 and bare["straddle"]["clearance_min"] < 0
    assert bare["gap"]["hits"] == 0  # the straight path runs through the gap
    coupled = run_rules(authors_primitive, authors_network, n=6)
    assert set(coupled) == {"sum", "strongest"} and set(coupled["sum"]) == set(FAMILIES)
    assert coupled["sum"]["straddle"]["hits"] < 6
    table = rules_markdown(coupled, name="authors")
    assert "| authors | chain3 | strongest |" in table and "| authors | all | sum |" in table


def test_the_command_prints_a_table_per_model(tmp_path, capsys) -> None:  # noqa: ANN001
    from tests.conftest import PROJECT_ROOT

    main(["--model", str(PROJECT_ROOT / "models" / "default.json"), "--scenes", "2"])
    out = capsys.readouterr().out
    assert out.count("| default-synthetic-nn |") == 2 * len(FAMILIES) + 2
    with pytest.raises(SystemExit):
        main(["--model", str(PROJECT_ROOT / "models" / "default.json"), "--scenes", "0"])
