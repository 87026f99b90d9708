"""``reactive-dmp bench --out DIR`` resolves a relative DIR against the caller's directory, not the
project root the suite runs in."""

from __future__ import annotations

from pathlib import Path

from reactive_dmp.cli_bench import _absolute_out


def test_relative_out_is_made_absolute_against_the_callers_directory(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert _absolute_out(["--quick", "--out", "rel/x", "--only", "ik"]) == [
        "--quick", "--out", str(tmp_path / "rel" / "x"), "--only", "ik"]
    assert _absolute_out(["--out=rel"]) == [f"--out={tmp_path / 'rel'}"]
    assert _absolute_out(["--only", "core"]) == ["--only", "core"]
