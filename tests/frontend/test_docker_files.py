"""docker/Dockerfile and docker/compose.yaml start what scripts/demo.sh starts (no Docker engine here)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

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
    assert {"8000:8000", "8080:8080"} <= set(svc["ports"])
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


def test_the_service_runs_as_an_unprivileged_user_who_owns_its_data() -> None:
    ins = _instructions(DOCKERFILE.read_text())
    words = [word for word, _ in ins]
    users = [rest for word, rest in ins if word == "USER"]
    assert users and users[-1] not in ("root", "0"), users
    user_i = len(words) - 1 - words[::-1].index("USER")
    runs = [(i, rest) for i, (word, rest) in enumerate(ins) if word == "RUN"]
    install_i = max(i for i, r in runs if "pip install" in r)
    compile_i = next(i for i, r in runs if r.endswith(" compile"))
    assert install_i < user_i < compile_i < words.index("CMD"), "install as root, compile and run as the user"
    setup = next(r for i, r in runs if i < user_i and "useradd" in r)
    assert re.search(rf"chown -R {users[-1]}(:{users[-1]})? /app /data", setup), setup
