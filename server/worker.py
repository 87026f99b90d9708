"""The training worker: runs in its own process (multiprocessing 'spawn'), one job per process.

It reads the job's demonstrations from the database (read-only), calls
``reactive_dmp.learning.train_from_demonstrations``, evaluates the result on the 63-sphere
benchmark (``evaluate_unseen``) and sends messages back through a one-way pipe (:class:`Outbox`):

* ``("started", {"pid": ...})``
* ``("progress", fraction, info, loss_points)``: throttled; ``loss_points`` are new loss-curve points
* ``("done", artifact_json_dict, unseen_summary)``
* ``("cancelled", message)`` / ``("error", message)``

This module imports only the standard library at import time, so spawning is cheap and the parent's
state never leaks in.
"""

from __future__ import annotations

import os
import threading
import time
import traceback
from typing import Any

PROGRESS_INTERVAL_S = 0.2
MAX_LOSS_POINTS = 5000
PARENT_POLL_S = 0.5


def exit_with_parent(parent_pid: int) -> None:
    """End this process when the server that started it is gone (``kill -9`` of the server leaves the
    worker orphaned: nothing would read its results, and it would train on, holding a CPU). Also the
    initializer of the planning worker processes, which would otherwise wait forever for work."""

    def watch() -> None:
        while True:
            time.sleep(PARENT_POLL_S)
            if os.getppid() != parent_pid:
                os._exit(3)

    threading.Thread(target=watch, name="rdmp-parent-watch", daemon=True).start()


class Outbox:
    """The worker's end of its pipe to the service. ``put`` sends one whole message; a lock keeps the
    messages of two threads from interleaving on the pipe."""

    def __init__(self, conn: Any) -> None:
        self._conn = conn
        self._lock = threading.Lock()

    def put(self, message: tuple[Any, ...]) -> None:
        with self._lock:
            self._conn.send(message)


def run_job(db_path: str, job_id: int, params: dict[str, Any], conn: Any, cancel_event: Any,
            primitive_json: dict[str, Any] | None = None, parent_pid: int | None = None) -> None:
    """Entry point of the worker process (its arguments must be picklable); ``conn``: the write end of
    the pipe the service reads; ``parent_pid``: the server's."""
    exit_with_parent(parent_pid if parent_pid is not None else os.getppid())
    outbox = Outbox(conn)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")
    try:
        os.nice(int(params.get("nice", 5)))
    except (OSError, AttributeError):
        pass
    outbox.put(("started", {"pid": os.getpid()}))
    try:
        _train(db_path, job_id, params, outbox, cancel_event, primitive_json)
    except Exception as exc:  # reported to the parent, which marks the job failed
        cancelled = type(exc).__name__ == "TrainingCancelled" or cancel_event.is_set()
        if cancelled:
            outbox.put(("cancelled", str(exc) or "cancelled"))
        else:
            message = str(exc) if isinstance(exc, ValueError) else f"{type(exc).__name__}: {exc}"
            outbox.put(("error", message, traceback.format_exc(limit=5)))


def _train(db_path: str, job_id: int, params: dict[str, Any], outbox: Outbox, cancel_event: Any,
           primitive_json: dict[str, Any] | None) -> None:
    from reactive_dmp.dmp import Primitive
    from reactive_dmp.learning import evaluate_unseen, train_from_demonstrations
    from reactive_dmp.training.lm import LMConfig

    from .services.demonstrations import load_stored_demos
    from .storage import Storage

    storage = Storage(db_path, read_only=True)
    try:
        baseline, demos, n_skipped = load_stored_demos(storage, shapes=params.get("shapes"),
                                                       settings=params.get("settings"),
                                                       baseline_settings=params.get("baseline_settings"))
    finally:
        storage.close()
    if params.get("preprocess"):  # raw captures: the reference preprocessing first, as train --preprocess
        from reactive_dmp.demos import preprocess

        baseline, demos = [preprocess(d) for d in baseline], [preprocess(d) for d in demos]
    primitive = Primitive.from_json_dict(primitive_json) if primitive_json is not None else None
    if primitive is None and not baseline:
        raise ValueError("no baseline (obstacle-free) demonstrations are stored and no primitive was given")
    if not demos:
        raise ValueError("no avoidance demonstrations match the job's shapes/settings")

    last = [0.0]
    pending: list[dict[str, Any]] = []
    n_points = [0]

    def progress(fraction: float, info: dict[str, Any]) -> None:
        if "train_mse" in info and n_points[0] < MAX_LOSS_POINTS:
            pending.append({k: info[k] for k in ("restart", "epoch", "train_mse", "val_mse") if k in info})
            n_points[0] += 1
        now = time.monotonic()
        if now - last[0] >= PROGRESS_INTERVAL_S or fraction >= 1.0:
            last[0] = now
            small = {k: v for k, v in info.items() if isinstance(v, int | float | str | bool)}
            outbox.put(("progress", 0.95 * float(fraction), small, list(pending)))
            pending.clear()

    options: dict[str, Any] = {}
    for key in ("max_epochs", "restarts", "candidates", "augment", "closed_loop_rounds"):
        if params.get(key) is not None:
            options[key] = int(params[key])
    for key in ("fade_aware", "unroll_tuning"):
        if params.get(key) is not None:
            options[key] = bool(params[key])
    if params.get("select") is not None:
        options["select"] = str(params["select"])
    if params.get("algorithm", "nn") != "rai2014":
        # one core for training: the service's 300 Hz control loop keeps the other
        options["num_threads"] = 1
        options["lm_config"] = LMConfig(threads=1)
    artifact = train_from_demonstrations(
        baseline, demos, algorithm=params.get("algorithm", "nn"), seed=int(params.get("seed", 0)),
        name=params.get("name") or f"job{job_id}-{params.get('algorithm', 'nn')}-seed{params.get('seed', 0)}",
        progress=progress, cancel=cancel_event.is_set, primitive=primitive, **options)
    if pending:
        outbox.put(("progress", 0.95, {}, list(pending)))
    if cancel_event.is_set():
        outbox.put(("cancelled", "cancelled before evaluation"))
        return
    outbox.put(("progress", 0.96, {"stage": "evaluating on the 63 unseen spheres"}, []))
    unseen = evaluate_unseen(artifact)
    artifact.metrics = {**artifact.metrics, "unseen": unseen}
    # demonstrations among several obstacles match the job's filter but have no per-obstacle target
    artifact.training = {**artifact.training, "job_id": job_id, "skipped_multi_obstacle_demos": n_skipped}
    outbox.put(("done", artifact.to_json_dict(), unseen))
