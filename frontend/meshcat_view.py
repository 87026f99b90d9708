"""A meshcat view of the same control loop (a lighter alternative to the viser scene).

The view starts its own meshcat server process (:mod:`frontend._meshcat_server`: meshcat's bridge with
its page bound to the service's host, loopback by default), which serves its page offline. The arm is
drawn from the URDF's visual shapes (boxes, cylinders, spheres), each placed every frame at its link's
pose from pinocchio forward kinematics of the loop's joint angles; obstacles, the trail and the
goal are drawn too. ``stop()`` ends the meshcat server process by its own PID.

Read-only: there is no GUI here; drive the loop through the REST API.
"""

from __future__ import annotations

import atexit
import io
import logging
import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from reactive_dmp.frames import quat_wxyz_to_matrix

from ._bridge import SimBridge

if TYPE_CHECKING:
    from server.services import Services

log = logging.getLogger(__name__)

UPDATE_HZ = 30.0


#: seconds the meshcat server may take to print its URLs
SERVER_START_TIMEOUT_S = 30.0


def _start_server(host: str) -> tuple[subprocess.Popen[bytes], str, str]:
    """Start :mod:`frontend._meshcat_server` on ``host``; returns the process, its ZeroMQ and web URLs."""
    root = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)}
    proc = subprocess.Popen([sys.executable, "-u", "-m", "frontend._meshcat_server", "--host", host],
                            stdout=subprocess.PIPE, env=env, start_new_session=True)
    lines: queue.Queue[str] = queue.Queue()

    def read() -> None:  # all it prints, to the end: a full pipe would block it
        assert proc.stdout is not None
        for raw in proc.stdout:
            lines.put(raw.decode("utf-8", "replace").strip())

    threading.Thread(target=read, name="rdmp-meshcat-out", daemon=True).start()
    urls: dict[str, str] = {}
    deadline = time.monotonic() + SERVER_START_TIMEOUT_S
    try:
        while len(urls) < 2:
            left = deadline - time.monotonic()
            if left <= 0 or proc.poll() is not None:
                raise RuntimeError(f"the meshcat server did not start on {host} "
                                   f"({'it exited' if proc.poll() is not None else 'no URL in time'})")
            try:
                key, _, value = lines.get(timeout=min(left, 0.5)).partition("=")
            except queue.Empty:
                continue
            if key in ("zmq_url", "web_url"):
                urls[key] = value
    except BaseException:
        _end(proc)
        raise
    return proc, urls["zmq_url"], urls["web_url"]


def _end(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(5.0)
        except Exception:  # noqa: BLE001 - last resort
            proc.kill()
            proc.wait(5.0)


def _pose(position: Any, wxyz: Any) -> NDArray[np.float64]:
    m = np.eye(4)
    m[:3, :3] = quat_wxyz_to_matrix(np.asarray(wxyz, float))
    m[:3, 3] = np.asarray(position, float)
    return m


class MeshcatView:
    """Draws the loop's arm and obstacles in meshcat at ``UPDATE_HZ`` (start it with ``start_scene``)."""

    def __init__(self, services: Services, *, update_hz: float = UPDATE_HZ, host: str = "127.0.0.1") -> None:
        import meshcat

        self.bridge = SimBridge(services)
        self.update_hz = float(update_hz)
        self.server_proc, zmq_url, web_url = _start_server(host)
        # ended with the service as well (its own session: Ctrl-C in the terminal does not reach it)
        atexit.register(_end, self.server_proc)
        try:
            self.vis = meshcat.Visualizer(zmq_url=zmq_url)
            self.url: str = web_url
            self._stop = threading.Event()
            self._links = self._build_arm()
            self._obstacles: dict[str, tuple[Any, ...]] = {}
            import meshcat.geometry as g

            self.vis["goal"].set_object(g.Sphere(0.015), g.MeshLambertMaterial(color=0x285ADC))
            self.frames = 0
            self._thread = threading.Thread(target=self._run, name="rdmp-meshcat", daemon=True)
            self._thread.start()
        except BaseException:
            _end(self.server_proc)
            raise

    @property
    def server_pid(self) -> int:
        return self.server_proc.pid

    def stop(self) -> None:
        """Stop updating and end the meshcat server process (by its PID)."""
        self._stop.set()
        self._thread.join(5.0)
        _end(self.server_proc)

    # --- drawing -----------------------------------------------------------------------------------

    def _build_arm(self) -> list[tuple[str, int, NDArray[np.float64]]]:
        """One meshcat object per URDF visual; returns (path, pinocchio frame id, link-from-visual)."""
        import meshcat.geometry as g
        import yourdfpy

        robot = self.bridge.robot()
        self._model = robot.model
        self._data = robot.model.createData()
        urdf = yourdfpy.URDF.load(io.StringIO(robot.urdf or ""), build_scene_graph=False, load_meshes=False)
        links = []
        for link in urdf.robot.links:
            if not self._model.existFrame(link.name):
                continue
            fid = self._model.getFrameId(link.name)
            for i, visual in enumerate(link.visuals):
                geom = visual.geometry
                if geom.box is not None:
                    shape: Any = g.Box(list(geom.box.size))
                    fix = np.eye(4)
                elif geom.cylinder is not None:
                    shape = g.Cylinder(float(geom.cylinder.length), float(geom.cylinder.radius))
                    fix = np.eye(4)  # meshcat cylinders lie along y; URDF ones along z
                    fix[:3, :3] = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
                elif geom.sphere is not None:
                    shape, fix = g.Sphere(float(geom.sphere.radius)), np.eye(4)
                else:
                    continue
                rgba = (0.8, 0.8, 0.85, 1.0)
                if visual.material is not None and visual.material.color is not None:
                    rgba = tuple(visual.material.color.rgba)
                color = int(rgba[0] * 255) << 16 | int(rgba[1] * 255) << 8 | int(rgba[2] * 255)
                path = f"robot/{link.name}/{i}"
                self.vis[path].set_object(shape, g.MeshLambertMaterial(color=color))
                origin = np.eye(4) if visual.origin is None else np.asarray(visual.origin, float)
                links.append((path, fid, origin @ fix))
        return links

    def _draw_arm(self, q: NDArray[np.float64]) -> None:
        import pinocchio as pin

        pin.framesForwardKinematics(self._model, self._data, np.asarray(q, float))
        for path, fid, local in self._links:
            self.vis[path].set_transform(self._data.oMf[fid].homogeneous @ local)

    def _draw_obstacles(self) -> None:
        import meshcat.geometry as g

        _, current = self.bridge.obstacles()
        for key in [k for k in self._obstacles if k not in current]:
            self.vis[f"obstacles/{key}"].delete()
            del self._obstacles[key]
        for key, obstacle in current.items():
            d = obstacle.to_dict()
            sig = tuple(sorted((k, str(v)) for k, v in d.items()))
            if self._obstacles.get(key) == sig:
                continue
            node = self.vis[f"obstacles/{key}"]
            mat = g.MeshLambertMaterial(color=0xC84632, opacity=0.8)
            fix = np.eye(4)
            if d["kind"] == "sphere":
                node.set_object(g.Sphere(float(d["radius"])), mat)
            elif d["kind"] in ("box", "cube"):
                node.set_object(g.Box(list(d["size"])), mat)
            elif d["kind"] == "cylinder":
                node.set_object(g.Cylinder(float(d["height"]), float(d["radius"])), mat)
                fix[:3, :3] = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
            else:
                pts = obstacle.points().T.astype(np.float32)
                node.set_object(g.PointCloud(pts, size=0.01))
                self._obstacles[key] = sig
                continue
            node.set_transform(_pose(d["position"], d.get("wxyz", (1, 0, 0, 0))) @ fix)
            self._obstacles[key] = sig

    def _run(self) -> None:
        import meshcat.geometry as g

        period = 1.0 / self.update_hz
        trail_n = -1
        while not self._stop.is_set():
            t = time.monotonic()
            try:
                snap = self.bridge.snapshot()
                if snap is not None:
                    self._draw_arm(snap.q)
                    trail = np.asarray(snap.trail, float)
                    if trail.shape[0] >= 2 and trail.shape[0] != trail_n:
                        trail_n = trail.shape[0]
                        self.vis["trail"].set_object(g.Line(g.PointsGeometry(trail.T.astype(np.float32)),
                                                            g.LineBasicMaterial(color=0xFA8C00)))
                    self.vis["goal"].set_transform(_pose(snap.goal, (1, 0, 0, 0)))
                self._draw_obstacles()
                self.frames += 1
            except Exception:  # keep drawing
                log.exception("meshcat update failed")
            self._stop.wait(max(0.0, period - (time.monotonic() - t)))
