"""docker/Dockerfile and docker/compose.yaml start what scripts/demo.sh starts (no Docker engine here)."""

from __future__ import annotations

import os
import re
import shlex
import shutil
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
DOCKERFILE = ROOT / "docker" / "Dockerfile"
COMPOSE = ROOT / "docker" / "compose.yaml"
DEMO = ROOT / "scripts" / "demo.sh"


def _instructions(text: str) -> list[tuple[str, str]]:
    joined = re.sub(r"\\\n", " ", text)
    out = []
    for line in joined.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def _demo_command() -> list[str]:
    line = next(ln for ln in DEMO.read_text().splitlines() if ln.startswith("exec "))
    return shlex.split(line)[1:]


def test_dockerfile_installs_and_starts_the_demo() -> None:
    ins = _instructions(DOCKERFILE.read_text())
    assert ins[0] == ("FROM", "python:3.11-slim")
    runs = [rest for word, rest in ins if word == "RUN"]
    torch_i = next(i for i, r in enumerate(runs) if "torch==2.13.0" in r)
    project_i = next(i for i, r in enumerate(runs) if re.search(r"pip install (/app|\.)\b", r))
    assert torch_i < project_i, "torch (CPU) must be installed before the project"
    exposed = {p for word, rest in ins if word == "EXPOSE" for p in rest.split()}
    assert {"8000", "8080"} <= exposed
    health = next(rest for word, rest in ins if word == "HEALTHCHECK")
    assert "/healthz" in health and ":8000" in health
    cmd = next(rest for word, rest in ins if word == "CMD")
    import json

    argv = json.loads(cmd)
    demo = _demo_command()
    assert argv[:4] == ["python", "-m", "server", "--scene"]
    assert demo[0].endswith("python") and demo[1:4] == ["-m", "server", "--scene"]
    assert "8000" in argv and "RDMP_SCENE_PORT=8080" in DOCKERFILE.read_text()


def test_compose_matches_the_dockerfile_and_demo() -> None:
    doc = yaml.safe_load(COMPOSE.read_text())
    (name, svc), = doc["services"].items()
    assert svc["build"]["dockerfile"] == "docker/Dockerfile"
    # published on the host's loopback only: the scene answers without a token
    assert {"127.0.0.1:8000:8000", "127.0.0.1:8080:8080"} <= set(svc["ports"])
    assert svc["command"][:4] == ["python", "-m", "server", "--scene"]
    assert str(svc["environment"]["RDMP_SCENE_PORT"]) == "8080"
    assert any("/healthz" in part for part in svc["healthcheck"]["test"])
    assert "RDMP_TOKEN" not in svc["environment"], "an empty token must not be passed"


def test_demo_script_sets_up_and_prints_both_urls() -> None:
    text = DEMO.read_text()
    assert "scripts/setup-venv.sh" in text
    assert 'RDMP_PORT="${RDMP_PORT:-8000}"' in text and 'RDMP_SCENE_PORT="${RDMP_SCENE_PORT:-8080}"' in text
    assert "/docs" in text and "scene:" in text
    assert DEMO.stat().st_mode & 0o111, "scripts/demo.sh must be executable"


def test_image_compiles_the_sources_it_runs_and_leaves_the_developers_files_out() -> None:
    ins = _instructions(DOCKERFILE.read_text())
    runs = [rest for word, rest in ins if word == "RUN"]
    workdir = [rest for word, rest in ins if word == "WORKDIR"][-1]
    compile_run = next(r for r in runs if r.endswith(" compile"))
    # `python -m server` in WORKDIR imports WORKDIR's sources; numba caches per source file, so the
    # compile must import the same copy (a console script would take site-packages')
    assert workdir == "/app" and compile_run == "python -m reactive_dmp.cli compile", compile_run
    ignored = {ln.strip() for ln in (ROOT / ".dockerignore").read_text().splitlines()
               if ln.strip() and not ln.startswith("#")}
    assert {".venv", "data", ".git"} <= ignored, ignored  # data/ holds the API token and database


def test_the_image_compiles_as_the_service_user_and_the_entry_point_drops_to_it() -> None:
    ins = _instructions(DOCKERFILE.read_text())
    words = [word for word, _ in ins]
    users = [(i, rest) for i, (word, rest) in enumerate(ins) if word == "USER"]
    runs = [(i, rest) for i, (word, rest) in enumerate(ins) if word == "RUN"]
    install_i = max(i for i, r in runs if "pip install" in r)
    compile_i = next(i for i, r in runs if r.endswith(" compile"))
    setup = next(r for i, r in runs if "useradd" in r)
    assert "--uid 10001 rdmp" in setup and re.search(r"chown rdmp:rdmp /data \S*NUMBA_CACHE_DIR", setup), setup
    assert any(word == "ENV" and "NUMBA_CACHE_DIR=" in rest for word, rest in ins)  # not beside root's sources
    # installed as root, compiled as rdmp (its cache is what each start reads), started by the entry point
    assert install_i < next(i for i, u in users if u == "rdmp") < compile_i
    assert users[-1][1] == "root" and words.index("ENTRYPOINT") > users[-1][0]
    assert next(rest for word, rest in ins if word == "ENTRYPOINT") == '["/app/docker/entrypoint.sh"]'
    assert (ROOT / "docker" / "entrypoint.sh").stat().st_mode & 0o111


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("setpriv") is None, reason="needs root and setpriv")
def test_the_entry_point_hands_the_data_to_the_service_user_and_runs_the_command_as_it() -> None:
    """A volume an older image (run as root) wrote holds root's token and database: the entry point
    gives them to the service user, then runs the command as that user (here ``nobody``)."""
    import pwd
    import subprocess
    import tempfile

    top = Path(tempfile.mkdtemp(dir="/tmp"))  # pytest's tmp_path sits below a folder only root may enter
    try:
        top.chmod(0o755)
        data = top / "data"
        data.mkdir()
        (data / "token").write_text("secret")
        (data / "token").chmod(0o600)
        outside = top / "outside"  # a link in a mounted folder must not hand its target over
        outside.write_text("root's")
        (data / "link").symlink_to(outside)
        nobody = pwd.getpwnam("nobody")
        entry = str(ROOT / "docker" / "entrypoint.sh")
        env = {**os.environ, "RDMP_RUN_AS": "nobody", "RDMP_DATA_DIR": str(data)}
        out = subprocess.run([entry, "sh", "-c", f"id -u; cat {data / 'token'}"],
                             env=env, capture_output=True, text=True, timeout=30)
        assert out.returncode == 0 and out.stdout.split() == [str(nobody.pw_uid), "secret"], out
        assert (data / "token").stat().st_uid == nobody.pw_uid and data.stat().st_uid == nobody.pw_uid
        assert outside.stat().st_uid == 0 and (data / "link").lstat().st_uid == nobody.pw_uid
        # a chown that fails (a read-only or root-squashed mount) warns and starts anyway
        shim = top / "bin"
        shim.mkdir()
        (shim / "chown").write_text("#!/bin/sh\nexit 1\n")
        (shim / "chown").chmod(0o755)
        (data / "new").write_text("x")
        out = subprocess.run([entry, "sh", "-c", "echo started"], env={**env, "PATH": f"{shim}:{env['PATH']}"},
                             capture_output=True, text=True, timeout=30)
        assert out.returncode == 0 and out.stdout.strip() == "started" and "starting anyway" in out.stderr, out
        # without the setuid capability (--cap-drop ALL) it says how to run instead of failing obscurely
        out = subprocess.run(["setpriv", "--bounding-set=-all", entry, "echo", "started"], env=env,
                             capture_output=True, text=True, timeout=30)
        assert out.returncode == 1 and "started" not in out.stdout and "docker run --user" in out.stderr, out
    finally:
        shutil.rmtree(top)
