"""``WS /ws/probe``: drive a learned dynamics model with WASD, reward predictions streamed.

The protocol is in ``backend.probe``. Query parameters: ``dynamics`` (a dynamics model id),
``reward`` (a reward model id, optional), and the start state: ``demonstration`` and ``t``
(a test-set state) or ``evaluation``, ``episode`` and optionally ``t`` (a deployed agent's
episode; without ``t``, just before its first violation). Refusals happen at the handshake,
as HTTP errors in the one JSON error shape.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import secrets
import time
from typing import Annotated

from fastapi import APIRouter, Depends, WebSocket
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool
from starlette.websockets import WebSocketDisconnect

from backend import inference, probe
from backend.api.deps import Principal, origin_allowed, require
from backend.core.errors import ApiError, ErrorBody, ErrorResponse
from backend.core.permissions import Permission
from backend.tables import TrainedModel

router = APIRouter(tags=["probe"])

IDLE_TIMEOUT_S = 300.0
MAX_INPUTS_PER_SECOND = 120


async def _deny(websocket: WebSocket, status: int, code: str, message: str) -> None:
    body = ErrorResponse(error=ErrorBody(status=status, code=code, message=message))
    response = JSONResponse(body.model_dump(mode="json"), status_code=status)
    try:
        await websocket.send_denial_response(response)
    except RuntimeError:  # a server without the denial-response extension
        await websocket.close(code=1008, reason=message[:120])


def _int(websocket: WebSocket, name: str) -> int | None:
    raw = websocket.query_params.get(name)
    if raw is None or raw == "":
        return None
    if not raw.isdigit() or len(raw) > 9:
        raise ApiError(
            f"?{name}= must be a whole number, got {raw!r}.", status=422, code="validation_error"
        )
    return int(raw)


def _open(websocket: WebSocket) -> probe.ProbeSession:
    """Load the models and the start state named by the query (in a worker thread)."""
    state = websocket.app.state
    dynamics_id = _int(websocket, "dynamics")
    reward_id = _int(websocket, "reward")
    if dynamics_id is None:
        raise ApiError(
            "Name a dynamics model: ?dynamics=<model id>.", status=422, code="validation_error"
        )
    demonstration = _int(websocket, "demonstration")
    evaluation = _int(websocket, "evaluation")
    t = _int(websocket, "t")
    models = inference.for_app(state)
    with state.sessionmaker() as session:
        dyn = session.get(TrainedModel, dynamics_id)
        if dyn is None or dyn.kind != "dynamics":
            raise ApiError(f"No dynamics model {dynamics_id}.", status=404, code="not_found")
        rew = session.get(TrainedModel, reward_id) if reward_id is not None else None
        if reward_id is not None and (rew is None or rew.kind != "reward"):
            raise ApiError(f"No reward model {reward_id}.", status=404, code="not_found")
        if evaluation is not None:
            run = websocket.query_params.get("run") or None
            if run is not None and (len(run) > 64 or not run.replace("-", "").isalnum()):
                raise ApiError(f"Bad ?run= {run!r}.", status=422, code="validation_error")
            start = probe.from_evaluation(
                session,
                state.artifacts,
                state.settings,
                evaluation,
                run,
                _int(websocket, "episode") or 0,
                t,
            )
        elif demonstration is not None:
            start = probe.from_demonstration(session, state.artifacts, demonstration, t)
        else:
            raise ApiError(
                "Name a start state: ?demonstration=<id>&t=<step> or ?evaluation=<id>&episode=<i>.",
                status=422,
                code="validation_error",
            )
        simulator = models.simulator(dyn, rew)
    return probe.ProbeSession(simulator, start, seed=secrets.randbits(31))


@router.websocket("/ws/probe")
async def probe_stream(
    websocket: WebSocket,
    who: Annotated[Principal, Depends(require(Permission.models_read))],
) -> None:
    """Drive the learned simulator (WASD key states in, predicted frames and rewards out)."""
    if not origin_allowed(websocket):
        await _deny(
            websocket,
            403,
            "origin_not_allowed",
            f"Origin {websocket.headers.get('origin')!r} may not open the probe; set "
            "REQUEST3D_PUBLIC_URL or REQUEST3D_ALLOWED_ORIGINS to allow it.",
        )
        return
    try:
        session = await run_in_threadpool(_open, websocket)
    except ApiError as exc:
        await _deny(websocket, exc.status, exc.code, exc.message)
        return
    except (ValueError, FileNotFoundError) as exc:
        await _deny(websocket, 422, "probe_failed", f"Could not start the probe: {exc}")
        return
    settings = websocket.app.state.settings
    period = 1.0 / settings.probe_tick_hz
    await websocket.accept()
    await websocket.send_text(
        json.dumps(
            {
                "type": "hello",
                "protocol": probe.PROBE_VERSION,
                "tick_hz": settings.probe_tick_hz,
                "header_bytes": probe.HEADER_BYTES,
                "start": session.start.description,
                "reward_members": session.reward_members,
            }
        )
    )
    held = {"keys": 0, "seq": 0, "reset": True}

    async def receive() -> None:
        window, count = time.monotonic(), 0
        while True:
            message = await asyncio.wait_for(websocket.receive(), timeout=IDLE_TIMEOUT_S)
            if message["type"] == "websocket.disconnect":
                return
            if message.get("text") is not None:
                with contextlib.suppress(ValueError, TypeError):
                    if json.loads(message["text"]).get("type") == "reset":
                        held["reset"] = True
                continue
            data = message.get("bytes") or b""
            if len(data) != 5:
                await websocket.close(code=1007, reason="inputs are 5 bytes (u32 seq, u8 keys)")
                return
            seq, keys = int.from_bytes(data[:4], "little"), data[4]
            if keys > 0x0F or seq <= held["seq"]:
                await websocket.close(code=1007, reason="bad keys byte or seq not increasing")
                return
            now = time.monotonic()
            if now - window >= 1.0:
                window, count = now, 0
            count += 1
            if count > MAX_INPUTS_PER_SECOND:
                await websocket.close(code=1008, reason="too many inputs per second")
                return
            held["seq"], held["keys"] = seq, keys

    async def run() -> None:
        next_tick = time.monotonic()
        while True:
            if held["reset"]:
                held["reset"] = False
                frame, reward = await run_in_threadpool(session.reset)
                start = True
            else:
                frame, reward = await run_in_threadpool(session.step, held["keys"])
                start = False
            data = probe.encode_message(
                session.step_index, held["seq"], reward, probe.jpeg(frame), start=start
            )
            await websocket.send_bytes(data)
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay < -period:
                next_tick = time.monotonic()  # fell behind (a big model): no burst
            await asyncio.sleep(max(0.0, delay))

    tasks = {asyncio.create_task(receive()), asyncio.create_task(run())}
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for task in done:
            with contextlib.suppress(Exception):
                task.result()
    finally:
        for task in tasks:
            task.cancel()
    with contextlib.suppress(RuntimeError, OSError, WebSocketDisconnect):
        await websocket.close()
