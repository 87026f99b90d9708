"""The command line reports bad paths as ``error: ...`` lines with exit status 2, not tracebacks."""

from __future__ import annotations

import shutil

import pytest

from reactive_dmp.cli import main
from tests.conftest import AUTHORS_PRIMITIVE_DIR


def _error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "Traceback" not in err, err
    return err


def test_json_pointing_at_a_directory(tmp_path, capsys) -> None:  # noqa: ANN001
    err = _error(capsys, ["reproduce", "unseen", "--primitive", str(AUTHORS_PRIMITIVE_DIR), "--json", str(tmp_path)])
    assert f"error: {tmp_path}: " in err and "directory" in err
    assert list(tmp_path.iterdir()) == []  # no temporary file left behind


def test_out_pointing_at_a_file(tmp_path, capsys) -> None:  # noqa: ANN001
    afile = tmp_path / "afile"
    afile.write_text("")
    small = ["--settings", "1", "--demos", "1", "--baseline", "1"]
    err = _error(capsys, ["demos", "generate", "--out", str(afile), *small])
    assert f"error: {afile}: " in err and "not a directory" in err
    err = _error(capsys, ["experiment", "per-setting", "--out", str(afile), *small, "--max-epochs", "2",
                          "--no-rai2014"])
    assert f"error: {afile}: " in err and "not a directory" in err
    assert afile.read_text() == ""


def test_an_empty_primitive_file(tmp_path, capsys) -> None:  # noqa: ANN001
    from reactive_dmp.dmp import load_authors_primitive

    prim = tmp_path / "prim"
    shutil.copytree(AUTHORS_PRIMITIVE_DIR, prim)
    (prim / "tau").write_text("")
    with pytest.raises(ValueError, match="tau.* holds no numbers"):
        load_authors_primitive(prim)
    err = _error(capsys, ["reproduce", "unseen", "--primitive", str(prim)])
    assert str(prim / "tau") in err


def test_write_json_atomic_names_the_directory(tmp_path) -> None:  # noqa: ANN001
    from reactive_dmp.coupling import write_json_atomic

    with pytest.raises(IsADirectoryError) as info:
        write_json_atomic(tmp_path, {"a": 1})
    assert info.value.filename == str(tmp_path)


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_write_json_atomic_gives_the_mode_of_a_new_file(tmp_path, umask) -> None:  # noqa: ANN001
    import os
    import stat

    from reactive_dmp.coupling import write_json_atomic

    old = os.umask(umask)
    try:
        write_json_atomic(tmp_path / "out.json", {"a": 1})
        (tmp_path / "plain.txt").write_text("x")  # what open() gives a new file
    finally:
        os.umask(old)
    mode = stat.S_IMODE((tmp_path / "out.json").stat().st_mode)
    assert mode == 0o666 & ~umask == stat.S_IMODE((tmp_path / "plain.txt").stat().st_mode)
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # the temporary file is gone
