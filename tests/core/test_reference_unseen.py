"""The unseen-settings experiment against the numbers the authors' reference logic gives (REFERENCE §8)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from reactive_dmp.experiments.unseen import run_unseen, unseen_sphere_centers
from reactive_dmp.planning import rollout
from reactive_dmp.postprocess import PostProcessing
from tests.conftest import AUTHORS_NETWORK_DIR, AUTHORS_PRIMITIVE_DIR


@pytest.fixture(scope="module")
def initial(authors_primitive):
    return run_unseen(authors_primitive)


@pytest.fixture(scope="module")
def coupled(authors_primitive, authors_network):
    return run_unseen(authors_primitive, authors_network, post=PostProcessing.paper())


def test_sphere_grid_order(authors_primitive):
    c = unseen_sphere_centers(authors_primitive.start, authors_primitive.goal)
    assert c.shape == (63, 3)
    # index = iy + 3*ix + 21*iz: y varies fastest, then x, then z.
    assert c[1, 1] - c[0, 1] == pytest.approx(0.025)
    assert c[3, 0] > c[0, 0] and c[3, 1] == c[0, 1]
    assert c[21, 2] - c[0, 2] == pytest.approx(0.025)
    xs = np.unique(np.round(c[:, 0], 12))
    assert len(xs) == 7 and xs.min() < authors_primitive.start[0] and xs.max() > authors_primitive.goal[0]


@pytest.mark.parametrize("goal", [(0.4, 0.4, 0.2), (0.3, 0.5, 0.0), (-0.2, 0.1, -0.45)])
def test_sphere_grid_lies_along_a_reach_oblique_to_every_world_axis(goal):
    """A world-axis grid would put most spheres of a diagonal reach off its path (17 of 63 within 5 cm
    of it for (0.4, 0.4, 0.2)): an oblique reach gets the grid in its own frame."""
    start, goal = np.array([0.0, 0.0, 0.0]), np.asarray(goal, dtype=float)
    c = unseen_sphere_centers(start, goal)
    u = (goal - start) / np.linalg.norm(goal - start)
    along, rel = (c - start) @ u, c - start
    across = np.linalg.norm(rel - np.outer(along, u), axis=1)
    assert across.max() == pytest.approx(np.hypot(0.025, 0.025)) and np.sum(across < 1e-12) == 7
    step = np.linalg.norm(goal - start) / 6
    np.testing.assert_allclose(np.unique(np.round(along, 9)), np.array([-1, 1, 2, 3, 4, 5, 7]) * step, atol=1e-9)
    assert np.allclose(c[1] - c[0], c[4] - c[3])  # the reference order: y fastest, then x, then z


@pytest.mark.parametrize("axis", [1, 2])
def test_sphere_grid_follows_a_movement_along_another_world_axis(axis):
    # the reference lays the grid along world x; a reach along y or z gets the same grid along its axis
    start, goal = np.array([0.4, 0.0, 0.5]), np.array([0.4, 0.0, 0.5])
    goal[axis] += 0.6
    goal[(axis + 1) % 3] += 0.05  # not exactly axis-aligned
    c = unseen_sphere_centers(start, goal)
    along = np.unique(np.round(c[:, axis], 12))
    assert len(along) == 7 and along.min() < start[axis] and along.max() > goal[axis]
    for k in {0, 1, 2} - {axis}:
        mid = 0.5 * (start[k] + goal[k])
        np.testing.assert_allclose(np.unique(np.round(c[:, k], 12)), mid + np.array([-0.025, 0.0, 0.025]))
    # the same grid as for the x-axis reach, with the axes relabelled
    perm = [axis, *[k for k in range(3) if k != axis]]
    ref = unseen_sphere_centers(start[perm], goal[perm])
    np.testing.assert_allclose(c[:, perm], ref)


def test_initial_matches_reference(initial):
    s = initial.summary()
    assert s["hits"] == 37
    assert s["obstacle_distance_min"] == pytest.approx(-0.918, abs=5e-4)
    assert int(np.argmin(initial.min_distance)) + 1 == 25
    assert s["goal_distance_max"] < 0.002


def test_authors_network_matches_reference(coupled):
    s = coupled.summary()
    assert s["hits"] == 0
    assert s["obstacle_distance_min"] == pytest.approx(0.029, abs=5e-4)
    assert int(np.argmin(coupled.min_distance)) + 1 == 18
    assert s["obstacle_distance_mean"] == pytest.approx(1.714, abs=5e-4)
    assert s["goal_distance_mean"] == pytest.approx(0.039, abs=5e-4)
    assert s["goal_distance_max"] == pytest.approx(0.131, abs=5e-4)


def test_per_setting_numbers_are_deterministic_and_batch_independent(authors_primitive, authors_network, coupled):
    again = run_unseen(authors_primitive, authors_network, post=PostProcessing.paper())
    np.testing.assert_allclose(again.min_distance, coupled.min_distance, atol=1e-6, rtol=0)
    np.testing.assert_allclose(again.goal_distance, coupled.goal_distance, atol=1e-6, rtol=0)
    # one scene at a time gives the batch's numbers
    from reactive_dmp.obstacles import reference_sphere_points

    for k in (0, 17, 24, 62):
        pts = reference_sphere_points(coupled.centers[k], 0.05)
        single = rollout(authors_primitive, obstacle_points=[pts], model=authors_network, post=PostProcessing.paper())
        np.testing.assert_allclose(single.positions[0], coupled.rollout.positions[k], atol=1e-9, rtol=0)


def test_coupling_is_what_avoids(initial, coupled):
    hit = initial.min_distance <= 0
    assert np.all(coupled.min_distance[hit] > 0)
    assert np.all(coupled.min_distance[hit] > initial.min_distance[hit])


def test_cli_prints_both_rows_and_writes_json(tmp_path):
    out = tmp_path / "unseen.json"
    proc = subprocess.run(
        [sys.executable, "-m", "reactive_dmp.cli", "reproduce", "unseen", "--primitive", str(AUTHORS_PRIMITIVE_DIR),
         "--network", str(AUTHORS_NETWORK_DIR), "--json", str(out)],
        capture_output=True, text=True, timeout=120, check=True,
    )
    assert "paper: cylinder-trained NN" in proc.stdout and "ours: NN" in proc.stdout
    data = json.loads(out.read_text())
    assert data["summary"]["hits"] == 0
    assert len(data["settings"]) == 63
    first = data["settings"][0]
    assert set(first) >= {"center", "min_distance", "min_step", "goal_distance", "hit"}
    assert data["settings"][17]["min_distance"] == pytest.approx(0.0288, abs=1e-3)


def test_cli_leaves_out_the_paper_row_for_another_primitive(tmp_path):
    """The paper's Table III is for the authors' 1.61 s reach; the same primitive slowed to 2.5 s is
    another movement, so its unrolls are shown alone."""
    prim = tmp_path / "prim"
    shutil.copytree(AUTHORS_PRIMITIVE_DIR, prim)
    (prim / "tau").write_text("2.5\n")
    proc = subprocess.run(
        [sys.executable, "-m", "reactive_dmp.cli", "reproduce", "unseen", "--primitive", str(prim)],
        capture_output=True, text=True, timeout=120, check=True,
    )
    assert "ours: Initial" in proc.stdout
    assert "paper:" not in proc.stdout
    assert "no paper row" in proc.stdout


def test_cli_adds_the_plan_check_row_on_request():
    proc = subprocess.run(
        [sys.executable, "-m", "reactive_dmp.cli", "reproduce", "unseen", "--primitive", str(AUTHORS_PRIMITIVE_DIR),
         "--network", str(AUTHORS_NETWORK_DIR), "--plan-check"],
        capture_output=True, text=True, timeout=120, check=True,
    )
    row = next(line for line in proc.stdout.splitlines() if line.startswith("ours + plan check"))
    # the authors' net passes sphere 18 at d_n = 0.029; checked, that plan is scaled up and clears 0.3
    goal_mean, goal_max, obst_mean, obst_min, hits = row.split()[-5:]
    assert int(hits) == 0 and float(obst_min) > 0.3


def test_cli_refuses_a_bad_network_dir(tmp_path):
    (tmp_path / "IW1_1.txt").write_text("not numbers\n")
    proc = subprocess.run(
        [sys.executable, "-m", "reactive_dmp.cli", "reproduce", "unseen", "--primitive", str(AUTHORS_PRIMITIVE_DIR),
         "--network", str(tmp_path)], capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2
    assert "lacks" in proc.stderr or "numeric" in proc.stderr


def test_cli_json_holds_the_plan_check_run(tmp_path):
    out = tmp_path / "unseen.json"
    subprocess.run(
        [sys.executable, "-m", "reactive_dmp.cli", "reproduce", "unseen", "--primitive", str(AUTHORS_PRIMITIVE_DIR),
         "--network", str(AUTHORS_NETWORK_DIR), "--plan-check", "--json", str(out)],
        capture_output=True, text=True, timeout=120, check=True,
    )
    data = json.loads(out.read_text())
    assert data["summary"]["hits"] == 0 and len(data["settings"]) == 63  # the plain run, as without the check
    assert data["settings"][17]["min_distance"] == pytest.approx(0.0288, abs=1e-3)
    pc = data["plan_check"]
    assert pc["gains"][0] == 1.0 and pc["margin"] == pytest.approx(0.3)
    assert len(pc["settings"]) == 63 and pc["summary"]["hits"] == 0
    assert pc["summary"]["obstacle_distance_min"] > 0.3  # sphere 18 is re-planned with a larger gain
    assert pc["settings"][17]["coupling_gain"] > 1.0
    assert pc["summary"]["scaled_plans"] == sum(s["coupling_gain"] != 1.0 for s in pc["settings"])


def test_the_return_pull_brings_the_authors_plans_to_the_goal(authors_primitive, authors_network, coupled):
    """The default post-processing's return pull (not the paper's): the authors' net ends its 63 unseen plans
    up to 13.1 cm from the goal with the paper's post-processing, within 2 cm with the pull, which comes in
    only past the sphere: each plan is the paper's until it passes the sphere's last point along the reach."""
    from reactive_dmp.obstacles import reference_sphere_points

    pulled = run_unseen(authors_primitive, authors_network)
    assert coupled.goal_distance.max() > 0.1
    assert pulled.goal_distance.max() < 0.02
    assert pulled.hits.sum() == 0
    np.testing.assert_allclose(pulled.min_distance.min(), coupled.min_distance.min(), atol=1e-9)
    ro = coupled.rollout
    for k in range(63):
        x_max = (reference_sphere_points(coupled.centers[k], 0.05) - ro.origins[k]) @ ro.rotations[k][:, 0]
        before = ro.positions_local[k, :, 0] <= x_max.max()
        np.testing.assert_allclose(pulled.rollout.positions[k, before], ro.positions[k, before], atol=1e-12)
