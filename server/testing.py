"""The service as its own process, started the way a user starts it (``python -m server``), for tests and
benchmarks: fault injection (``kill -9``), soak runs and load measurements need a real process and a
real port on loopback, not an app object.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

PROJECT_ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _children(pid: int) -> list[int]:
    out: list[int] = []
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return out
    for task in tasks:
        try:
            out += [int(x) for x in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def process_tree(pid: int) -> list[int]:
    """``pid`` and all its descendants (Linux /proc)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += _children(p)
    return out


def process_tree_rss_bytes(pid: int) -> int:
    """Resident memory of ``pid`` and its descendants (the plan and training workers), bytes."""
    total = 0
    for p in process_tree(pid):
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1]) * 1024
        except OSError:
            pass
    return total


class ServiceProcess:
    """``python -m server`` on a free port, in its own process group (so ``kill -9`` hits it as a crash
    would), with its output in ``log_path``; returns once ``/healthz`` answers.

    Args:
        data_dir: the service's data directory. default_model: artifact JSON registered at start.
        token: the bearer token. log_path: where stdout/stderr go (default next to ``data_dir``).
        log_level: uvicorn's. env: further ``RDMP_*`` settings.
    """

    def __init__(self, data_dir: Path, default_model: Path, *, token: str, log_path: Path | None = None,
                 log_level: str = "warning", env: dict[str, str] | None = None, start_timeout_s: float = 90.0) -> None:
        self.data_dir = data_dir
        self.token = token
        self.port = free_port()
        self.base_url = f"http://127.0.0.1:{self.port}"
        self.log_path = log_path or data_dir.parent / f"{data_dir.name}-service-{self.port}.log"
        environ = {**os.environ, "RDMP_TOKEN": token, "RDMP_DATA_DIR": str(data_dir), "RDMP_PORT": str(self.port),
                   "RDMP_DEFAULT_MODEL_PATH": str(default_model), "PYTHONPATH": str(PROJECT_ROOT), **(env or {})}
        self._log = open(self.log_path, "ab")  # noqa: SIM115 - closed in stop() / kill9()
        self.proc = subprocess.Popen([sys.executable, "-m", "server", "--log-level", log_level], cwd=PROJECT_ROOT,
                                     env=environ, stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + start_timeout_s
        while True:
            try:
                if httpx.get(self.base_url + "/healthz", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"service did not start: {self.log()[-2000:]}")
            time.sleep(0.1)

    @property
    def auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}

    def client(self, **kw) -> httpx.Client:  # noqa: ANN003
        return httpx.Client(base_url=self.base_url, timeout=60.0, **kw)

    def children(self) -> list[int]:
        """PIDs of the service's child processes (training worker, planning worker)."""
        return _children(self.proc.pid)

    def rss_bytes(self) -> int:
        """Resident memory of the service and its workers, bytes."""
        return process_tree_rss_bytes(self.proc.pid)

    def kill9(self) -> None:
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(30)
        self._log.close()

    def stop(self) -> None:
        """SIGINT (a clean shutdown), then SIGKILL after 30 s."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._log.close()

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""
