"""Rollouts in a worker process (multiprocessing 'spawn'), so long unrolls never hold the server's GIL
against the 300 Hz loop thread and the request threads.

The parent sends the artifact's JSON with each batch; the worker keeps the parsed artifacts of the
last few models. Only the standard library is imported at import time.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Any

_ARTIFACTS: OrderedDict[Any, Any] = OrderedDict()
_SCALED: OrderedDict[int, tuple[Any, Any]] = OrderedDict()
_SCALED_LOCK = threading.Lock()
_MAX_CACHED = 8


def init_worker(parent_pid: int) -> None:
    """Process-pool initializer: exit when the server process is gone (see ``worker.exit_with_parent``)."""
    from .worker import exit_with_parent

    exit_with_parent(parent_pid)


def warm_up() -> bool:
    """Import the library and load its compiled kernels (called once when the worker starts)."""
    from reactive_dmp.planning import warm_up_kernels

    warm_up_kernels()
    return True


def service_primitive(art: Any) -> Any:
    """The primitive the service plans and moves with: the artifact's, with the paper's amplitude term
    (eq. 2-3: the forcing term scaled by the reach's length over the demonstrations') switched on. At
    the primitive's own start and goal nothing changes; a reach of another length keeps the shape of the
    demonstrations instead of overshooting a short one (a 0.3 m reach with the authors' primitive: 4.2 cm
    past the goal and 1.9 cm from it at T without the term, 0.05 cm with it). The library's rollout keeps
    the reference formulation (REFERENCE §1, amplitude 1) unless a primitive's config asks for the term."""
    prim = art.primitive
    if prim.config.scale_amplitude:
        return prim
    # made once per primitive, not per plan (0.17 ms each, on the planner's path); the entry holds its
    # primitive, so no other can take that id while it is kept
    with _SCALED_LOCK:  # the planner's thread and the simulation's both ask
        found = _SCALED.get(id(prim))
        if found is None or found[0] is not prim:
            found = (prim, prim.with_config(scale_amplitude=True))
            _SCALED[id(prim)] = found
            while len(_SCALED) > _MAX_CACHED:
                _SCALED.popitem(last=False)
    return found[1]


def rollout_arrays(art: Any, coupled: bool, post: Any, starts: Any, goals: Any, durations: Any,
                   obstacle_points: list[Any], check: Any = None) -> dict[str, Any]:
    """Unroll S scenes with the artifact's primitive (and model when ``coupled``): one batched
    ``reactive_dmp.planning.rollout`` (the compiled kernel for the learned network), or with ``check``
    (a ``reactive_dmp.planning.PlanCheck``) ``checked_rollout``. Returns arrays shaped like ``Rollout``'s (positions,
    velocities: world frame; coupling: local frame), and with ``check`` each scene's ``gains`` and
    ``passed``."""
    from reactive_dmp.coupling import NoCoupling
    from reactive_dmp.planning import checked_rollout, rollout

    model = art.coupling_model() if coupled else NoCoupling()
    extra: dict[str, Any] = {}
    if check is not None and coupled:
        checked = checked_rollout(service_primitive(art), starts, goals, durations=durations,
                                  obstacle_points=obstacle_points, model=model, post=post, check=check)
        r = checked.rollout
        extra = {"gains": checked.gains, "passed": checked.passed}
    else:
        r = rollout(service_primitive(art), starts, goals, durations=durations, obstacle_points=obstacle_points,
                    model=model, post=post)
    return {"positions": r.positions, "velocities": r.velocities, "coupling": r.coupling, "n_steps": r.n_steps,
            "rotations": r.rotations, "origins": r.origins, **extra}


def run_rollout(key: Any, artifact_json: dict[str, Any], coupled: bool, post: dict[str, Any], starts: Any,
                goals: Any, durations: Any, obstacle_points: list[Any], check: Any = None) -> dict[str, Any]:
    """:func:`rollout_arrays` in the worker, with the artifact parsed once per model."""
    from reactive_dmp.artifacts import ModelArtifact
    from reactive_dmp.postprocess import PostProcessing

    art = _ARTIFACTS.get(key)
    if art is None:
        art = ModelArtifact.from_json_dict(artifact_json)
        _ARTIFACTS[key] = art
        while len(_ARTIFACTS) > _MAX_CACHED:
            _ARTIFACTS.popitem(last=False)
    else:
        _ARTIFACTS.move_to_end(key)
    return rollout_arrays(art, coupled, PostProcessing(**post), starts, goals, durations, obstacle_points, check)
