"""The benchmark suite: a quick run produces numeric figures and the report; absent things are reported."""

from __future__ import annotations

import json
import math
import sys
import textwrap
from pathlib import Path

import pytest

from bench import suite
from bench.__main__ import main as bench_main


def _read(out: Path) -> tuple[dict, str]:
    return json.loads((out / "results.json").read_text()), (out / "BENCHMARKS.md").read_text()


def test_quick_core_and_peers(tmp_path: Path) -> None:
    assert bench_main(["--quick", "--only", "core,peers", "--out", str(tmp_path)]) == 0
    data, md = _read(tmp_path)
    assert list(data["benchmarks"]) == ["core", "peers"]
    for name in ("core", "peers"):
        entry = data["benchmarks"][name]
        assert entry["status"] == "ok", entry
        figures = entry["figures"]
        assert figures and all(isinstance(v, float) and math.isfinite(v) for v in figures.values()), figures
        for fig, target in entry["targets"].items():
            assert fig in figures, f"{name}: target {fig} has no figure"
            assert target["op"] in ("<=", ">=") and isinstance(target["pass"], bool)
    core = data["benchmarks"]["core"]["figures"]
    assert core["coupled_step_median_us"] > 0 and core["coupled_steps_per_s"] > 0
    peers = data["benchmarks"]["peers"]["figures"]
    assert peers["ours_coupled_step_median_us"] > 0
    assert "ours_batched63_coupled_rollout_steps_per_s_median" in peers
    env = data["environment"]
    assert env["cpu_model"] and env["versions"]["python"] and env["versions"]["numpy"]
    machine = [line for line in md.splitlines() if line.startswith("- machine: ")]
    assert machine and env["cpu_model"] in machine[0]
    assert "git commit" in md and "load average" in md and "other busy processes" in md and "numpy " in md
    assert "| core | coupled_step_median_us |" in md


@pytest.mark.parametrize("peer, modules, tokens", [
    ("pydmps", ("pydmps", "pydmps.dmp_discrete"), ("pydmps",)),
    # pydmps' hand-coupled step borrows movement_primitives' obstacle term, so it goes too
    ("movement_primitives", ("movement_primitives.dmp",), ("mp_", "_mp", "handcoupled")),
])
def test_absent_peer_is_reported_not_faked(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, peer: str,
                                            modules: tuple[str, ...], tokens: tuple[str, ...]) -> None:
    for mod in modules:
        monkeypatch.setitem(sys.modules, mod, None)  # makes ``import mod`` raise ImportError
    assert bench_main(["--quick", "--only", "peers", "--out", str(tmp_path)]) == 0
    data, md = _read(tmp_path)
    entry = data["benchmarks"]["peers"]
    assert entry["status"] == "ok"
    assert peer in entry["skipped"] and "Error" in entry["skipped"][peer]
    faked = [f for f in entry["figures"] if any(t in f for t in tokens)]
    assert not faked, faked
    assert entry["figures"]["ours_coupled_step_median_us"] > 0
    assert f"SKIPPED {peer}" in md
    if peer == "movement_primitives":  # the target depends on it: reported as not measured
        assert entry["targets"]["ratio_coupled_step_ours_over_mp"]["pass"] is None


def test_missing_and_failing_modules_are_reported(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pkg = tmp_path / "fakebench"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "boom.py").write_text(textwrap.dedent("""
        def run(quick=False):
            raise RuntimeError("kaboom")
    """))
    (pkg / "norun.py").write_text("X = 1\n")
    (pkg / "good.py").write_text(textwrap.dedent("""
        TARGETS = {"speed_per_s": (">=", 10.0), "lat_us": ("<=", 1.0)}
        def run(quick=False):
            return {"speed_per_s": 12.0, "lat_us": 2.0, "label": "not a number"}
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(suite, "REGISTRY", {"absent": "fakebench.absent", "boom": "fakebench.boom",
                                            "norun": "fakebench.norun", "good": "fakebench.good"})
    assert suite.main(["--out", str(tmp_path / "out")]) == 0
    assert suite.main(["--out", str(tmp_path / "out"), "--strict"]) == 1
    data, md = _read(tmp_path / "out")
    b = data["benchmarks"]
    assert b["absent"]["status"] == "missing"
    assert b["boom"]["status"] == "error" and "kaboom" in b["boom"]["reason"]
    assert b["norun"]["status"] == "missing"
    assert b["good"]["figures"] == {"speed_per_s": 12.0, "lat_us": 2.0}
    assert b["good"]["targets"]["speed_per_s"]["pass"] is True
    assert b["good"]["targets"]["lat_us"]["pass"] is False
    assert "MISS" in md and "missing" in md and "kaboom" in md


def test_unknown_bench_name_is_refused() -> None:
    with pytest.raises(SystemExit):
        suite.parse_args(["--only", "nope"])


def test_registry_lists_the_suite() -> None:
    assert set(suite.REGISTRY) == {"peers", "core", "ik", "loop", "training", "service", "scene"}


def test_leading_separator_is_accepted() -> None:
    args = suite.parse_args(["--", "--quick", "--only", "core,peers"])
    assert args.quick and args.names == ["core", "peers"]


def test_merge_keeps_the_other_benches_and_says_which_run_they_come_from(tmp_path: Path) -> None:
    old = {"environment": {"git_commit": "0123456789abcdef", "date_utc": "2026-01-01 00:00:00 UTC"},
           "command": "python -m bench",
           "benchmarks": {"loop": {"status": "ok", "seconds": 1.0, "figures": {"tick_median_us": 42.0},
                                   "targets": {}},
                          "core": {"status": "ok", "seconds": 1.0, "figures": {"coupled_step_median_us": -1.0},
                                   "targets": {}}}}
    (tmp_path / "results.json").write_text(json.dumps(old))
    assert bench_main(["--quick", "--only", "core", "--out", str(tmp_path), "--merge"]) == 0
    data, md = _read(tmp_path)
    assert set(data["benchmarks"]) == {"core", "loop"}
    assert data["benchmarks"]["loop"]["figures"] == {"tick_median_us": 42.0}  # kept as it was
    assert data["benchmarks"]["loop"]["run"]["commit"] == "0123456789abcdef"
    assert data["benchmarks"]["core"]["figures"]["coupled_step_median_us"] > 0  # replaced by this run
    assert data["benchmarks"]["core"]["run"]["commit"] == data["environment"]["git_commit"]
    assert "| loop | tick_median_us | 42.0 |" in md
    assert "from earlier runs" in md and "loop (commit 0123456789ab, 2026-01-01" in md
    # Without --merge the file holds this run only.
    assert bench_main(["--quick", "--only", "core", "--out", str(tmp_path)]) == 0
    assert list(_read(tmp_path)[0]["benchmarks"]) == ["core"]


def _fake_suite(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, *, boom: bool) -> tuple[Path, Path]:
    """A fake checkout under ``tmp_path`` with published files holding a sentinel; returns their paths."""
    pkg = tmp_path / "fakebench2"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "good.py").write_text("def run(quick=False):\n    return {'speed_per_s': 12.0}\n")
    (pkg / "boom.py").write_text("def run(quick=False):\n    raise RuntimeError('kaboom')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    registry = {"good": "fakebench2.good"} | ({"boom": "fakebench2.boom"} if boom else {})
    monkeypatch.setattr(suite, "REGISTRY", registry)
    root = tmp_path / "checkout"
    (root / "bench").mkdir(parents=True)
    monkeypatch.setattr(suite, "ROOT", root)
    monkeypatch.setattr(suite, "BENCH_DIR", root / "bench")
    published_md, published_json = root / "BENCHMARKS.md", root / "bench" / "results.json"
    published_md.write_text("published\n")
    published_json.write_text('{"published": true}\n')
    return published_md, published_json


def test_quick_run_never_writes_the_published_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    md, js = _fake_suite(tmp_path, monkeypatch, boom=True)
    for argv in (["--quick"], ["--quick", "--force"], ["--quick", "--merge"]):
        suite.main(argv)
        assert md.read_text() == "published\n" and js.read_text() == '{"published": true}\n', argv
    local = suite.ROOT / suite.LOCAL_DIR_NAME
    data, report = _read(local)
    assert data["environment"]["quick"] and "kaboom" in report


def test_full_run_with_an_error_is_not_published_unless_forced(tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    md, js = _fake_suite(tmp_path, monkeypatch, boom=True)
    assert suite.main([]) == 1
    assert md.read_text() == "published\n" and js.read_text() == '{"published": true}\n'
    assert _read(suite.ROOT / suite.LOCAL_DIR_NAME)[0]["benchmarks"]["boom"]["status"] == "error"
    assert suite.main(["--merge"]) == 1
    assert md.read_text() == "published\n"
    assert suite.main(["--force"]) == 0
    assert "kaboom" in md.read_text() and json.loads(js.read_text())["benchmarks"]["boom"]["status"] == "error"


def test_full_run_without_errors_publishes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    md, js = _fake_suite(tmp_path, monkeypatch, boom=False)
    assert suite.main([]) == 0
    assert "| good | speed_per_s |" in md.read_text()
    assert json.loads(js.read_text())["benchmarks"]["good"]["figures"] == {"speed_per_s": 12.0}
