"""Shared fixtures for the training tests: the authors' 823 real samples and synthetic Rai-2014 data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "gsutanto_dmp_learn_obs_avoid" / "static_obs"
UNROLL = DATA / "neural_nets" / "pmnn" / "unroll_test_dataset"
X_FILE = UNROLL / "subsampled_test_unroll_prim_1_X_raw_obs_avoid.txt"
Y_FILE = UNROLL / "subsampled_test_unroll_prim_1_Ct_target_obs_avoid.txt"
AUTHORS_NET = DATA / "data_multi_demo_vicon_static" / "trained_NN_params" / "cyl_multi_settings"


@pytest.fixture(scope="session")
def real_xy() -> tuple[np.ndarray, np.ndarray]:
    """(823, 17) features and (823, 3) coupling-term targets from the authors' data (must exist)."""
    assert X_FILE.is_file() and Y_FILE.is_file(), f"test data missing under {UNROLL}"
    X, Y = np.loadtxt(X_FILE), np.loadtxt(Y_FILE)
    assert X.shape == (823, 17) and Y.shape == (823, 3)
    return X, Y


@pytest.fixture(scope="session")
def authors_net_dir() -> Path:
    """The authors' ``cyl_multi_settings`` network export (must exist)."""
    assert AUTHORS_NET.is_dir(), f"test data missing: {AUTHORS_NET}"
    return AUTHORS_NET


@pytest.fixture(scope="session")
def make_states():
    """``make_states(n, seed)`` -> synthetic (p, v, obstacle_points, duration)."""
    return synthetic_states


def synthetic_states(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """States passing a 12-point spherical obstacle (radius 5 cm at x = 0.3 m), local frame."""
    rng = np.random.default_rng(seed)
    p = np.column_stack([rng.uniform(0.0, 0.6, n), rng.uniform(-0.1, 0.1, n), rng.uniform(-0.1, 0.1, n)])
    v = np.column_stack([rng.uniform(0.2, 0.6, n), rng.normal(0.0, 0.1, n), rng.normal(0.0, 0.1, n)])
    az, el = rng.uniform(0.0, 2 * np.pi, 12), rng.uniform(-1.0, 1.0, 12)
    ring = np.sqrt(1.0 - el**2)
    pts = np.array([0.3, 0.0, 0.02]) + 0.05 * np.column_stack([ring * np.cos(az), ring * np.sin(az), el])
    return p, v, pts, 1.6
