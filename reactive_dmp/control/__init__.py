"""The simulated real-time control loop: tracked obstacles -> coupled DMP -> IK -> joints.

* ``ObstacleTracker``: simulated Vicon (sample-and-hold at 25 Hz, latency, noise), thread-safe.
* ``ControlLoop``: fixed-rate (300 Hz default, 1 kHz works) loop over any ``RobotModel``, with a
  real-time thread or simulated time, safety stops, snapshots and statistics.
* ``scene_obstacles``: named scenes for the ``sim`` command (``unseen:N``, ``none``).

All positions are world frame, m; joint values rad; times s.
"""

from .loop import ControlLoop, LoopConfig, LoopSnapshot, LoopStatus, MovementStats, TickStats
from .scenes import scene_obstacles
from .tracker import ObstacleEstimate, ObstacleTracker

__all__ = [
    "ControlLoop",
    "LoopConfig",
    "LoopSnapshot",
    "LoopStatus",
    "MovementStats",
    "ObstacleEstimate",
    "ObstacleTracker",
    "TickStats",
    "scene_obstacles",
]
