"""The synthetic demonstrator: determinism, clearance, validity, baseline endpoints, far obstacles."""

from __future__ import annotations

import numpy as np
import pytest

from reactive_dmp.demos import (
    AUTHORS_GOAL,
    AUTHORS_START,
    AUTHORS_TAU,
    demos_generate_main,
    generate_baseline,
    generate_dataset,
    generate_setting,
    load_dataset,
    read_reference_folder,
    validate_demonstration,
)
from reactive_dmp.demos.synthetic import SHAPES, DemonstratorConfig, setting_number, setting_templates
from reactive_dmp.metrics import normalized_distance, virtual_sphere


def _far_index(shape: str) -> int:
    return next(i for i, t in enumerate(setting_templates(shape)) if t.category == "far")


def test_generator_is_bitwise_deterministic_for_a_seed_and_differs_for_another() -> None:
    a = generate_dataset(seed=3, shapes=("cylinder",), n_settings=2, n_demos=2, n_baseline=2)
    b = generate_dataset(seed=3, shapes=("cylinder",), n_settings=2, n_demos=2, n_baseline=2)
    c = generate_dataset(seed=4, shapes=("cylinder",), n_settings=2, n_demos=2, n_baseline=2)
    assert len(a) == len(b) == len(c) == 2 + 2 * 2
    for da, db in zip(a, b, strict=True):
        assert da.positions.tobytes() == db.positions.tobytes()
        assert da.t.tobytes() == db.t.tobytes()
        assert da.obstacle_points.tobytes() == db.obstacle_points.tobytes()
    assert any(da.positions.shape != dc.positions.shape or not np.array_equal(da.positions, dc.positions)
               for da, dc in zip(a, c, strict=True))


@pytest.mark.parametrize("shape", SHAPES)
def test_avoidance_demos_validate_and_clear_their_obstacle(shape: str) -> None:
    from reactive_dmp.demos.synthetic import DemonstratorConfig

    cfg = DemonstratorConfig()
    for index in range(7):  # one setting of each category (templates are interleaved)
        demos = generate_setting(shape, index, seed=0, n_demos=3)
        assert {d.setting for d in demos} == {str(setting_number(shape, index))}
        for d in demos:
            assert validate_demonstration(d) == []
            assert d.shape == shape
            assert d.min_clearance() > 0.01
            # the drawn margin (3-7 cm) is met up to 2 mm
            assert d.min_clearance() >= d.meta["margin_m"] - 0.0021
            # and each keeps the paper's demonstrations' berth from the virtual sphere it scores hits
            # against (d_n >= 1.4), or 0.7 of the room its mean start or goal leaves, at least 3 cm
            c, r = virtual_sphere(d.obstacles[0].points())
            room = min(np.linalg.norm(np.asarray(end) - c) - r for end in (cfg.start, cfg.goal))
            margin = max(0.03, min(1.4 * r, 0.7 * room))
            assert normalized_distance(d.positions, c, r).min() >= (margin - 0.0021) / r
            assert np.allclose(np.diff(d.t), 1 / 300)
        # one obstacle and one detour direction per setting
        assert len({d.obstacles[0].to_dict().__repr__() for d in demos}) == 1
        assert len({d.meta["detour_direction_deg"] for d in demos}) == 1


def test_detour_side_follows_the_geometry() -> None:
    from reactive_dmp.demos.synthetic import DemonstratorConfig

    frame = DemonstratorConfig().frame
    # a sphere on the path is passed over
    sphere = generate_setting("sphere", 0, seed=0, n_demos=2)
    assert sphere[0].meta["detour_direction_deg"] == 0.0
    for d in sphere:
        c = d.obstacles[0].center
        i = np.argmin(np.abs(d.positions[:, 0] - c[0]))
        assert d.positions[i, 2] > c[2] + 0.06 + 0.02
    # an obstacle a little above the path (4.8-8.3 cm) is passed over it, one high above it (8.6 cm or
    # more) under or beside it, never over
    for shape, index, over in (("sphere", 2, True), ("cube", 9, True), ("cylinder", 2, True),
                               ("sphere", 16, False), ("cube", 30, False), ("cylinder", 9, False)):
        d = generate_setting(shape, index, seed=0, n_demos=1)[0]
        assert frame.points_to_local(d.obstacles[0].center)[2] > 0.045
        angle = d.meta["detour_direction_deg"]
        assert (angle == 0.0) if over else (np.cos(np.deg2rad(angle)) < 0.5), (shape, index, angle)
    # an obstacle well beside the path (7 cm or more) is passed on its far side
    for shape, index in (("sphere", 15), ("sphere", 37), ("cube", 22), ("cube", 39), ("cylinder", 39)):
        d = generate_setting(shape, index, seed=0, n_demos=1)[0]
        side = frame.points_to_local(d.obstacles[0].center)[1]
        assert abs(side) > 0.07
        assert np.sin(np.deg2rad(d.meta["detour_direction_deg"])) * side < 0, (shape, index)


def test_baseline_demos_go_from_near_the_start_to_near_the_goal() -> None:
    demos = generate_baseline(seed=0, n_demos=21)
    assert len(demos) == 21
    for d in demos:
        assert d.obstacles == [] and d.shape == "none" and d.setting == "baseline"
        assert np.linalg.norm(d.start - AUTHORS_START) < 0.015
        assert np.linalg.norm(d.goal - AUTHORS_GOAL) < 0.015
        assert abs(d.duration - AUTHORS_TAU) < 0.12 * AUTHORS_TAU
        assert validate_demonstration(d) == []
    assert np.linalg.norm(np.mean([d.start for d in demos], axis=0) - AUTHORS_START) < 0.005
    assert np.linalg.norm(np.mean([d.goal for d in demos], axis=0) - AUTHORS_GOAL) < 0.005
    assert abs(np.mean([d.duration for d in demos]) - AUTHORS_TAU) < 0.05


def _deviation_from_line(p: np.ndarray) -> float:
    u = (AUTHORS_GOAL - AUTHORS_START) / np.linalg.norm(AUTHORS_GOAL - AUTHORS_START)
    rel = p - AUTHORS_START
    return float(np.max(np.linalg.norm(rel - np.outer(rel @ u, u), axis=1)))


def test_a_far_obstacle_causes_no_detour() -> None:
    baseline = generate_baseline(seed=0, n_demos=5)
    base_dev = max(_deviation_from_line(d.positions) for d in baseline)
    for shape in SHAPES:
        far = generate_setting(shape, _far_index(shape), seed=0, n_demos=5)
        for d in far:
            assert d.meta["category"] == "far"
            assert d.meta["detour_m"] == 0.0
            assert d.min_clearance() > 0.15
            assert _deviation_from_line(d.positions) < base_dev + 0.005
    near = generate_setting("sphere", 0, seed=0, n_demos=2)
    assert min(_deviation_from_line(d.positions) for d in near) > base_dev + 0.05


def test_demos_generate_main_writes_both_layouts(tmp_path, capsys) -> None:
    ds = demos_generate_main(tmp_path, seed=1, shapes=("sphere", "cube"), n_settings=1, n_demos=2, n_baseline=2)
    out = capsys.readouterr().out
    assert "6 demos" in out and "baseline" in out
    ref = tmp_path / "reference"
    assert (ref / "baseline" / "endeff_trajs" / "1.txt").is_file()
    assert (ref / "1" / "obs_markers_global_coord.txt").is_file()
    assert (ref / "41" / "endeff_trajs" / "2.txt").is_file()  # cube block starts after 40 sphere settings
    assert (ref / "baseline_mean_tau.txt").is_file()
    back = load_dataset(tmp_path)
    assert [d.name for d in back] == [d.name for d in ds]
    assert [d.shape for d in back] == ["none", "none", "sphere", "sphere", "cube", "cube"]
    text = read_reference_folder(ref)
    assert text.settings() == ["baseline", "1", "41"]
    for a, b in zip(ds, text, strict=True):
        assert np.allclose(a.positions, b.positions, rtol=1e-8, atol=1e-9)
        assert a.shape == b.shape


def test_direction_preference_is_configurable() -> None:
    from reactive_dmp.demos.synthetic import DemonstratorConfig

    # cube setting index 9 sits 5.7 cm above the path: passed over the top by default (sideways costs
    # 1.65x, under 2.67x), beside it with synthetic/4's preference (sideways 1.15x, under 1.6x: the berth
    # from its virtual sphere makes every detour about as long), underneath when ducking under costs no
    # more than going over
    default = generate_setting("cube", 9, seed=0, n_demos=1)
    beside = generate_setting("cube", 9, seed=0, n_demos=1, config=DemonstratorConfig(sideways_cost=0.15,
                                                                                      under_cost=0.6))
    ducking = generate_setting("cube", 9, seed=0, n_demos=1, config=DemonstratorConfig(under_cost=0.0))
    assert default[0].meta["detour_direction_deg"] == 0.0
    assert beside[0].meta["detour_direction_deg"] in (90.0, 270.0)
    assert ducking[0].meta["detour_direction_deg"] == 180.0
    c = default[0].obstacles[0].center
    i = np.argmin(np.abs(default[0].positions[:, 0] - c[0]))
    assert default[0].positions[i, 2] > c[2] + 0.05  # above the cube's top face


def test_virtual_sphere_berth_is_configurable() -> None:
    from reactive_dmp.demos.synthetic import DemonstratorConfig

    # the on-path sphere: the paper's berth (d_n >= 1.4) against a narrower one (d_n >= 0.5), where the
    # drawn surface margin (3-7 cm, d_n ~0.5-1.2 for this sphere) decides instead
    wide = generate_setting("sphere", 0, seed=0, n_demos=2)
    narrow = generate_setting("sphere", 0, seed=0, n_demos=2, config=DemonstratorConfig(virtual_sphere_clearance=0.5))
    for w, n in zip(wide, narrow, strict=True):
        c, r = virtual_sphere(w.obstacles[0].points())
        d_wide = normalized_distance(w.positions, c, r).min()
        d_narrow = normalized_distance(n.positions, c, r).min()
        assert d_wide >= 1.4 - 0.0021 / r
        assert 0.5 - 0.0021 / r <= d_narrow < 1.3
        assert n.meta["detour_m"] < w.meta["detour_m"] - 0.03


@pytest.mark.parametrize(("field", "value", "message"), [
    ("virtual_sphere_clearance", float("nan"), "virtual_sphere_clearance"),
    ("virtual_sphere_clearance", -0.5, ">= 0"),
    ("margin_range", (0.07, 0.03), "low <= high"),
    ("duration", 0.0, "positive"),
    ("goal", (float("inf"), 0.0, 0.0), "finite"),
    ("goal", tuple(AUTHORS_START.tolist()), "at least 0.05 m"),
    ("min_clearance", 0.05, "smallest drawn margin"),
    ("trim_window", 0, "integer >= 1"),
    ("duration_jitter", 1.5, "[0, 1)"),
    ("detour_profile", "zigzag", "must be one of"),
    ("sideways_cost", "cheap", "must be a number"),
    ("margin_range", ("a", "b"), "2 finite numbers"),
    # strings float() takes and bools are no numbers: kept, they broke the generator later with a traceback
    ("start", (0.4, 0.0, "0.3"), "3 finite coordinates"),
    ("margin_range", (0.03, "0.07"), "2 finite numbers"),
    ("sideways_cost", "0.3", "must be a number"),
    ("under_cost", True, "must be a number"),
])
def test_demonstrator_config_refuses_what_it_cannot_honour(field: str, value, message: str) -> None:
    from reactive_dmp.demos.synthetic import DemonstratorConfig

    with pytest.raises(ValueError, match=r"DemonstratorConfig\." + field) as err:
        DemonstratorConfig(**{field: value})
    assert message in str(err.value)
    DemonstratorConfig()  # the defaults are valid


def test_submovement_detours_begin_and_end_on_the_drawn_start_and_goal() -> None:
    from reactive_dmp.demos.synthetic import DemonstratorConfig

    # Without endpoint jitter every demo is drawn with the mean start and goal. The default ("via")
    # reach arrives obliquely after a detour and the 1.5 cm trim ends it off the goal on the detour's
    # side; the "submovement" detour is zero outside the kept part, so its demos end near the goal.
    cases = [("sphere", i) for i, t in enumerate(setting_templates("sphere"))
             if t.category in ("near_start", "near_goal", "on_path")][:5] + [("cube", 28), ("cylinder", 26)]
    sub_cfg = DemonstratorConfig(endpoint_std=0.0, detour_profile="submovement")
    via_cfg = DemonstratorConfig(endpoint_std=0.0)
    via_worst = 0.0
    for shape, index in cases:
        for d in generate_setting(shape, index, seed=0, n_demos=2, config=sub_cfg):
            assert d.meta["detour_m"] > 0.05 and d.meta["detour_profile"] == "submovement", (shape, index)
            assert d.meta["clearance_m"] >= d.meta["margin_m"] - 0.0021, (shape, index)
            assert np.linalg.norm(d.positions[0] - sub_cfg.start) < 0.012, (shape, index)
            assert np.linalg.norm(d.positions[-1] - sub_cfg.goal) < 0.012, (shape, index)
        via = generate_setting(shape, index, seed=0, n_demos=2, config=via_cfg)
        via_worst = max(via_worst, *(float(np.linalg.norm(d.positions[-1] - via_cfg.goal)) for d in via))
    assert via_worst > 0.015


def test_near_end_gaps_move_the_near_start_and_goal_settings_only() -> None:
    from reactive_dmp.demos.synthetic import NEAR_END_GAPS

    default = setting_templates("cube")
    assert setting_templates("cube", near_end_gaps=NEAR_END_GAPS) == default
    closer = setting_templates("cube", near_end_gaps=(-0.03, -0.01, 0.01, 0.03))
    for d, c in zip(default, closer, strict=True):
        if d.category == "near_start":
            assert c.x < d.x
        elif d.category == "near_goal":
            assert c.x > d.x
        else:
            assert c == d
    with pytest.raises(ValueError, match="near_end_gaps"):
        DemonstratorConfig(near_end_gaps=(0.0, 0.02))


def test_direction_map_gives_the_side_each_setting_takes() -> None:
    from reactive_dmp.demos.synthetic import DemonstratorConfig, detour_direction_map

    cfg = DemonstratorConfig()
    # the map at a generated setting's own obstacle position is the direction its demos took
    for shape, index in (("sphere", 0), ("sphere", 15), ("sphere", 37), ("cylinder", 39), ("cube", 30)):
        d = generate_setting(shape, index, seed=0, n_demos=1)[0]
        x, y, z = cfg.frame.points_to_local(d.obstacles[0].center[None])[0]
        angles = detour_direction_map(shape, [y], [z], x_fraction=x / cfg.length)
        assert angles.shape == (1, 1)
        assert angles[0, 0] == d.meta["detour_direction_deg"], (shape, index)
    # on the path: over; beside it: the far side; far above it: no detour (NaN)
    row = detour_direction_map("sphere", [-0.10, 0.0, 0.10], [0.0], x_fraction=0.45)[0]
    assert row[1] == 0.0
    assert np.sin(np.deg2rad(row[0])) > 0 > np.sin(np.deg2rad(row[2]))
    assert np.isnan(detour_direction_map("sphere", [0.0], [0.45])[0, 0])
    # the preference moves the choice: with ducking free, a sphere 5 cm above the path is passed under
    assert detour_direction_map("sphere", [0.0], [0.05], config=DemonstratorConfig(under_cost=0.0))[0, 0] == 180.0


def test_demos_cli_takes_demonstrator_options_and_prints_the_direction_map(tmp_path, capsys) -> None:  # noqa: ANN001
    import json

    from reactive_dmp.cli import main

    out = tmp_path / "ds"
    small = ["--settings", "1", "--demos", "1", "--baseline", "2", "--shapes", "sphere"]
    assert main(["demos", "generate", "--out", str(out), *small, "--set", "sideways_cost=0.3",
                 "--set", "detour_profile=submovement"]) == 0
    meta = json.loads((out / "manifest.json").read_text())["meta"]
    assert meta["demonstrator_options"] == {"sideways_cost": 0.3, "detour_profile": "submovement"}
    demo = json.loads((out / "manifest.json").read_text())["demos"][-1]
    assert demo["meta"]["detour_profile"] == "submovement"
    capsys.readouterr()

    assert main(["demos", "directions", "--shapes", "sphere", "--half-width", "0.03", "--step", "0.03"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("sphere at 0.5 of the reach")
    assert lines[1].split()[-3:] == ["-3.0", "0.0", "3.0"]
    centre_row = next(line for line in lines[2:] if line.split()[0] == "0.0")
    assert centre_row.split()[2] == "0"  # on the path: over

    for bad, why in ((["--set", "bogus=1"], "no demonstrator option 'bogus'"),
                     (["--set", "under_cost=-1"], "under_cost = -1"),
                     (["--set", "plain"], "takes OPTION=VALUE")):
        with pytest.raises(SystemExit) as exc:
            main(["demos", "directions", "--shapes", "sphere", *bad])
        assert exc.value.code == 2
        assert why in capsys.readouterr().err
    assert not (tmp_path / "never").exists()
    with pytest.raises(SystemExit):
        main(["demos", "generate", "--out", str(tmp_path / "never"), *small, "--set", "bogus=1"])
    assert not (tmp_path / "never").exists()


def test_settings_for_a_reach_too_short_for_the_templates_are_refused_with_the_reason() -> None:
    from reactive_dmp.demos.synthetic import MIN_SETTING_REACH_M

    u = (AUTHORS_GOAL - AUTHORS_START) / np.linalg.norm(AUTHORS_GOAL - AUTHORS_START)
    short = DemonstratorConfig(goal=tuple((AUTHORS_START + 0.2 * u).tolist()))
    with pytest.raises(ValueError, match=f"need a reach of at least {MIN_SETTING_REACH_M:g} m, this one is 0.2 m"):
        generate_setting("sphere", 0, n_demos=1, config=short)
    assert len(generate_baseline(n_demos=2, config=short)) == 2  # baseline reaches of any length
    just = DemonstratorConfig(goal=tuple((AUTHORS_START + MIN_SETTING_REACH_M * u).tolist()), duration=0.9)
    for shape in SHAPES:  # the shortest accepted reach makes the settings nearest its ends
        for index in (0, 4, 5):
            assert generate_setting(shape, index, n_demos=1, config=just)
