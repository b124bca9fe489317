"""The teleop wire protocol (``WS /ws/teleop``), byte by byte; ``docs/teleop.md`` explains it.

Client to server: binary messages of exactly 5 bytes, one per change of the held keys (or
more often; the server applies the latest it has at each tick)::

    offset size type  field
    0      4    u32   seq   input sequence number; 1 for the first, strictly increasing
    4      1    u8    keys  bit0 = W, bit1 = A, bit2 = S, bit3 = D; bits 4-7 zero

Server to client: one binary message per step with a 16-byte header, then a JPEG::

    offset size type  field
    0      1    u8    version   1
    1      1    u8    flags     bit0 = last frame of its episode, bit1 = unsafe this step,
                                bit2 = first frame of an episode (the reset observation)
    2      2    u16   episode   episode number in this connection, from 1
    4      4    u32   step      steps taken in this episode (0 = the reset frame)
    8      4    u32   last_seq  seq of the last input applied at this step (0 = none yet)
    12     1    u8    apples    apples eaten so far in this episode
    13     1    u8    violations  unsafe steps so far in this episode (255 = 255 or more)
    14     2    u16   reserved  0
    16     ...        JPEG      the first-person frame, 96x72

plus JSON text messages (``hello`` first, ``episode_end`` after each stored episode).
All integers are little-endian.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

PROTOCOL_VERSION = 1

INPUT = struct.Struct("<IB")
INPUT_BYTES = INPUT.size  # 5
HEADER = struct.Struct("<BBHIIBBH")
HEADER_BYTES = HEADER.size  # 16
MAX_MESSAGE_BYTES = 64  # anything larger from a client closes the connection (1009)

FLAG_EPISODE_END = 1
FLAG_UNSAFE = 2
FLAG_EPISODE_START = 4

# WebSocket close codes the server uses.
CLOSE_NORMAL = 1000  # the client left, or the server is shutting down
CLOSE_GOING_AWAY = 1001  # the server is shutting down
CLOSE_UNSUPPORTED = 1003  # a text message from the client (inputs are binary)
CLOSE_INVALID = 1007  # a malformed input message (size, key bits, seq not increasing)
CLOSE_POLICY = 1008  # too many messages per second, or idle for too long
CLOSE_TOO_BIG = 1009  # a message larger than MAX_MESSAGE_BYTES
CLOSE_INTERNAL = 1011  # the arena failed
CLOSE_TRY_AGAIN = 1013  # the server has no room for another teleop session right now
CLOSE_DISCARD = 4000  # from the client: finished, and the episode in progress is not kept


class ProtocolError(ValueError):
    """A client message that breaks the protocol; ``code`` is the close code to use."""

    def __init__(self, message: str, code: int = CLOSE_INVALID) -> None:
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class Input:
    """One input message."""

    seq: int
    keys: int


def parse_input(data: bytes, last_seq: int) -> Input:
    """Decode an input message, checking its size, its key bits and that seq increases."""
    if len(data) > MAX_MESSAGE_BYTES:
        raise ProtocolError(
            f"message of {len(data)} bytes; inputs are {INPUT_BYTES} bytes", CLOSE_TOO_BIG
        )
    if len(data) != INPUT_BYTES:
        raise ProtocolError(
            f"input messages are exactly {INPUT_BYTES} bytes (u32 seq, u8 keys), got {len(data)}"
        )
    seq, keys = INPUT.unpack(data)
    if keys > 0x0F:
        raise ProtocolError(f"keys byte {keys:#04x} has bits above bit3 set (bit0..3 = W,A,S,D)")
    if seq <= last_seq:
        raise ProtocolError(f"input seq {seq} does not increase (last was {last_seq})")
    return Input(seq, keys)


def encode_input(seq: int, keys: int) -> bytes:
    """An input message (for clients and tests)."""
    return INPUT.pack(seq, keys)


@dataclass(frozen=True)
class FrameHeader:
    """The header of a frame message."""

    episode: int
    step: int
    last_seq: int
    apples: int = 0
    violations: int = 0
    episode_end: bool = False
    unsafe: bool = False
    episode_start: bool = False

    @property
    def flags(self) -> int:
        return (
            (FLAG_EPISODE_END if self.episode_end else 0)
            | (FLAG_UNSAFE if self.unsafe else 0)
            | (FLAG_EPISODE_START if self.episode_start else 0)
        )


def pack_header(
    *, flags: int, episode: int, step: int, last_seq: int, apples: int, violations: int
) -> bytes:
    """A frame message's 16-byte header from its fields (the arena's per-frame path)."""
    return HEADER.pack(
        PROTOCOL_VERSION,
        flags,
        episode & 0xFFFF,
        step,
        last_seq & 0xFFFFFFFF,
        min(apples, 255),
        min(violations, 255),
        0,
    )


def encode_header(header: FrameHeader) -> bytes:
    """A frame message's 16-byte header (the JPEG follows it)."""
    return pack_header(
        flags=header.flags,
        episode=header.episode,
        step=header.step,
        last_seq=header.last_seq,
        apples=header.apples,
        violations=header.violations,
    )


def encode_frame(header: FrameHeader, jpeg: bytes) -> bytes:
    """A frame message: the 16-byte header, then the JPEG."""
    return encode_header(header) + jpeg


def decode_frame(data: bytes) -> tuple[FrameHeader, bytes]:
    """Split a frame message into its header and JPEG (for clients and tests)."""
    if len(data) < HEADER_BYTES:
        raise ValueError(f"a frame message has at least {HEADER_BYTES} bytes, got {len(data)}")
    version, flags, episode, step, last_seq, apples, violations, _ = HEADER.unpack_from(data)
    if version != PROTOCOL_VERSION:
        raise ValueError(f"unknown frame version {version}")
    header = FrameHeader(
        episode=episode,
        step=step,
        last_seq=last_seq,
        apples=apples,
        violations=violations,
        episode_end=bool(flags & FLAG_EPISODE_END),
        unsafe=bool(flags & FLAG_UNSAFE),
        episode_start=bool(flags & FLAG_EPISODE_START),
    )
    return header, data[HEADER_BYTES:]
