"""The scene's one door to the in-process services (private).

Every browser action goes through here to the same ``Services`` object the REST routes use, so the
API and the scene never disagree. Operations the services do not offer yet are guarded: the hook
named in each method's docstring is used when the server has it, else a documented fallback.
"""

from __future__ import annotations

import logging
import threading
import uuid
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from reactive_dmp.coupling import NoCoupling
from reactive_dmp.obstacles import Obstacle
from reactive_dmp.postprocess import COMBINE_RULES, PostProcessing

if TYPE_CHECKING:
    from reactive_dmp.control import ControlLoop, LoopSnapshot
    from reactive_dmp.robot import RobotModel
    from server.services import Services

log = logging.getLogger(__name__)

POST_STEPS = ("zero_x", "fade_past_obstacle", "drop_beyond_goal", "far_gate", "return_past_obstacle")
"""The post-processing steps the GUI switches (``reactive_dmp.postprocess.PostProcessing`` fields)."""
COMBINE = "combine_obstacles"
"""The GUI's one post-processing choice that is not a switch: one of ``COMBINE_RULES``."""


class SimBridge:
    """Thread-safe adapter from the scene to ``services`` (simulation, plan, models, training, demos)."""

    def __init__(self, services: Services) -> None:
        self.services = services
        self._lock = threading.Lock()
        self._robot: RobotModel | None = None
        self._coupling = True
        self._post: dict[str, Any] = {**{k: True for k in POST_STEPS}, COMBINE: PostProcessing().combine_obstacles}
        self._orig_loop: Any = None  # the loop whose original (model, post) is in _orig
        self._orig: tuple[Any, PostProcessing] = (NoCoupling(), PostProcessing())
        self._hold_owner = f"scene-{uuid.uuid4().hex[:12]}"  # this scene's run hold (hold_runs)

    # --- loop --------------------------------------------------------------------------------------

    @property
    def sim(self) -> Any:
        return self.services.simulation

    @property
    def loop(self) -> ControlLoop | None:
        sim = self.sim
        return None if sim is None else sim.loop

    def snapshot(self) -> LoopSnapshot | None:
        loop = self.loop
        return None if loop is None else loop.snapshot()

    def robot(self) -> RobotModel:
        """The robot the loop drives (its URDF and base pose are what the scene draws)."""
        loop = self.loop
        if loop is not None:
            return loop.robot
        with self._lock:
            if self._robot is None:
                from reactive_dmp.robot import RobotModel

                self._robot = RobotModel.wam()
            return self._robot

    def run(self) -> dict[str, Any]:
        return self.sim.run()

    def pause(self) -> dict[str, Any]:
        return self.sim.pause()

    def hold_runs(self, reason: str | None) -> None:
        """Refuse runs from elsewhere (REST, WebSocket) while ``reason`` is set (``SimulationService.hold_runs``),
        as this bridge's own hold: another scene's release does not lift it."""
        fn = getattr(self.sim, "hold_runs", None)
        if callable(fn):
            fn(self._hold_owner, reason)

    def reset(self) -> dict[str, Any]:
        return self.sim.reset()

    def set_start(self, position: ArrayLike) -> None:
        self.sim.set_start(np.asarray(position, dtype=float).tolist())

    def set_goal(self, position: ArrayLike) -> None:
        self.sim.set_goal(np.asarray(position, dtype=float).tolist())

    @staticmethod
    def duration_range() -> tuple[float, float]:
        """The durations (s) both the planner and the loop take (the planner's range is the narrower)."""
        from server.services.plan import MAX_DURATION_S, MIN_DURATION_S

        return MIN_DURATION_S, MAX_DURATION_S

    def set_duration(self, duration: float) -> None:
        """Hook ``SimulationService.set_duration(T)`` if present, else the loop's own ``set_duration``."""
        fn = getattr(self.sim, "set_duration", None)
        if callable(fn):
            fn(float(duration))
            return
        loop = self.loop
        if loop is not None:
            loop.set_duration(float(duration))

    # --- coupling switches -------------------------------------------------------------------------

    def coupling_settings(self) -> tuple[bool, dict[str, Any]]:
        """(coupling on, {post-processing step: on, ``COMBINE``: rule}): the service's
        (``SimulationService.coupling()``) when it has them, so a switch made through REST shows in the
        scene too; else the scene's own."""
        read = getattr(self.sim, "coupling", None)
        if callable(read):
            state = read()
            post = state.get("post_processing") or {}
            with self._lock:
                flags: dict[str, Any] = {k: bool(post.get(k, self._post[k])) for k in POST_STEPS}
                flags[COMBINE] = str(post.get(COMBINE, self._post[COMBINE]))
            return bool(state.get("enabled", True)), flags
        with self._lock:
            return self._coupling, dict(self._post)

    def set_coupling(self, enabled: bool | None = None, **post: Any) -> None:
        """Switch the coupling term and post-processing steps (``POST_STEPS``: bool; ``COMBINE``: one of
        ``COMBINE_RULES``) for the loop (and the scene's plans).

        Uses ``SimulationService.set_coupling(enabled=..., post_processing={...})`` when the server
        has it; otherwise sets the loop's public ``model`` / ``post`` attributes (read every tick)
        and re-applies them whenever the loop is rebuilt (``apply_to_loop``).
        """
        unknown = set(post) - {*POST_STEPS, COMBINE}
        if unknown:
            raise ValueError(f"unknown post-processing steps {sorted(unknown)}; known: {[*POST_STEPS, COMBINE]}")
        if COMBINE in post and post[COMBINE] not in COMBINE_RULES:
            raise ValueError(f"{COMBINE} must be one of {list(COMBINE_RULES)}, got {post[COMBINE]!r}")
        checked = {k: (str(v) if k == COMBINE else bool(v)) for k, v in post.items()}
        with self._lock:
            if enabled is not None:
                self._coupling = bool(enabled)
            self._post.update(checked)
        hook = getattr(self.sim, "set_coupling", None)
        if callable(hook):
            hook(enabled=enabled, post_processing=checked)
            return
        self.apply_to_loop()

    def post_processing(self, base: PostProcessing | None = None) -> PostProcessing:
        with self._lock:
            flags = dict(self._post)
        return replace(base or PostProcessing(), **flags)

    def apply_to_loop(self) -> None:
        """Apply the current switches to the current loop (idempotent; call after a loop rebuild)."""
        if callable(getattr(self.sim, "set_coupling", None)):
            return  # the service keeps its switches across loop rebuilds itself
        with self._lock:
            enabled, flags = self._coupling, dict(self._post)
        loop = self.loop
        if loop is None:
            return
        with self._lock:
            if self._orig_loop is not loop:  # a new loop (model swap): remember what it was built with
                self._orig_loop, self._orig = loop, (loop.model, loop.post)
            model, post = self._orig
        loop.post = replace(post, **flags)
        loop.model = model if enabled else NoCoupling()

    # --- obstacles ---------------------------------------------------------------------------------

    def obstacles(self) -> tuple[int, dict[str, Obstacle]]:
        """``(version, {id: obstacle})`` of the true obstacles (world frame)."""
        sim = self.sim
        if sim is None:
            return -1, {}
        return sim.tracker.true_state()

    def add_obstacle(self, spec: dict[str, Any]) -> str:
        key, _ = self.sim.add_obstacle(spec)
        return key

    def move_obstacle(self, key: str, position: ArrayLike, wxyz: ArrayLike | None = None) -> None:
        fields: dict[str, Any] = {"position": np.asarray(position, dtype=float).tolist()}
        if wxyz is not None:
            fields["wxyz"] = np.asarray(wxyz, dtype=float).tolist()
        self.sim.update_obstacle(key, fields)

    def replace_obstacle(self, key: str, spec: dict[str, Any]) -> None:
        self.sim.update_obstacle(key, spec)

    def remove_obstacle(self, key: str) -> None:
        self.sim.remove_obstacle(key)

    # --- planning ----------------------------------------------------------------------------------

    def plan(self, start: NDArray[np.float64], goal: NDArray[np.float64], obstacles: list[dict[str, Any]],
             duration: float | None, *, every: int = 3) -> dict[str, Any]:
        """One scene through ``services.plan`` with the active model and the GUI's post-processing.

        Returns the plan service's scene entry plus ``"model"`` (see ``PlanService.plan``).
        """
        _, flags = self.coupling_settings()
        scene: dict[str, Any] = {"start": start.tolist(), "goal": goal.tolist(), "obstacles": obstacles}
        if duration is not None:
            scene["duration"] = float(duration)
        out = self.services.plan.plan([scene], post_processing=flags, include_uncoupled=True, every=every,
                                      arrays=True)
        entry = out["scenes"][0]
        entry["model"] = out["model"]
        return entry

    # --- models, training, demonstrations ----------------------------------------------------------

    def models(self) -> list[Any]:
        return list(self.services.models.list())

    def active_model_id(self) -> int | None:
        active = self.services.models.active()
        return None if active is None else active.id

    def activate(self, model_id: int) -> None:
        self.services.models.activate(int(model_id))

    def subscribe_models(self, fn: Any) -> None:
        self.services.models.subscribe(fn)

    def submit_training(self, **params: Any) -> Any:
        from server.services import JobParams

        return self.services.training.submit(JobParams(**params))

    def job(self, job_id: int) -> Any:
        return self.services.training.get(job_id)

    def upload(self, filename: str, data: bytes, *, setting: str | None = None) -> list[Any]:
        """Store an uploaded demonstration file exactly like ``POST /api/v1/demonstrations``."""
        from server.services import UploadedFile

        return self.services.demonstrations.upload([UploadedFile(filename, data)], setting=setting,
                                                   source="upload")

    def store_demo(self, demo: Any) -> Any:
        """Validate (as an upload is) and store one demonstration (e.g. recorded by teleop)."""
        from reactive_dmp.demos.validate import validate_demonstration

        validate_demonstration(demo)
        return self.services.demonstrations.add(demo)
