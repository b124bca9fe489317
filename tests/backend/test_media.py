"""backend/media.py directly: the sprite sheet decodes (Pillow) to exactly the frames in their
grid cells, the MP4 decodes (PyAV) to H.264 yuv420p with every frame, at the right size and
rate, with its index first, and both are cached in the artifact store.

The route that serves them is in ``tests/backend/api/routes/test_sketch_queue.py``.
"""

from __future__ import annotations

import io
from pathlib import Path

import av
import numpy as np
import pytest
from PIL import Image

from backend import media
from backend.artifacts import ArtifactStore


def _noise(n: int, h: int = 72, w: int = 96, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, h, w, 3), dtype=np.uint8)


def _moving_square(n: int, h: int = 72, w: int = 96) -> np.ndarray:
    """Smooth frames a video codec keeps close: a grey ramp and a bright square moving right."""
    ramp = np.linspace(40, 200, w, dtype=np.float32)[None, :, None]
    frames = np.broadcast_to(ramp, (n, h, w, 3)).astype(np.uint8).copy()
    for i in range(n):
        x = 4 + 3 * i
        frames[i, 20:44, x : x + 24] = (230, 60, 30)
    return frames


def _decode(path: Path) -> tuple[list[np.ndarray], dict]:
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        info = {
            "codec": stream.codec_context.name,
            "pix_fmt": stream.codec_context.pix_fmt,
            "width": stream.codec_context.width,
            "height": stream.codec_context.height,
            "rate": stream.average_rate,
            "container_frames": stream.frames,
        }
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
    return frames, info


@pytest.mark.parametrize(
    ("frames", "columns", "rows"),
    [(50, 10, 5), (1, 1, 1), (7, 7, 1), (10, 10, 1), (11, 10, 2), (23, 10, 3), (0, 1, 0)],
)
def test_sprite_layout_fills_rows_of_ten(frames: int, columns: int, rows: int) -> None:
    layout = media.sprite_layout(frames, 96, 72)
    assert (layout.frames, layout.columns, layout.rows) == (frames, columns, rows)
    assert (layout.frame_width, layout.frame_height) == (96, 72)


@pytest.mark.parametrize("n", [50, 13, 3])
def test_sprite_sheet_is_a_lossless_png_of_the_frames_in_their_cells(n: int) -> None:
    frames = _noise(n, seed=n)
    png = media.sprite_sheet(frames)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    image = Image.open(io.BytesIO(png))
    assert image.format == "PNG" and image.mode == "RGB"
    layout = media.sprite_layout(n, 96, 72)
    assert image.size == (layout.columns * 96, layout.rows * 72)
    sheet = np.asarray(image)
    for i in range(layout.rows * layout.columns):
        r, c = divmod(i, layout.columns)
        cell = sheet[r * 72 : (r + 1) * 72, c * 96 : (c + 1) * 96]
        if i < n:
            np.testing.assert_array_equal(cell, frames[i], err_msg=f"frame {i}")
        else:
            assert not cell.any(), f"cell {i} after the last frame is not blank"


def test_h264_mp4_decodes_to_every_frame_at_the_rate_and_size(tmp_path: Path) -> None:
    frames = _moving_square(20)
    path = tmp_path / "clip.mp4"
    media.h264_mp4(frames, path)
    decoded, info = _decode(path)
    assert info["codec"] == "h264" and info["pix_fmt"] == "yuv420p"
    assert (info["width"], info["height"]) == (96, 72)
    assert info["rate"] == media.VIDEO_FPS
    assert len(decoded) == 20
    for i, (got, want) in enumerate(zip(decoded, frames, strict=True)):
        assert got.shape == (72, 96, 3)
        error = np.abs(got.astype(np.int16) - want.astype(np.int16)).mean()
        assert error < 6, f"frame {i} is off by {error:.1f} on average"
    # The square moves: each decoded frame is nearest to its own source frame.
    for i, got in enumerate(decoded):
        errors = [np.abs(got.astype(np.int16) - f.astype(np.int16)).mean() for f in frames]
        assert int(np.argmin(errors)) == i
    # +faststart: the index (moov) comes before the media data, so playback starts at once.
    data = path.read_bytes()
    assert 0 < data.index(b"moov") < data.index(b"mdat")


def test_h264_mp4_pads_odd_sizes_and_takes_the_rate(tmp_path: Path) -> None:
    frames = _moving_square(6, h=71, w=95)
    path = tmp_path / "odd.mp4"
    media.h264_mp4(frames, path, fps=5)
    decoded, info = _decode(path)
    assert (info["width"], info["height"]) == (96, 72)  # even, for yuv420p
    assert info["rate"] == 5
    assert len(decoded) == 6
    # The frame sits top-left; the padding repeats the last row and column.
    error = np.abs(decoded[0][:71, :95].astype(np.int16) - frames[0].astype(np.int16)).mean()
    assert error < 6
    edge = np.abs(decoded[0][71, :95].astype(np.int16) - frames[0][70].astype(np.int16)).mean()
    assert edge < 12


def test_clip_media_renders_once_and_caches_under_the_frames_hash(tmp_path: Path) -> None:
    store = ArtifactStore(tmp_path / "artifacts")
    frames = _moving_square(12)
    digest = store.put_frames(frames)
    clip = media.clip_media(store, digest)
    assert clip.layout == media.sprite_layout(12, 96, 72)
    assert clip.sprite.name == f"{digest}.{media.SPRITE_VERSION}.png"
    assert clip.video.name == f"{digest}.{media.VIDEO_VERSION}.mp4"
    assert clip.sprite.read_bytes() == media.sprite_sheet(frames)
    decoded, _ = _decode(clip.video)
    assert len(decoded) == 12
    # A second request finds the files: same paths, not rebuilt.
    stamps = (clip.sprite.stat().st_mtime_ns, clip.video.stat().st_mtime_ns)
    assert media.sprite_path(store, digest) == clip.sprite
    assert media.video_path(store, digest) == clip.video
    assert (clip.sprite.stat().st_mtime_ns, clip.video.stat().st_mtime_ns) == stamps
    # Other frames, other files.
    other = media.clip_media(store, store.put_frames(_noise(12)))
    assert other.sprite != clip.sprite and other.video != clip.video
    assert other.sprite.read_bytes() != clip.sprite.read_bytes()
