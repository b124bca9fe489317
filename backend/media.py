"""Clip media: a sprite sheet for frame-exact scrubbing and an H.264 MP4 for playback.

- Sprite sheet: PNG (lossless, so every frame is exactly the frame; JPEG's 16x16 chroma
  blocks would bleed across the 72-pixel frame rows), frames left to right, top to bottom
  in a grid of ``SPRITE_COLUMNS`` columns (10x5 for a 50-frame clip of 96x72 frames).
- Video: H.264 (libx264), yuv420p, ``+faststart``, even dimensions, ``VIDEO_FPS`` frames
  per second: what Chromium plays (OpenCV's mp4v it refuses, see PLATFORM-NOTES).

Both are derived from the clip's frames artifact and cached in the artifact store under a
key of the frames hash and the format version, rendered on first request.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
from PIL import Image

from backend.artifacts import ArtifactStore

SPRITE_COLUMNS = 10
SPRITE_VERSION = "sprite-v1"
VIDEO_VERSION = "h264-v1"
VIDEO_FPS = 10
"""Playback rate of clip videos: 50 frames in 5 s, slow enough to judge each moment."""


@dataclass(frozen=True)
class SpriteLayout:
    """Where frame ``i`` is in a sprite sheet: column ``i % columns``, row ``i // columns``."""

    frames: int
    columns: int
    rows: int
    frame_width: int
    frame_height: int


def sprite_layout(frames: int, frame_width: int, frame_height: int) -> SpriteLayout:
    """The grid for ``frames`` frames."""
    columns = min(SPRITE_COLUMNS, max(frames, 1))
    return SpriteLayout(frames, columns, math.ceil(frames / columns), frame_width, frame_height)


def sprite_sheet(frames: np.ndarray) -> bytes:
    """PNG sprite sheet of frames uint8 (N, H, W, 3)."""
    n, h, w, _ = frames.shape
    layout = sprite_layout(n, w, h)
    sheet = np.zeros((layout.rows * h, layout.columns * w, 3), dtype=np.uint8)
    for i, frame in enumerate(frames):
        r, c = divmod(i, layout.columns)
        sheet[r * h : (r + 1) * h, c * w : (c + 1) * w] = frame
    buf = io.BytesIO()
    Image.fromarray(sheet).save(buf, format="PNG", optimize=False, compress_level=6)
    return buf.getvalue()


def h264_mp4(frames: np.ndarray, path: Path, *, fps: int = VIDEO_FPS) -> None:
    """Write frames uint8 (N, H, W, 3) as an H.264 yuv420p MP4 with +faststart."""
    n, h, w, _ = frames.shape
    # yuv420p needs even sizes: pad the right/bottom edge by repeating the last pixel.
    pad_h, pad_w = h % 2, w % 2
    if pad_h or pad_w:
        frames = np.pad(frames, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")
    with av.open(str(path), mode="w", format="mp4", options={"movflags": "+faststart"}) as out:
        stream = out.add_stream("libx264", rate=fps)
        stream.width = w + pad_w
        stream.height = h + pad_h
        stream.pix_fmt = "yuv420p"
        stream.time_base = Fraction(1, fps)
        stream.options = {"crf": "18", "preset": "veryfast", "tune": "animation"}
        for i, frame in enumerate(frames):
            video_frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
            video_frame.pts = i
            for packet in stream.encode(video_frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)


@dataclass(frozen=True)
class ClipMedia:
    """Paths of a clip's rendered media and its sprite layout."""

    sprite: Path
    video: Path
    layout: SpriteLayout


def sprite_path(store: ArtifactStore, frames_artifact: str) -> Path:
    """The clip's PNG sprite sheet (rendered and cached on first use)."""

    def build(tmp: Path) -> None:
        tmp.write_bytes(sprite_sheet(store.load_frames(frames_artifact)))

    return store.derived(f"{frames_artifact}.{SPRITE_VERSION}.png", build)


def video_path(store: ArtifactStore, frames_artifact: str) -> Path:
    """The clip's H.264 MP4 (rendered and cached on first use)."""

    def build(tmp: Path) -> None:
        h264_mp4(store.load_frames(frames_artifact), tmp)

    return store.derived(f"{frames_artifact}.{VIDEO_VERSION}.mp4", build)


def clip_media(store: ArtifactStore, frames_artifact: str) -> ClipMedia:
    """Render (or find) both media of a clip; synthesis jobs may call this to pre-render."""
    frames = store.load_frames(frames_artifact)
    n, h, w, _ = frames.shape
    return ClipMedia(
        sprite_path(store, frames_artifact),
        video_path(store, frames_artifact),
        sprite_layout(n, w, h),
    )
