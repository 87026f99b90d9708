"""Shared fixtures: the authors' data in ../shared/data (read in place, never copied)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

PROJECT_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = PROJECT_ROOT.parent / "shared" / "data" / "gsutanto_dmp_learn_obs_avoid"
STATIC_OBS = SHARED_DATA / "static_obs"
AUTHORS_PRIMITIVE_DIR = STATIC_OBS / "learned_prims_params" / "position" / "prim1"
AUTHORS_NETWORK_DIR = STATIC_OBS / "data_multi_demo_vicon_static" / "trained_NN_params" / "cyl_multi_settings"
REAL_SAMPLES_DIR = STATIC_OBS / "neural_nets" / "pmnn" / "unroll_test_dataset"


@pytest.fixture(scope="session")
def authors_primitive():
    from reactive_dmp.dmp import load_authors_primitive

    assert AUTHORS_PRIMITIVE_DIR.is_dir(), f"shared data missing: {AUTHORS_PRIMITIVE_DIR}"
    return load_authors_primitive(AUTHORS_PRIMITIVE_DIR)


@pytest.fixture(scope="session")
def authors_network():
    from reactive_dmp.coupling import NeuralCoupling, load_authors_network

    return NeuralCoupling(load_authors_network(AUTHORS_NETWORK_DIR))


@pytest.fixture(scope="session")
def real_samples():
    """The authors' 823 held-out (features, C_t target) pairs, local frame."""
    x = np.loadtxt(REAL_SAMPLES_DIR / "subsampled_test_unroll_prim_1_X_raw_obs_avoid.txt")
    y = np.loadtxt(REAL_SAMPLES_DIR / "subsampled_test_unroll_prim_1_Ct_target_obs_avoid.txt")
    return x, y


def min_jerk_demo(duration: float = 1.6, dt: float = 1 / 300, start=(-0.7, 2.0, 0.94), goal=(-0.06, 2.04, 0.94),
                  bump: float = 0.08):
    """A smooth synthetic reach: minimum-jerk along the line plus a vertical bump of ``bump`` m."""
    from reactive_dmp.dmp import Trajectory

    start, goal = np.asarray(start, float), np.asarray(goal, float)
    t = np.arange(round(duration / dt) + 1) * dt
    s = t / duration
    s = 10 * s**3 - 15 * s**4 + 6 * s**5
    p = start + (goal - start) * s[:, None]
    p[:, 2] += 4 * bump * s * (1 - s)
    return Trajectory.from_positions(t, p)
