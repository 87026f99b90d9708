"""File formats: round trips, the reference layout, uploads from bytes, safe NPZ loading."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

from reactive_dmp.demos import (
    Dataset,
    Demonstration,
    DemonstrationError,
    generate_baseline,
    generate_setting,
    load_dataset,
    load_demonstration,
    read_reference_file,
    read_reference_folder,
    save_dataset,
    save_demonstration,
    write_reference_folder,
)
from reactive_dmp.demos.io import demonstration_to_json, write_npz
from reactive_dmp.obstacles import Box, PointCloud, Sphere

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
SYNTHETIC = DATA / "gsutanto_dmp_learn_obs_avoid" / "learning_algo_verification" / "synthetic_data"


@pytest.fixture(scope="module")
def demo() -> Demonstration:
    return generate_setting("cube", 0, seed=0, n_demos=1)[0]


def _same(a: Demonstration, b: Demonstration, tol: float, *, obstacles: bool = True) -> None:
    for f in ("t", "positions", "velocities", "accelerations"):
        x, y = getattr(a, f), getattr(b, f)
        assert x.shape == y.shape
        assert np.allclose(x, y, rtol=tol, atol=tol), f
    if obstacles:
        assert [o.to_dict() for o in a.obstacles] == [o.to_dict() for o in b.obstacles]
        assert a.shape == b.shape


@pytest.mark.parametrize(("suffix", "tol", "keeps_obstacles"),
                         [(".npz", 1e-9, True), (".json", 1e-9, True), (".csv", 1e-12, False),
                          (".txt", 1e-8, False)])
def test_round_trip_through_every_format(tmp_path, demo, suffix, tol, keeps_obstacles) -> None:
    path = tmp_path / f"d{suffix}"
    save_demonstration(demo, path)
    back = load_demonstration(path)
    _same(demo, back, tol, obstacles=keeps_obstacles)
    if keeps_obstacles:
        assert (back.setting, back.source, back.name) == (demo.setting, demo.source, demo.name)
        assert back.meta["margin_m"] == demo.meta["margin_m"]
    # the same file as an upload (bytes), format from the name or sniffed from the content
    up = load_demonstration(path.read_bytes(), name=f"upload{suffix}")
    _same(demo, up, tol, obstacles=keeps_obstacles)
    sniffed = load_demonstration(path.read_bytes())
    _same(demo, sniffed, tol, obstacles=keeps_obstacles)


@pytest.mark.parametrize("fmt", ["%.6e", "%.6E", "%.9g", "%.4f"])
def test_reference_layout_without_a_name_is_recognised_in_any_number_format(demo, fmt) -> None:
    raw = np.column_stack([demo.t, demo.positions, demo.velocities, demo.accelerations])
    buf = io.StringIO()
    np.savetxt(buf, raw, fmt=fmt)
    back = load_demonstration(buf.getvalue().encode(), obstacles=demo.obstacles)  # no file name to go by
    np.testing.assert_allclose(back.positions, demo.positions, atol=1e-4)
    np.testing.assert_allclose(back.velocities, demo.velocities, atol=1e-3)  # the 10-column layout's own


def test_npz_and_json_are_exact(tmp_path, demo) -> None:
    buf = io.BytesIO()
    write_npz(demo, buf)
    back = load_demonstration(buf.getvalue(), format="npz")
    assert np.array_equal(back.positions, demo.positions)
    body = json.dumps(demonstration_to_json(demo)).encode()
    assert np.array_equal(load_demonstration(body, format="json").positions, demo.positions)


def test_json_rest_body_minimal(demo) -> None:
    body = {"t": demo.t.tolist(), "positions": demo.positions.tolist(),
            "obstacles": [demo.obstacles[0].to_dict()], "setting": "s1", "source": "teleop"}
    d = load_demonstration(json.dumps(body).encode(), format="json")
    assert (d.setting, d.source, d.shape) == ("s1", "teleop", "cube")
    assert np.allclose(d.velocities, np.gradient(demo.positions, demo.t, axis=0))


@pytest.mark.parametrize(("key", "where", "bad"), [("t", (3,), "0.01"), ("positions", (5, 1), True),
                                                   ("velocities", (2, 0), None), ("obstacle_points", (0, 2), "x")])
def test_json_numbers_must_be_numbers(demo, key: str, where: tuple[int, ...], bad) -> None:
    """Strings and booleans in a JSON demo's arrays are refused, naming the field, as setting: 3 is:
    numpy would read "0.01" and true as numbers."""
    body = {"t": demo.t.tolist(), "positions": demo.positions.tolist(), "velocities": demo.velocities.tolist(),
            "obstacle_points": demo.obstacles[0].points().tolist(), "setting": "s1"}
    target = body[key]
    for i in where[:-1]:
        target = target[i]
    target[where[-1]] = bad
    with pytest.raises(DemonstrationError, match=f"d.json: {key}: its values must hold numbers only, found {bad!r}"):
        load_demonstration(json.dumps(body).encode(), name="d.json")


def test_json_body_with_a_misspelt_field_is_refused(demo) -> None:
    body = {"t": demo.t.tolist(), "positions": demo.positions.tolist(), "velocity": demo.velocities.tolist()}
    with pytest.raises(DemonstrationError, match=r"d.json: velocity: unknown field\(s\) \['velocity'\]"):
        load_demonstration(json.dumps(body).encode(), name="d.json")


def test_csv_with_only_positions_gets_derivatives(tmp_path, demo) -> None:
    table = np.column_stack([demo.t, demo.positions])
    lines = ["t,x,y,z"] + [",".join(repr(float(v)) for v in row) for row in table]
    d = load_demonstration("\n".join(lines).encode(), name="up.csv", obstacles=demo.obstacles, setting="9")
    assert d.setting == "9" and d.shape == "cube" and d.source == "upload"
    assert np.allclose(d.velocities, np.gradient(demo.positions, demo.t, axis=0))


@pytest.mark.parametrize("style", ["quoted", "trailing", "semicolon", "tab"])
def test_csv_from_a_spreadsheet_is_read(demo, style: str) -> None:
    table = np.column_stack([demo.t, demo.positions])
    sep = {"semicolon": ";", "tab": "\t"}.get(style, ",")
    head = sep.join(f'"{c}"' if style == "quoted" else c for c in ("t", "x", "y", "z"))
    end = sep if style == "trailing" else ""
    lines = [head + end] + [sep.join(repr(float(v)) for v in row) + end for row in table]
    d = load_demonstration("\n".join(lines).encode(), name="sheet.csv")
    np.testing.assert_array_equal(d.positions, demo.positions)
    np.testing.assert_array_equal(d.t, demo.t)
    # quoted values and rows of separators only, as spreadsheets export them
    quoted = [lines[0]] + [sep.join(f'"{v}"' for v in ln.split(sep)) for ln in lines[1:]] + [sep * 3, sep * 3]
    again = load_demonstration("\n".join(quoted).encode(), name="sheet.csv")
    np.testing.assert_array_equal(again.positions, demo.positions)


@pytest.mark.parametrize("sep", [";", ","])
def test_csv_with_decimal_commas_is_refused_with_the_hint(demo, sep: str) -> None:
    # with comma separators a spreadsheet quotes such values: "0,5","1,25"
    table = np.column_stack([demo.t, demo.positions])
    quote = '"' if sep == "," else ""
    lines = [sep.join("txyz")] + [sep.join(quote + f"{v:.6f}".replace(".", ",") + quote for v in row)
                                  for row in table]
    with pytest.raises(DemonstrationError, match="line 2 is not numeric .*decimal commas\\? export numbers with a "
                                                 "decimal point"):
        load_demonstration("\n".join(lines).encode(), name="comma.csv")


def test_csv_quoted_field_may_hold_the_separator(demo) -> None:
    """A quoted field is one field even where it holds a separator (csv quoting), so a stray comma in
    a quoted number is reported as that value, not as a column count."""
    table = np.column_stack([demo.t, demo.positions])
    lines = ["t,x,y,z"] + [",".join(f'"{float(v)!r}"' for v in row) for row in table]
    lines[5] = lines[5].replace('"', '"1,', 1)
    with pytest.raises(DemonstrationError, match="line 6 is not numeric"):
        load_demonstration("\n".join(lines).encode(), name="q.csv")


def test_dataset_round_trip(tmp_path) -> None:
    demos = generate_baseline(seed=0, n_demos=2) + generate_setting("sphere", 1, seed=0, n_demos=2)
    ds = Dataset(demos, {"seed": 0})
    manifest_path = save_dataset(ds, tmp_path / "ds")
    manifest = json.loads(manifest_path.read_text())
    assert [e["file"] for e in manifest["demos"]] == [f"demos/{d.name}.npz" for d in demos]
    assert [e["shape"] for e in manifest["demos"]] == ["none", "none", "sphere", "sphere"]
    assert manifest["demos"][2]["obstacles"][0]["kind"] == "sphere"
    back = load_dataset(tmp_path / "ds")
    assert back.meta == {"seed": 0}
    for a, b in zip(ds, back, strict=True):
        _same(a, b, 1e-12)
        assert (a.setting, a.source, a.name) == (b.setting, b.source, b.name)


def test_reference_folder_round_trip(tmp_path) -> None:
    demos = generate_baseline(seed=0, n_demos=2) + generate_setting("cylinder", 2, seed=0, n_demos=2)
    folders = write_reference_folder(Dataset(demos), tmp_path)
    assert folders == {"baseline": "baseline", "83": "83"}
    markers = np.loadtxt(tmp_path / "83" / "obs_markers_global_coord.txt")
    assert np.allclose(markers, demos[-1].obstacle_points, atol=1e-9)
    back = read_reference_folder(tmp_path)
    assert [d.setting for d in back] == ["baseline", "baseline", "83", "83"]
    for a, b in zip(demos, back, strict=True):
        _same(a, b, 1e-8)
    # without the geometry file the markers are read as a point cloud
    (tmp_path / "83" / "obstacle.json").unlink()
    pc = read_reference_folder(tmp_path)[-1]
    assert isinstance(pc.obstacles[0], PointCloud) and pc.shape == "points"


def test_reads_the_authors_reference_layout_file() -> None:
    path = SYNTHETIC / "1" / "endeff_trajs" / "1.txt"
    raw = np.loadtxt(path)
    d = read_reference_file(path)
    assert d.n_samples == raw.shape[0] == 462
    assert np.array_equal(d.t, raw[:, 0]) and np.array_equal(d.positions, raw[:, 1:4])
    assert np.array_equal(d.velocities, raw[:, 4:7]) and np.array_equal(d.accelerations, raw[:, 7:10])
    assert d.setting == "1" and d.source == "reference"
    assert isinstance(d.obstacles[0], Sphere)
    assert np.allclose(d.obstacles[0].center, [0.3005, 0.344, 0.067]) and d.obstacles[0].radius == 0.05
    ds = read_reference_folder(SYNTHETIC)
    assert ds.settings() == ["baseline", "1"] and ds[0].shape == "none"
    assert np.allclose(load_demonstration(path).positions, raw[:, 1:4])


def test_reference_file_with_explicit_marker_file(tmp_path, demo) -> None:
    save_demonstration(demo, tmp_path / "1.txt")
    np.savetxt(tmp_path / "markers.txt", demo.obstacle_points)
    d = read_reference_file(tmp_path / "1.txt", obstacle_points_path=tmp_path / "markers.txt", setting="5")
    assert d.setting == "5" and np.allclose(d.obstacle_points, demo.obstacle_points)


_UNPICKLED: list[str] = []


def _mark() -> str:
    _UNPICKLED.append("unpickled!")
    return "x"


class _Payload:
    def __reduce__(self):  # noqa: ANN204 - pickle protocol
        return (_mark, ())


def test_npz_with_an_object_array_is_refused_not_unpickled(demo) -> None:
    buf = io.BytesIO()
    np.savez(buf, t=demo.t, positions=demo.positions, evil=np.array([_Payload()], dtype=object))
    with pytest.raises(DemonstrationError, match="object array"):
        load_demonstration(buf.getvalue(), name="evil.npz")
    assert _UNPICKLED == []


def test_a_pickle_is_not_an_npz() -> None:
    import pickle

    with pytest.raises(DemonstrationError, match="not an NPZ"):
        load_demonstration(pickle.dumps(_Payload()), format="npz", name="x.npz")
    assert _UNPICKLED == []


def test_box_obstacle_in_json_round_trip(tmp_path, demo) -> None:
    assert isinstance(demo.obstacles[0], Box)
    save_demonstration(demo, tmp_path / "d.json")
    assert load_demonstration(tmp_path / "d.json").obstacles[0].to_dict() == demo.obstacles[0].to_dict()


def test_npz_with_a_non_array_member_is_refused():
    import io as _io
    import zipfile

    import numpy as np
    import pytest

    from reactive_dmp.demos import load_demonstration

    buf = _io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for name, arr in (("t.npy", np.linspace(0, 1, 50)), ("positions.npy", np.zeros((50, 3)))):
            b = _io.BytesIO()
            np.save(b, arr)
            z.writestr(name, b.getvalue())
        z.writestr("notes.txt", b"not an array")
    with pytest.raises(ValueError, match="not a .npy array member"):
        load_demonstration(buf.getvalue(), format="npz", name="x.npz")


def test_reference_folder_keeps_each_settings_obstacle_and_its_time_stamps(tmp_path) -> None:
    import copy

    from reactive_dmp.demos import DemonstrationError

    base = generate_baseline(seed=0, n_demos=2)
    avoid = generate_setting("sphere", 0, seed=0, n_demos=2)
    # avoidance demos read from files without a setting are labelled "baseline": they get a numbered
    # folder with their obstacle, not the baseline one
    unlabelled = copy.deepcopy(avoid)
    for d in unlabelled:
        d.setting = "baseline"
    folders = write_reference_folder(Dataset(base + unlabelled), tmp_path / "a")
    assert folders == {"baseline": "baseline", "baseline (with obstacles)": "1"}
    back = read_reference_folder(tmp_path / "a")
    assert [d.shape for d in back] == ["none", "none", "sphere", "sphere"]
    # two obstacles under one setting: refused before anything is written
    moved = copy.deepcopy(avoid[1])
    moved.obstacles = [o.moved(position=o.center + [0.2, 0.0, 0.0]) for o in moved.obstacles]
    with pytest.raises(ValueError, match="holds demonstrations among different obstacles"):
        write_reference_folder(Dataset([avoid[0], moved]), tmp_path / "b")
    assert not (tmp_path / "b").exists()
    # epoch time stamps survive the text layout
    stamped = copy.deepcopy(base[0])
    stamped.t = stamped.t + 1.7e9
    write_reference_folder(Dataset([stamped]), tmp_path / "c")
    again = read_reference_folder(tmp_path / "c")[0]
    np.testing.assert_allclose(again.t - 1.7e9, base[0].t, atol=1e-6)
    # a numbered folder whose obstacle file is missing is refused, not read as baseline reaches
    setting_dir = tmp_path / "a" / "1"
    (setting_dir / "obstacle.json").unlink()
    (setting_dir / "obs_markers_global_coord.txt").rename(setting_dir / "obs_markers_global_coords.txt")  # a typo
    with pytest.raises(DemonstrationError, match="holds trajectories but no obstacle description"):
        read_reference_folder(tmp_path / "a")
    (tmp_path / "a" / "1" / "does_obs_exist.txt").write_text("0\n")  # said to be obstacle-free: read as such
    assert [d.shape for d in read_reference_folder(tmp_path / "a")] == ["none"] * 4


def test_a_hand_written_manifest_over_csv_and_json_files_is_a_dataset(tmp_path) -> None:
    """`reactive-dmp train DIR` reads a manifest: one written by hand may list CSV, JSON or text files
    with their obstacles, not only the NPZ files `demos generate` writes."""
    from reactive_dmp.demos import DemonstrationError, read_dataset_folder

    base = generate_baseline(seed=0, n_demos=2)
    avoid = generate_setting("sphere", 0, seed=0, n_demos=2)
    (tmp_path / "files").mkdir()
    entries = []
    for d in base + avoid[:1]:
        rows = ["t,x,y,z"] + [",".join(repr(float(v)) for v in (t, *p)) for t, p in zip(d.t, d.positions, strict=True)]
        (tmp_path / "files" / f"{d.name}.csv").write_text("\n".join(rows))
        entry = {"file": f"files/{d.name}.csv", "setting": d.setting}
        if d.obstacles:
            entry["obstacles"] = [o.to_dict() for o in d.obstacles]
        entries.append(entry)
    (tmp_path / "files" / "j.json").write_text(json.dumps(demonstration_to_json(avoid[1])))
    entries.append({"file": "files/j.json", "setting": avoid[1].setting})
    (tmp_path / "manifest.json").write_text(json.dumps({"demos": entries}))
    ds, layout = read_dataset_folder(tmp_path)
    assert layout == "dataset" and [d.shape for d in ds] == ["none", "none", "sphere", "sphere"]
    assert [d.setting for d in ds] == ["baseline", "baseline", avoid[0].setting, avoid[1].setting]
    assert ds.demos[2].obstacles[0].to_dict() == avoid[0].obstacles[0].to_dict()
    np.testing.assert_allclose(ds.demos[2].positions, avoid[0].positions)
    no_setting = [dict(e) for e in entries]
    del no_setting[2]["setting"]
    (tmp_path / "manifest.json").write_text(json.dumps({"demos": no_setting}))
    with pytest.raises(DemonstrationError, match=r"demos\[2\]\.setting: has obstacles but no setting"):
        read_dataset_folder(tmp_path)
    json_only = [dict(entries[3])]
    del json_only[0]["setting"]  # a JSON file carries its own setting and obstacles: no entry needs them
    (tmp_path / "manifest.json").write_text(json.dumps({"demos": json_only}))
    (demo_back,), _ = read_dataset_folder(tmp_path, validate=True)
    assert demo_back.setting == avoid[1].setting and demo_back.shape == "sphere"
    entries[2]["obstacles"] = [{"kind": "sphere", "position": [0, 0, 0]}]  # no radius
    (tmp_path / "manifest.json").write_text(json.dumps({"demos": entries}))
    with pytest.raises(DemonstrationError, match=r"demos\[2\]\.obstacles.*needs 'radius'"):
        read_dataset_folder(tmp_path)
    # a misspelt key would leave the avoidance demo a baseline reach: refused, naming the entry
    typo = [dict(e) for e in entries[:2]] + [{"file": entries[2]["file"], "Setting": "3",
                                             "obstacle": [o.to_dict() for o in avoid[0].obstacles]}]
    (tmp_path / "manifest.json").write_text(json.dumps({"demos": typo}))
    with pytest.raises(DemonstrationError, match=r"demos\[2\]: unknown keys \['Setting', 'obstacle'\]"):
        read_dataset_folder(tmp_path)
    for bad, message in (([1, 2], "must be a JSON object"), ({"demos": [{"file": 5}]}, r"demos\[0\]\.file: must be")):
        (tmp_path / "manifest.json").write_text(json.dumps(bad))
        with pytest.raises(DemonstrationError, match=message):
            read_dataset_folder(tmp_path)


def test_a_manifest_entry_cannot_give_an_npz_file_other_obstacles(tmp_path) -> None:
    """An NPZ file carries its obstacles; an entry listing others would have been ignored silently."""
    from reactive_dmp.demos import DemonstrationError, read_dataset_folder
    from reactive_dmp.demos.io import save_dataset
    from reactive_dmp.demos.types import Dataset

    save_dataset(Dataset(generate_baseline(seed=0, n_demos=2) + generate_setting("sphere", 0, seed=0, n_demos=1),
                         {}), tmp_path)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert len(read_dataset_folder(tmp_path)[0].demos) == 3  # as written: the file's own obstacles
    manifest["demos"][2]["obstacles"] = [{"kind": "sphere", "position": [0.0, 0.0, 1.5], "radius": 0.2}]
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DemonstrationError, match=r"demos\[2\]\.obstacles: differ from the obstacles its NPZ"):
        read_dataset_folder(tmp_path)


def test_csv_edge_cases_are_read_or_named(demo) -> None:
    table = np.column_stack([demo.t, demo.positions])
    rows = [",".join(repr(float(v)) for v in row) for row in table]
    # a tab before a quoted name (skipinitialspace skips blanks only)
    d = load_demonstration("\n".join(['t,\t"x", "y",z', *rows]).encode(), name="tab.csv")
    np.testing.assert_array_equal(d.positions, demo.positions)
    # a field past the csv module's size limit is a refusal naming the line, not a csv.Error
    huge = rows[:3] + ["1" * 200_000 + ",0,0,0"] + rows[3:]
    with pytest.raises(DemonstrationError, match="huge.csv: values: line 5 cannot be read as CSV"):
        load_demonstration("\n".join(["t,x,y,z", *huge]).encode(), name="huge.csv")


@pytest.mark.parametrize(("centre", "radius", "message"), [
    ("0.1 abc 0.3", "0.05", r"obs_sph_center_coord\.txt: must hold 3 numbers"),
    ("0.1 0.2", "0.05", r"obs_sph_\*\.txt: position must have shape \(3,\)"),
    ("0.1 0.2 0.3", "", r"obs_sph_radius\.txt: must hold one number, the radius in m"),
    ("0.1 0.2 0.3", "-0.05", r"obs_sph_\*\.txt: radius must be a positive"),
])
def test_a_bad_sphere_file_of_a_reference_setting_is_named(tmp_path, centre: str, radius: str, message: str) -> None:
    """The reference layout's sphere centre/radius pair: a bad one names its file (it had raised an
    IndexError, or a message without the file)."""
    from reactive_dmp.demos import DemonstrationError
    from reactive_dmp.demos.io import read_reference_folder, write_reference_trajectory

    for sub, demo in (("baseline", generate_baseline(seed=0, n_demos=1)[0]),
                      ("1", generate_setting("sphere", 0, seed=0, n_demos=1)[0])):
        (tmp_path / sub / "endeff_trajs").mkdir(parents=True)
        write_reference_trajectory(demo, tmp_path / sub / "endeff_trajs" / "1.txt")
    (tmp_path / "1" / "obs_sph_center_coord.txt").write_text(centre)
    (tmp_path / "1" / "obs_sph_radius.txt").write_text(radius)
    with pytest.raises(DemonstrationError, match=message):
        read_reference_folder(tmp_path)
    (tmp_path / "1" / "obs_sph_center_coord.txt").write_text("-0.4 2.0 0.95")
    (tmp_path / "1" / "obs_sph_radius.txt").write_text("0.05\n")
    assert read_reference_folder(tmp_path).demos[1].obstacles[0].to_dict()["radius"] == 0.05


def test_a_reference_setting_folder_that_is_not_numbered_is_named_not_skipped(tmp_path) -> None:
    from reactive_dmp.demos import DemonstrationError
    from reactive_dmp.demos.io import read_reference_folder, write_reference_trajectory

    for sub, demo in (("baseline", generate_baseline(seed=0, n_demos=1)[0]),
                      ("sphere2", generate_setting("sphere", 0, seed=0, n_demos=1)[0])):
        (tmp_path / sub / "endeff_trajs").mkdir(parents=True)
        write_reference_trajectory(demo, tmp_path / sub / "endeff_trajs" / "1.txt")
    (tmp_path / "sphere2" / "obs_sph_center_coord.txt").write_text("-0.4 2.0 0.95")
    (tmp_path / "sphere2" / "obs_sph_radius.txt").write_text("0.05")
    with pytest.raises(DemonstrationError, match=r"sphere2: holds endeff_trajs/ but its name is not a setting"):
        read_reference_folder(tmp_path)
    (tmp_path / "sphere2").rename(tmp_path / "2")
    assert [d.setting for d in read_reference_folder(tmp_path).demos] == ["baseline", "2"]
