"""TrainingService: training jobs in a separate worker process, tracked in the database.

Jobs run one at a time, each in a fresh process from the multiprocessing ``spawn`` context (the
300 Hz loop and the API stay responsive: training never holds this process's GIL). A monitor thread
per job reads the worker's queue and writes status, progress and the loss curve to the database.
Cancelling sets an event the worker polls every epoch, then terminates it if it does not stop in
time. A worker that dies without reporting marks its job failed. On success the model is
registered and activated according to the job's ``activate`` policy: ``"never"`` (default),
``"always"`` or ``"if_better"`` (fewer hits on the 63-sphere benchmark, then a larger closest approach).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from reactive_dmp.artifacts import ModelArtifact
from reactive_dmp.demos.training_set import obstacle_shapes

from ..storage import FINAL_STATUSES, JobRecord, Storage
from .demonstrations import count_multi_obstacle_demos
from .errors import Conflict, NotFound
from .models import ModelRegistry, unseen_summary

log = logging.getLogger(__name__)

ALGORITHMS = ("nn", "nn-adam", "rai2014")
ACTIVATE_POLICIES = ("never", "always", "if_better")
PRIMITIVE_SOURCES = ("auto", "fit", "active")
CANCEL_GRACE_S = 5.0
MAX_LOSS_CURVE = 5000
#: what :meth:`TrainingService._receive` returns once the worker's end of the pipe is closed
_GONE = ("gone",)
INTERRUPTED = "interrupted: the server stopped while the job was queued or running"


@dataclass
class JobParams:
    """What a training job trains on and how."""

    shapes: list[str] | None = None
    settings: list[str] | None = None
    baseline_settings: list[str] | None = None
    algorithm: str = "nn"
    seed: int = 0
    activate: str = "never"
    name: str | None = None
    max_epochs: int | None = None
    restarts: int | None = None
    primitive: str = "auto"
    select: str | None = None
    candidates: int | None = None
    augment: int | None = None
    closed_loop_rounds: int | None = None
    fade_aware: bool | None = None
    unroll_tuning: bool | None = None
    preprocess: bool = False

    def check(self) -> None:
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"algorithm must be one of {list(ALGORITHMS)}, got {self.algorithm!r}")
        if self.activate not in ACTIVATE_POLICIES:
            raise ValueError(f"activate must be one of {list(ACTIVATE_POLICIES)}, got {self.activate!r}")
        if self.primitive not in PRIMITIVE_SOURCES:
            raise ValueError(f"primitive must be one of {list(PRIMITIVE_SOURCES)}, got {self.primitive!r}")
        for key in ("max_epochs", "restarts"):
            value = getattr(self, key)
            if value is not None and int(value) < 1:
                raise ValueError(f"{key} must be >= 1, got {value}")
        if self.closed_loop_rounds is not None and int(self.closed_loop_rounds) < 0:
            raise ValueError(f"closed_loop_rounds must be >= 0, got {self.closed_loop_rounds}")

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class _Running:
    job_id: int
    process: Any
    #: the service's end of the worker's one-way pipe (the worker holds the only write end)
    conn: Any
    cancel: Any
    thread: threading.Thread | None = None
    cancel_requested_at: float | None = None
    loss: list[dict[str, Any]] = field(default_factory=list)


class TrainingService:
    """Queue, run, cancel and report training jobs."""

    def __init__(self, storage: Storage, registry: ModelRegistry, *, max_epochs_cap: int | None = None) -> None:
        self.storage = storage
        self.registry = registry
        self.max_epochs_cap = max_epochs_cap
        self._ctx = mp.get_context("spawn")
        self._lock = threading.RLock()
        self._running: _Running | None = None
        self._closed = False
        self._wake = threading.Event()
        self._dispatcher: threading.Thread | None = None
        self._listeners: list[Any] = []

    # --- life cycle --------------------------------------------------------------------------------

    def start(self) -> None:
        n = self.storage.fail_unfinished_jobs(INTERRUPTED)
        if n:
            log.warning("marked %d unfinished training job(s) failed after a restart", n)
        self._dispatcher = threading.Thread(target=self._dispatch_loop, name="rdmp-training-dispatch", daemon=True)
        self._dispatcher.start()

    def close(self, timeout: float = 5.0) -> None:
        self._closed = True
        self._wake.set()
        with self._lock:
            run = self._running
        if run is not None:
            run.cancel.set()
            run.process.join(timeout)
            if run.process.is_alive():
                run.process.terminate()
                run.process.join(2.0)
            if run.thread is not None:
                run.thread.join(timeout)
        if self._dispatcher is not None:
            self._dispatcher.join(timeout)

    def subscribe(self, fn: Any) -> None:
        """Call ``fn(job_record)`` whenever a job changes state (from a background thread)."""
        self._listeners.append(fn)

    # --- API ---------------------------------------------------------------------------------------

    def submit(self, params: JobParams) -> JobRecord:
        params.check()
        if self.max_epochs_cap is not None:
            params.max_epochs = min(params.max_epochs or self.max_epochs_cap, self.max_epochs_cap)
        n_demos = self.storage.count_demos(shape=obstacle_shapes(params.shapes), setting=params.settings,
                                           n_obstacles=1)
        if n_demos == 0:
            n_several = count_multi_obstacle_demos(self.storage, shapes=params.shapes, settings=params.settings)
            several = (f"; {n_several} match but have several obstacles, and the coupling term is learned from "
                       "demonstrations with one obstacle each") if n_several else ""
            raise ValueError(f"no stored single-obstacle avoidance demonstrations match shapes={params.shapes} "
                             f"settings={params.settings}{several}")
        n_base = self.storage.count_demos(shape="none", setting=params.baseline_settings)
        if params.baseline_settings is not None and n_base == 0:
            # else 'auto' would quietly take the active model's primitive for a misspelt setting
            stored = sorted({r.setting for r in self.storage.list_demos(shape="none", limit=None)})
            raise ValueError(f"baseline_settings {params.baseline_settings} match no stored obstacle-free "
                             f"demonstration (their settings: {stored})")
        if params.primitive == "fit" and n_base == 0:
            raise ValueError("primitive 'fit' needs stored baseline (obstacle-free) demonstrations; none are stored")
        if params.primitive == "active" and self.registry.active() is None:
            raise Conflict("primitive 'active' needs an active model")
        if params.primitive == "auto" and n_base == 0 and self.registry.active() is None:
            raise ValueError("no baseline demonstrations are stored and no model is active to take a primitive from")
        job_id = self.storage.insert_job(params.to_dict())
        self._wake.set()
        return self.get(job_id)

    def get(self, job_id: int) -> JobRecord:
        job = self.storage.get_job(job_id)
        if job is None:
            raise NotFound(f"job {job_id} does not exist")
        return job

    def list(self, *, status: str | None = None, offset: int = 0, limit: int = 100) -> tuple[list[JobRecord], int]:
        return self.storage.list_jobs(status=status, offset=offset, limit=limit), self.storage.count_jobs(status=status)

    def cancel(self, job_id: int) -> JobRecord:
        # Under the lock the dispatcher takes to move a job from queued to running, so a job is either
        # cancelled while still queued or its worker is told to stop - never cancelled here and then
        # started anyway (which left a worker training a "cancelled" job and the queue stalled).
        with self._lock:
            job = self.get(job_id)
            if job.status in FINAL_STATUSES:
                raise Conflict(f"job {job_id} is already {job.status}")
            run = self._running
            if run is not None and run.job_id == job_id:
                run.cancel.set()
                run.cancel_requested_at = time.monotonic()
                return self.get(job_id)
            if job.status == "queued":
                self._finish(job_id, "cancelled", error="cancelled before it started")
        return self.get(job_id)

    def running_job(self) -> int | None:
        with self._lock:
            return None if self._running is None else self._running.job_id

    def worker_pid(self) -> int | None:
        with self._lock:
            return None if self._running is None else self._running.process.pid

    def wait(self, job_id: int, timeout: float = 60.0) -> JobRecord:
        """Block until the job is final (for in-process callers and tests)."""
        deadline = time.monotonic() + timeout
        while True:
            job = self.get(job_id)
            if job.status in FINAL_STATUSES or time.monotonic() > deadline:
                return job
            time.sleep(0.05)

    # --- internals ---------------------------------------------------------------------------------

    def _dispatch_loop(self) -> None:
        while not self._closed:
            self._wake.wait(0.5)
            self._wake.clear()
            if self._closed:
                return
            with self._lock:
                busy = self._running is not None
            if busy:
                continue
            try:
                self._dispatch_next()
            except Exception:  # a database error, say: never let the dispatcher die (the queue would stall)
                if not self._closed:
                    log.exception("training dispatcher: could not start the next job; trying again")

    def _dispatch_next(self) -> None:
        queued = self.storage.list_jobs(status="queued", limit=1000)
        if not queued:
            return
        job = min(queued, key=lambda j: j.id)
        try:
            self._launch(job)
        except Exception as exc:
            log.warning("could not start training job %s: %s", job.id, exc)
            with self._lock:
                self._running = None
            message = str(exc) if isinstance(exc, ValueError) else f"could not start the worker: {exc}"
            self._finish(job.id, "failed", error=message)
            self._wake.set()

    def _primitive_for(self, job: JobRecord) -> dict[str, Any] | None:
        source = job.params.get("primitive", "auto")
        n_base = self.storage.count_demos(shape="none", setting=job.params.get("baseline_settings"))
        if source == "fit" or (source == "auto" and n_base > 0):
            return None
        active = self.registry.active()
        if active is None:
            raise ValueError("no active model to take the baseline primitive from")
        return active.artifact.primitive.to_json_dict()

    def _launch(self, job: JobRecord) -> None:
        from ..worker import run_job

        primitive_json = self._primitive_for(job)
        # A pipe, not a multiprocessing.Queue: a Queue keeps a write end open in this process too, so a
        # worker killed in the middle of a message (kill -9, the OOM killer) left the monitor blocked for
        # ever on the rest of it, and the queue of jobs stalled behind it. With the worker holding the
        # only write end, its death ends the read (EOFError).
        conn, worker_end = self._ctx.Pipe(duplex=False)
        cancel = self._ctx.Event()
        proc = self._ctx.Process(target=run_job, name=f"rdmp-train-{job.id}", daemon=True,
                                 args=(str(self.storage.path), job.id, job.params, worker_end, cancel,
                                       primitive_json, os.getpid()))
        run = _Running(job.id, proc, conn, cancel)
        with self._lock:
            current = self.storage.get_job(job.id)
            if current is None or current.status != "queued":  # cancelled since the dispatcher listed it
                conn.close()
                worker_end.close()
                return
            self.storage.update_job(job.id, status="running", started_at=time.time(), progress=0.0,
                                    info={"stage": "starting worker"})
            self._running = run
        try:
            proc.start()
        finally:
            worker_end.close()  # the worker has its own copy now
        run.thread = threading.Thread(target=self._monitor, args=(run,), name=f"rdmp-train-monitor-{job.id}",
                                      daemon=True)
        run.thread.start()
        self._notify(job.id)

    @staticmethod
    def _receive(run: _Running, timeout: float) -> tuple[Any, ...] | None:
        """The worker's next message; None if none came within ``timeout``; :data:`_GONE` once its end of
        the pipe is closed (it exited, or died, maybe in the middle of a message)."""
        try:
            if not run.conn.poll(timeout):
                return None
            return run.conn.recv()
        except (EOFError, OSError):
            return _GONE

    def _worker_exited(self, run: _Running) -> None:
        run.process.join(2.0)
        message = f"training worker exited with code {run.process.exitcode} before finishing"
        if run.cancel.is_set():
            self._stopped(run, message)
        else:
            self._finish(run.job_id, "failed", error=message)

    def _monitor(self, run: _Running) -> None:
        final = False
        try:
            while not final:
                msg = self._receive(run, 0.2)
                if msg is None:
                    if run.cancel_requested_at is not None and \
                            time.monotonic() - run.cancel_requested_at > CANCEL_GRACE_S:
                        run.process.terminate()
                        run.process.join(2.0)
                        self._finish(run.job_id, "cancelled", error="cancelled (worker terminated)")
                        final = True
                        continue
                    if run.process.is_alive():
                        continue
                    msg = self._receive(run, 0.5)  # it may have sent its last message just before exiting
                    if msg is None:
                        msg = _GONE
                if msg is _GONE:
                    self._worker_exited(run)
                    final = True
                    continue
                final = self._handle(run, msg)
        except Exception as exc:
            if self._closed:  # the service is shutting down and its database may be closed already
                log.info("training monitor for job %s stopped at shutdown; the next start marks it interrupted",
                         run.job_id)
            else:
                log.exception("training monitor failed")
                self._finish(run.job_id, "failed", error=f"monitor error: {exc}")
        finally:
            run.conn.close()
            run.process.join(5.0)
            if run.process.is_alive():
                run.process.terminate()
                run.process.join(2.0)
            with self._lock:
                self._running = None
            self._wake.set()

    def _handle(self, run: _Running, msg: tuple[Any, ...]) -> bool:
        kind = msg[0]
        if kind == "started":
            self.storage.update_job(run.job_id, info={"stage": "training", "pid": msg[1].get("pid")})
            return False
        if kind == "progress":
            _, fraction, info, points = msg
            room = MAX_LOSS_CURVE - len(run.loss)
            if room > 0:
                run.loss.extend(points[:room])
            # Each progress message replaces the job's info: keep the worker's pid in it, so a client
            # can see which process runs the job for as long as it runs, not only until the first epoch.
            info = {**info, "pid": run.process.pid}
            self.storage.update_job(run.job_id, progress=float(fraction), info=info, loss_curve=run.loss)
            self._notify(run.job_id)
            return False
        if kind == "done":
            self._complete(run, msg[1], msg[2])
            return True
        if kind == "cancelled":
            self._stopped(run, str(msg[1]))
            return True
        if kind == "error":
            log.warning("training job %s failed: %s", run.job_id, msg[1])
            self._finish(run.job_id, "failed", error=str(msg[1]))
            return True
        return False

    def _complete(self, run: _Running, artifact_json: dict[str, Any], unseen: dict[str, Any]) -> None:
        job = self.get(run.job_id)
        artifact = ModelArtifact.from_json_dict(artifact_json)
        policy = job.params.get("activate", "never")
        activate = policy == "always"
        decision = "not activated (policy 'never')" if policy == "never" else "activated (policy 'always')"
        if policy == "if_better":
            incumbent = self.registry.active()
            incumbent_summary = None if incumbent is None else self._incumbent_summary(incumbent.id)
            from reactive_dmp.learning import beats, misses_goal

            activate = beats(unseen, incumbent_summary)
            miss = misses_goal(unseen)
            decision = ("not activated (policy 'if_better': " + miss + ")" if miss else
                        f"{'activated' if activate else 'not activated'} (policy 'if_better': {unseen.get('hits')} "
                        f"hits, min {unseen.get('obstacle_distance_min', float('nan')):.3f} vs "
                        + ("no active model" if incumbent_summary is None else
                           f"{incumbent_summary.get('hits')} hits, min "
                           f"{incumbent_summary.get('obstacle_distance_min', float('nan')):.3f}") + ")")
        # The job's row is finished in the model's transaction: a kill -9 between two commits left a
        # registered (and maybe active) model beside a job marked interrupted at the next start. Any
        # error text a job kept from before (another service marking it interrupted) goes.
        finished = {"status": "succeeded", "progress": 1.0, "activated": activate, "error": None,
                    "info": {"stage": "done", "activation": decision, "unseen": unseen,
                             "warnings": list(artifact.training.get("warnings", []))},
                    "loss_curve": run.loss, "finished_at": time.time()}
        try:
            self.registry.register(artifact, origin=f"job:{run.job_id}", activate=activate,
                                   job_update=(run.job_id, finished))
        except ValueError as exc:  # a model the planner could not use (its primitive's duration, say)
            self._finish(run.job_id, "failed", error=f"the trained model was not registered: {exc}")
            return
        self._notify(run.job_id)

    def _incumbent_summary(self, model_id: int) -> dict[str, Any]:
        """The active model's benchmark summary, computed now, as the candidate's was: a summary stored on
        its card may come from an older version of the unroll or post-processing (one from before the
        far gate, say), and the candidate is compared like for like. The card is updated where it differs."""
        from reactive_dmp.learning import evaluate_unseen

        summary = evaluate_unseen(self.registry.artifact(model_id))
        if unseen_summary(self.registry.record(model_id).card) != summary:
            self.registry.update_metrics(model_id, {"unseen": summary})
        return summary

    def _stopped(self, run: _Running, message: str) -> None:
        """A worker that stopped on its cancel event: cancelled if a user asked, else it was the
        server's shutdown (close()), which interrupts a job as a kill -9 would and is reported so."""
        if run.cancel_requested_at is None and self._closed:
            self._finish(run.job_id, "failed", error=INTERRUPTED)
        else:
            self._finish(run.job_id, "cancelled", error=message)

    def _finish(self, job_id: int, status: str, *, error: str | None = None) -> None:
        self.storage.update_job(job_id, status=status, error=error, finished_at=time.time())
        self._notify(job_id)

    def _notify(self, job_id: int) -> None:
        if not self._listeners:
            return
        job = self.storage.get_job(job_id)
        for fn in list(self._listeners):
            try:
                fn(job)
            except Exception:
                log.exception("job listener failed")


__all__: Sequence[str] = ("ACTIVATE_POLICIES", "ALGORITHMS", "JobParams", "TrainingService")
