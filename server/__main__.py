"""``python -m server``: run the API with uvicorn (settings from ``RDMP_*`` environment variables)."""

from __future__ import annotations

import argparse
import fcntl
import os
import sys
from pathlib import Path

import uvicorn

from .app import create_app
from .settings import Settings
from .storage import database_problem


def data_dir_problem(path: Path) -> str | None:
    """Why the service could not keep its database, artifacts and token in ``path``, or None."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        return (f"the data directory {str(path)!r} cannot be created or written ({exc.strerror or exc}); "
                "choose another with --data-dir or RDMP_DATA_DIR")
    return None


LOCK_FILE = "service.lock"


def hold_data_dir(path: Path, database: Path | None = None) -> str | None:
    """Take the data directory (and a database outside it) for this process, or say which service has
    it. An exclusive ``fcntl.flock`` on ``<data_dir>/service.lock`` (and ``<database>.lock``), held (the
    descriptor left open) until the process ends, however it ends: the OS releases it after a
    ``kill -9`` too, so no stale lock is left. A second service on the same data (or two data
    directories sharing one ``RDMP_DATABASE_URL``) would mark the first one's running job interrupted
    at its start and then write the same database."""
    locks = [(path / LOCK_FILE, f"data dir {str(path)!r}")]
    if database is not None and database.resolve().parent != path.resolve():
        locks.append((database.with_name(database.name + ".lock"), f"database {str(database)!r}"))
    for lock_path, what in locks:
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            return f"{what} is in use by another service (pid {holder})"
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return None


def settings_problem(exc: ValueError) -> str:
    """A settings error without the values given: pydantic's text repeats its input, the token included."""
    errors = getattr(exc, "errors", None)
    if callable(errors):
        return "; ".join(f"{'.'.join(map(str, e.get('loc', ()))) or 'settings'}: {e.get('msg')}"
                         for e in errors(include_input=False))
    return str(exc)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m server", description=__doc__)
    parser.add_argument("--host", help="bind address (default RDMP_HOST or 127.0.0.1)")
    parser.add_argument("--port", type=int, help="port (default RDMP_PORT or 8000)")
    parser.add_argument("--data-dir", help="data directory (default RDMP_DATA_DIR or data/ in the project root)")
    parser.add_argument("--scene", action="store_true", help="also start the viser scene (frontend)")
    parser.add_argument("--log-level", default="info")
    args = parser.parse_args(argv)
    overrides = {k: v for k, v in {"host": args.host, "port": args.port, "data_dir": args.data_dir}.items()
                 if v is not None}
    if args.scene:
        overrides["scene_enabled"] = True
    try:
        settings = Settings(**overrides)
    except ValueError as exc:
        print(f"refusing to start: {settings_problem(exc)}", file=sys.stderr)
        return 2
    problem = (data_dir_problem(settings.data_dir) or hold_data_dir(settings.data_dir, settings.database_path)
               or database_problem(settings.database_path))
    if problem is not None:
        print(f"refusing to start: {problem}", file=sys.stderr)
        return 2
    app = create_app(settings)
    host = f"[{settings.host}]" if ":" in settings.host else settings.host
    print(f"[reactive-dmp] API on http://{host}:{settings.port}/api/v1  (docs: http://{host}:{settings.port}/docs)",
          flush=True)
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=args.log_level)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
