"""The viser scene: the simulated WAM live, draggable start / goal / obstacles, predicted paths, GUI.

Features (one shared, server-level scene: every browser tab sees the same thing):

* the arm (``viser.extras.ViserUrdf`` from the robot's URDF, placed at its base pose), its joint
  angles copied from the control loop's snapshot at ~30 Hz by a background thread;
* transform gizmos on the start, the goal and every obstacle; obstacles added / removed / reshaped
  from the GUI or the REST API appear in both (the tracker is the one source of truth);
* the executed end-effector trail, the predicted coupled path for the current scene (re-planned
  through ``services.plan`` whenever the scene changes; coalesced so only the latest scene is
  planned), the uncoupled baseline, the coupling term C_t as segments along the predicted path, and
  a red marker with a label when the arm comes within 2 cm of an obstacle or touches one;
* GUI: model selector, coupling and post-processing switches, run / pause / reset, speed and
  duration, live plots (clearance, |C_t|, tick time), retraining with progress, demonstration
  upload, teleoperation with recording.

Frames: everything is in the world frame (m); viser poses are (position, wxyz) "to parent frame from
local frame"; the coupling term comes from the plan service in the DMP's local frame and is rotated
to the world with the frame the plan reports.
"""

from __future__ import annotations

import itertools
import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from reactive_dmp.demos.training_set import TRAINABLE_SHAPES
from reactive_dmp.frames import matrix_to_quat_wxyz
from reactive_dmp.obstacles import Obstacle
from reactive_dmp.postprocess import COMBINE_RULES, PostProcessing

from ._bridge import COMBINE, POST_STEPS, SimBridge
from .teleop import TeleopSession

if TYPE_CHECKING:
    import viser

    from server.services import Services
    from server.settings import Settings

log = logging.getLogger(__name__)

UPDATE_HZ = 30.0
"""Rate (Hz) at which the arm, trail and markers are refreshed."""
PLAN_POLL_S = 0.005
"""How often (s) the planner checks whether the scene changed (it also wakes on every edit)."""
PLAN_MIN_INTERVAL_S = 0.01
"""Least time (s) between two plans: while dragging, the newest scene wins and the rest are dropped."""
WARN_CLEARANCE_M = 0.02
"""Clearance (m) below which the proximity marker turns on."""
MESSAGE_KEEP_S = 20.0
"""How long (s) a notice stays in the message area: an old error must not read as the last action's."""
ARROW_M_PER_UNIT = 0.0008
"""Length (m) drawn per unit of |C_t| (m/s^2) for the coupling-term segments."""
ARROW_EVERY = 6
"""Draw one coupling segment every this many predicted samples."""
PLOT_SECONDS = 10.0
PLOT_HZ = 10.0
WORKSPACE_CENTER = np.array([-0.39, 2.02, 0.94])
"""Middle of the paper's reference movement (start (-0.725, 2.0015, 0.9435) -> goal (-0.062, 2.038, 0.940))."""
CAMERA_POSITION = np.array([0.55, 2.75, 1.40])

_COLORS = {
    "start": (40, 170, 70), "goal": (40, 90, 220), "trail": (250, 140, 0), "predicted": (220, 30, 160),
    "baseline": (120, 120, 120), "coupling": (0, 170, 200), "obstacle": (200, 70, 50), "warn": (255, 0, 0),
    "target": (255, 200, 0),
}
_DEFAULT_SIZES = {"sphere": {"radius": 0.05}, "box": {"size": [0.1, 0.1, 0.1]},
                  "cylinder": {"radius": 0.025, "height": 0.19}}


def _segments(path: NDArray[np.float64]) -> NDArray[np.float32]:
    """(N, 3) polyline -> (max(N-1, 1), 2, 3) segments (a degenerate one when N < 2)."""
    p = np.asarray(path, dtype=np.float32).reshape(-1, 3)
    if p.shape[0] < 2:
        p = np.zeros((2, 3), np.float32) if p.shape[0] == 0 else np.repeat(p, 2, axis=0)
    return np.stack([p[:-1], p[1:]], axis=1)


#: Where "Add obstacle" places the n-th obstacle, as a fraction of the way from start to goal.
_NEW_OBSTACLE_SLOTS = (0.5, 0.65, 0.35, 0.8, 0.2)


def _pose_of(obstacle: Obstacle) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    d = obstacle.to_dict()
    if "position" in d:
        return np.asarray(d["position"], float), np.asarray(d.get("wxyz", (1.0, 0.0, 0.0, 0.0)), float)
    return obstacle.center, np.array([1.0, 0.0, 0.0, 0.0])


def _geometry_key(obstacle: Obstacle) -> tuple[Any, ...]:
    if obstacle.kind == "points":  # its shape about its centroid: a moved cloud keeps its drawing, a new one not
        rel = obstacle.points() - obstacle.center
        return ("points", len(rel), hash((np.round(rel, 6) + 0.0).tobytes()))  # + 0.0: no -0.0 bytes
    d = obstacle.to_dict()
    d.pop("position", None)
    d.pop("wxyz", None)
    return tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in d.items()))


@dataclass
class _ObstacleNode:
    key: str
    name: str  # scene-tree name (sanitised; REST ids may contain any character)
    gizmo: Any
    mesh: Any
    geometry: tuple[Any, ...]
    dragging: bool = False


@dataclass
class PlanRecord:
    """What the last drawn prediction was computed for (for tests and the benchmark)."""

    obstacles_version: int
    signature: tuple[Any, ...]
    drawn_at: float
    plan_s: float
    coupled: NDArray[np.float64]
    uncoupled: NDArray[np.float64] | None
    min_clearance: float | None


@dataclass
class SceneStats:
    frames: int = 0
    plans: int = 0
    plan_errors: int = 0
    last_error: str | None = None
    frame_times: deque = field(default_factory=lambda: deque(maxlen=300))


class ReactiveScene:
    """The viser scene bound to ``services`` (start it with :func:`start_scene`).

    Args:
        services: the server's in-process ``Services``.
        host, port: where viser serves (the next free port if ``port`` is taken).
        update_hz: refresh rate of the arm and the overlays.
    """

    def __init__(self, services: Services, *, host: str = "127.0.0.1", port: int = 8080,
                 update_hz: float = UPDATE_HZ) -> None:
        import viser

        self.services = services
        self.bridge = SimBridge(services)
        self.update_hz = float(update_hz)
        self.stats = SceneStats()
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._plan_wake = threading.Event()
        self.server: viser.ViserServer = viser.ViserServer(host=host, port=port, label="reactive-dmp", verbose=False)
        self._obstacles: dict[str, _ObstacleNode] = {}
        self._node_ids = 0
        self._obstacles_version = -2
        self._start, self._goal = self._initial_endpoints()
        self._dragging_endpoint: set[str] = set()
        self._duration: float | None = None
        self._recorded_obstacles: int | None = None  # the tracker's version when the teleop recording started
        self._syncing_thread: int | None = None  # the thread writing a synced duration into the field
        self._timing_applied_at = -math.inf  # monotonic s of the GUI's last duration change
        self._speed = 1.0
        self._loop_ref: Any = None
        self._trail_sig: tuple[Any, ...] = ()
        self._last_plan: PlanRecord | None = None
        self._plan_listeners: list[Callable[[PlanRecord], None]] = []
        self._teleop: TeleopSession | None = None
        self._job_id: int | None = None
        self._message_at: float | None = None  # when the message area's notice was shown (monotonic s)
        self._message_lock = threading.Lock()
        self._models_sig: tuple[Any, ...] = ()
        self._plots: dict[str, deque] = {k: deque(maxlen=int(PLOT_SECONDS * PLOT_HZ))
                                         for k in ("t", "clearance", "coupling", "tick_ms")}
        self._t0 = time.monotonic()
        self._build_scene()
        self._build_gui()
        self.bridge.subscribe_models(lambda _active: self._on_model_changed())
        self._threads = [threading.Thread(target=self._update_loop, name="rdmp-scene-update", daemon=True),
                         threading.Thread(target=self._plan_loop, name="rdmp-scene-plan", daemon=True)]
        for t in self._threads:
            t.start()

    # ============================================================ life cycle

    def _initial_endpoints(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(start, goal), world m: the loop's, else the active primitive's, else the paper's."""
        snap = self.bridge.snapshot()
        if snap is not None:
            return np.array(snap.start, float), np.array(snap.goal, float)
        active = self.services.models.active()
        if active is not None:
            prim = active.artifact.primitive
            return np.array(prim.start, float), np.array(prim.goal, float)
        from reactive_dmp.robot import PAPER_GOAL, PAPER_START

        return PAPER_START.copy(), PAPER_GOAL.copy()

    @property
    def url(self) -> str:
        host = self.server.get_host()
        if host in ("0.0.0.0", "::", ""):
            host = "127.0.0.1"
        return f"http://{host}:{self.server.get_port()}"

    def stop(self) -> None:
        """Stop the threads and the viser server (its port is freed)."""
        self._stop.set()
        self._plan_wake.set()
        for t in self._threads:
            t.join(5.0)
        if self._teleop is not None:
            self._teleop.close()
            self._teleop = None
            self.bridge.hold_runs(None)  # no scene left to drive the arm
        self.server.stop()

    # ============================================================ scene

    def _build_scene(self) -> None:
        from viser.extras import ViserUrdf

        sc = self.server.scene
        sc.set_up_direction("+z")
        self.server.initial_camera.position = tuple(CAMERA_POSITION)
        self.server.initial_camera.look_at = tuple(WORKSPACE_CENTER)
        sc.add_grid("/floor", width=4.0, height=4.0, cell_size=0.1, section_size=0.5, position=(-0.39, 2.0, 0.0))
        sc.add_grid("/table", width=1.2, height=0.6, cell_size=0.05, section_size=0.25, plane_color=(235, 235, 225),
                    plane_opacity=0.35, position=(-0.39, 2.02, 0.80))
        sc.add_light_hemisphere("/light", sky_color=(255, 255, 255), ground_color=(90, 90, 90), intensity=1.2)

        robot = self.bridge.robot()
        base = np.asarray(robot.base_transform, float)
        if base[2, 3] > 0.05:  # a pedestal under the base, down to the floor
            sc.add_box("/pedestal", color=(90, 90, 100), dimensions=(0.24, 0.24, float(base[2, 3])),
                       position=(float(base[0, 3]), float(base[1, 3]), 0.5 * float(base[2, 3])))
        sc.add_frame("/robot", show_axes=False, position=tuple(base[:3, 3]),
                     wxyz=tuple(matrix_to_quat_wxyz(base[:3, :3])))
        self.urdf = ViserUrdf(self.server, self._load_urdf(robot.urdf or ""), root_node_name="/robot")
        urdf_names = list(self.urdf.get_actuated_joint_names())
        robot_names = list(robot.joint_names)
        self._joint_order = [robot_names.index(n) for n in urdf_names] if set(urdf_names) <= set(robot_names) \
            else list(range(len(urdf_names)))
        self._set_joints(robot.home)

        self.start_gizmo = sc.add_transform_controls("/start", scale=0.12, disable_rotations=True,
                                                     position=tuple(self._start))
        sc.add_icosphere("/start/marker", radius=0.018, color=_COLORS["start"])
        sc.add_label("/start/label", "start", position=(0.0, 0.0, 0.05))
        self.goal_gizmo = sc.add_transform_controls("/goal", scale=0.12, disable_rotations=True,
                                                    position=tuple(self._goal))
        sc.add_icosphere("/goal/marker", radius=0.018, color=_COLORS["goal"])
        sc.add_label("/goal/label", "goal", position=(0.0, 0.0, 0.05))
        for name, gizmo in (("start", self.start_gizmo), ("goal", self.goal_gizmo)):
            self._wire_endpoint(name, gizmo)

        empty = _segments(np.zeros((0, 3)))
        self.trail = sc.add_line_segments("/paths/trail", empty, _COLORS["trail"], thickness=4.0,
                                          thickness_units="screen")
        self.predicted = sc.add_line_segments("/paths/predicted", empty, _COLORS["predicted"], thickness=4.0,
                                              thickness_units="screen")
        self.baseline = sc.add_line_segments("/paths/baseline", empty, _COLORS["baseline"], thickness=2.0,
                                             thickness_units="screen")
        self.arrows = sc.add_line_segments("/paths/coupling", empty, _COLORS["coupling"], thickness=2.0,
                                           thickness_units="screen")
        self.ee_marker = sc.add_icosphere("/ee", radius=0.012, color=_COLORS["trail"])
        self.warn_marker = sc.add_icosphere("/warning", radius=0.035, color=_COLORS["warn"], opacity=0.55,
                                            visible=False)
        self.warn_label = sc.add_label("/warning/label", "", position=(0.0, 0.0, 0.06), visible=False)
        self.target_gizmo = sc.add_transform_controls("/teleop_target", scale=0.15, disable_rotations=True,
                                                      visible=False)
        sc.add_icosphere("/teleop_target/marker", radius=0.015, color=_COLORS["target"])

        @self.target_gizmo.on_update
        def _(event: Any) -> None:
            session = self._teleop
            if session is not None:
                session.set_target(np.asarray(event.target.position, float))

    @staticmethod
    def _load_urdf(text: str) -> Any:
        import io

        import yourdfpy

        if not text.strip():
            from reactive_dmp.robot.wam import wam_urdf_string

            text = wam_urdf_string()
        return yourdfpy.URDF.load(io.StringIO(text), build_scene_graph=True, load_meshes=True)

    def _set_joints(self, q: NDArray[np.float64]) -> None:
        q = np.asarray(q, float)
        self.urdf.update_cfg(q[self._joint_order])

    def _wire_endpoint(self, which: str, gizmo: Any) -> None:
        @gizmo.on_update
        def _(event: Any) -> None:
            p = np.asarray(event.target.position, float)
            phase = getattr(event, "phase", "update")
            with self._lock:
                if phase == "start":
                    self._dragging_endpoint.add(which)
                elif phase == "end":
                    self._dragging_endpoint.discard(which)
                if which == "start":
                    self._start = p
                else:
                    self._goal = p
            if which == "goal":
                self._call(self.bridge.set_goal, p)  # the moving arm follows the goal at once
            elif phase == "end":
                self._call(self.bridge.set_start, p)  # places the arm there (a simulation reset)
            self._plan_wake.set()

    def _call(self, fn: Callable[..., Any], *args: Any, **kw: Any) -> Any:
        """Run a service call; a refusal (4xx-like error) is shown in the GUI instead of raised."""
        try:
            return fn(*args, **kw)
        except Exception as exc:  # noqa: BLE001 - surfaced to the user
            log.info("scene action %s refused: %s", getattr(fn, "__name__", fn), exc)
            self._notify(f"{getattr(fn, '__name__', 'action')}: {exc}")
            return None

    def _notify(self, text: str) -> None:
        if hasattr(self, "gui_message"):
            with self._message_lock:  # GUI callbacks notify from their threads, the update loop expires
                self.gui_message.content = f"**{time.strftime('%H:%M:%S')}** {text}"
                self._message_at = time.monotonic()

    def _expire_message(self) -> None:
        """Clear the message area once its notice is MESSAGE_KEEP_S old."""
        with self._message_lock:
            at = self._message_at
            if at is not None and time.monotonic() - at >= MESSAGE_KEEP_S:
                self._message_at = None
                self.gui_message.content = ""

    # ------------------------------------------------------------ obstacles

    def _add_obstacle_node(self, key: str, obstacle: Obstacle) -> _ObstacleNode:
        self._node_ids += 1
        name = f"/obstacles/o{self._node_ids}"
        position, wxyz = _pose_of(obstacle)
        # a point cloud has no orientation of its own to set: its gizmo only translates it
        cloud = obstacle.kind == "points"
        gizmo = self.server.scene.add_transform_controls(name, scale=0.15, position=tuple(position),
                                                         wxyz=tuple(wxyz), disable_rotations=cloud)
        node = _ObstacleNode(key, name, gizmo, None, _geometry_key(obstacle))
        node.mesh = self._add_mesh(name, obstacle)

        @gizmo.on_update
        def _(event: Any) -> None:
            phase = getattr(event, "phase", "update")
            node.dragging = phase != "end"
            self.drag_obstacle(node.key, event.target.position, None if cloud else event.target.wxyz)

        self._obstacles[key] = node
        return node

    def _add_mesh(self, name: str, obstacle: Obstacle) -> Any:
        sc, d, color = self.server.scene, obstacle.to_dict(), _COLORS["obstacle"]
        kind = d["kind"]
        if kind == "sphere":
            return sc.add_icosphere(f"{name}/mesh", radius=float(d["radius"]), color=color, opacity=0.8)
        if kind in ("box", "cube"):
            return sc.add_box(f"{name}/mesh", color=color, dimensions=tuple(d["size"]), opacity=0.8)
        if kind == "cylinder":
            return sc.add_cylinder(f"{name}/mesh", radius=float(d["radius"]), height=float(d["height"]),
                                   color=color, opacity=0.8)
        pts = obstacle.points() - obstacle.center
        return sc.add_point_cloud(f"{name}/mesh", points=pts.astype(np.float32), colors=color, point_size=0.01)

    def _sync_obstacles(self) -> None:
        """Mirror the tracker's true obstacles (added / moved / reshaped / removed by anyone)."""
        with self._lock:  # read under the lock too: an older snapshot applied after a newer one would undo it
            version, current = self.bridge.obstacles()
            if version == self._obstacles_version:
                return
            for key in [k for k in self._obstacles if k not in current]:
                node = self._obstacles.pop(key)
                node.gizmo.remove()
            for key, obstacle in current.items():
                node = self._obstacles.get(key)
                if node is None:
                    self._add_obstacle_node(key, obstacle)
                    continue
                geometry = _geometry_key(obstacle)
                if geometry != node.geometry:
                    node.mesh.remove()
                    node.mesh = self._add_mesh(node.name, obstacle)
                    node.geometry = geometry
                if not node.dragging:
                    position, wxyz = _pose_of(obstacle)
                    if not np.allclose(node.gizmo.position, position, atol=1e-6):
                        node.gizmo.position = tuple(position)
                    if not np.allclose(node.gizmo.wxyz, wxyz, atol=1e-6):
                        node.gizmo.wxyz = tuple(wxyz)
            self._obstacles_version = version
        self._refresh_obstacle_list()

    def drag_obstacle(self, key: str, position: Any, wxyz: Any = None) -> None:
        """What a gizmo drag does: move the tracker's obstacle and wake the planner."""
        self._call(self.bridge.move_obstacle, key, np.asarray(position, float),
                   None if wxyz is None else np.asarray(wxyz, float))
        self._plan_wake.set()

    def obstacle_node_names(self) -> dict[str, str]:
        """``{obstacle id: scene-tree name}`` of the obstacles drawn now."""
        with self._lock:
            return {k: n.name for k, n in self._obstacles.items()}

    # ============================================================ GUI

    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large")
        self.gui_message = gui.add_markdown("")
        with gui.add_folder("Movement"):
            self.gui_run = gui.add_button("Run", icon=None, color="green")
            self.gui_pause = gui.add_button("Pause")
            self.gui_reset = gui.add_button("Reset")
            self.gui_speed = gui.add_slider("Speed", min=0.25, max=2.0, step=0.05, initial_value=1.0)
            active = self.services.models.active()
            t0 = float(active.artifact.primitive.duration) if active is not None else 1.6
            self.gui_duration = gui.add_number("Duration (s)", initial_value=round(t0, 3), min=0.01, max=40.0,
                                               step=0.05)
            self.gui_status = gui.add_markdown("status: -")
        with gui.add_folder("Model & coupling"):
            self.gui_model = gui.add_dropdown("Model", options=("(none)",), initial_value="(none)")
            self.gui_coupling = gui.add_checkbox("Coupling term", initial_value=True)
            self.gui_post = {k: gui.add_checkbox(k, initial_value=True) for k in POST_STEPS}
            # how several obstacles' terms make one (README "Several obstacles"): summed (the default) they
            # hit less, with the strongest push the plans end nearer the goal
            self.gui_combine = gui.add_dropdown("Several obstacles", options=COMBINE_RULES,
                                                initial_value=PostProcessing().combine_obstacles)
            self.gui_show_baseline = gui.add_checkbox("Show uncoupled baseline", initial_value=True)
            self.gui_show_arrows = gui.add_checkbox("Show C_t along the path", initial_value=True)
            self.gui_plan_info = gui.add_markdown("")
        with gui.add_folder("Obstacles"):
            self.gui_shape = gui.add_dropdown("Shape", options=("sphere", "box", "cylinder"), initial_value="sphere")
            self.gui_radius = gui.add_number("Radius (m)", initial_value=0.05, min=0.005, max=0.5, step=0.005)
            self.gui_size = gui.add_vector3("Box size (m)", initial_value=(0.1, 0.1, 0.1), min=(0.005,) * 3,
                                            max=(1.0,) * 3, step=0.005)
            self.gui_height = gui.add_number("Cylinder height (m)", initial_value=0.19, min=0.01, max=1.0, step=0.01)
            self.gui_add_obstacle = gui.add_button("Add obstacle")
            self.gui_selected = gui.add_dropdown("Selected", options=("(none)",), initial_value="(none)")
            self.gui_apply_shape = gui.add_button("Apply shape & size to selected")
            self.gui_remove_obstacle = gui.add_button("Remove selected")
        with gui.add_folder("Live plots", expand_by_default=False):
            empty = (np.zeros(1), np.zeros(1))
            self.plot_clearance = gui.add_uplot(empty, ({"label": "t (s)"}, {"label": "clearance (m)",
                                                                           "stroke": "red"}),
                                                title="arm clearance", aspect=2.0)
            self.plot_coupling = gui.add_uplot(empty, ({"label": "t (s)"}, {"label": "|C_t|", "stroke": "teal"}),
                                               title="|C_t|", aspect=2.0)
            self.plot_tick = gui.add_uplot(empty, ({"label": "t (s)"}, {"label": "tick p99 (ms)",
                                                                      "stroke": "blue"}),
                                           title="control tick", aspect=2.0)
            self.gui_readout = gui.add_markdown("")
        with gui.add_folder("Teleop", expand_by_default=False):
            self.gui_teleop = gui.add_checkbox("Teleop mode (drag the yellow target)", initial_value=False)
            self.gui_record = gui.add_button("Start recording")
            self.gui_save_demo = gui.add_button("Save recording as demonstration")
            self.gui_teleop_info = gui.add_markdown("")
        with gui.add_folder("Retrain", expand_by_default=False):
            self.gui_algorithm = gui.add_dropdown("Algorithm", options=("nn", "nn-adam", "rai2014"), initial_value="nn")
            self.gui_epochs = gui.add_number("Max epochs", initial_value=50, min=1, max=10000, step=1)  # a job's
            self.gui_activate = gui.add_dropdown("Activate", options=("never", "if_better", "always"),
                                                 initial_value="if_better")
            # raw captures (uploaded files): trim, resample, low-pass first, as the job's "preprocess"
            self.gui_preprocess = gui.add_checkbox("Preprocess raw recordings", initial_value=False)
            # what it trains on, as a job's shapes / baseline_settings (blank: every stored demonstration)
            self.gui_train_shape = gui.add_dropdown("Train on shape", options=("all", *TRAINABLE_SHAPES),
                                                    initial_value="all")
            self.gui_train_baseline = gui.add_text("Baseline settings (comma-separated)", initial_value="")
            self.gui_train = gui.add_button("Start training")
            self.gui_progress = gui.add_progress_bar(0.0, animated=False)
            self.gui_job = gui.add_markdown("no job started from this scene")
        with gui.add_folder("Demonstrations", expand_by_default=False):
            self.gui_setting = gui.add_text("Setting label", initial_value="")
            self.gui_upload = gui.add_upload_button("Upload demonstration", mime_type="*/*")
            self.gui_upload_info = gui.add_markdown("CSV / NPZ / JSON / reference text, as the REST upload")
        self._wire_gui()
        self._refresh_models(force=True)

    def _wire_gui(self) -> None:
        self.gui_run.on_click(lambda _e: self.run_movement())
        self.gui_pause.on_click(lambda _e: self._call(self.bridge.pause))
        self.gui_reset.on_click(lambda _e: self._call(self.bridge.reset))
        self.gui_speed.on_update(lambda _e: self._apply_timing())
        self.gui_duration.on_update(lambda _e: self._apply_timing())

        @self.gui_model.on_update
        def _(event: Any) -> None:
            value = str(event.target.value)
            if value.split(":")[0].isdigit() and int(value.split(":")[0]) != self.bridge.active_model_id():
                self._call(self.bridge.activate, int(value.split(":")[0]))

        def switch(_event: Any) -> None:
            self._call(self.bridge.set_coupling, self.gui_coupling.value,
                       **{k: cb.value for k, cb in self.gui_post.items()}, **{COMBINE: str(self.gui_combine.value)})
            self._plan_wake.set()

        self.gui_coupling.on_update(switch)
        for cb in self.gui_post.values():
            cb.on_update(switch)
        self.gui_combine.on_update(switch)
        self.gui_show_baseline.on_update(lambda e: setattr(self.baseline, "visible", bool(e.target.value)))
        self.gui_show_arrows.on_update(lambda e: setattr(self.arrows, "visible", bool(e.target.value)))
        self.gui_add_obstacle.on_click(lambda _e: self.add_obstacle_from_gui())
        self.gui_apply_shape.on_click(lambda _e: self._reshape_selected())
        self.gui_remove_obstacle.on_click(lambda _e: self._remove_selected())
        self.gui_teleop.on_update(lambda e: self.set_teleop(bool(e.target.value)))
        self.gui_record.on_click(lambda _e: self._toggle_recording())
        self.gui_save_demo.on_click(lambda _e: self.save_teleop_demo())
        self.gui_train.on_click(lambda _e: self.start_training())
        self.gui_upload.on_upload(lambda e: self._on_upload(e.target.value))

    # ------------------------------------------------------------ GUI actions

    def run_movement(self) -> None:
        """The Run button: start the movement (not while teleop drives the arm: it would run unseen and be
        reset when teleop ends)."""
        if self._teleop is not None:
            self._notify("Run: switch teleop mode off first (the arm follows the target now)")
            return
        self._call(self.bridge.run)

    def _apply_timing(self) -> None:
        if self._syncing_thread == threading.get_ident():  # the field shows a duration set elsewhere
            return
        speed = float(self.gui_speed.value)
        wanted = float(self.gui_duration.value) / speed
        lo, hi = self.bridge.duration_range()
        duration = min(max(wanted, lo), hi)  # else the loop would run a movement the planner refuses to draw
        with self._lock:  # kept for the plans
            self._speed, self._duration = speed, duration
            self._timing_applied_at = time.monotonic()
        self._call(self.bridge.set_duration, duration)  # within the loop's range too: refused only without a loop
        if duration != wanted:
            self._notify(f"duration {wanted:g} s (duration / speed) is outside [{lo:g}, {hi:g}] s: "
                         f"using {duration:g} s")
        self._plan_wake.set()

    def _obstacle_spec(self, position: NDArray[np.float64]) -> dict[str, Any]:
        shape = str(self.gui_shape.value)
        spec: dict[str, Any] = {"kind": shape, "position": np.asarray(position, float).tolist()}
        if shape == "sphere":
            spec["radius"] = float(self.gui_radius.value)
        elif shape == "box":
            spec["size"] = [float(v) for v in self.gui_size.value]
        else:
            spec.update(radius=float(self.gui_radius.value), height=float(self.gui_height.value))
        return spec

    def add_obstacle_from_gui(self) -> str | None:
        """The "Add obstacle" button: the GUI's shape and size, on the straight line start -> goal."""
        with self._lock:
            start, goal = self._start.copy(), self._goal.copy()
        _, current = self.bridge.obstacles()  # the tracker's, not the nodes drawn so far (they may lag)
        taken = [o.center for o in current.values()]
        # the first free slot: along the segment (never on start or goal), each round of slots 6 cm higher
        for k in itertools.count():
            frac = _NEW_OBSTACLE_SLOTS[k % len(_NEW_OBSTACLE_SLOTS)]
            spot = start + frac * (goal - start) + np.array([0.0, 0.0, 0.06 * (k // len(_NEW_OBSTACLE_SLOTS))])
            if all(np.linalg.norm(spot - c) > 0.03 for c in taken):
                break
        key = self._call(self.bridge.add_obstacle, self._obstacle_spec(spot))
        if key is not None:
            self._sync_obstacles()
            self.gui_selected.value = key
            self._plan_wake.set()
        return key

    def _reshape_selected(self) -> None:
        key = str(self.gui_selected.value)
        node = self._obstacles.get(key)
        if node is None:
            return
        spec = self._obstacle_spec(np.asarray(node.gizmo.position, float))
        spec["wxyz"] = list(map(float, node.gizmo.wxyz))
        self._call(self.bridge.replace_obstacle, key, spec)
        self._sync_obstacles()
        self._plan_wake.set()

    def _remove_selected(self) -> None:
        key = str(self.gui_selected.value)
        if key in self._obstacles:
            self._call(self.bridge.remove_obstacle, key)
            self._sync_obstacles()
            self._plan_wake.set()

    def _refresh_obstacle_list(self) -> None:
        keys = tuple(sorted(self._obstacles)) or ("(none)",)
        if tuple(self.gui_selected.options) != keys:
            current = self.gui_selected.value
            self.gui_selected.options = keys
            if current in keys:
                self.gui_selected.value = current

    def _on_model_changed(self) -> None:
        if self._stop.is_set():  # the registry keeps its listeners after the scene stopped
            return
        self._refresh_models(force=True)
        self._plan_wake.set()

    def _refresh_models(self, force: bool = False) -> None:
        records = self.bridge.models()
        active = self.bridge.active_model_id()
        sig = (tuple(r.id for r in records), active)
        if sig == self._models_sig and not force:
            return
        self._models_sig = sig
        labels = {r.id: f"{r.id}: {r.name} ({r.kind})" for r in records}
        options = tuple(labels.values()) or ("(none)",)
        self.gui_model.options = options
        self.gui_model.value = labels.get(active, options[0]) if active is not None else options[0]

    def start_training(self) -> int | None:
        """The "Start training" button: a job in ``services.training`` (listed by ``GET /api/v1/jobs``)."""
        shape = str(self.gui_train_shape.value)
        baseline = [b.strip() for b in str(self.gui_train_baseline.value).split(",") if b.strip()]
        job = self._call(self.bridge.submit_training, algorithm=str(self.gui_algorithm.value),
                         max_epochs=int(self.gui_epochs.value), activate=str(self.gui_activate.value),
                         preprocess=bool(self.gui_preprocess.value), name="scene-retrain",
                         shapes=None if shape == "all" else [shape], baseline_settings=baseline or None)
        if job is None:
            return None
        self._job_id = job.id
        self.gui_job.content = f"job {job.id}: {job.status}"
        self.gui_progress.value = 0.0
        return job.id

    def _refresh_job(self) -> None:
        if self._job_id is None:
            return
        job = self._call(self.bridge.job, self._job_id)
        if job is None:
            return
        self.gui_progress.value = float(100.0 * (job.progress or 0.0))
        extra = f" (model {job.model_id})" if getattr(job, "model_id", None) else ""
        err = f": {job.error}" if getattr(job, "error", None) else ""
        self.gui_job.content = f"job {job.id}: **{job.status}** {100 * (job.progress or 0):.0f}%{extra}{err}"

    def _on_upload(self, file: Any) -> None:
        setting = str(self.gui_setting.value).strip() or None
        try:
            records = self.bridge.upload(file.name or "upload", bytes(file.content), setting=setting)
        except Exception as exc:  # noqa: BLE001 - shown beside the button (the message area may be out of view)
            log.info("scene upload refused: %s", exc)
            self.gui_upload_info.content = f"**not stored**: {exc}"
            self._notify(f"upload: {exc}")
            return
        self.gui_upload_info.content = "stored: " + ", ".join(f"#{r.id} {r.name} ({r.shape})" for r in records)

    # ------------------------------------------------------------ teleop

    def set_teleop(self, enabled: bool) -> None:
        """Teleop mode on: the loop pauses and the arm follows the yellow target through IK."""
        if enabled and self._teleop is None:
            snap = self.bridge.snapshot()
            if snap is None:
                self._notify("teleop needs the simulation loop")
                return
            self._call(self.bridge.pause)
            session = TeleopSession(self.bridge.robot(), snap.q)
            self._teleop = session
            self.bridge.hold_runs("the scene's teleop mode drives the arm: switch it off to run a movement")
            self.target_gizmo.position = tuple(session.ee_position)
            self.target_gizmo.visible = True
        elif not enabled and self._teleop is not None:
            session, self._teleop = self._teleop, None
            session.close()
            self.target_gizmo.visible = False
            self.gui_record.label = "Start recording"  # the session and its recording are gone
            self.gui_teleop_info.content = ""
            if session.n_samples:
                self._notify(f"teleop off: the unsaved recording of {session.n_samples} samples was discarded")
            self.bridge.hold_runs(None)
            self._call(self.bridge.reset)
        if self.gui_teleop.value != enabled:
            self.gui_teleop.value = enabled

    def _toggle_recording(self) -> None:
        session = self._teleop
        if session is None:
            self._notify("switch teleop mode on first")
            return
        if session.recording:
            session.stop_recording()
            self.gui_record.label = "Start recording"
        else:
            # the obstacles the motion is made among (the tracker's version: any change, even one put
            # back, counts): a demonstration is stored with these only
            self._recorded_obstacles = self.bridge.obstacles()[0]
            session.start_recording()
            self.gui_record.label = "Stop recording"

    def save_teleop_demo(self) -> Any:
        """Store the recorded teleop motion as a Demonstration (source "teleop") with the obstacles present."""
        session = self._teleop
        if session is None:
            self._notify("nothing to save: teleop mode is off")
            return None
        session.stop_recording()
        self.gui_record.label = "Start recording"
        version, obstacles = self.bridge.obstacles()
        before = self._recorded_obstacles
        if session.n_samples and before is not None and before != version:
            # stored with today's obstacles, the motion would be a demonstration among ones it never met
            self._notify("not saved: the obstacles changed since the recording started; record again among "
                         "the obstacles as they are")
            return None
        try:
            demo = session.demonstration(list(obstacles.values()), name=f"teleop-{time.strftime('%Y%m%d-%H%M%S')}")
        except ValueError as exc:
            self._notify(str(exc))
            return None
        record = self._call(self.bridge.store_demo, demo)
        if record is not None:
            session.clear_recording()  # saved once: a second click has nothing new to store
            # in the message area, which stays: the teleop line is rewritten at every frame
            self._notify(f"stored demonstration #{record.id} ({record.n_samples} samples)")
        return record

    # ============================================================ background threads

    def _update_loop(self) -> None:
        period = 1.0 / self.update_hz
        next_t = time.monotonic()
        k = 0
        while not self._stop.is_set():
            t = time.perf_counter()
            try:
                self._update_once(k)
            except Exception as exc:  # keep the scene alive; shown in the GUI
                log.exception("scene update failed")
                self.stats.last_error = str(exc)
            self.stats.frames += 1
            self.stats.frame_times.append(time.perf_counter() - t)
            k += 1
            next_t += period
            delay = next_t - time.monotonic()
            if delay <= 0:
                next_t = time.monotonic()
                delay = 0.0
            self._stop.wait(delay)

    def _update_once(self, k: int) -> None:
        snap = self.bridge.snapshot()
        self._sync_obstacles()
        if snap is not None:
            loop = self.bridge.loop
            if loop is not self._loop_ref:  # a new loop (model swap): re-apply the GUI's switches
                self._loop_ref = loop  # (its duration the service keeps itself, REST's changes included)
                self._call(self.bridge.apply_to_loop)
            session = self._teleop
            if session is not None:
                q = session.q
                self.ee_marker.position = tuple(session.ee_position)
                self.gui_teleop_info.content = (f"recording: {session.n_samples} samples" if session.recording
                                                else "teleop: drag the target")
            else:
                q = snap.q
                self.ee_marker.position = tuple(map(float, snap.ee_position))
            self._set_joints(q)
            self._draw_trail(snap)
            self._draw_warning(snap)
            self._sync_endpoints(snap)
            if k % max(1, int(self.update_hz / PLOT_HZ)) == 0:
                self._sample_plots(snap)
            if k % max(1, int(self.update_hz / 3)) == 0:
                self._draw_plots(snap)
        if k % int(self.update_hz) == 0:
            self._refresh_models()
            self._sync_switches()
            self._expire_message()
            if snap is not None:
                self._sync_duration(float(snap.duration))
        if k % max(1, int(self.update_hz / 2)) == 0:
            self._refresh_job()

    def _sync_duration(self, duration: float) -> None:
        """Show a duration set elsewhere (REST) in the GUI, whose field reads T x speed, and plan with it:
        the scene had kept its own, drawn the path for it and re-applied it over REST's."""
        with self._lock:  # the field too, so a user's edit in between cannot be shown over or lost
            if self._duration is not None and abs(duration - self._duration) <= 1e-6:
                return
            if time.monotonic() - self._timing_applied_at < 1.5:  # the GUI's own change, on its way to the loop
                return
            self._duration = duration
            self._syncing_thread = threading.get_ident()  # its own callback, run at once: not an edit
            try:
                self.gui_duration.value = round(duration * float(self.gui_speed.value), 3)
            finally:
                self._syncing_thread = None
        self._plan_wake.set()

    def _sync_switches(self) -> None:
        """Show switches changed elsewhere (REST) in the GUI."""
        enabled, flags = self.bridge.coupling_settings()
        if self.gui_coupling.value != enabled:
            self.gui_coupling.value = enabled
        for k, cb in self.gui_post.items():
            if cb.value != flags[k]:
                cb.value = flags[k]
        if self.gui_combine.value != flags[COMBINE]:
            self.gui_combine.value = flags[COMBINE]

    def _draw_trail(self, snap: Any) -> None:
        trail = np.asarray(snap.trail, float)
        sig = (trail.shape[0], tuple(trail[-1]) if trail.shape[0] else ())
        if sig == self._trail_sig:
            return
        self._trail_sig = sig
        if trail.shape[0] > 600:
            trail = trail[np.linspace(0, trail.shape[0] - 1, 600).astype(int)]
        self.trail.points = _segments(trail)

    def _draw_warning(self, snap: Any) -> None:
        clear = [c for c in (snap.ee_clearance, snap.arm_clearance) if np.isfinite(c)]
        c = min(clear) if clear else float("inf")
        if c < WARN_CLEARANCE_M:
            self.warn_marker.position = tuple(map(float, snap.ee_position))
            text = "COLLISION" if c <= 0 else f"too close: {100 * c:.1f} cm"
            if snap.arm_clearance_link and snap.arm_clearance <= snap.ee_clearance:
                text += f" ({snap.arm_clearance_link})"
            self.warn_label.text = text
            self.warn_marker.visible = self.warn_label.visible = True
        elif self.warn_marker.visible:
            self.warn_marker.visible = self.warn_label.visible = False

    def _sync_endpoints(self, snap: Any) -> None:
        with self._lock:
            dragging = set(self._dragging_endpoint)
            changed = False
            for which, gizmo in (("start", self.start_gizmo), ("goal", self.goal_gizmo)):
                if which in dragging:
                    continue
                p = np.asarray(snap.start if which == "start" else snap.goal, float)
                mine = self._start if which == "start" else self._goal
                if not np.allclose(p, mine, atol=1e-6):
                    if which == "start":
                        self._start = p
                    else:
                        self._goal = p
                    gizmo.position = tuple(p)
                    changed = True
        if changed:
            self._plan_wake.set()

    def _sample_plots(self, snap: Any) -> None:
        clear = min(snap.ee_clearance, snap.arm_clearance)
        self._plots["t"].append(time.monotonic() - self._t0)
        self._plots["clearance"].append(float(clear) if np.isfinite(clear) else np.nan)
        self._plots["coupling"].append(float(np.linalg.norm(snap.coupling)))
        p99 = snap.ticks.p99_s
        self._plots["tick_ms"].append(1e3 * float(p99) if np.isfinite(p99) else np.nan)

    def _draw_plots(self, snap: Any) -> None:
        t = np.array(self._plots["t"])
        if t.size < 2:
            return
        self.plot_clearance.data = (t, np.array(self._plots["clearance"]))
        self.plot_coupling.data = (t, np.array(self._plots["coupling"]))
        self.plot_tick.data = (t, np.array(self._plots["tick_ms"]))
        ct = float(np.linalg.norm(snap.coupling))
        self.gui_readout.content = (
            f"clearance {100 * min(snap.ee_clearance, snap.arm_clearance):.1f} cm · |C_t| {ct:.2f} · "
            f"tick p99 {1e3 * snap.ticks.p99_s:.2f} ms · misses {snap.ticks.misses} · hits "
            f"{snap.movement.arm_hits}")
        self.gui_status.content = (f"status: **{snap.status.value}** · t = {snap.dmp_time:.2f} / "
                                   f"{snap.duration:.2f} s" + (f" · {snap.reason}" if snap.reason else ""))

    # ------------------------------------------------------------ planner

    def _plan_request(self) -> tuple[tuple[Any, ...], dict[str, Any]]:
        version, obstacles = self.bridge.obstacles()
        enabled, flags = self.bridge.coupling_settings()
        with self._lock:
            start, goal, duration = self._start.copy(), self._goal.copy(), self._duration
        sig = (version, tuple(start.round(6)), tuple(goal.round(6)), duration, enabled, tuple(sorted(flags.items())),
               self.bridge.active_model_id())
        return sig, {"version": version, "start": start, "goal": goal, "duration": duration, "coupled": enabled,
                     "obstacles": [o.to_dict() for o in obstacles.values()]}

    def _plan_loop(self) -> None:
        last_sig: tuple[Any, ...] | None = None
        last_t = 0.0
        while not self._stop.is_set():
            self._plan_wake.wait(PLAN_POLL_S)
            self._plan_wake.clear()
            if self._stop.is_set():
                return
            sig, req = self._plan_request()
            if sig == last_sig:
                continue
            wait = PLAN_MIN_INTERVAL_S - (time.monotonic() - last_t)
            if wait > 0:
                self._stop.wait(wait)
                sig, req = self._plan_request()  # the newest scene wins
            last_t = time.monotonic()
            if sig[-1] is None or np.linalg.norm(req["goal"] - req["start"]) < 1e-3:
                last_sig = sig  # nothing to plan: no drawing of a movement that is no longer asked for
                empty = _segments(np.zeros((0, 3)))
                self.predicted.points = self.baseline.points = self.arrows.points = empty
                continue
            try:
                self._plan_and_draw(sig, req)
                last_sig = sig
            except Exception as exc:  # a bad scene: keep the last drawing, say why
                self.stats.plan_errors += 1
                self.stats.last_error = str(exc)
                self.gui_plan_info.content = f"plan failed: {exc}"
                last_sig = sig

    def _plan_and_draw(self, sig: tuple[Any, ...], req: dict[str, Any]) -> None:
        t0 = time.perf_counter()
        entry = self.bridge.plan(req["start"], req["goal"], req["obstacles"], req["duration"])
        plan_s = time.perf_counter() - t0
        coupled = np.asarray(entry["coupled"]["positions"], float)
        uncoupled = np.asarray(entry["uncoupled"]["positions"], float) if entry["uncoupled"] else None
        metrics = entry["coupled"]["metrics"]
        if not req["coupled"] and uncoupled is not None:  # coupling off: the arm would follow the baseline
            coupled, metrics = uncoupled, entry["uncoupled"]["metrics"]
        self.predicted.points = _segments(coupled)
        self.baseline.points = _segments(uncoupled if uncoupled is not None else np.zeros((0, 3)))
        if req["coupled"] and req["obstacles"]:
            rot = np.asarray(entry["frame"]["rotation"], float)
            ct_world = np.asarray(entry["coupling"], float) @ rot.T
            idx = np.arange(0, coupled.shape[0], ARROW_EVERY)
            tips = coupled[idx] + ARROW_M_PER_UNIT * ct_world[idx]
            self.arrows.points = np.stack([coupled[idx], tips], axis=1).astype(np.float32)
        else:
            self.arrows.points = _segments(np.zeros((0, 3)))
        clearance = metrics.get("min_clearance")
        gated = sum(bool(o.get("far_gated")) for o in metrics.get("obstacles", []))
        self.gui_plan_info.content = (
            f"model {entry['model']['name']} · predicted min clearance "
            + ("-" if clearance is None else f"{100 * clearance:.1f} cm") + f" · plan {1e3 * plan_s:.0f} ms"
            + (f" · {gated} obstacle(s) beyond the model's range: not avoided" if gated else ""))
        record = PlanRecord(req["version"], sig, time.perf_counter(), plan_s, coupled, uncoupled, clearance)
        self._last_plan = record
        self.stats.plans += 1
        for fn in list(self._plan_listeners):
            fn(record)

    @property
    def last_plan(self) -> PlanRecord | None:
        """The prediction drawn last."""
        return self._last_plan

    def wait_for_plan(self, predicate: Callable[[PlanRecord], bool], timeout: float = 10.0) -> PlanRecord | None:
        """Block until a drawn prediction satisfies ``predicate`` (for tests and the benchmark)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            rec = self._last_plan
            if rec is not None and predicate(rec):
                return rec
            time.sleep(0.001)
        return None


# ================================================================ entry point


@dataclass
class SceneHandle:
    """A running scene: ``url`` to open, ``stop()`` to end it (frees its port / server process)."""

    url: str
    viewer: str
    scene: Any

    def stop(self) -> None:
        self.scene.stop()

    close = stop


def _viewer_choice(settings: Any) -> str:
    choice = getattr(settings, "scene_viewer", None) or os.environ.get("RDMP_SCENE_VIEWER") or "viser"
    choice = str(choice).strip().lower()
    if choice not in ("viser", "meshcat"):
        raise ValueError(f"scene viewer must be 'viser' or 'meshcat', got {choice!r}")
    return choice


def start_scene(services: Services, settings: Settings | Any) -> SceneHandle:
    """Start the browser view bound to ``services`` and return its handle.

    Args:
        services: the server's ``Services`` (the same object the REST routes use).
        settings: the server's ``Settings``: ``host``, ``scene_port`` (default 8080) and the viewer
            (``scene_viewer`` if the settings have it, else ``RDMP_SCENE_VIEWER``; ``"viser"`` or
            ``"meshcat"``).
    """
    viewer = _viewer_choice(settings)
    host = str(getattr(settings, "host", "127.0.0.1"))
    port = int(getattr(settings, "scene_port", 8080))
    if viewer == "meshcat":
        from .meshcat_view import MeshcatView

        view = MeshcatView(services, host=host)
        handle = SceneHandle(view.url, "meshcat", view)
    else:
        scene = ReactiveScene(services, host=host, port=port)
        handle = SceneHandle(scene.url, "viser", scene)
    print(f"[reactive-dmp] scene ({viewer}) on {handle.url}", flush=True)
    return handle
