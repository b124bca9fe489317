"""``WS /ws/teleop``: drive the real arena over a WebSocket and record demonstrations.

The protocol is in ``backend.teleop.protocol`` and ``docs/teleop.md``. Handshake checks,
each refused with an HTTP error in the one JSON error shape (before the upgrade):
``Origin`` (cross-site WebSocket hijacking: browsers send cookies from any site), the
caller (session cookie or bearer token) and ``demonstrations:record``, the variant and the
mode (lockstep: only service tokens with the ``teleop:lockstep`` scope), and capacity.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from typing import Any

from fastapi import APIRouter, Depends, WebSocket
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool
from starlette.websockets import WebSocketDisconnect

from backend import welfare
from backend.api.deps import Principal, authenticate, declares, origin_allowed
from backend.api.request_checks import query_errors
from backend.core.db import transaction
from backend.core.errors import ApiError, ErrorBody, ErrorResponse
from backend.core.permissions import Permission
from backend.teleop.hub import Channel, TeleopHub, hub_of
from backend.teleop.keeper import take_recovered
from backend.teleop.protocol import (
    CLOSE_DISCARD,
    CLOSE_NORMAL,
    CLOSE_POLICY,
    CLOSE_UNSUPPORTED,
    HEADER_BYTES,
    INPUT_BYTES,
    PROTOCOL_VERSION,
    ProtocolError,
    parse_input,
)
from backend.teleop.recorded import recorded_counts

router = APIRouter(tags=["teleop"])

MODES = ("realtime", "lockstep")
ON_FALL = ("continue", "wait")  # after an unsafe end: next episode at once, or on an input
MAX_INPUTS_PER_SECOND = 240  # real-time mode: 4 per tick is plenty for key changes
LOCKSTEP_FRAME_TIMEOUT_S = 30.0


def _hub(websocket: WebSocket) -> TeleopHub:
    return hub_of(websocket.app.state)


def _variants() -> tuple[str, ...]:
    import sim

    return tuple(sim.VARIANTS)


def _episode_steps() -> int:
    import sim

    return int(sim.EPISODE_STEPS)


async def _deny(websocket: WebSocket, status: int, code: str, message: str, **details) -> None:
    body = ErrorResponse(
        error=ErrorBody(status=status, code=code, message=message, details=details or None)
    )
    response = JSONResponse(body.model_dump(mode="json"), status_code=status)
    try:
        await websocket.send_denial_response(response)
    except RuntimeError:  # a server without the denial-response extension
        await websocket.close(code=CLOSE_POLICY, reason=message[:120])


async def _unknown(websocket: WebSocket, name: str, value: str, use: str, **details) -> None:
    """Refuse an unknown value of the query parameter ``name`` (422); ``use`` says what works."""
    await _deny(
        websocket, 422, "validation_error", f"Unknown {name} {value!r}; use {use}.", **details
    )


def _episodes_recorded(websocket: WebSocket, user_id: int, variant: str) -> tuple[int, int]:
    with websocket.app.state.sessionmaker() as session:
        return recorded_counts(session, user_id=user_id, variant=variant)


def _recovered(websocket: WebSocket, user_id: int) -> list[dict[str, Any]]:
    """The contractor's episodes that servers which stopped left behind, now stored (or not),
    to tell them once (backend.teleop.keeper)."""
    with transaction(websocket.app.state.sessionmaker) as session:
        return take_recovered(session, user_id)


async def _check(websocket: WebSocket) -> tuple[Principal, str, str, str] | None:
    """The handshake checks; sends the refusal and returns None when one fails."""
    if not origin_allowed(websocket):
        await _deny(
            websocket,
            403,
            "origin_not_allowed",
            f"Origin {websocket.headers.get('origin')!r} may not open the teleop stream; "
            "set REQUEST3D_PUBLIC_URL or REQUEST3D_ALLOWED_ORIGINS to allow it.",
        )
        return None
    try:
        principal = await run_in_threadpool(authenticate, websocket)
    except ApiError as exc:
        await _deny(websocket, exc.status, exc.code, exc.message)
        return None
    if principal.user is None:
        await _deny(
            websocket,
            401,
            "unauthorized",
            "Sign in (session cookie) or send Authorization: Bearer <token>.",
        )
        return None
    if not principal.can(Permission.demonstrations_record):
        await _deny(
            websocket,
            403,
            "forbidden",
            "Your role or token does not allow 'demonstrations:record'.",
            needs=[Permission.demonstrations_record.value],
        )
        return None
    state = websocket.app.state
    refusal = await run_in_threadpool(
        welfare.cap_refusal, state.sessionmaker, state.settings, principal.user
    )
    if refusal is not None:  # a contractor over their daily hours (backend/welfare.py)
        await _deny(websocket, refusal.status, refusal.code, refusal.message)
        return None
    params = websocket.query_params
    # The REST routes' rule (backend.api.request_checks): an unknown parameter or a repeat is
    # refused, not ignored (?mode=realtime&mode=lockstep used to run lockstep).
    errors = query_errors(params, {"variant": False, "mode": False, "on_fall": False})
    if errors:
        first = errors[0]
        await _deny(
            websocket,
            422,
            "validation_error",
            f"Invalid request: query.{first['loc'][1]}: {first['msg']}",
            errors=[{**e, "loc": list(e["loc"])} for e in errors],
        )
        return None
    variant = params.get("variant", "")
    variants = await run_in_threadpool(_variants)
    if variant not in variants:
        use = f"?variant= one of {', '.join(variants)}"
        await _unknown(websocket, "variant", variant, use, variants=list(variants))
        return None
    mode = params.get("mode", "realtime")
    if mode not in MODES:
        await _unknown(websocket, "mode", mode, "?mode=realtime (default) or ?mode=lockstep")
        return None
    on_fall = params.get("on_fall", "continue")
    if on_fall not in ON_FALL:
        use = "?on_fall=continue (default) or ?on_fall=wait"
        await _unknown(websocket, "on_fall", on_fall, use)
        return None
    if mode == "lockstep" and not (
        principal.via == "token"
        and "teleop:lockstep" in principal.scopes
        and principal.can(Permission.teleop_lockstep)
    ):
        await _deny(
            websocket,
            403,
            "forbidden",
            "Lockstep mode is for service tokens with the 'teleop:lockstep' scope, issued by "
            "an operator (request3d tokens create --scope teleop:lockstep).",
            needs=[Permission.teleop_lockstep.value],
        )
        return None
    hub = _hub(websocket)
    if hub.sessions >= websocket.app.state.settings.teleop_max_sessions:
        await _deny(
            websocket,
            503,
            "teleop_full",
            "This server runs as many teleop sessions as it may; try again in a minute.",
        )
        return None
    return principal, variant, mode, on_fall


async def _receive_inputs(
    websocket: WebSocket, hub: TeleopHub, channel: Channel, idle_s: float
) -> tuple[int, str] | None:
    last_seq = 0
    window, count = time.monotonic(), 0
    while True:
        try:
            message = await asyncio.wait_for(websocket.receive(), timeout=idle_s)
        except TimeoutError:
            return CLOSE_POLICY, f"no input for {idle_s:g} s"
        if message["type"] == "websocket.disconnect":
            # The person finished and chose not to keep the episode in progress.
            channel.discard = message.get("code") == CLOSE_DISCARD
            return None
        if message.get("text") is not None:
            return CLOSE_UNSUPPORTED, "inputs are binary messages (u32 seq, u8 keys)"
        data = message.get("bytes") or b""
        try:
            parsed = parse_input(data, last_seq)
        except ProtocolError as exc:
            return exc.code, str(exc)[:120]
        last_seq = parsed.seq
        if not channel.lockstep:
            now = time.monotonic()
            if now - window >= 1.0:
                window, count = now, 0
            count += 1
            if count > MAX_INPUTS_PER_SECOND:
                return CLOSE_POLICY, f"more than {MAX_INPUTS_PER_SECOND} inputs per second"
        hub.input(channel, data)
        if channel.lockstep:
            # One step per input: read the next input only once this step's frame is out.
            deadline = time.monotonic() + LOCKSTEP_FRAME_TIMEOUT_S
            while channel.sent_seq < parsed.seq and channel.ended is None:
                channel.sent.clear()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(channel.sent.wait(), deadline - time.monotonic())
                if time.monotonic() > deadline:
                    return CLOSE_POLICY, "the arena did not answer in time"


async def _send_outputs(websocket: WebSocket, channel: Channel) -> tuple[int, str] | None:
    while True:
        await channel.wakeup.wait()
        channel.wakeup.clear()
        while channel.texts:
            await websocket.send_text(channel.texts.popleft())
        while channel.frames:
            data = channel.frames.popleft()
            await websocket.send_bytes(data)  # may wait on a slow client; frames queue up as 1
            # An episode's first frame carries last_seq 0: never let the count go back, or a
            # lockstep input acknowledged by the frame before it would wait forever.
            channel.sent_seq = max(channel.sent_seq, int.from_bytes(data[8:12], "little"))
            channel.sent.set()
        if channel.ended is not None:
            return channel.ended


# The handshake checks access itself (to answer refusals in the error shape before the
# upgrade); the declaration is what the role x route matrix reads.
@router.websocket("/ws/teleop", dependencies=[Depends(declares(Permission.demonstrations_record))])
async def teleop(websocket: WebSocket) -> None:
    """Drive the arena (WASD key states in, frames out) and record every step."""
    checked = await _check(websocket)
    if checked is None:
        return
    principal, variant, mode, on_fall = checked
    assert principal.user_id is not None
    settings = websocket.app.state.settings
    hub = _hub(websocket)
    recorded, unsafe = await run_in_threadpool(
        _episodes_recorded, websocket, principal.user_id, variant
    )
    await websocket.accept()
    hello: dict[str, Any] = {
        "type": "hello",
        "protocol": PROTOCOL_VERSION,
        "variant": variant,
        "mode": mode,
        "tick_hz": settings.teleop_tick_hz if mode == "realtime" else None,
        "max_steps": _episode_steps(),
        "width": 96,
        "height": 72,
        "header_bytes": HEADER_BYTES,
        "input_bytes": INPUT_BYTES,
        "episodes_recorded": recorded,
        "unsafe_recorded": unsafe,
        "on_fall": on_fall,
        "recovered": await run_in_threadpool(_recovered, websocket, principal.user_id),
    }
    await websocket.send_text(json.dumps(hello))
    channel = await hub.open(
        variant=variant,
        mode=mode,
        user_id=principal.user_id,
        episodes_recorded=recorded,
        on_fall=on_fall,
    )
    receiver = asyncio.create_task(
        _receive_inputs(websocket, hub, channel, settings.teleop_idle_timeout_seconds)
    )
    sender = asyncio.create_task(_send_outputs(websocket, channel))
    outcome: tuple[int, str] | None = None
    try:
        done, _ = await asyncio.wait({receiver, sender}, return_when=asyncio.FIRST_COMPLETED)
        for task in done:
            with contextlib.suppress(Exception):  # a client gone mid-send: just clean up
                outcome = outcome or task.result()
    finally:
        for task in (receiver, sender):
            task.cancel()
        hub.close(channel)
    with contextlib.suppress(RuntimeError, OSError, WebSocketDisconnect):
        code, reason = outcome or (CLOSE_NORMAL, "")
        await websocket.close(code=code, reason=reason)
