"""Reading and writing demonstrations.

Formats (all SI units, world frame):

``reference``
    The authors' layout: one space-separated text file per demo with 10 columns
    ``t x y z xd yd zd xdd ydd zdd`` (s, m, m/s, m/s^2), e.g. ``<setting>/endeff_trajs/<k>.txt``; the
    obstacle's marker points in ``<setting>/obs_markers_global_coord.txt`` (P x 3, m). A folder holds
    ``baseline/`` and numbered settings ``1/``, ``2/``, ... The reader also understands the
    ``obs_sph_center_coord.txt`` + ``obs_sph_radius.txt`` pair of the authors' synthetic example and
    this project's ``obstacle.json`` (full obstacle geometry, written next to the markers).
``csv``
    A header naming the columns (``t,x,y,z`` required; ``xd,yd,zd`` and ``xdd,ydd,zdd`` optional),
    then one row per sample. Lines starting with ``#`` are comments.
``npz``
    ``numpy.savez`` archive loaded with ``allow_pickle=False``: ``t`` (N,), ``positions`` (N, 3),
    optional ``velocities``, ``accelerations`` (N, 3), ``obstacle_points`` (P, 3), and the string
    scalars ``obstacles_json`` (a JSON list of obstacle dicts), ``setting``, ``source``, ``name``,
    ``meta_json``. Object arrays are refused.
``json``
    The REST body ``{"t": [...], "positions": [[x, y, z], ...], "obstacles": [obstacle dicts],
    "setting": ..., "source": ...}`` with optional ``velocities``, ``accelerations``, ``name``, ``meta``.

A dataset on disk (:func:`save_dataset`, :func:`load_dataset`) is a folder with ``manifest.json`` and
one NPZ file per demo under ``demos/``.
"""

from __future__ import annotations

import csv
import io
import json
import re
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from .. import jsonio
from ..obstacles import Obstacle, PointCloud, Sphere, check_numbers, obstacle_from_dict
from .types import Dataset, Demonstration, DemonstrationError
from .validate import validate_demonstration

__all__ = [
    "Format",
    "REFERENCE_COLUMNS",
    "demonstration_from_json",
    "demonstration_to_json",
    "dataset_layout",
    "load_dataset",
    "load_demonstration",
    "read_dataset_folder",
    "read_csv",
    "read_json",
    "read_npz",
    "read_reference_file",
    "read_reference_folder",
    "read_reference_trajectory",
    "save_dataset",
    "save_demonstration",
    "write_csv",
    "write_json",
    "write_npz",
    "write_reference_folder",
    "write_reference_trajectory",
]

Format = Literal["reference", "csv", "npz", "json"]
Source = str | Path | bytes | bytearray

REFERENCE_COLUMNS = ("t", "x", "y", "z", "xd", "yd", "zd", "xdd", "ydd", "zdd")
OBSTACLE_MARKERS_FILE = "obs_markers_global_coord.txt"
OBSTACLE_JSON_FILE = "obstacle.json"
MANIFEST_FILE = "manifest.json"
_TEXT_FORMAT = "%.10g"
_CSV_ALIASES = {"time": "t", "vx": "xd", "vy": "yd", "vz": "zd", "ax": "xdd", "ay": "ydd", "az": "zdd"}


# --- helpers -----------------------------------------------------------------------------------------


def _read_source(src: Source, name: str | None) -> tuple[bytes, str]:
    if isinstance(src, bytes | bytearray):
        return bytes(src), name or "<upload>"
    path = Path(src)
    try:
        return path.read_bytes(), name or str(path)
    except OSError as exc:
        raise DemonstrationError(f"cannot read file ({exc.strerror or exc})", name=name or str(path)) from exc


def _decode(data: bytes, name: str) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise DemonstrationError(f"is not UTF-8 text ({exc.reason} at byte {exc.start})", name=name) from exc


def _parse_table(text: str, n_cols: int, name: str, what: str) -> NDArray[np.float64]:
    """Whitespace-separated numbers, ``n_cols`` per line; ``#`` comments and blank lines skipped."""
    rows: list[list[float]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        stripped = line.split("#", 1)[0].strip()
        if not stripped:
            continue
        fields = stripped.replace(",", " ").split()
        if len(fields) != n_cols:
            raise DemonstrationError(f"line {lineno} has {len(fields)} columns, expected {n_cols} ({what})",
                                     name=name, field="columns")
        try:
            rows.append([float(f) for f in fields])
        except ValueError as exc:
            raise DemonstrationError(f"line {lineno} is not numeric ({exc})", name=name, field="values") from exc
    return np.asarray(rows, dtype=float).reshape(-1, n_cols)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _obstacles_from_json(items: Any, name: str, field: str = "obstacles") -> list[Obstacle]:
    if items is None:
        return []
    if not isinstance(items, list):
        raise DemonstrationError(f"must be a list of obstacle objects, got {type(items).__name__}", name=name,
                                 field=field)
    out: list[Obstacle] = []
    for i, item in enumerate(items):
        if isinstance(item, dict) and item.get("kind") == "points" and np.size(item.get("points", [])) == 0:
            raise DemonstrationError("obstacle has no points", name=name, field=f"{field}[{i}]")
        try:
            out.append(obstacle_from_dict(item))
        except (TypeError, ValueError) as exc:
            raise DemonstrationError(str(exc), name=name, field=f"{field}[{i}]") from exc
    return out


def _points_obstacle(points: Any, name: str, field: str) -> PointCloud:
    try:
        pts = np.asarray(points, dtype=float)
    except (TypeError, ValueError) as exc:
        raise DemonstrationError(f"must be numeric ({exc})", name=name, field=field) from exc
    if pts.size == 0:
        raise DemonstrationError("obstacle has no points", name=name, field=field)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise DemonstrationError(f"must have shape (P, 3), got {pts.shape}", name=name, field=field)
    if not np.all(np.isfinite(pts)):
        raise DemonstrationError("obstacle points contain NaN or Inf", name=name, field=field)
    return PointCloud(pts)


def _finish(demo: Demonstration, validate: bool) -> Demonstration:
    if validate:
        # meta["warnings"] is the validator's: this validation's replace whatever the file or a client put
        # there (a re-uploaded export's from another validation, say), and none leaves none
        warnings = validate_demonstration(demo)
        meta = {k: v for k, v in demo.meta.items() if k != "warnings"}
        demo.meta = {**meta, "warnings": warnings} if warnings else meta
    return demo


def _table(demo: Demonstration) -> NDArray[np.float64]:
    assert demo.velocities is not None and demo.accelerations is not None
    return np.column_stack([demo.t, demo.positions, demo.velocities, demo.accelerations])


# --- reference text layout ------------------------------------------------------------------------------


def read_reference_trajectory(src: Source, *, name: str | None = None, obstacles: list[Obstacle] | None = None,
                              setting: str = "baseline", source: str = "reference",
                              validate: bool = True) -> Demonstration:
    """One reference-layout trajectory file (10 columns ``t x y z xd yd zd xdd ydd zdd``, SI, world).

    Args:
        src: a path or the file's bytes.
        name: the name used in messages (default: the path).
        obstacles: obstacles to attach (the layout keeps them in a separate file).
        setting, source: stored on the demo.
        validate: run :func:`validate_demonstration` (raises :class:`DemonstrationError`).
    """
    data, label = _read_source(src, name)
    table = _parse_table(_decode(data, label), len(REFERENCE_COLUMNS), label, " ".join(REFERENCE_COLUMNS))
    if table.shape[0] == 0:
        raise DemonstrationError("has no samples", name=label, field="t")
    stem = Path(label).stem if not isinstance(src, bytes | bytearray) else label
    demo = Demonstration(table[:, 0], table[:, 1:4], table[:, 4:7], table[:, 7:10], obstacles=list(obstacles or []),
                         setting=setting, source=source, name=stem)
    if validate:
        demo.name = label
        _finish(demo, True)
        demo.name = stem
    return demo


def read_reference_file(path: str | Path, *, obstacle_points_path: str | Path | None = None,
                        setting: str | None = None, source: str = "reference",
                        validate: bool = True) -> Demonstration:
    """One trajectory file of a reference-layout setting folder, with that setting's obstacle.

    The obstacle comes from ``obstacle_points_path`` when given, else from the setting folder two
    levels up (``<setting>/endeff_trajs/<k>.txt``) when it holds an obstacle description.
    """
    path = Path(path)
    setting_dir = path.parent.parent if path.parent.name == "endeff_trajs" else path.parent
    if obstacle_points_path is not None:
        data, label = _read_source(obstacle_points_path, None)
        pts = _parse_table(_decode(data, label), 3, label, "x y z")
        obstacles: list[Obstacle] = [_points_obstacle(pts, label, "obstacle points")]
    else:
        obstacles = _read_setting_obstacles(setting_dir)
    if setting is None:
        setting = setting_dir.name if (setting_dir / "endeff_trajs").is_dir() else "baseline"
    demo = read_reference_trajectory(path, obstacles=obstacles, setting=setting, source=source, validate=validate)
    demo.name = f"{setting}_{path.stem}"
    return demo


def _says_obstacle_free(setting_dir: Path) -> bool:
    exists_file = setting_dir / "does_obs_exist.txt"
    return exists_file.is_file() and exists_file.read_text().strip() in ("0", "0.0")


def _read_setting_obstacles(setting_dir: Path) -> list[Obstacle]:
    if _says_obstacle_free(setting_dir):
        return []
    js = setting_dir / OBSTACLE_JSON_FILE
    if js.is_file():
        try:
            items = json.loads(js.read_text())
        except json.JSONDecodeError as exc:
            raise DemonstrationError(f"is not valid JSON ({exc.msg}, line {exc.lineno})", name=str(js)) from exc
        return _obstacles_from_json(items, str(js))
    markers = setting_dir / OBSTACLE_MARKERS_FILE
    if markers.is_file():
        pts = _parse_table(markers.read_text(), 3, str(markers), "x y z")
        return [_points_obstacle(pts, str(markers), "obstacle points")]
    centre, radius = setting_dir / "obs_sph_center_coord.txt", setting_dir / "obs_sph_radius.txt"
    if centre.is_file() and radius.is_file():
        try:
            c = np.asarray(centre.read_text().split(), dtype=float)
        except ValueError as exc:
            raise DemonstrationError(f"must hold 3 numbers, the centre x y z in m ({exc})", name=str(centre)) from exc
        words = radius.read_text().split()
        try:
            r = float(words[0]) if len(words) == 1 else float("nan")
        except ValueError:
            r = float("nan")
        if not np.isfinite(r):
            raise DemonstrationError(f"must hold one number, the radius in m, got {' '.join(words)[:40]!r}",
                                     name=str(radius))
        try:
            return [Sphere(position=c, radius=r)]
        except ValueError as exc:  # a centre of 2 numbers, a radius <= 0
            raise DemonstrationError(str(exc), name=str(centre.parent / "obs_sph_*.txt")) from exc
    return []


def _natural_key(p: Path) -> tuple[int, str]:
    return (int(p.stem), "") if p.stem.isdigit() else (1 << 30, p.stem)


def read_reference_folder(root: str | Path, *, source: str = "reference", validate: bool = True) -> Dataset:
    """A whole reference-layout folder: ``baseline/`` and numbered settings ``1/``, ``2/``, ...

    Each setting folder holds ``endeff_trajs/<k>.txt`` and its obstacle description
    (``obstacle.json``, else ``obs_markers_global_coord.txt`` as a point cloud, else the sphere
    centre/radius files). Demos are ordered baseline first, then settings and files numerically.
    """
    root = Path(root)
    if not root.is_dir():
        raise DemonstrationError("is not a folder", name=str(root))
    folders = [root / "baseline"] if (root / "baseline").is_dir() else []
    folders += sorted((p for p in root.iterdir() if p.is_dir() and p.name.isdigit()), key=lambda p: int(p.name))
    for p in sorted(root.iterdir()):
        if p.is_dir() and p.name != "baseline" and not p.name.isdigit() and (p / "endeff_trajs").is_dir():
            # its demos would be left out without a word
            raise DemonstrationError("holds endeff_trajs/ but its name is not a setting number (the layout is "
                                     "baseline/ and numbered settings 1/, 2/, ...): rename it", name=str(p))
    demos: list[Demonstration] = []
    for folder in folders:
        traj_dir = folder / "endeff_trajs"
        if not traj_dir.is_dir():
            continue
        files = sorted(traj_dir.glob("*.txt"), key=_natural_key)
        obstacles = [] if folder.name == "baseline" else _read_setting_obstacles(folder)
        if files and not obstacles and folder.name != "baseline" and not _says_obstacle_free(folder):
            # a missing or misnamed obstacle file would make the setting's detours baseline reaches
            raise DemonstrationError(
                f"holds trajectories but no obstacle description ({OBSTACLE_JSON_FILE}, {OBSTACLE_MARKERS_FILE}, "
                "or obs_sph_center_coord.txt with obs_sph_radius.txt); a setting without an obstacle says 0 in "
                "does_obs_exist.txt", name=str(folder))
        for f in files:
            demo = read_reference_trajectory(f, obstacles=obstacles, setting=folder.name, source=source,
                                             validate=validate)
            demo.name = f"{folder.name}_{f.stem}"
            demos.append(demo)
    if not demos:
        raise DemonstrationError("holds no <setting>/endeff_trajs/<k>.txt files", name=str(root))
    return Dataset(demos, {"source_folder": str(root)})


def write_reference_trajectory(demo: Demonstration, path: str | Path, *, fmt: str = _TEXT_FORMAT) -> None:
    """Write one demo as a 10-column reference text file (``fmt`` sets the printed precision of the
    positions and rates; time is written to full precision, so epoch stamps stay increasing)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, _table(demo), fmt=["%.17g"] + [fmt] * 9, delimiter=" ")


def write_reference_folder(dataset: Dataset, root: str | Path, *, fmt: str = _TEXT_FORMAT) -> dict[str, str]:
    """Write a dataset in the reference layout.

    Obstacle-free demos go to ``baseline/endeff_trajs/<k>.txt``; the demos of every other setting, in
    order of first appearance, to a numbered folder (the setting's own name when it is a positive
    integer, else the next free number; so also avoidance demos whose setting is called "baseline")
    with ``obs_markers_global_coord.txt`` (the obstacle's points), ``obstacle.json`` (its geometry),
    ``does_obs_exist.txt`` and ``is_obs_static.txt``. A folder holds one obstacle description, so a
    setting whose demos have different obstacles is refused (ValueError) before anything is written.

    Returns:
        setting name -> folder name ("baseline" -> "baseline" for the obstacle-free demos; avoidance
        demos of a setting called "baseline" are listed under "baseline (with obstacles)").
    """
    root = Path(root)
    groups: dict[tuple[bool, str], list[Demonstration]] = {}
    for d in dataset.demos:
        group = groups.setdefault((bool(d.obstacles), d.setting if d.obstacles else "baseline"), [])
        if group and [o.to_dict() for o in group[0].obstacles] != [o.to_dict() for o in d.obstacles]:
            raise ValueError(f"setting {d.setting!r} holds demonstrations among different obstacles "
                             f"({group[0].name!r}, {d.name!r}); the reference layout keeps one obstacle "
                             "description per setting folder")
        group.append(d)
    numbered = {s for has_obs, s in groups if has_obs and s.isdigit() and int(s) > 0}
    used = {int(s) for s in numbered}
    folders: dict[tuple[bool, str], str] = {}
    counter = 1
    for key in groups:
        has_obs, setting = key
        if not has_obs or setting in numbered:
            folders[key] = setting
            continue
        while counter in used:
            counter += 1
        used.add(counter)
        folders[key] = str(counter)
    root.mkdir(parents=True, exist_ok=True)
    for key, demos in groups.items():
        folder = root / folders[key]
        (folder / "endeff_trajs").mkdir(parents=True, exist_ok=True)
        for k, d in enumerate(demos, start=1):
            write_reference_trajectory(d, folder / "endeff_trajs" / f"{k}.txt", fmt=fmt)
        has_obs = key[0]
        (folder / "does_obs_exist.txt").write_text("1\n" if has_obs else "0\n")
        (folder / "is_obs_static.txt").write_text("1\n")
        if has_obs:
            np.savetxt(folder / OBSTACLE_MARKERS_FILE, demos[0].obstacle_points, fmt=fmt, delimiter=" ")
            (folder / OBSTACLE_JSON_FILE).write_text(json.dumps([o.to_dict() for o in demos[0].obstacles]))
    return {(f"{s} (with obstacles)" if has_obs and s == "baseline" else s): f for (has_obs, s), f in folders.items()}


# --- CSV ------------------------------------------------------------------------------------------------


def read_csv(src: Source, *, name: str | None = None, obstacles: list[Obstacle] | None = None,
             setting: str = "baseline", source: str = "upload", validate: bool = True) -> Demonstration:
    """A CSV demo with a header: ``t,x,y,z`` required, ``xd,yd,zd`` / ``xdd,ydd,zdd`` optional (SI, world).
    Separated by commas, or by semicolons or tabs where the header has no comma; quoted column names
    and a separator ending every line (spreadsheet exports) are taken."""
    data, label = _read_source(src, name)
    lines = [(i, ln) for i, ln in enumerate(_decode(data, label).splitlines(), start=1)
             if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise DemonstrationError("is empty", name=label)
    first = lines[0][1]
    # spreadsheet exports: semicolon or tab separated, quoted names, a separator ending every line
    sep = "," if "," in first else ";" if ";" in first else "\t" if "\t" in first else ","

    def split(line: str, lineno: int) -> list[str]:  # the csv module: a quoted field keeps a separator it holds
        try:
            fields = next(csv.reader([line], delimiter=sep, skipinitialspace=True))
        except csv.Error as exc:  # e.g. a field past the module's size limit
            raise DemonstrationError(f"line {lineno} cannot be read as CSV ({exc})", name=label,
                                     field="values") from exc
        # white space other than blanks before a quote ('\t"x"') is left to the csv module: strip both
        return [f.strip().strip('"').strip() for f in fields]

    names = [h.strip("'").strip().lower() for h in split(first, lines[0][0])]
    trailing = len(names) > 1 and names[-1] == ""
    header = [_CSV_ALIASES.get(h, h) for h in (names[:-1] if trailing else names)]
    if all(_is_number(h) for h in header):
        raise DemonstrationError("CSV header is missing: the first line must name the columns (t,x,y,z,...)",
                                 name=label, field="header")
    allowed = set(REFERENCE_COLUMNS)
    unknown = [h for h in header if h not in allowed]
    if unknown:
        raise DemonstrationError(f"CSV header has unknown column(s) {unknown}; allowed: {list(REFERENCE_COLUMNS)}",
                                 name=label, field="header")
    if len(set(header)) != len(header):
        raise DemonstrationError(f"CSV header repeats a column: {header}", name=label, field="header")
    missing = [c for c in ("t", "x", "y", "z") if c not in header]
    if missing:
        raise DemonstrationError(f"CSV header lacks required column(s) {missing} (needs t,x,y,z)", name=label,
                                 field="header")
    for group in (("xd", "yd", "zd"), ("xdd", "ydd", "zdd")):
        present = [c for c in group if c in header]
        if present and len(present) != 3:
            raise DemonstrationError(f"CSV header has {present} but not all of {list(group)}", name=label,
                                     field="header")
    rows: list[list[float]] = []
    for lineno, line in lines[1:]:
        fields = split(line, lineno)
        if not any(fields):  # a spreadsheet's empty rows: separators only
            continue
        if trailing and len(fields) == len(header) + 1 and not fields[-1]:
            fields = fields[:-1]
        if len(fields) != len(header):
            raise DemonstrationError(f"line {lineno} has {len(fields)} columns, expected {len(header)} "
                                     f"({','.join(header)})", name=label, field="columns")
        try:
            rows.append([float(f) for f in fields])
        except ValueError as exc:
            hint = ("; decimal commas? export numbers with a decimal point"
                    if any(re.fullmatch(r"[-+]?\d+,\d*", f) for f in fields) else "")
            raise DemonstrationError(f"line {lineno} is not numeric ({exc}){hint}", name=label,
                                     field="values") from exc
    table = np.asarray(rows, dtype=float).reshape(-1, len(header))
    col = {h: table[:, i] for i, h in enumerate(header)}
    vel = np.column_stack([col[c] for c in ("xd", "yd", "zd")]) if "xd" in col else None
    acc = np.column_stack([col[c] for c in ("xdd", "ydd", "zdd")]) if "xdd" in col else None
    demo = Demonstration(col["t"], np.column_stack([col["x"], col["y"], col["z"]]), vel, acc,
                         obstacles=list(obstacles or []), setting=setting, source=source, name=label)
    return _finish(demo, validate)


def write_csv(demo: Demonstration, path: str | Path, *, fmt: str = "%.17g") -> None:
    """Write a demo as CSV with the header ``t,x,y,z,xd,yd,zd,xdd,ydd,zdd`` (obstacles are not kept)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, _table(demo), fmt=fmt, delimiter=",", header=",".join(REFERENCE_COLUMNS), comments="")


# --- NPZ ------------------------------------------------------------------------------------------------


def read_npz(src: Source, *, name: str | None = None, validate: bool = True,
             setting: str | None = None, source: str | None = None) -> Demonstration:
    """An NPZ demo, loaded with ``allow_pickle=False`` (object arrays are refused, never unpickled)."""
    data, label = _read_source(src, name)
    if not zipfile.is_zipfile(io.BytesIO(data)):
        raise DemonstrationError("is not an NPZ (zip) archive", name=label)
    try:
        archive = np.load(io.BytesIO(data), allow_pickle=False)
    except ValueError as exc:
        raise DemonstrationError(f"cannot be loaded safely ({exc})", name=label) from exc
    arrays: dict[str, np.ndarray] = {}
    with archive:
        for key in archive.files:
            try:
                member = archive[key]
            except ValueError as exc:
                raise DemonstrationError(f"holds an object array, refused (pickled data is never loaded: {exc})",
                                         name=label, field=key) from exc
            if not isinstance(member, np.ndarray):  # numpy hands back raw bytes for a non-.npy member
                raise DemonstrationError("is not a .npy array member of the archive", name=label, field=key)
            arrays[key] = member
    for key, arr in arrays.items():
        if arr.dtype.kind not in "biufU":
            raise DemonstrationError(f"has unsupported dtype {arr.dtype}", name=label, field=key)
    for key in ("t", "positions"):
        if key not in arrays:
            raise DemonstrationError(f"NPZ lacks the required array {key!r} (has {sorted(arrays)})", name=label,
                                     field=key)

    def text(key: str) -> str | None:
        if key not in arrays:
            return None
        if arrays[key].dtype.kind != "U" or arrays[key].ndim != 0:
            raise DemonstrationError("must be a string scalar", name=label, field=key)
        return str(arrays[key][()])

    obstacles: list[Obstacle] = []
    obs_text = text("obstacles_json")
    if obs_text is not None:
        try:
            obstacles = _obstacles_from_json(jsonio.loads(obs_text), label, "obstacles_json")
        except json.JSONDecodeError as exc:
            raise DemonstrationError(f"is not valid JSON ({exc.msg})", name=label, field="obstacles_json") from exc
    elif "obstacle_points" in arrays:
        obstacles = [_points_obstacle(arrays["obstacle_points"], label, "obstacle_points")]
    meta_text = text("meta_json")
    meta: Any = {}
    if meta_text:
        try:
            meta = jsonio.loads(meta_text)
        except json.JSONDecodeError as exc:
            raise DemonstrationError(f"is not valid JSON ({exc.msg})", name=label, field="meta_json") from exc
        if not isinstance(meta, dict):
            raise DemonstrationError(f"must be a JSON object, got {type(meta).__name__}", name=label, field="meta_json")
    for key in ("t", "positions", "velocities", "accelerations"):
        if key in arrays and arrays[key].dtype.kind not in "biuf":
            raise DemonstrationError(f"must be numeric, got dtype {arrays[key].dtype}", name=label, field=key)
    demo = Demonstration(arrays["t"], arrays["positions"], arrays.get("velocities"), arrays.get("accelerations"),
                         obstacles=obstacles, setting=setting or text("setting") or "baseline",
                         source=source or text("source") or "upload", name=label, meta=meta)
    _finish(demo, validate)
    stored_name = text("name")
    demo.name = stored_name if stored_name is not None else (Path(label).stem if label != "<upload>" else "")
    return demo


#: the time stamp of every NPZ member (numpy's savez writes the same today; fixed here, so the bytes of a
#: demo never depend on numpy's writer)
_NPZ_MEMBER_TIME = (1980, 1, 1, 0, 0, 0)


def write_npz(demo: Demonstration, path: str | Path | io.BytesIO) -> None:
    """Write a demo as a compressed NPZ (no object arrays: loadable with ``allow_pickle=False``). The
    bytes depend on the demo alone (fixed member time stamps), so a dataset written twice is the same."""
    if not isinstance(path, io.BytesIO):
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
    payload: dict[str, Any] = {
        "t": demo.t, "positions": demo.positions, "velocities": demo.velocities,
        "accelerations": demo.accelerations,
        "obstacles_json": np.array(json.dumps([o.to_dict() for o in demo.obstacles])),
        "setting": np.array(demo.setting), "source": np.array(demo.source), "name": np.array(demo.name),
        "meta_json": np.array(json.dumps(demo.meta)),
    }
    if demo.obstacles:
        payload["obstacle_points"] = demo.obstacle_points
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for key, value in payload.items():
            member = zipfile.ZipInfo(f"{key}.npy", date_time=_NPZ_MEMBER_TIME)
            member.compress_type = zipfile.ZIP_DEFLATED
            with archive.open(member, "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)


# --- JSON -----------------------------------------------------------------------------------------------


def demonstration_to_json(demo: Demonstration) -> dict[str, Any]:
    """The REST body of a demo (lists of floats; obstacles as their ``to_dict`` form)."""
    assert demo.velocities is not None and demo.accelerations is not None
    return {
        "t": demo.t.tolist(), "positions": demo.positions.tolist(), "velocities": demo.velocities.tolist(),
        "accelerations": demo.accelerations.tolist(), "obstacles": [o.to_dict() for o in demo.obstacles],
        "setting": demo.setting, "source": demo.source, "name": demo.name, "meta": demo.meta,
    }


def _json_text(body: dict[str, Any], key: str, default: str, label: str) -> str:
    value = body.get(key, default)
    if value is None:
        return default
    if not isinstance(value, str):
        raise DemonstrationError(f"must be a string, got {type(value).__name__}", name=label, field=key)
    return value


#: The keys of a demo's JSON body; any other is refused (a misspelt "velocity" would be dropped unseen).
#: ``shape`` is the REST body's optional check of the obstacles' shape (the service reads it).
JSON_KEYS = frozenset({"t", "positions", "velocities", "accelerations", "obstacles", "obstacle_points", "setting",
                       "source", "name", "meta", "shape"})


def demonstration_from_json(body: Any, *, name: str | None = None, validate: bool = True) -> Demonstration:
    """A demo from a parsed REST body (see the module docstring); raises DemonstrationError naming the field."""
    label = name or "<json>"
    if not isinstance(body, dict):
        raise DemonstrationError(f"must be a JSON object, got {type(body).__name__}", name=label)
    unknown = sorted(str(k) for k in body if k not in JSON_KEYS)
    if unknown:
        raise DemonstrationError(f"unknown field(s) {unknown}; known: {sorted(JSON_KEYS)}", name=label,
                                 field=unknown[0])
    for key in ("t", "positions"):
        if key not in body:
            raise DemonstrationError("is required", name=label, field=key)
    for key in ("t", "positions", "velocities", "accelerations", "obstacle_points"):
        if body.get(key) is not None:  # numpy would read "0.1" and true as numbers
            try:
                check_numbers(body[key], "its values")
            except ValueError as exc:
                raise DemonstrationError(str(exc), name=label, field=key) from None
    obstacles = _obstacles_from_json(body.get("obstacles"), label)
    if body.get("obstacle_points") is not None:
        obstacles.append(_points_obstacle(body["obstacle_points"], label, "obstacle_points"))
    meta = body.get("meta") or {}
    if not isinstance(meta, dict):
        raise DemonstrationError("must be an object", name=label, field="meta")
    try:
        demo = Demonstration(body["t"], body["positions"], body.get("velocities"), body.get("accelerations"),
                             obstacles=obstacles, setting=_json_text(body, "setting", "baseline", label),
                             source=_json_text(body, "source", "upload", label), name=label, meta=dict(meta))
    except DemonstrationError:
        raise
    except (TypeError, ValueError) as exc:
        raise DemonstrationError(str(exc), name=label) from exc
    _finish(demo, validate)
    demo.name = _json_text(body, "name", "", label) or ("" if label == "<json>" else Path(label).stem)
    return demo


def read_json(src: Source, *, name: str | None = None, validate: bool = True) -> Demonstration:
    """A JSON file or bytes holding the REST body of one demo."""
    data, label = _read_source(src, name)
    try:
        body = jsonio.loads(_decode(data, label))
    except json.JSONDecodeError as exc:
        raise DemonstrationError(f"is not valid JSON ({exc.msg}, line {exc.lineno})", name=label) from exc
    return demonstration_from_json(body, name=label, validate=validate)


def write_json(demo: Demonstration, path: str | Path) -> None:
    """Write a demo as its REST JSON body (floats printed with full precision)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(demonstration_to_json(demo)))


# --- dispatch -------------------------------------------------------------------------------------------


_EXTENSIONS: dict[str, Format] = {".txt": "reference", ".dat": "reference", ".csv": "csv", ".npz": "npz",
                                  ".json": "json"}


def sniff_format(data: bytes, name: str) -> Format:
    """The format of a file's bytes: by its name's extension, else by its content."""
    suffix = Path(name).suffix.lower()
    if suffix in _EXTENSIONS:
        return _EXTENSIONS[suffix]
    if data[:4] == b"PK\x03\x04":
        return "npz"
    head = data.lstrip()[:1]
    if head in (b"{", b"["):
        return "json"
    first = next((ln for ln in data.decode("utf-8", "replace").splitlines() if ln.strip()
                  and not ln.lstrip().startswith("#")), "")
    # a header has letters; numbers may too (1.5E-03, nan, inf), so those are removed first
    numberless = re.sub(r"(?<=[0-9.])[eE][-+]?(?=[0-9])|nan|inf", "", first, flags=re.IGNORECASE)
    return "csv" if re.search(r"[A-Za-z_]", numberless) else "reference"


def load_demonstration(src: Source, format: Format | None = None, *, name: str | None = None,
                       obstacles: list[Obstacle] | None = None, setting: str | None = None,
                       source: str | None = None, validate: bool = True) -> Demonstration:
    """Load one demo from a path or bytes (an upload), in any supported format.

    Args:
        src: a file path, or the file's bytes.
        format: ``"reference"``, ``"csv"``, ``"npz"``, ``"json"``; ``None`` guesses from the name's
            extension, else from the content (zip -> npz, ``{`` -> json, a header -> csv, else reference).
        name: file name for messages and format guessing (for bytes: e.g. the upload's file name).
        obstacles: obstacles to attach when the format carries none (reference, csv); they replace
            those found in the file when given.
        setting, source: override the stored values.
        validate: run :func:`validate_demonstration`; raises :class:`DemonstrationError` on bad data.
    """
    data, label = _read_source(src, name)
    fmt = format or sniff_format(data, label)
    if fmt == "reference":
        demo = read_reference_trajectory(data, name=label, obstacles=obstacles, setting=setting or "baseline",
                                         source=source or "upload", validate=validate)
        demo.name = Path(label).stem if label != "<upload>" else ""
        return demo
    if fmt == "csv":
        demo = read_csv(data, name=label, obstacles=obstacles, setting=setting or "baseline",
                        source=source or "upload", validate=validate)
        demo.name = Path(label).stem if label != "<upload>" else ""
        return demo
    if fmt == "npz":
        demo = read_npz(data, name=label, validate=validate, setting=setting, source=source)
    elif fmt == "json":
        demo = read_json(data, name=label, validate=validate)
    else:
        raise DemonstrationError(f"format must be one of reference, csv, npz, json; got {fmt!r}", name=label,
                                 field="format")
    if obstacles is not None:
        demo.obstacles = list(obstacles)
    if setting is not None:
        demo.setting = setting
    if source is not None:
        demo.source = source
    return demo


def save_demonstration(demo: Demonstration, path: str | Path, format: Format | None = None) -> None:
    """Write one demo; the format defaults from the extension (.txt reference, .csv, .npz, .json)."""
    path = Path(path)
    fmt = format or _EXTENSIONS.get(path.suffix.lower())
    writers = {"reference": write_reference_trajectory, "csv": write_csv, "npz": write_npz, "json": write_json}
    if fmt not in writers:
        raise ValueError(f"format must be one of {sorted(writers)} (or a known extension), got {fmt!r}")
    writers[fmt](demo, path)


# --- datasets -------------------------------------------------------------------------------------------


def _file_stem(demo: Demonstration, index: int, taken: set[str]) -> str:
    stem = re.sub(r"[^A-Za-z0-9_.-]", "_", demo.name) or f"demo_{index:05d}"
    candidate, k = stem, 1
    while candidate in taken:
        k += 1
        candidate = f"{stem}_{k}"
    taken.add(candidate)
    return candidate


def save_dataset(dataset: Dataset, directory: str | Path) -> Path:
    """Write ``directory/manifest.json`` and one NPZ per demo under ``directory/demos/``.

    Returns the manifest path. The manifest lists per demo: file, name, setting, shape, source,
    sample count, duration, obstacle dicts and meta.
    """
    directory = Path(directory)
    (directory / "demos").mkdir(parents=True, exist_ok=True)
    taken: set[str] = set()
    files: list[str] = []
    for i, demo in enumerate(dataset.demos):
        rel = f"demos/{_file_stem(demo, i, taken)}.npz"
        write_npz(demo, directory / rel)
        files.append(rel)
    manifest_path = directory / MANIFEST_FILE
    manifest_path.write_text(json.dumps(dataset.manifest(files), indent=1))
    return manifest_path


def same_obstacles(listed: Any, carried: Sequence[Obstacle]) -> bool:
    """Whether ``listed`` (obstacle dicts or objects, as a manifest entry or a form field gives them)
    describe the obstacles a file carries (their points within 1 nm: a JSON round trip may change a
    float's last bit)."""
    try:
        given = [o if isinstance(o, Obstacle) else obstacle_from_dict(o) for o in listed]
    except (TypeError, ValueError, AttributeError):
        return False
    if len(given) != len(carried):
        return False
    for a, b in zip(given, carried, strict=True):
        pa, pb = a.points(), b.points()
        if a.kind != b.kind or pa.shape != pb.shape or not np.allclose(pa, pb, rtol=0, atol=1e-9):
            return False
    return True


#: the keys a manifest entry may hold (``Demonstration.manifest_entry`` writes them all)
_MANIFEST_KEYS = frozenset({"file", "name", "setting", "shape", "source", "n_samples", "duration_s", "obstacles",
                            "meta"})


def load_dataset(directory: str | Path, *, validate: bool = True) -> Dataset:
    """Read a dataset written by :func:`save_dataset` (NPZ files are loaded with ``allow_pickle=False``),
    or a manifest written by hand: its entries may also name CSV, JSON or reference text files (any
    format :func:`load_demonstration` reads), each with its ``obstacles`` (``to_dict`` form; none for
    a baseline reach), ``setting`` and ``source``."""
    directory = Path(directory)
    manifest_path = directory / MANIFEST_FILE
    if not manifest_path.is_file():
        raise DemonstrationError(f"has no {MANIFEST_FILE}", name=str(directory))
    try:
        manifest = json.loads(manifest_path.read_text())
    except json.JSONDecodeError as exc:
        raise DemonstrationError(f"is not valid JSON ({exc.msg})", name=str(manifest_path)) from exc
    if not isinstance(manifest, dict):
        raise DemonstrationError("must be a JSON object with a 'demos' list", name=str(manifest_path))
    entries = manifest.get("demos")
    if not isinstance(entries, list):
        raise DemonstrationError("must hold a 'demos' list", name=str(manifest_path), field="demos")
    demos: list[Demonstration] = []
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict) or "file" not in entry:
            raise DemonstrationError("needs a 'file'", name=str(manifest_path), field=f"demos[{i}]")
        unknown = sorted(set(entry) - _MANIFEST_KEYS)
        if unknown:  # a misspelt "Setting" or "obstacle" would leave an avoidance demo a baseline reach
            raise DemonstrationError(f"unknown keys {unknown}; an entry takes {sorted(_MANIFEST_KEYS)}",
                                     name=str(manifest_path), field=f"demos[{i}]")
        if not isinstance(entry["file"], str) or not entry["file"].strip():
            raise DemonstrationError(f"must be a file name, got {entry['file']!r}", name=str(manifest_path),
                                     field=f"demos[{i}].file")
        path = (directory / entry["file"]).resolve()
        if directory.resolve() not in path.parents:
            raise DemonstrationError("points outside the dataset folder", name=str(manifest_path),
                                     field=f"demos[{i}].file")
        if path.suffix.lower() == ".npz":
            if not path.is_file():
                raise DemonstrationError("does not exist", name=str(path))
            demo = read_npz(path, validate=validate)
            if entry.get("obstacles") is not None and not same_obstacles(entry["obstacles"], demo.obstacles):
                # save_dataset lists the file's own obstacles; other ones here would be ignored silently
                raise DemonstrationError("differ from the obstacles its NPZ file carries: edit the file, or "
                                         "list the file's own (or none)", name=str(manifest_path),
                                         field=f"demos[{i}].obstacles")
        else:  # a hand-written manifest over CSV, JSON or reference text files: the entry gives the obstacles
            obstacles = None
            if entry.get("obstacles") is not None:
                try:
                    obstacles = [obstacle_from_dict(o) for o in entry["obstacles"]]
                except (TypeError, ValueError) as exc:
                    raise DemonstrationError(str(exc), name=str(manifest_path), field=f"demos[{i}].obstacles") from exc
            if not path.is_file():
                raise DemonstrationError("does not exist", name=str(path))
            demo = load_demonstration(path, obstacles=obstacles, validate=validate)
            if demo.obstacles and demo.setting == "baseline" and not entry.get("setting"):
                # the formats' default label: the avoidance demo would be taken for a baseline reach
                raise DemonstrationError("has obstacles but no setting (neither in the entry nor in its file); "
                                         "the settings group a task's demonstrations among one obstacle",
                                         name=str(manifest_path), field=f"demos[{i}].setting")
        demo.setting = str(entry.get("setting", demo.setting))
        demo.source = str(entry.get("source", demo.source))
        demos.append(demo)
    return Dataset(demos, dict(manifest.get("meta") or {}))


DatasetLayout = Literal["dataset", "reference"]
_DATASET_FOLDER = "a dataset folder (manifest.json and demos/, as `reactive-dmp demos generate` writes)"
_REFERENCE_FOLDER = "a reference-layout folder (baseline/ and numbered settings 1/, 2/, ... with endeff_trajs/*.txt)"
_EXPECTED_FOLDER = f"{_DATASET_FOLDER} or {_REFERENCE_FOLDER}"


def dataset_layout(directory: str | Path) -> DatasetLayout:
    """Which layout a folder of demonstrations is in: ``"dataset"`` (``manifest.json``, :func:`load_dataset`;
    it wins when both are present) or ``"reference"`` (:func:`read_reference_folder`).

    Raises:
        DemonstrationError: naming the path and what was expected, for anything else.
    """
    directory = Path(directory)
    if not directory.exists():
        raise DemonstrationError(f"does not exist; expected {_EXPECTED_FOLDER}", name=str(directory))
    if not directory.is_dir():
        raise DemonstrationError(f"is not a folder; expected {_EXPECTED_FOLDER}", name=str(directory))
    if (directory / MANIFEST_FILE).is_file():
        return "dataset"
    settings = [directory / "baseline", *(p for p in directory.iterdir() if p.is_dir() and p.name.isdigit())]
    if any((p / "endeff_trajs").is_dir() for p in settings):
        return "reference"
    hint = (f" (its reference/ subfolder is one: pass {directory / 'reference'})"
            if (directory / "reference").is_dir() else "")
    raise DemonstrationError(f"is neither {_DATASET_FOLDER} nor {_REFERENCE_FOLDER}{hint}", name=str(directory))


def read_dataset_folder(directory: str | Path, *, validate: bool = True) -> tuple[Dataset, DatasetLayout]:
    """Read a folder in either layout (:func:`dataset_layout`): the dataset and the layout found."""
    layout = dataset_layout(directory)
    if layout == "dataset":
        return load_dataset(directory, validate=validate), layout
    return read_reference_folder(directory, validate=validate), layout
