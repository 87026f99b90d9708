"""PlanService: coupled and uncoupled unrolls for start/goal/obstacle scenes, with their metrics.

Every request takes one reference to its model (the active one, or a given id) at its start. The
unrolls themselves are ``reactive_dmp.planning.rollout`` (the compiled kernel for the learned network),
run in a worker process (``workers``; 0 = in this process: the kernel releases the GIL, the numpy
glue around it does not) so they never hold this process's GIL against the 300 Hz loop; requests that
arrive while a batch runs are merged into the next batched rollout (scenes that share model,
post-processing and obstacle layout are stacked along the batch axis; ``batch_window_s`` > 0 also
waits that long before each batch), which is what makes throughput scale. Uncoupled unrolls depend
only on (primitive, start, goal, duration) and are kept in a small LRU cache, since an interactive
scene replans with the same endpoints while an obstacle is dragged.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import orjson
from numpy.typing import NDArray

from reactive_dmp.artifacts import ModelArtifact
from reactive_dmp.dmp import min_duration, n_steps
from reactive_dmp.metrics import goal_distance, normalized_distance, virtual_sphere
from reactive_dmp.obstacles import Obstacle, obstacle_from_dict
from reactive_dmp.postprocess import PostProcessing

from .errors import Conflict
from .models import ActiveModel, ModelRegistry

log = logging.getLogger(__name__)

MAX_DURATION_S = 20.0
#: Start and goal must lie within this distance of the world origin on every axis (m): far beyond any
#: arm's reach, and small enough that the local frame and the unroll stay finite (1e300 would not).
MAX_COORDINATE_M = 100.0
MAX_OBSTACLES = 16
MAX_OBSTACLE_POINTS = 4096
#: Steps of one unroll (T / dt + 1): 20 s at 1 kHz. An imported artifact may carry any dt; one with a
#: tiny dt would otherwise hold the shared planner (and gigabytes) for a single public request.
MAX_STEPS = 20_001
_CACHE_SIZE = 512


@dataclass
class Scene:
    """One planning problem, world frame, m / s."""

    start: NDArray[np.float64]
    goal: NDArray[np.float64]
    obstacles: list[Obstacle]
    duration: float
    points: list[NDArray[np.float64]] = field(default_factory=list)  # each obstacle's (P, 3) feature points

    def __post_init__(self) -> None:
        if not self.points:
            self.points = [o.points() for o in self.obstacles]


@dataclass
class _Unroll:
    positions: NDArray[np.float64]  # (N, 3) world
    velocities: NDArray[np.float64]
    coupling: NDArray[np.float64]  # (N, 3) local
    n_steps: int
    rotation: NDArray[np.float64]
    origin: NDArray[np.float64]
    check: dict[str, Any] | None = None  # with a plan check: {"coupling_gain", "passed"}


@dataclass
class _Item:
    key: tuple[Any, ...]
    artifact: ModelArtifact
    post: PostProcessing
    coupled: bool
    scene: Scene
    check: Any = None  # the reactive_dmp.planning.PlanCheck of a coupled plan, if any
    future: Future = field(default_factory=Future)


MIN_DURATION_S = 0.05


def _within_rollout_limit(group: list[_Item]) -> list[list[_Item]]:
    """``group`` cut into consecutive batches a single rollout can hold (scenes x longest scene's steps
    at most MAX_ROLLOUT_SAMPLES): requests that are each valid must not fail for being batched."""
    from reactive_dmp.planning import MAX_ROLLOUT_SAMPLES

    batches: list[list[_Item]] = [[]]
    longest = 0
    for it in group:
        steps = n_steps(it.scene.duration, it.artifact.primitive.config.dt)
        if batches[-1] and (len(batches[-1]) + 1) * max(longest, steps) > MAX_ROLLOUT_SAMPLES:
            batches.append([])
            longest = 0
        batches[-1].append(it)
        longest = max(longest, steps)
    return batches


def check_plannable(primitive: Any) -> None:
    """ValueError unless a plan can use ``primitive``'s own duration (a plan with no duration given
    takes it): within [max(MIN_DURATION_S, its stability bound), MAX_DURATION_S] s and MAX_STEPS steps."""
    shortest = max(MIN_DURATION_S, min_duration(primitive.config))
    if not shortest <= primitive.duration <= MAX_DURATION_S:
        raise ValueError(f"its primitive's duration of {primitive.duration:g} s lies outside the "
                         f"[{shortest:.4g}, {MAX_DURATION_S:g}] s a plan accepts")
    if n_steps(primitive.duration, primitive.config.dt) > MAX_STEPS:
        raise ValueError(f"its primitive's {primitive.duration:g} s at its dt of {primitive.config.dt:g} s take more "
                         f"than the {MAX_STEPS} steps a plan may")


def within_point_limit(obstacle: Obstacle) -> Obstacle:
    """``obstacle`` if it has at most :data:`MAX_OBSTACLE_POINTS` points, else ValueError: what the planner,
    the simulation and stored demonstrations (which must replay here) all take."""
    n = obstacle.points().shape[0]
    if n > MAX_OBSTACLE_POINTS:
        raise ValueError(f"at most {MAX_OBSTACLE_POINTS} points, got {n}")
    return obstacle


def limited_obstacle(spec: Any) -> Obstacle:
    """An obstacle from its dict (:func:`obstacle_from_dict`) within :func:`obstacle_limits`; ValueError
    otherwise. The planner and the simulation both take obstacles through it."""
    return obstacle_limits(obstacle_from_dict(spec))


def obstacle_limits(obstacle: Obstacle) -> Obstacle:
    """``obstacle`` if it has at most :data:`MAX_OBSTACLE_POINTS` points and lies, as start and goal do,
    within :data:`MAX_COORDINATE_M` of the origin; ValueError otherwise (also for a moved obstacle)."""
    obstacle = within_point_limit(obstacle)
    reach = float(np.max(np.abs(obstacle.points())))
    if reach > MAX_COORDINATE_M:
        raise ValueError(f"must lie within {MAX_COORDINATE_M:g} m of the origin on every axis (world frame, m), "
                         f"reaches {reach:.4g} m")
    return obstacle


def obstacle_identity(points: NDArray[np.float64]) -> bytes:
    """What makes two obstacles one for the coupling: the points it sees (equal points, equal pushes),
    whatever their kind or order (a box turned half a turn lists its points in another order), to the
    nanometre (a cloud moved onto its twin differs in the last bits)."""
    pts = np.round(points, 9) + 0.0  # + 0.0: -0.0 is 0.0
    return pts[np.lexsort(pts.T[::-1])].tobytes()


def obstacle_footprint(points: NDArray[np.float64]) -> tuple[int, bytes]:
    """Point count and centroid (to the nanometre): equal for copies, and cheap, so the full
    :func:`obstacle_identity` (a sort of the points) is needed only where two footprints agree."""
    return points.shape[0], (np.round(points.mean(axis=0), 9) + 0.0).tobytes()


def parse_scene(data: dict[str, Any], primitive_duration: float, label: str = "scene",
                min_duration_s: float = MIN_DURATION_S) -> Scene:
    """A Scene from a request dict; ValueError naming the field on any problem. The duration must lie in
    [``min_duration_s``, MAX_DURATION_S] (the caller raises the minimum to the primitive's stability bound,
    :func:`reactive_dmp.dmp.min_duration`, where that is longer: 0.042 s at the default 300 Hz)."""
    def point(key: str) -> NDArray[np.float64]:
        if data.get(key) is None:
            raise ValueError(f"{label}.{key} is required")
        try:
            arr = np.asarray(data[key], dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{label}.{key} must be 3 numbers: {exc}") from exc
        if arr.shape != (3,) or not np.all(np.isfinite(arr)):
            raise ValueError(f"{label}.{key} must be 3 finite numbers (world frame, m), got {data[key]!r}")
        if np.max(np.abs(arr)) > MAX_COORDINATE_M:
            raise ValueError(f"{label}.{key} must lie within {MAX_COORDINATE_M:g} m of the origin on every axis "
                             f"(world frame, m), got {arr.tolist()}")
        return arr

    start, goal = point("start"), point("goal")
    if np.linalg.norm(goal - start) < 1e-3:
        raise ValueError(f"{label}: start and goal must be at least 1 mm apart")
    duration = data.get("duration")
    duration = primitive_duration if duration is None else float(duration)
    if not (np.isfinite(duration) and min_duration_s <= duration <= MAX_DURATION_S):
        raise ValueError(f"{label}.duration must lie in [{min_duration_s:.4g}, {MAX_DURATION_S}] s, got {duration}")
    raw = data.get("obstacles") or []
    if not isinstance(raw, list):
        raise ValueError(f"{label}.obstacles must be a list of obstacle objects")
    if len(raw) > MAX_OBSTACLES:
        raise ValueError(f"{label}.obstacles: at most {MAX_OBSTACLES} obstacles, got {len(raw)}")
    obstacles, points = [], []
    seen: dict[tuple[int, bytes], list[int]] = {}
    for k, item in enumerate(raw):
        try:
            obstacle = limited_obstacle(item)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{label}.obstacles[{k}]: {exc}") from exc
        # the coupling is summed per obstacle: a copy would double the push of one object (16 copies of a
        # sphere 8 cm beside the shipped model's path end its plan 22 cm from the goal, one 1.5 cm)
        pts = obstacle.points()
        footprint = obstacle_footprint(pts)
        for j in seen.get(footprint, []):
            if obstacle_identity(points[j]) == obstacle_identity(pts):
                raise ValueError(f"{label}.obstacles[{k}] repeats obstacles[{j}]: each obstacle once (the "
                                 "coupling terms of all obstacles add up)")
        seen.setdefault(footprint, []).append(k)
        obstacles.append(obstacle)
        points.append(pts)
    return Scene(start, goal, obstacles, duration, points)


def _metrics(positions: NDArray[np.float64], scene: Scene, gate: Any = None) -> dict[str, Any]:
    """Clearance, goal and hit numbers of one path; with ``gate`` = (post-processing, the model's far-gate
    box, the plan's rotation local -> world), each obstacle also says whether the far gate left it no
    coupling at any step (``far_gated``): the model treated it as out of its range, so a user knows
    the plan did not react to it."""
    per = []
    for obs, pts in zip(scene.obstacles, scene.points, strict=True):
        try:
            c, r = virtual_sphere(pts)
            dn = float(np.min(normalized_distance(positions, c, r)))
        except ValueError:
            dn = float("nan")
        distance = obs.signed_distance(positions)
        clear = float(np.min(distance))
        entry: dict[str, Any] = {"min_normalized_distance": dn if np.isfinite(dn) else None,
                                 "min_clearance": clear if np.isfinite(clear) else None,
                                 "hit": bool(np.any(obs.contains(positions, distance)))}
        if gate is not None:
            post, box, rotation = gate
            relative = (pts.mean(axis=0) - positions) @ rotation  # centroid - p, local frame
            entry["far_gated"] = bool(np.all(post.gate(relative, box) == 0.0))
        per.append(entry)
    clearances = [p["min_clearance"] for p in per if p["min_clearance"] is not None]
    normalized = [p["min_normalized_distance"] for p in per if p["min_normalized_distance"] is not None]
    clearance = min(clearances, default=None)
    return {
        "obstacles": per,
        "min_clearance": clearance,
        "min_normalized_distance": min(normalized, default=None),
        "goal_distance": float(goal_distance(positions[-1], scene.goal)),
        "hit": any(p["hit"] for p in per),
    }


ROUND_DECIMALS = 6  # 1 um in positions: far below any tolerance, and short JSON numbers


def _finite(x: NDArray[np.float64], arrays: bool = False) -> list[Any] | NDArray[np.float64]:
    """Rounded ``tolist`` with non-finite numbers as None (JSON has no NaN); with ``arrays`` the rounded
    array itself (non-finite numbers kept: :func:`json_bytes` writes them as null)."""
    x = np.round(x, ROUND_DECIMALS)
    if arrays:
        return x
    if np.all(np.isfinite(x)):
        return x.tolist()
    return np.where(np.isfinite(x), x, None).tolist()


def json_bytes(result: dict[str, Any]) -> bytes:
    """``plan(..., arrays=True)``'s result as JSON (orjson: numpy arrays written directly, NaN/Inf as
    null), several times faster than ``json.dumps`` of the lists."""
    return orjson.dumps(result, option=orjson.OPT_SERIALIZE_NUMPY)


class PlanService:
    """Plans scenes with the active (or a given) model; thread-safe, usable without HTTP."""

    def __init__(self, registry: ModelRegistry, *, max_scenes: int = 256, batch_window_s: float = 0.0,
                 workers: int = 0) -> None:
        self.registry = registry
        self.max_scenes = max_scenes
        self.batch_window_s = batch_window_s
        self.workers = int(workers)
        self._pool: ProcessPoolExecutor | None = None
        self._pool_lock = threading.Lock()
        self._slots = threading.Semaphore(max(self.workers, 1))
        self._art_json: OrderedDict[int, tuple[ModelArtifact, dict[str, Any]]] = OrderedDict()
        if self.workers > 0:
            self._get_pool()
        else:  # plans run in this process: load the compiled kernels now, not in the first request
            from reactive_dmp.planning import warm_up_kernels

            threading.Thread(target=warm_up_kernels, name="rdmp-plan-warm-up", daemon=True).start()
        self._queue: list[_Item] = []
        self._cv = threading.Condition()
        self._closed = False
        self._cache: OrderedDict[tuple[Any, ...], tuple[Any, _Unroll]] = OrderedDict()
        self._cache_lock = threading.Lock()
        self._thread = threading.Thread(target=self._batch_loop, name="rdmp-plan-batcher", daemon=True)
        self._thread.start()
        self.stats = {"requests": 0, "scenes": 0, "rollouts": 0, "cache_hits": 0}

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        self._thread.join(2.0)
        with self._pool_lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)

    def _get_pool(self) -> ProcessPoolExecutor:
        with self._pool_lock:
            if self._pool is None:
                from ..plan_worker import init_worker, warm_up

                self._pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=mp.get_context("spawn"),
                                                 initializer=init_worker, initargs=(os.getpid(),))
                for _ in range(self.workers):
                    self._pool.submit(warm_up)
            return self._pool

    def _drop_pool(self, pool: ProcessPoolExecutor) -> None:
        with self._pool_lock:
            if self._pool is pool:
                self._pool = None
        pool.shutdown(wait=False, cancel_futures=True)

    def _artifact_json(self, art: ModelArtifact) -> dict[str, Any]:
        found = self._art_json.get(id(art))
        if found is None or found[0] is not art:
            found = (art, art.to_json_dict())
            self._art_json[id(art)] = found
            while len(self._art_json) > 16:
                self._art_json.popitem(last=False)
        return found[1]

    # --- public ------------------------------------------------------------------------------------

    def model_for(self, model_id: int | None) -> ActiveModel:
        if model_id is None:
            active = self.registry.active()
            if active is None:
                raise Conflict("no model is active: import or train one and activate it, or pass model_id")
            return active
        return ActiveModel(model_id, self.registry.artifact(model_id))

    def plan(self, scenes: Sequence[dict[str, Any]], *, model_id: int | None = None,
             post_processing: dict[str, Any] | None = None, plan_check: dict[str, Any] | None = None,
             include_uncoupled: bool = True, include_velocities: bool = False, every: int = 1,
             arrays: bool = False) -> dict[str, Any]:
        """Plan S scenes (dicts with start, goal, obstacles, duration?) and return a JSON-ready result.

        ``plan_check`` (``reactive_dmp.planning.PlanCheck`` fields, ``{}`` for its defaults) checks each
        coupled plan's clearance (``checked_rollout``); each coupled path then has ``"plan_check":
        {"coupling_gain", "passed"}``.

        Returns ``{"model": {...}, "scenes": [{"t", "coupled": {"positions", "velocities"?, "metrics"},
        "uncoupled": {...} | None, "coupling", "frame": {"rotation", "origin"}}]}``; positions and velocities
        (N, 3) world frame (velocities only with ``include_velocities``), coupling (N, 3) local frame,
        ``t`` (N,) s; samples every ``every``-th step (the last one always included), rounded to 1e-6.
        With ``arrays`` the (N, 3) entries are numpy arrays (for :func:`json_bytes` or in-process users).
        """
        if not scenes:
            raise ValueError("scenes must hold at least one scene")
        if len(scenes) > self.max_scenes:
            raise ValueError(f"scenes: at most {self.max_scenes} per request, got {len(scenes)}")
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        model = self.model_for(model_id)  # one reference for the whole request
        art = model.artifact
        post = art.post_processing
        if post_processing:
            try:
                post = replace(post, **post_processing)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"post_processing: {exc}") from exc
        check = None
        if plan_check is not None:
            from reactive_dmp.planning import PlanCheck

            try:
                check = PlanCheck(**plan_check)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"plan_check: {exc}") from exc
        label = "scene" if len(scenes) == 1 else "scenes[{}]"
        shortest = max(MIN_DURATION_S, min_duration(art.primitive.config))
        parsed = [parse_scene(s, art.primitive.duration, label.format(i), shortest) for i, s in enumerate(scenes)]
        longest = max(p.duration for p in parsed)
        if n_steps(longest, art.primitive.config.dt) > MAX_STEPS:
            raise ValueError(f"a {longest:g} s plan at the model's dt of {art.primitive.config.dt:g} s takes more than "
                             f"{MAX_STEPS} steps; use a shorter duration or a model with a coarser dt")
        coupled = [self._submit(model.id, art, post, True, s, check) for s in parsed]
        uncoupled = [self._uncoupled(model.id, art, s) if include_uncoupled else None for s in parsed]
        out = []
        dt = art.primitive.config.dt
        box = getattr(art.coupling_model(), "far_gate_box", None) if post.far_gate else None
        for scene, fc, fu in zip(parsed, coupled, uncoupled, strict=True):
            c = fc.result()
            u = fu.result() if isinstance(fu, Future) else fu
            idx = np.arange(0, c.n_steps, every)
            if idx[-1] != c.n_steps - 1:
                idx = np.append(idx, c.n_steps - 1)
            entry: dict[str, Any] = {
                "t": (idx * dt).tolist(),
                "coupled": {"positions": _finite(c.positions[idx], arrays),
                            "metrics": _metrics(c.positions[: c.n_steps], scene,
                                                None if box is None else (post, box, c.rotation))},
                "coupling": _finite(c.coupling[idx], arrays),
                "frame": {"rotation": c.rotation.tolist(), "origin": c.origin.tolist()},
                "uncoupled": None,
            }
            if include_velocities:
                entry["coupled"]["velocities"] = _finite(c.velocities[idx], arrays)
            if c.check is not None:
                entry["coupled"]["plan_check"] = c.check
            if u is not None:
                entry["uncoupled"] = {"positions": _finite(u.positions[idx], arrays),
                                      "metrics": _metrics(u.positions[: u.n_steps], scene)}
                if include_velocities:
                    entry["uncoupled"]["velocities"] = _finite(u.velocities[idx], arrays)
            out.append(entry)
        self.stats["requests"] += 1
        self.stats["scenes"] += len(parsed)
        return {"model": {"id": model.id, "name": art.name, "kind": art.kind}, "dt": dt * every,
                "post_processing": post.to_dict(), "scenes": out}

    # --- batching ----------------------------------------------------------------------------------

    def _uncoupled(self, model_id: int, art: ModelArtifact, scene: Scene) -> _Unroll | Future:
        key = (id(art.primitive), scene.start.tobytes(), scene.goal.tobytes(), scene.duration)
        with self._cache_lock:
            hit = self._cache.get(key)
            # the entry holds its primitive, so no other primitive can take that id while it is cached
            if hit is not None and hit[0] is art.primitive:
                self._cache.move_to_end(key)
                self.stats["cache_hits"] += 1
                return hit[1]
        fut = self._submit(model_id, art, PostProcessing(), False, Scene(scene.start, scene.goal, [], scene.duration))

        def remember(f: Future) -> None:
            if f.exception() is None:
                with self._cache_lock:
                    self._cache[key] = (art.primitive, f.result())
                    while len(self._cache) > _CACHE_SIZE:
                        self._cache.popitem(last=False)

        fut.add_done_callback(remember)
        return fut

    def _submit(self, model_id: int, art: ModelArtifact, post: PostProcessing, coupled: bool, scene: Scene,
                check: Any = None) -> Future:
        layout = tuple(p.shape[0] for p in scene.points) if coupled else ()
        check = check if coupled else None  # a PlanCheck is frozen, so it keys the batch as it is
        key = (id(art), model_id, post if coupled else None, coupled, layout, check)
        item = _Item(key, art, post, coupled, scene, check)
        with self._cv:
            if self._closed:
                raise RuntimeError("plan service is closed")
            self._queue.append(item)
            self._cv.notify()
        return item.future

    def _batch_loop(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._closed:
                    self._cv.wait()
                if self._closed and not self._queue:
                    return
            if self.batch_window_s > 0:
                time.sleep(self.batch_window_s)
            # wait for a free worker: requests arriving meanwhile join this batch
            self._slots.acquire()
            with self._cv:
                items, self._queue = self._queue, []
            groups: dict[tuple[Any, ...], list[_Item]] = {}
            for it in items:
                groups.setdefault(it.key, []).append(it)
            batches = [chunk for group in groups.values() for chunk in _within_rollout_limit(group)]
            for k, group in enumerate(batches):
                if k > 0:
                    self._slots.acquire()
                self._run_group(group)

    def _run_group(self, group: list[_Item]) -> None:
        """Run one batched rollout (in the worker process when there is one); releases a slot when done."""
        first = group[0]
        try:
            starts = np.stack([it.scene.start for it in group])
            goals = np.stack([it.scene.goal for it in group])
            durations = np.array([it.scene.duration for it in group])
            n_obs = len(first.scene.obstacles) if first.coupled else 0
            obstacle_points = [np.stack([it.scene.points[k] for it in group]) for k in range(n_obs)]
            if self.workers > 0:
                from ..plan_worker import run_rollout

                pool = self._get_pool()
                try:
                    fut = pool.submit(run_rollout, (first.key[1], id(first.artifact)),
                                      self._artifact_json(first.artifact), first.coupled, first.post.to_dict(),
                                      starts, goals, durations, obstacle_points, first.check)
                except BrokenProcessPool as exc:
                    self._fall_back(pool, exc)
                else:
                    fut.add_done_callback(lambda f: self._deliver(group, f, pool))
                    return
            from ..plan_worker import rollout_arrays

            arrays = rollout_arrays(first.artifact, first.coupled, first.post, starts, goals, durations,
                                    obstacle_points, first.check)
        except Exception as exc:
            self._slots.release()
            for it in group:
                it.future.set_exception(exc)
            return
        self._slots.release()
        self._split(group, arrays)

    def _deliver(self, group: list[_Item], fut: Future, pool: ProcessPoolExecutor) -> None:
        self._slots.release()
        exc = fut.exception()
        if exc is not None:
            if isinstance(exc, BrokenProcessPool):
                self._fall_back(pool, exc)
                self._slots.acquire()
                self._run_group(group)
                return
            for it in group:
                it.future.set_exception(exc)
            return
        self._split(group, fut.result())

    def _fall_back(self, pool: ProcessPoolExecutor, exc: BaseException) -> None:
        """The worker died (killed, or a spawn child that cannot start, e.g. from a script without a
        ``__main__`` guard): plan in this process from now on rather than failing every request."""
        log.warning("planning worker process died (%s); planning in the server process from now on", exc)
        self._drop_pool(pool)
        self.workers = 0

    def _split(self, group: list[_Item], r: dict[str, Any]) -> None:
        self.stats["rollouts"] += 1
        for i, it in enumerate(group):
            n = int(r["n_steps"][i])
            check = None
            if "gains" in r:
                check = {"coupling_gain": float(r["gains"][i]), "passed": bool(r["passed"][i])}
            it.future.set_result(_Unroll(positions=r["positions"][i, :n], velocities=r["velocities"][i, :n],
                                         coupling=r["coupling"][i, :n], n_steps=n, rotation=r["rotations"][i],
                                         origin=r["origins"][i], check=check))
