"""/api/v1/sim: the simulated 300 Hz WAM loop (run/pause/reset, goal, start, obstacles, state, WebSocket)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
from typing import TYPE_CHECKING, Any

from fastapi import APIRouter, Query, WebSocket, WebSocketDisconnect, status

from reactive_dmp import jsonio

from ..deps import RequireToken, ServicesDep
from ..schemas.sim import CouplingBody, DurationBody, ObstacleCreated, PointBody, SimObstacleCreate, SimObstacleUpdate
from ..security import tokens_equal
from ..services import Services, Unavailable

if TYPE_CHECKING:
    from ..services.simulation import SimulationService

router = APIRouter(prefix="/sim", tags=["sim"])
log = logging.getLogger("server.sim")


def _sim(services: Services) -> SimulationService:
    if services.simulation is None:
        raise Unavailable("the simulation loop is not available on this server (see /healthz)")
    return services.simulation


@router.get("/state", summary="The loop's latest snapshot (joint angles, end effector, DMP, obstacles, timing)")
def get_state(services: ServicesDep) -> dict[str, Any]:
    return _sim(services).state()


@router.post("/start", dependencies=[RequireToken], summary="Run (or resume) the loop")
def start(services: ServicesDep) -> dict[str, Any]:
    return _sim(services).run()


@router.post("/pause", dependencies=[RequireToken])
def pause(services: ServicesDep) -> dict[str, Any]:
    return _sim(services).pause()


@router.post("/reset", dependencies=[RequireToken], summary="Back to the start, paused")
def reset(services: ServicesDep) -> dict[str, Any]:
    return _sim(services).reset()


@router.put("/goal", dependencies=[RequireToken], summary="Move the goal (world frame, m)")
def put_goal(body: PointBody, services: ServicesDep) -> dict[str, Any]:
    return _sim(services).set_goal(body.position)


@router.put("/start", dependencies=[RequireToken], summary="Move the start (applies at the next reset)")
def put_start(body: PointBody, services: ServicesDep) -> dict[str, Any]:
    return _sim(services).set_start(body.position)


@router.put("/duration", dependencies=[RequireToken], summary="Change the movement's duration T (s)")
def put_duration(body: DurationBody, services: ServicesDep) -> dict[str, Any]:
    return _sim(services).set_duration(body.duration)


@router.get("/coupling", summary="Whether the loop applies the coupling term, and its post-processing")
def get_coupling(services: ServicesDep) -> dict[str, Any]:
    return _sim(services).coupling()


@router.put("/coupling", dependencies=[RequireToken], summary="Switch the coupling term / post-processing steps")
def put_coupling(body: CouplingBody, services: ServicesDep) -> dict[str, Any]:
    flags = None if body.post_processing is None else body.post_processing.model_dump(exclude_none=True)
    return _sim(services).set_coupling(body.enabled, flags)


@router.post("/obstacles", status_code=status.HTTP_201_CREATED, response_model=ObstacleCreated,
             dependencies=[RequireToken])
def add_obstacle(body: SimObstacleCreate, services: ServicesDep) -> ObstacleCreated:
    spec = body.to_library()
    oid = spec.pop("id", None)
    new_id, obstacle = _sim(services).add_obstacle(spec, oid)
    return ObstacleCreated(id=new_id, obstacle=obstacle)


@router.put("/obstacles/{obstacle_id}", response_model=ObstacleCreated, dependencies=[RequireToken])
def update_obstacle(obstacle_id: str, body: SimObstacleUpdate, services: ServicesDep) -> ObstacleCreated:
    obstacle = _sim(services).update_obstacle(obstacle_id, body.model_dump(exclude_none=True))
    return ObstacleCreated(id=obstacle_id, obstacle=obstacle)


@router.delete("/obstacles/{obstacle_id}", status_code=status.HTTP_204_NO_CONTENT, dependencies=[RequireToken])
def delete_obstacle(obstacle_id: str, services: ServicesDep) -> None:
    _sim(services).remove_obstacle(obstacle_id)


# --- WebSocket ----------------------------------------------------------------------------------------

CONTROL_TYPES = ("run", "start", "pause", "reset", "set_goal", "set_start", "add_obstacle", "move_obstacle",
                 "update_obstacle", "remove_obstacle")


def _control(sim: SimulationService, msg: dict[str, Any]) -> Any:
    from ..services.simulation import checked_obstacle_id  # loaded with the service that called us

    kind = msg.get("type")
    if kind in ("run", "start"):
        return sim.run()
    if kind == "pause":
        return sim.pause()
    if kind == "reset":
        return sim.reset()
    if kind == "set_goal":
        return sim.set_goal(msg.get("position"))
    if kind == "set_start":
        return sim.set_start(msg.get("position"))
    if kind == "add_obstacle":
        spec = dict(msg.get("obstacle") or {})
        new_id, obstacle = sim.add_obstacle(spec, msg.get("id"))
        return {"id": new_id, "obstacle": obstacle}
    if kind in ("move_obstacle", "update_obstacle"):
        oid = checked_obstacle_id(msg.get("id"))
        unknown = sorted(set(msg) - {"type", "id", "position", "wxyz", "obstacle"})
        if unknown:  # as REST's PUT refuses them: a "radius" here would be dropped without a word
            raise ValueError(f"{kind} takes id, position, wxyz and obstacle (a replacement's spec, with its "
                             f"kind and size), not {unknown}")
        replacement = msg.get("obstacle")
        if replacement is not None and not isinstance(replacement, dict):
            raise ValueError(f"obstacle must be an object (a replacement's spec), got {type(replacement).__name__}")
        fields = {k: msg[k] for k in ("position", "wxyz") if k in msg}
        fields.update(replacement or {})
        return {"id": oid, "obstacle": sim.update_obstacle(oid, fields)}
    if kind == "remove_obstacle":
        sim.remove_obstacle(checked_obstacle_id(msg.get("id")))
        return {"id": msg.get("id")}
    raise ValueError(f"unknown message type {kind!r}; expected 'auth' or one of {list(CONTROL_TYPES)}")


@router.websocket("/ws")
async def state_stream(websocket: WebSocket, rate: str = Query(default="30"),
                       token: str | None = Query(default=None)) -> None:
    """Streams ``{"type": "state", ...}`` at ``rate`` Hz (at most the server's limit, 60 Hz by default).

    Control messages (``{"type": "set_goal", "position": [x, y, z]}``, ``run``, ``pause``, ``reset``,
    ``set_start``, ``add_obstacle``, ``move_obstacle``, ``remove_obstacle``) need the token: either the
    ``token`` query parameter or a first message ``{"type": "auth", "token": "..."}``. Each control
    message is answered with ``{"type": "ack", "request": <type>, "result": ...}`` or
    ``{"type": "error", "detail": ...}``.
    """
    services: Services = websocket.app.state.services
    settings = websocket.app.state.settings
    expected: str = websocket.app.state.token
    await websocket.accept()
    sim = services.simulation
    if sim is None:
        await websocket.send_json({"type": "error", "detail": "the simulation loop is not available"})
        await websocket.close(code=1011)
        return
    try:  # parsed here, not by FastAPI: a refused query parameter would close the socket without a word
        rate_hz = float(rate)
    except ValueError:
        rate_hz = math.nan
    if not (math.isfinite(rate_hz) and 0 < rate_hz <= settings.max_ws_rate_hz):
        await websocket.send_json({"type": "error",
                                   "detail": f"rate must lie in (0, {settings.max_ws_rate_hz}] Hz, got {rate!r}"})
        await websocket.close(code=1008)
        return
    authorized = token is not None and tokens_equal(token, expected)
    if token is not None and not authorized:
        await websocket.send_json({"type": "error", "detail": "invalid token"})
        await websocket.close(code=1008)
        return
    state = {"authorized": authorized, "first": True}

    async def sender() -> None:
        period = 1.0 / rate_hz
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            snapshot = sim.state()
            await websocket.send_text(json.dumps({"type": "state", **snapshot}, allow_nan=False, default=str))
            next_t += period
            delay = next_t - loop.time()
            if delay < -period:
                next_t = loop.time()
                delay = 0.0
            await asyncio.sleep(max(delay, 0.0))

    async def receiver() -> None:
        while True:
            raw = await websocket.receive_text()
            first, state["first"] = state["first"], False
            try:
                msg = jsonio.loads(raw)
                if not isinstance(msg, dict):
                    raise ValueError("messages must be JSON objects")
            except ValueError as exc:
                await websocket.send_json({"type": "error", "detail": f"invalid message: {exc}"})
                continue
            if msg.get("type") == "auth":
                if not first and not state["authorized"]:
                    await websocket.send_json({"type": "error", "detail": "auth must be the first message"})
                    continue
                if isinstance(msg.get("token"), str) and tokens_equal(msg["token"], expected):
                    state["authorized"] = True
                    await websocket.send_json({"type": "ack", "request": "auth"})
                else:
                    await websocket.send_json({"type": "error", "detail": "invalid token"})
                    await websocket.close(code=1008)
                    return
                continue
            if not state["authorized"]:
                await websocket.send_json({"type": "error", "detail": "control messages need the token: pass "
                                           "?token= or send {'type': 'auth', 'token': ...} first"})
                continue
            try:
                result = await asyncio.to_thread(_control, sim, msg)
                await websocket.send_text(json.dumps({"type": "ack", "request": msg.get("type"), "result": result},
                                                     default=str))
            except (ValueError, KeyError, TypeError) as exc:
                await websocket.send_json({"type": "error", "request": msg.get("type"), "detail": str(exc)})
            except Exception as exc:  # service errors (404 unknown obstacle, ...)
                await websocket.send_json({"type": "error", "request": msg.get("type"), "detail": str(exc)})

    tasks = [asyncio.create_task(sender()), asyncio.create_task(receiver())]
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for t in done:
            exc = t.exception()
            if exc is not None and not isinstance(exc, WebSocketDisconnect):
                log.debug("state stream ended: %r", exc)  # typically the client went away mid-send
    finally:
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
