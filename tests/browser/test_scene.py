"""The viser scene in headless Chromium, bound to the real service (REST on one port, scene on another)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.browser.conftest import VIEWPORT, open_scene, screenshot_array, wait_until

pytestmark = pytest.mark.timeout(180)

PROJECT_ROOT = Path(__file__).resolve().parents[2]
ON_PATH = [-0.39, 2.02, 0.94]  # on the straight start -> goal line, at table height


def _state(live: Any) -> dict[str, Any]:
    with live.client() as c:
        r = c.get("/api/v1/sim/state")
        r.raise_for_status()
        return r.json()


def _loop_context(live: Any) -> dict[str, Any]:
    st = _state(live)
    return {k: st.get(k) for k in ("status", "reason", "tick", "time", "dmp_time", "time_scale", "ticks")} | {
        "trail": len(st["trail"]), "health": live.services.simulation.health()}


def _clear_obstacles(live: Any) -> None:
    with live.client() as c:
        for key in list(_state(live)["obstacles"]):
            c.delete(f"/api/v1/sim/obstacles/{key}", headers=live.auth).raise_for_status()
    wait_until(lambda: not live.scene.obstacle_node_names())


def _rest_obstacle(live: Any, position: list[float], **kw: Any) -> str:
    body = {"kind": "sphere", "position": position, "radius": 0.05, **kw}
    with live.client() as c:
        r = c.post("/api/v1/sim/obstacles", json=body, headers=live.auth)
        assert r.status_code == 201, r.text
        return r.json()["id"]


def _fresh_plan(live: Any, **match: Any) -> Any:
    """The first prediction drawn for the tracker's current obstacle version (and ``match``)."""
    version = live.services.simulation.tracker.version

    def ok(rec: Any) -> bool:
        return rec.obstacles_version >= version and all(v(rec) for v in match.values())

    rec = live.scene.wait_for_plan(ok, timeout=15)
    assert rec is not None, "no prediction drawn for the current scene"
    return rec


def _path_gap(a: np.ndarray, b: np.ndarray) -> float:
    n = min(len(a), len(b))
    return float(np.max(np.linalg.norm(a[:n] - b[:n], axis=1)))


def test_scene_connects_and_renders_the_arm(live: Any, page: Any) -> None:
    img = screenshot_array(page)
    assert img.shape[0] == VIEWPORT["height"]
    assert float(img.std()) > 10.0, "the page looks blank"
    # the 3D canvas itself (left of the GUI panel) is not blank either
    canvas = img[:, : VIEWPORT["width"] // 2]
    assert float(canvas.std()) > 5.0
    names = set(live.scene.server.scene._handle_from_node_name)
    links = {n.rsplit("/", 1)[-1] for n in names if n.startswith("/robot/")}
    assert {f"wam_link{i}" for i in range(1, 8)} <= links, sorted(links)
    assert len(live.scene.server.get_clients()) >= 1


def test_run_button_moves_the_arm_and_grows_the_trail(live: Any, page: Any) -> None:
    live.scene.gui_reset.value = True  # the GUI button, pressed server-side
    wait_until(lambda: _state(live)["status"] == "stopped")
    q0 = np.array(_state(live)["q"])
    page.get_by_role("button", name="Run", exact=True).click()  # the GUI button, clicked in the page
    wait_until(lambda: _state(live)["status"] in ("running", "finished"), timeout=10)
    # the executed trail spreads along x (start -> goal). (Not its length: the trail records a point
    # every tick, also while stopped, and the API returns at most 200 of them.)
    wait_until(lambda: np.ptp(np.array(_state(live)["trail"])[:, 0]) > 0.05, timeout=10,
               context=lambda: _loop_context(live))
    wait_until(lambda: np.max(np.abs(np.array(_state(live)["q"]) - q0)) > 0.05, timeout=10)
    # the scene's trail line grows along x (start -> goal)
    wait_until(lambda: np.ptp(live.scene.trail.points[:, 0, 0]) > 0.05, timeout=10)


def test_obstacles_gui_to_rest_and_rest_to_scene(live: Any, page: Any) -> None:
    _clear_obstacles(live)
    live.scene.gui_shape.value = "box"
    live.scene.gui_add_obstacle.value = True  # "Add obstacle" in the GUI
    obstacles = wait_until(lambda: _state(live)["obstacles"])
    (key, spec), = obstacles.items()
    assert spec["kind"] == "box"
    live.scene.gui_shape.value = "sphere"

    rest_id = _rest_obstacle(live, [-0.2, 2.1, 0.95], id="from-rest")
    names = wait_until(lambda: live.scene.obstacle_node_names().get(rest_id))
    assert names in live.scene.server.scene._handle_from_node_name
    assert f"{names}/mesh" in live.scene.server.scene._handle_from_node_name
    with live.client() as c:
        c.put(f"/api/v1/sim/obstacles/{rest_id}", json={"position": [-0.25, 2.1, 1.0]},
              headers=live.auth).raise_for_status()
    node = live.scene._obstacles[rest_id]
    wait_until(lambda: np.allclose(node.gizmo.position, [-0.25, 2.1, 1.0], atol=1e-6))
    with live.client() as c:
        c.delete(f"/api/v1/sim/obstacles/{rest_id}", headers=live.auth).raise_for_status()
    wait_until(lambda: rest_id not in live.scene.obstacle_node_names())
    assert names not in live.scene.server.scene._handle_from_node_name
    assert key in live.scene.obstacle_node_names()


def test_coupling_switch_changes_the_predicted_path(live: Any, page: Any) -> None:
    _clear_obstacles(live)
    _rest_obstacle(live, ON_PATH)
    on = _fresh_plan(live, coupled=lambda r: r.signature[4] is True)
    assert on.min_clearance is not None and on.min_clearance > 0.0  # the coupled path clears the ball
    live.scene.gui_coupling.value = False
    off = _fresh_plan(live, coupled=lambda r: r.signature[4] is False)
    assert _path_gap(on.coupled, off.coupled) > 0.01
    assert off.min_clearance < on.min_clearance
    live.scene.gui_coupling.value = True
    _fresh_plan(live, coupled=lambda r: r.signature[4] is True)


def test_the_several_obstacles_choice_shows_and_changes_the_predicted_path(live: Any, page: Any) -> None:
    """Three touching spheres 6 cm above the path: summed (the default) their pushes add up; the "Several
    obstacles" dropdown's strongest push draws a path that ends nearer the goal. Both with the
    ``return_past_obstacle`` box unticked: ticked (the default), the summed path comes back to the goal too."""
    assert page.get_by_text("Several obstacles", exact=True).is_visible()
    assert page.get_by_text("return_past_obstacle", exact=True).is_visible()
    _clear_obstacles(live)
    start, goal = live.scene._start.copy(), live.scene._goal.copy()
    for dx in (-0.09, 0.0, 0.09):
        _rest_obstacle(live, ((start + goal) / 2 + [dx, 0.0, 0.06]).tolist())

    def rule_is(name: str, pull: bool = False) -> Any:
        return lambda r: (dict(r.signature[5])["combine_obstacles"] == name
                          and dict(r.signature[5])["return_past_obstacle"] is pull)

    live.scene.gui_post["return_past_obstacle"].value = False
    try:
        summed = _fresh_plan(live, rule=rule_is("sum"))
        live.scene.gui_combine.value = "strongest"
        strongest = _fresh_plan(live, rule=rule_is("strongest"))
        assert _path_gap(summed.coupled, strongest.coupled) > 0.01
        miss = [float(np.linalg.norm(p.coupled[-1] - goal)) for p in (summed, strongest)]
        assert miss[1] + 0.02 < miss[0], miss
        assert strongest.min_clearance is not None and strongest.min_clearance > 0.0
        live.scene.gui_combine.value = "sum"
        live.scene.gui_post["return_past_obstacle"].value = True
        pulled = _fresh_plan(live, rule=rule_is("sum", pull=True))
        assert float(np.linalg.norm(pulled.coupled[-1] - goal)) < 0.02 < miss[0]
        assert pulled.min_clearance is not None and pulled.min_clearance > 0.0
    finally:
        live.scene.gui_combine.value = "sum"
        live.scene.gui_post["return_past_obstacle"].value = True
        _clear_obstacles(live)


def test_dragging_an_obstacle_replans(live: Any, page: Any) -> None:
    _clear_obstacles(live)
    key = _rest_obstacle(live, ON_PATH)
    before = _fresh_plan(live)
    # 1) through the REST API
    with live.client() as c:
        c.put(f"/api/v1/sim/obstacles/{key}", json={"position": [-0.39, 2.02, 0.99]},
              headers=live.auth).raise_for_status()
    after_rest = _fresh_plan(live)
    assert _path_gap(before.coupled, after_rest.coupled) > 0.005
    # 2) what the gizmo's on_update does (pixel-dragging the gizmo is brittle in software WebGL)
    live.scene.drag_obstacle(key, [-0.39, 2.02, 0.89])
    assert np.allclose(_state(live)["obstacles"][key]["position"], [-0.39, 2.02, 0.89])
    after_drag = _fresh_plan(live)
    assert _path_gap(after_rest.coupled, after_drag.coupled) > 0.005


def test_two_tabs_see_one_scene(live: Any, browser: Any, page: Any) -> None:
    other = browser.new_page(viewport=VIEWPORT)
    try:
        open_scene(other, live)
        assert len(live.scene.server.get_clients()) >= 2
        _rest_obstacle(live, [-0.5, 2.05, 1.0], id="shared")
        wait_until(lambda: "shared" in live.scene.obstacle_node_names())
        page.wait_for_timeout(1200)
        a, b = screenshot_array(page).astype(float), screenshot_array(other).astype(float)
        # same camera, same scene: the two tabs render (almost) the same picture
        assert float(np.mean(np.abs(a - b))) < 12.0
    finally:
        other.close()


def test_retrain_from_the_gui_starts_a_job_the_api_lists(live: Any, page: Any, tmp_path: Path) -> None:
    from reactive_dmp.demos.io import demonstration_to_json
    from reactive_dmp.demos.synthetic import generate_setting

    demo = generate_setting("sphere", 0, seed=0, n_demos=1)[0]
    path = tmp_path / "sphere_demo.json"
    path.write_text(json.dumps(demonstration_to_json(demo)))
    n0 = live.services.demonstrations.count()
    page.get_by_text("Demonstrations", exact=True).click()  # open the folder
    page.locator("input[type=file]").first.set_input_files(str(path))  # the GUI's upload button
    wait_until(lambda: live.services.demonstrations.count() > n0, timeout=30)
    with live.client() as c:
        demos = c.get("/api/v1/demonstrations").json()
    assert any(d["source"] == "upload" and d["shape"] == "sphere" for d in demos["items"])

    live.scene.gui_train.value = True  # "Start training"
    job_id = wait_until(lambda: live.scene._job_id)
    with live.client() as c:
        jobs = c.get("/api/v1/jobs").json()
        assert job_id in [j["id"] for j in jobs["items"]]
        c.post(f"/api/v1/jobs/{job_id}/cancel", headers=live.auth)  # keep CI short
    wait_until(lambda: live.services.training.get(job_id).status in ("cancelled", "succeeded", "failed"),
               timeout=60)


def test_screenshot_for_the_readme(live: Any, page: Any, tmp_path: Path) -> None:
    """A picture with the arm, two obstacles and all paths; copied to docs/ with RDMP_UPDATE_SCREENSHOT=1."""
    _clear_obstacles(live)
    live.scene.gui_reset.value = True
    _rest_obstacle(live, ON_PATH, radius=0.06)
    _rest_obstacle(live, [-0.2, 2.05, 0.90], kind="cylinder", radius=0.03, height=0.2)
    _fresh_plan(live)
    live.scene.gui_run.value = True
    wait_until(lambda: _state(live)["dmp_time"] > 0.4, timeout=15)
    page.wait_for_timeout(1500)
    toast_close = page.locator(".mantine-Notification-closeButton")
    if toast_close.count():
        toast_close.first.click()  # the "software WebGL" notice
        page.wait_for_timeout(300)
    out = tmp_path / "scene.png"
    page.screenshot(path=str(out))
    assert float(screenshot_array(page).std()) > 10.0
    if os.environ.get("RDMP_UPDATE_SCREENSHOT") == "1":
        (PROJECT_ROOT / "docs").mkdir(exist_ok=True)
        shutil.copy(out, PROJECT_ROOT / "docs" / "scene.png")
