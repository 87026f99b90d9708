"""Rollouts in a worker process (multiprocessing 'spawn'), so long unrolls never hold the server's GIL
against the 300 Hz loop thread and the request threads.

The parent sends the artifact's JSON with each batch; the worker keeps the parsed artifacts of the
last few models. Only the standard library is imported at import time.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

_ARTIFACTS: OrderedDict[Any, Any] = OrderedDict()
_MAX_CACHED = 8


def warm_up() -> bool:
    """Import the library (called once when the worker starts)."""
    import reactive_dmp.planning  # noqa: F401

    return True


def run_rollout(key: Any, artifact_json: dict[str, Any], coupled: bool, post: dict[str, Any], starts: Any,
                goals: Any, durations: Any, obstacle_points: list[Any]) -> dict[str, Any]:
    """One batched ``reactive_dmp.planning.rollout``; returns its arrays (world frame; coupling local)."""
    from reactive_dmp.artifacts import ModelArtifact
    from reactive_dmp.coupling import NoCoupling
    from reactive_dmp.planning import rollout
    from reactive_dmp.postprocess import PostProcessing

    art = _ARTIFACTS.get(key)
    if art is None:
        art = ModelArtifact.from_json_dict(artifact_json)
        _ARTIFACTS[key] = art
        while len(_ARTIFACTS) > _MAX_CACHED:
            _ARTIFACTS.popitem(last=False)
    else:
        _ARTIFACTS.move_to_end(key)
    model = art.coupling_model() if coupled else NoCoupling()
    r = rollout(art.primitive, starts, goals, durations=durations, obstacle_points=obstacle_points, model=model,
                post=PostProcessing(**post))
    return {"positions": r.positions, "velocities": r.velocities, "coupling": r.coupling, "n_steps": r.n_steps,
            "rotations": r.rotations, "origins": r.origins}
