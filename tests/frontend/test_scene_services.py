"""The scene and the meshcat view bound to in-process services (no browser)."""

from __future__ import annotations

import socket
import time
import urllib.request
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from tests.browser.conftest import wait_until
from tests.server.conftest import TOKEN, free_port

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def services(tmp_path_factory: pytest.TempPathFactory, authors_primitive: Any, authors_network: Any) -> Iterator[Any]:
    from reactive_dmp.artifacts import ModelArtifact
    from server.services import build_services
    from server.settings import Settings

    root = tmp_path_factory.mktemp("scene-unit")
    art = ModelArtifact.from_model("authors", authors_network, authors_primitive)
    art.save(root / "model.json")
    settings = Settings(data_dir=root / "data", token=TOKEN, default_model_path=root / "model.json",
                        scene_port=free_port())
    svc = build_services(settings)
    svc.start()
    yield svc
    svc.close()


@pytest.fixture(scope="module")
def scene(services: Any) -> Iterator[Any]:
    from frontend import start_scene

    handle = start_scene(services, services.settings)
    yield handle.scene
    handle.stop()


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def test_stop_frees_the_port(services: Any) -> None:
    from frontend import start_scene

    settings = services.settings.model_copy(update={"scene_port": free_port()})
    handle = start_scene(services, settings)
    port = handle.scene.server.get_port()
    assert handle.url.endswith(f":{port}") and not _port_free(port)
    handle.stop()
    wait_until(lambda: _port_free(port), timeout=10)


def test_model_selector_activates_for_the_api_too(services: Any, scene: Any) -> None:
    first = services.models.active().id
    rec = services.models.register(services.models.artifact(first), origin="test:copy")
    wait_until(lambda: any(o.startswith(f"{rec.id}:") for o in scene.gui_model.options), timeout=5)
    scene.gui_model.value = next(o for o in scene.gui_model.options if o.startswith(f"{rec.id}:"))
    assert services.models.active().id == rec.id
    wait_until(lambda: services.simulation.summary()["model_id"] == rec.id, timeout=10)
    scene.gui_model.value = next(o for o in scene.gui_model.options if o.startswith(f"{first}:"))
    assert services.models.active().id == first


def test_coupling_switches_reach_the_loop(services: Any, scene: Any) -> None:
    from reactive_dmp.coupling import NoCoupling

    wait_until(lambda: scene.bridge.loop is scene._loop_ref, timeout=5)
    scene.gui_coupling.value = False
    assert type(services.simulation.loop.model) is NoCoupling
    scene.gui_post["zero_x"].value = False
    assert services.simulation.loop.post.zero_x is False
    scene.gui_coupling.value = True
    scene.gui_post["zero_x"].value = True
    assert type(services.simulation.loop.model) is not NoCoupling
    assert services.simulation.loop.post.zero_x is True
    scene.gui_post["far_gate"].value = False  # the project's own guard switches like the paper's steps
    assert services.simulation.loop.post.far_gate is False
    scene.gui_post["far_gate"].value = True
    assert services.simulation.loop.post.far_gate is True


def test_the_several_obstacles_rule_reaches_the_loop_and_the_plans_and_follows_rest(services: Any,
                                                                                  scene: Any) -> None:
    """The "Several obstacles" choice sets ``combine_obstacles`` for the loop and the scene's plans; a
    change made through the service (REST's PUT /sim/coupling) shows in the dropdown."""

    wait_until(lambda: scene.bridge.loop is scene._loop_ref, timeout=5)
    assert scene.gui_combine.value == "sum" and services.simulation.loop.post.combine_obstacles == "sum"
    start, goal = np.array([-0.725, 2.0015, 0.9435]), np.array([-0.0622, 2.0383, 0.9402])
    chain = [{"kind": "sphere", "position": ((start + goal) / 2 + [dx, 0.0, 0.06]).tolist(), "radius": 0.05}
             for dx in (-0.09, 0.0, 0.09)]
    scene.gui_post["return_past_obstacle"].value = False  # the pull would bring the summed plan back too
    summed = scene.bridge.plan(start, goal, chain, None)["coupled"]["metrics"]["goal_distance"]
    scene.gui_combine.value = "strongest"
    try:
        assert services.simulation.loop.post.combine_obstacles == "strongest"
        strongest = scene.bridge.plan(start, goal, chain, None)["coupled"]["metrics"]["goal_distance"]
        assert strongest + 0.02 < summed, (strongest, summed)  # the plans use it too
        services.simulation.set_coupling(post_processing={"combine_obstacles": "sum"})
        scene._sync_switches()
        assert scene.gui_combine.value == "sum"
        with pytest.raises(ValueError, match="combine_obstacles must be one of"):
            scene.bridge.set_coupling(combine_obstacles="max")
        assert services.simulation.loop.post.combine_obstacles == "sum"
    finally:
        services.simulation.set_coupling(post_processing={"combine_obstacles": "sum"})
        scene.gui_post["return_past_obstacle"].value = True


def test_teleop_records_a_demonstration_with_the_obstacles(services: Any, scene: Any) -> None:
    key, _ = services.simulation.add_obstacle({"kind": "sphere", "position": [-0.4, 2.1, 1.05], "radius": 0.04})
    try:
        scene.gui_teleop.value = True
        session = scene._teleop
        assert session is not None and scene.target_gizmo.visible
        start = session.ee_position
        scene._toggle_recording()
        for k in range(1, 31):  # a 0.3 m reach along x over ~1.5 s, with a bump
            s = k / 30
            session.set_target(start + np.array([0.3 * s, 0.0, 0.05 * np.sin(np.pi * s)]))
            time.sleep(0.05)
        time.sleep(0.4)
        n0 = services.demonstrations.count()
        record = scene.save_teleop_demo()
        assert record is not None, scene.gui_message.content
        assert services.demonstrations.count() == n0 + 1
        assert record.source == "teleop" and record.shape == "sphere" and record.n_samples > 50
        _, demo = services.demonstrations.get(record.id)
        assert np.linalg.norm(demo.positions[-1] - demo.positions[0]) > 0.2
        assert f"stored demonstration #{record.id}" in scene.gui_message.content  # stays, unlike the teleop line
        assert scene.save_teleop_demo() is None  # saved once: the second click stores no copy
        assert services.demonstrations.count() == n0 + 1 and "nothing recorded" in scene.gui_message.content
        scene.run_movement()  # Run while teleop drives the arm: refused, the loop stays paused
        assert "teleop mode off" in scene.gui_message.content
        assert services.simulation.summary()["status"] != "running"
        from server.services.errors import Conflict

        with pytest.raises(Conflict, match="teleop"):  # and so is a run from REST or the WebSocket
            services.simulation.run()
        # the obstacles moved during a recording: not stored with obstacles the motion never met
        scene._toggle_recording()
        for k in range(1, 21):
            session.set_target(start + np.array([0.3 * k / 20, 0.0, 0.0]))
            time.sleep(0.05)
        services.simulation.update_obstacle(key, {"position": [-0.2, 2.3, 1.2]})
        assert scene.save_teleop_demo() is None
        assert "obstacles changed since the recording started" in scene.gui_message.content
        assert services.demonstrations.count() == n0 + 1
        scene._toggle_recording()  # recording when teleop goes off: the button must not keep saying "Stop"
        assert scene.gui_record.label == "Stop recording"
        time.sleep(0.2)
        scene.gui_teleop.value = False
        assert scene.gui_record.label == "Start recording"
        assert "unsaved recording" in scene.gui_message.content and scene.gui_teleop_info.content == ""
        services.simulation.run()  # teleop off: runs are taken again
        services.simulation.reset()
    finally:
        scene.gui_teleop.value = False
        services.simulation.remove_obstacle(key)
    assert scene._teleop is None


def test_the_scene_follows_a_duration_set_elsewhere(services: Any, scene: Any) -> None:
    """A duration set over REST shows in the GUI (duration x speed) and is planned with; a model swap
    keeps it (the scene had re-applied its own)."""
    before = services.simulation.loop.snapshot().duration
    try:
        services.simulation.set_duration(3.0)
        # the scene's thread sets its duration, then the field: wait for what the user sees (waiting for
        # the first alone read the field in between, once in a CI dry run)
        wait_until(lambda: scene._duration == 3.0
                   and abs(scene.gui_duration.value - 3.0 * float(scene.gui_speed.value)) <= 1e-3, timeout=5)
        assert scene.gui_duration.value == pytest.approx(3.0 * float(scene.gui_speed.value), abs=1e-3)
        assert services.simulation.loop.snapshot().duration == 3.0  # the field's echo changed nothing
    finally:
        services.simulation.set_duration(before)


def test_a_refused_upload_says_so_beside_the_button(scene: Any) -> None:
    class File:
        name, content = "garbage.json", b"{not json"

    scene._on_upload(File())
    assert scene.gui_upload_info.content.startswith("**not stored**") and "garbage.json" in \
        scene.gui_upload_info.content


def test_meshcat_view_draws_and_ends_its_server(services: Any) -> None:
    from frontend.meshcat_view import MeshcatView

    view = MeshcatView(services)
    try:
        assert view.url.startswith("http://127.0.0.1:")
        assert view.server_pid > 0
        wait_until(lambda: view.frames > 3, timeout=20)
        # the page is served on loopback only (meshcat's own server listens on every interface)
        port = int(view.url.split(":")[2].split("/")[0])
        assert _listening_addresses(port) == {"127.0.0.1"}
        page = urllib.request.urlopen(view.url, timeout=10)
        assert page.status == 200
    finally:
        view.stop()
    assert view.server_proc.poll() is not None, "the meshcat server process is still running"
    # bound to another address (any of 127/8 is loopback here): served there, and its URL names it
    other = MeshcatView(services, host="127.0.0.2")
    try:
        assert other.url.startswith("http://127.0.0.2:"), other.url
        port = int(other.url.split(":")[2].split("/")[0])
        assert _listening_addresses(port) == {"127.0.0.2"}
        assert urllib.request.urlopen(other.url, timeout=10).status == 200
    finally:
        other.stop()


def _listening_addresses(port: int) -> set[str]:
    """The local addresses of the sockets listening on TCP ``port`` (Linux /proc/net)."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as fh:
            for line in fh.readlines()[1:]:
                local, state = line.split()[1], line.split()[3]
                addr, _, hexport = local.partition(":")
                if state != "0A" or int(hexport, 16) != port:
                    continue
                if len(addr) == 8:
                    found.add(socket.inet_ntop(socket.AF_INET, bytes.fromhex(addr)[::-1]))
                else:  # IPv6: four little-endian 32-bit words
                    raw = b"".join(bytes.fromhex(addr[i:i + 8])[::-1] for i in range(0, 32, 8))
                    found.add(socket.inet_ntop(socket.AF_INET6, raw))
    return found


def test_viewer_choice(monkeypatch: pytest.MonkeyPatch) -> None:
    from frontend.scene import _viewer_choice

    class S:
        scene_viewer = None

    monkeypatch.delenv("RDMP_SCENE_VIEWER", raising=False)
    assert _viewer_choice(S()) == "viser"
    monkeypatch.setenv("RDMP_SCENE_VIEWER", "meshcat")
    assert _viewer_choice(S()) == "meshcat"
    S.scene_viewer = "bogus"
    with pytest.raises(ValueError, match="viser"):
        _viewer_choice(S())



def test_a_point_cloud_is_drawn_and_the_scene_keeps_updating(services: Any, scene: Any) -> None:
    """A cloud added over the API (the scene called its centroid property as a method, and every frame
    failed from then on), and a long duration clamped to what the planner draws."""
    cloud = (np.array([-0.4, 2.1, 1.05]) + np.random.default_rng(0).normal(size=(30, 3)) * 0.02).tolist()
    key, _ = services.simulation.add_obstacle({"kind": "points", "points": cloud})
    try:
        wait_until(lambda: key in scene.obstacle_node_names(), timeout=10)
        frames = scene.stats.frames
        wait_until(lambda: scene.stats.frames > frames + 5, timeout=10)
        assert scene.stats.last_error is None, scene.stats.last_error
    finally:
        services.simulation.remove_obstacle(key)
    scene.gui_speed.value = 0.5
    scene.gui_duration.value = 20.0  # 40 s at half speed: more than the planner's 20 s
    try:
        wait_until(lambda: scene._duration == 20.0, timeout=5, context=lambda: scene._duration)
        assert "using 20 s" in scene.gui_message.content
        wait_until(lambda: services.simulation.state(max_age_s=0.0)["duration"] == 20.0, timeout=5)
    finally:
        scene.gui_speed.value = 1.0
        scene.gui_duration.value = 1.6


def test_the_scene_says_when_the_far_gate_leaves_an_obstacle_unavoided(services: Any, scene: Any) -> None:
    key, _ = services.simulation.add_obstacle({"kind": "sphere", "position": [-0.39, 2.02, -0.06], "radius": 0.05})
    try:  # a metre below the path: beyond the authors' net's training range
        wait_until(lambda: "beyond the model's range" in scene.gui_plan_info.content, timeout=15,
                   context=lambda: scene.gui_plan_info.content)
    finally:
        services.simulation.remove_obstacle(key)
    wait_until(lambda: "beyond the model's range" not in scene.gui_plan_info.content, timeout=15,
               context=lambda: scene.gui_plan_info.content)


def test_a_cloud_keeps_its_drawing_when_moved_and_new_obstacles_do_not_coincide(services: Any, scene: Any) -> None:
    from frontend.scene import _geometry_key
    from reactive_dmp.obstacles import PointCloud

    g = np.stack(np.meshgrid(*[np.linspace(-0.05, 0.05, 5)] * 3), axis=-1).reshape(-1, 3)  # centroid coordinates hit
    key = _geometry_key(PointCloud(g))
    assert all(_geometry_key(PointCloud(g + shift)) == key for shift in np.random.default_rng(1).normal(size=(50, 3)))
    assert _geometry_key(PointCloud(g * 1.1)) != key  # another shape is redrawn
    added = [scene.add_obstacle_from_gui() for _ in range(6)]
    try:
        _, obstacles = scene.bridge.obstacles()
        centres = np.array([obstacles[k].center for k in added])
        gaps = np.linalg.norm(centres[:, None] - centres[None], axis=-1) + np.eye(6)
        assert gaps.min() > 0.02, gaps.min()
    finally:
        for k in added:
            services.simulation.remove_obstacle(k)


def test_a_retrain_from_the_scene_takes_its_filters(services: Any, scene: Any) -> None:
    """The Retrain folder's shape, baseline settings and preprocessing reach the job (it had taken every
    stored demonstration, and could not preprocess raw captures as its own errors advised)."""
    from reactive_dmp.demos.synthetic import generate_baseline, generate_setting

    services.demonstrations.store([*generate_baseline(seed=5, n_demos=2),
                                   *generate_setting("cube", 41, seed=5, n_demos=2)])
    scene.gui_train_shape.value = "cube"
    scene.gui_train_baseline.value = " baseline, other "
    scene.gui_preprocess.value = True
    try:
        job_id = scene.start_training()
        assert job_id is not None, scene.gui_message.content
        params = services.training.get(job_id).params
        assert params["shapes"] == ["cube"] and params["baseline_settings"] == ["baseline", "other"]
        assert params["preprocess"] is True
        services.training.cancel(job_id)
    finally:
        scene.gui_train_shape.value, scene.gui_train_baseline.value, scene.gui_preprocess.value = "all", "", False


def test_a_goal_on_the_start_clears_the_drawn_path(services: Any, scene: Any) -> None:
    """No movement to plan: the drawing of the last one goes (it had stayed, pointing at the old goal)."""
    wait_until(lambda: np.ptp(np.asarray(scene.predicted.points)) > 0.1, timeout=15)  # a path is drawn
    snap = services.simulation.loop.snapshot()
    saved = np.asarray(snap.goal, float)
    services.simulation.set_goal(np.asarray(snap.start, float))  # the scene follows the sim's goal
    try:
        wait_until(lambda: np.ptp(np.asarray(scene.predicted.points)) == 0.0, timeout=10)
        assert np.ptp(np.asarray(scene.baseline.points)) == 0.0
    finally:
        services.simulation.set_goal(saved)


def test_teleop_that_fails_to_start_holds_no_runs(services: Any, scene: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    import frontend.scene as scene_module

    def broken(*_a: Any, **_k: Any) -> Any:
        raise RuntimeError("no IK today")

    monkeypatch.setattr(scene_module, "TeleopSession", broken)
    with pytest.raises(RuntimeError, match="no IK today"):
        scene.set_teleop(True)
    assert scene._teleop is None
    services.simulation.run()  # not refused: no teleop drives the arm
    services.simulation.reset()


def test_one_scenes_hold_on_runs_is_not_lifted_by_another(services: Any) -> None:
    """Two scenes on one service: the second turning teleop off (releasing its hold) leaves the first
    one's hold in place; runs are taken again only when every hold is released."""
    from frontend._bridge import SimBridge
    from server.services.errors import Conflict

    first, second = SimBridge(services), SimBridge(services)
    first.hold_runs("the first scene's teleop mode drives the arm")
    second.hold_runs("the second scene's teleop mode drives the arm")
    try:
        second.hold_runs(None)
        with pytest.raises(Conflict, match="the first scene's teleop"):
            services.simulation.run()
        second.hold_runs(None)  # releasing twice changes nothing
        with pytest.raises(Conflict, match="the first scene's teleop"):
            services.simulation.run()
    finally:
        first.hold_runs(None)
        second.hold_runs(None)
    services.simulation.run()  # no hold left
    services.simulation.reset()


def test_a_recording_during_which_an_obstacle_moved_and_came_back_is_not_saved(services: Any, scene: Any) -> None:
    key, _ = services.simulation.add_obstacle({"kind": "sphere", "position": [-0.4, 2.1, 1.05], "radius": 0.04})
    try:
        scene.gui_teleop.value = True
        session = scene._teleop
        start = session.ee_position
        scene._toggle_recording()
        for k in range(1, 21):
            session.set_target(start + np.array([0.3 * k / 20, 0.0, 0.0]))
            time.sleep(0.05)
        services.simulation.update_obstacle(key, {"position": [-0.2, 2.3, 1.2]})
        services.simulation.update_obstacle(key, {"position": [-0.4, 2.1, 1.05]})  # back where it was
        assert scene.save_teleop_demo() is None
        assert "obstacles changed since the recording started" in scene.gui_message.content
    finally:
        scene.gui_teleop.value = False
        services.simulation.remove_obstacle(key)


def test_a_duration_the_planner_cannot_take_is_refused_by_the_simulation(services: Any) -> None:
    with pytest.raises(ValueError, match=r"duration must lie in \[0.05, 20\] s"):
        services.simulation.set_duration(30.0)


def test_an_old_notice_leaves_the_message_area(scene: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    """A notice (e.g. an error) is cleared once it is MESSAGE_KEEP_S old, so it cannot read as the
    outcome of a later action; a newer notice restarts the clock."""
    import frontend.scene as scene_module

    monkeypatch.setattr(scene_module, "MESSAGE_KEEP_S", 1.5)
    scene._notify("upload refused: example")
    assert "upload refused: example" in scene.gui_message.content
    time.sleep(0.8)
    scene._notify("stored demonstration #7")
    time.sleep(0.9)  # the first notice would have expired by now
    assert "stored demonstration #7" in scene.gui_message.content
    wait_until(lambda: scene.gui_message.content == "", timeout=5)
