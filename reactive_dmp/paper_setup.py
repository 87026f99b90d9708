"""Facts of the paper's experimental setup used across the project (one home for them).

The start, goal and duration are the means over the authors' 21 baseline demonstrations
(``baseline_mean_{start_position,goal_position,tau}.txt`` in their data; the same start and goal as
their published primitive). World frame of their Vicon setup, m; s.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

AUTHORS_START = np.array([-0.72515, 2.00150952380952, 0.94348619047619])
AUTHORS_GOAL = np.array([-0.0622416666666667, 2.03832857142857, 0.940154285714286])
AUTHORS_TAU = 1.60887619047619
CONTROL_RATE_HZ = 300.0  # the WAM's control rate in the paper
TRACKING_RATE_HZ = 25.0  # the Vicon obstacle tracking rate in the paper

for _a in (AUTHORS_START, AUTHORS_GOAL):
    _a.setflags(write=False)


def is_authors_setup(start: ArrayLike, goal: ArrayLike, duration: float, *, tol_m: float = 1e-3,
                     tol_s: float = 1e-3) -> bool:
    """Whether a movement is the authors' reach (start and goal within ``tol_m``, duration within
    ``tol_s``): only then are the paper's numbers for it a like-for-like comparison."""
    return bool(np.all(np.abs(np.asarray(start, float) - AUTHORS_START) <= tol_m)
                and np.all(np.abs(np.asarray(goal, float) - AUTHORS_GOAL) <= tol_m)
                and abs(float(duration) - AUTHORS_TAU) <= tol_s)
