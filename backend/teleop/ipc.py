"""Messages between the web process and its arena processes, over a Unix socket pair.

Each message: ``u32 length`` (of what follows), ``u8 type``, ``u32 session id``, payload.
Little-endian. The web process owns the WebSockets; an arena process owns the simulators.
"""

from __future__ import annotations

import struct

PREFIX = struct.Struct("<IBI")
PREFIX_BYTES = PREFIX.size  # 9
BODY_PREFIX = 5  # type + session id, counted in the length

# web -> arena
CONFIG = 0  # JSON: what the arena process needs from the settings (first message)
OPEN = 1  # JSON: {"variant", "mode", "user_id", "episodes_recorded"}
INPUT = 2  # the client's 5-byte input message, already checked
CLOSE = 3  # the client left: store what was recorded, flagged incomplete
PREPARE = 4  # JSON {"variant"}: build a spare arena of it now (a record page opened); no session
# arena -> web
FRAME = 10  # a frame message, ready to send to the client as is
TEXT = 11  # a JSON text message for the client
END = 12  # JSON {"code", "reason"}: the arena ended this session
EPISODE = 13  # JSON {"episode", "seed", "controller_seed"}: an episode started (not for the client)


def pack(kind: int, session_id: int, payload: bytes = b"") -> bytes:
    """One message."""
    return PREFIX.pack(BODY_PREFIX + len(payload), kind, session_id) + payload


def pack_into(out: bytearray, kind: int, session_id: int, *payload: bytes | memoryview) -> None:
    """Append one message to ``out``; its payload is the ``payload`` parts, in order (no
    intermediate bytes object is made of them)."""
    out += PREFIX.pack(BODY_PREFIX + sum(len(part) for part in payload), kind, session_id)
    for part in payload:
        out += part


class Unpacker:
    """Splits a byte stream into messages."""

    def __init__(self) -> None:
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[tuple[int, int, bytes]]:
        """Add received bytes; returns the complete messages as (type, session id, payload)."""
        self._buffer += data
        out = []
        view = self._buffer
        start = 0
        while len(view) - start >= PREFIX_BYTES:
            length, kind, session_id = PREFIX.unpack_from(view, start)
            end = start + 4 + length
            if end > len(view):
                break
            out.append((kind, session_id, bytes(view[start + PREFIX_BYTES : end])))
            start = end
        del self._buffer[:start]
        return out
