"""The teleop wire format byte by byte, the IPC framing, and the latest-frame slot."""

from __future__ import annotations

import asyncio
import struct

import pytest

from backend.teleop import ipc
from backend.teleop.hub import Channel
from backend.teleop.protocol import (
    FrameHeader,
    ProtocolError,
    decode_frame,
    encode_frame,
    encode_input,
    parse_input,
)


def test_input_message_is_five_little_endian_bytes() -> None:
    assert encode_input(258, 0b1001) == b"\x02\x01\x00\x00\x09"
    parsed = parse_input(b"\x02\x01\x00\x00\x09", last_seq=0)
    assert (parsed.seq, parsed.keys) == (258, 0b1001)


@pytest.mark.parametrize(
    ("data", "last_seq", "code", "words"),
    [
        (b"\x01\x00\x00\x00", 0, 1007, "exactly 5 bytes"),
        (b"\x01\x00\x00\x00\x00\x00", 0, 1007, "exactly 5 bytes"),
        (b"\x01\x00\x00\x00\x10", 0, 1007, "bits above bit3"),
        (b"\x05\x00\x00\x00\x01", 5, 1007, "does not increase"),
        (b"\x00" * 65, 0, 1009, "inputs are 5 bytes"),
    ],
)
def test_bad_inputs_are_protocol_errors(data: bytes, last_seq: int, code: int, words: str) -> None:
    with pytest.raises(ProtocolError, match=words) as info:
        parse_input(data, last_seq)
    assert info.value.code == code


def test_frame_header_layout() -> None:
    header = FrameHeader(
        episode=3, step=899, last_seq=70000, apples=2, violations=300, episode_end=True
    )
    data = encode_frame(header, b"JPEG")
    assert len(data) == 16 + 4 and data[16:] == b"JPEG"
    assert struct.unpack("<BBHIIBBH", data[:16]) == (1, 0b001, 3, 899, 70000, 2, 255, 0)
    decoded, jpeg = decode_frame(data)
    assert jpeg == b"JPEG"
    assert (decoded.episode, decoded.step, decoded.last_seq, decoded.violations) == (
        3,
        899,
        70000,
        255,
    )
    start = encode_frame(FrameHeader(episode=1, step=0, last_seq=0, episode_start=True), b"")
    assert start[1] == 0b100
    unsafe = encode_frame(FrameHeader(episode=1, step=5, last_seq=2, unsafe=True), b"")
    assert unsafe[1] == 0b010


def test_ipc_unpacker_reassembles_split_messages() -> None:
    stream = ipc.pack(ipc.FRAME, 7, b"abc") + ipc.pack(ipc.CLOSE, 8) + ipc.pack(ipc.TEXT, 9, b"{}")
    unpacker = ipc.Unpacker()
    got = []
    for i in range(0, len(stream), 4):
        got += unpacker.feed(stream[i : i + 4])
    assert got == [(ipc.FRAME, 7, b"abc"), (ipc.CLOSE, 8, b""), (ipc.TEXT, 9, b"{}")]


def _frame(step: int, **flags: bool) -> bytes:
    return encode_frame(FrameHeader(episode=1, step=step, last_seq=step, **flags), b"j")


def test_latest_frame_slot_keeps_only_the_newest_frame_but_every_boundary() -> None:
    async def scenario() -> None:
        channel = Channel(1, lockstep=False)
        for step in range(1, 6):  # the client is not reading
            channel.put_frame(_frame(step))
        assert [decode_frame(f)[0].step for f in channel.frames] == [5]
        assert channel.dropped == 4
        channel.put_frame(_frame(6, episode_end=True))
        channel.put_frame(_frame(0, episode_start=True))
        channel.put_frame(_frame(1))
        channel.put_frame(_frame(2))
        steps = [decode_frame(f)[0].step for f in channel.frames]
        assert steps == [6, 0, 2]  # 5 replaced by the episode end; 1 replaced by 2
        lockstep = Channel(2, lockstep=True)
        for step in range(5):
            lockstep.put_frame(_frame(step))
        assert len(lockstep.frames) == 5 and lockstep.dropped == 0

    asyncio.run(scenario())


def test_pack_header_is_encode_headers_bytes() -> None:
    from backend.teleop.protocol import encode_header, pack_header

    header = FrameHeader(
        episode=70000, step=12, last_seq=2**33 + 5, apples=300, violations=3, unsafe=True
    )
    assert pack_header(
        flags=header.flags,
        episode=header.episode,
        step=header.step,
        last_seq=header.last_seq,
        apples=header.apples,
        violations=header.violations,
    ) == encode_header(header)
