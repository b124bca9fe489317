"""The artifact store's npz blobs: deterministic bytes, at the compression level asked for."""

from __future__ import annotations

import io
import zipfile
import zlib

import numpy as np

from backend.artifacts import write_npz


def _frames() -> np.ndarray:
    # Smooth gradients with a little noise: compressible, and zlib's levels differ on it.
    rng = np.random.default_rng(0)
    ramp = np.linspace(0, 200, 96, dtype=np.float32)[None, None, :, None]
    frames = ramp + rng.integers(0, 8, (20, 72, 96, 3))
    return frames.astype(np.uint8)


def test_equal_arrays_give_equal_bytes() -> None:
    frames = _frames()
    assert write_npz({"frames": frames}) == write_npz({"frames": frames.copy()})
    with np.load(io.BytesIO(write_npz({"frames": frames}))) as z:
        np.testing.assert_array_equal(z["frames"], frames)


def test_the_compression_level_is_the_one_asked_for() -> None:
    frames = _frames()
    payload = io.BytesIO()
    np.lib.format.write_array(payload, frames, allow_pickle=False)
    for level in (1, 3, 9):
        blob = write_npz({"frames": frames}, compresslevel=level)
        with zipfile.ZipFile(io.BytesIO(blob)) as zf:
            (info,) = zf.infolist()
        # A raw deflate stream at that level is exactly what the member holds.
        deflate = zlib.compressobj(level, zlib.DEFLATED, -15)
        expected = deflate.compress(payload.getvalue()) + deflate.flush()
        assert info.compress_size == len(expected), level
