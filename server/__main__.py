"""``python -m server``: run the API with uvicorn (settings from ``RDMP_*`` environment variables)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import uvicorn

from .app import create_app
from .settings import Settings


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
        print(f"refusing to start: {exc}", file=sys.stderr)
        return 2
    problem = data_dir_problem(settings.data_dir)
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
