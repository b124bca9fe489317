"""The content-addressed artifact store: large binary data under the data folder.

Every blob is stored under its SHA-256 (``<root>/sha256/ab/abcdef...``), written to a
temporary file, fsynced and renamed into place, so a reader sees either nothing or the whole
blob, and a crash never leaves a truncated artifact under a real name. SQL rows hold the
hashes. Identical content is stored once.

Formats the backend writes (helpers below):

- frames: a deterministic ``.npz`` with one array ``frames``, uint8 (N, 72, 96, 3)
  (:meth:`ArtifactStore.put_frames` / :meth:`ArtifactStore.load_frames`);
- JSON: UTF-8 JSON (:meth:`ArtifactStore.put_json`), e.g. a demonstration's per-step infos;
- folders (checkpoints): each file a blob, plus a JSON manifest blob whose hash names the
  folder (:meth:`ArtifactStore.put_dir` / :meth:`ArtifactStore.materialize_dir`).

Derived files (clip sprite sheets and MP4s, dataset exports) are cached under
``<root>/derived/`` by a key built from the hashes they derive from, written the same way.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import shutil
import tempfile
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

HASH_PATTERN = re.compile(r"^[0-9a-f]{64}$")
MANIFEST_FORMAT = "request3d-dir-v1"
_CHUNK = 1 << 20
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)


class ArtifactNotFound(LookupError):
    """No artifact with this hash in the store."""


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def zip_member(name: str, *, compresslevel: int) -> zipfile.ZipInfo:
    """A deflated zip member with a fixed timestamp (so equal content gives equal bytes).

    ``ZipFile.open`` with a ``ZipInfo`` ignores the archive's ``compresslevel`` (zlib's
    default 6 then: 2-4x the CPU of level 3 on frames, for a quarter fewer bytes), so the
    member carries its own.
    """
    info = zipfile.ZipInfo(name, date_time=_ZIP_EPOCH)
    info.compress_type = zipfile.ZIP_DEFLATED
    level = "compress_level" if hasattr(info, "compress_level") else "_compresslevel"
    setattr(info, level, compresslevel)  # public from Python 3.13
    return info


def write_npz(arrays: dict[str, np.ndarray], *, compresslevel: int = 3) -> bytes:
    """An ``.npz`` (readable by ``np.load``) whose bytes depend only on the arrays.

    ``np.savez_compressed`` stamps the current time into the zip, so equal arrays would get
    different hashes; fixed timestamps keep content addressing deduplicating.
    """
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, array in arrays.items():
            with zf.open(
                zip_member(f"{name}.npy", compresslevel=compresslevel), "w", force_zip64=True
            ) as f:
                np.lib.format.write_array(f, np.asarray(array), allow_pickle=False)
    return buf.getvalue()


class ArtifactStore:
    """Blobs by SHA-256 under one root folder (shared by all machines in the scaled mode)."""

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)

    @classmethod
    def from_settings(cls, settings: Any) -> ArtifactStore:
        """The store at ``settings.resolved_artifacts_dir``."""
        return cls(settings.resolved_artifacts_dir)

    # -- paths ------------------------------------------------------------------------------

    def path_for(self, digest: str) -> Path:
        """Where the blob with this hash lives (whether or not it exists)."""
        if not HASH_PATTERN.fullmatch(digest):
            raise ValueError(f"not a SHA-256 hex digest: {digest!r}")
        return self.root / "sha256" / digest[:2] / digest

    def exists(self, digest: str) -> bool:
        """True if the blob is in the store."""
        return HASH_PATTERN.fullmatch(digest) is not None and self.path_for(digest).is_file()

    def _tmp_dir(self) -> Path:
        tmp = self.root / "tmp"
        tmp.mkdir(parents=True, exist_ok=True)
        return tmp

    def _commit(self, tmp_path: Path, final: Path) -> None:
        final.parent.mkdir(parents=True, exist_ok=True)
        if final.exists():  # same content already stored
            tmp_path.unlink(missing_ok=True)
            return
        os.replace(tmp_path, final)
        _fsync_dir(final.parent)

    def _write_stream(self, chunks: Iterator[bytes]) -> str:
        digest = hashlib.sha256()
        fd, name = tempfile.mkstemp(dir=self._tmp_dir(), prefix="put-")
        tmp_path = Path(name)
        try:
            with os.fdopen(fd, "wb") as f:
                for chunk in chunks:
                    digest.update(chunk)
                    f.write(chunk)
                f.flush()
                os.fsync(f.fileno())
            hexdigest = digest.hexdigest()
            self._commit(tmp_path, self.path_for(hexdigest))
            return hexdigest
        except BaseException:
            tmp_path.unlink(missing_ok=True)
            raise

    # -- writing ----------------------------------------------------------------------------

    def put_bytes(self, data: bytes) -> str:
        """Store bytes; returns their SHA-256 hex digest."""
        return self._write_stream(iter([data]))

    def put_file(self, path: Path | str) -> str:
        """Store a file's content (copied, streamed); returns its SHA-256 hex digest."""

        def chunks() -> Iterator[bytes]:
            with open(path, "rb") as f:
                while chunk := f.read(_CHUNK):
                    yield chunk

        return self._write_stream(chunks())

    def put_dir(self, path: Path | str) -> str:
        """Store a folder (e.g. a checkpoint): every file, then a manifest; returns its hash.

        The manifest is JSON ``{"format": "request3d-dir-v1", "files": [{"path", "sha256",
        "size"}, ...]}`` with paths relative to the folder, sorted.
        """
        root = Path(path)
        if not root.is_dir():
            raise NotADirectoryError(f"put_dir needs a folder, got {root}")
        files = []
        for file in sorted(p for p in root.rglob("*") if p.is_file()):
            files.append(
                {
                    "path": file.relative_to(root).as_posix(),
                    "sha256": self.put_file(file),
                    "size": file.stat().st_size,
                }
            )
        return self.put_json({"format": MANIFEST_FORMAT, "files": files})

    def put_json(self, obj: Any) -> str:
        """Store a JSON document (sorted keys, UTF-8); returns its hash."""
        return self.put_bytes(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode())

    def put_frames(self, frames: np.ndarray) -> str:
        """Store frames uint8 (N, H, W, 3) as a deterministic npz with key ``frames``."""
        frames = np.asarray(frames)
        if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
            raise ValueError(
                f"frames must be uint8 (N, H, W, 3), got {frames.dtype} {frames.shape}"
            )
        return self.put_bytes(write_npz({"frames": frames}))

    # -- reading ----------------------------------------------------------------------------

    def _existing(self, digest: str) -> Path:
        path = self.path_for(digest)
        if not path.is_file():
            raise ArtifactNotFound(f"no artifact {digest} under {self.root}")
        return path

    def get_bytes(self, digest: str) -> bytes:
        """The bytes of a blob."""
        return self._existing(digest).read_bytes()

    def load_json(self, digest: str) -> Any:
        """A JSON blob, parsed."""
        return json.loads(self.get_bytes(digest))

    def load_frames(self, digest: str) -> np.ndarray:
        """Frames stored by :meth:`put_frames`."""
        with np.load(self._existing(digest), allow_pickle=False) as z:
            return z["frames"]

    def frames_shape(self, digest: str) -> tuple[int, ...]:
        """The shape of frames stored by :meth:`put_frames`, read from the npy header only."""
        with zipfile.ZipFile(self._existing(digest)) as zf, zf.open("frames.npy") as f:
            major, _ = np.lib.format.read_magic(f)
            read = (
                np.lib.format.read_array_header_1_0
                if major == 1
                else np.lib.format.read_array_header_2_0
            )
            shape, _, _ = read(f)
        return tuple(shape)

    def read_manifest(self, digest: str) -> dict:
        """The manifest of a folder stored by :meth:`put_dir`."""
        manifest = self.load_json(digest)
        if not isinstance(manifest, dict) or manifest.get("format") != MANIFEST_FORMAT:
            raise ValueError(f"artifact {digest} is not a folder manifest")
        return manifest

    def materialize_dir(self, digest: str, dest: Path | str) -> Path:
        """Recreate a folder stored by :meth:`put_dir` under ``dest``; returns ``dest``."""
        dest = Path(dest)
        for entry in self.read_manifest(digest)["files"]:
            target = dest / entry["path"]
            if not target.resolve().is_relative_to(dest.resolve()):
                raise ValueError(f"manifest path escapes the folder: {entry['path']!r}")
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(self._existing(entry["sha256"]), target)
        return dest

    # -- derived files ----------------------------------------------------------------------

    def derived(self, key: str, build: Callable[[Path], object]) -> Path:
        """A cached file derived from artifacts, built once by ``build(tmp_path)``.

        ``key`` must name the inputs and the format version (e.g. ``"<frames hash>.sprite-v1
        .png"``) so that the file at a key never changes. Concurrent builders write the same
        content; the atomic rename keeps one.
        """
        if "/" in key or key.startswith("."):
            raise ValueError(f"bad derived key {key!r}")
        final = self.root / "derived" / key[:2] / key
        if final.is_file():
            return final
        fd, name = tempfile.mkstemp(dir=self._tmp_dir(), prefix="derived-")
        os.close(fd)
        tmp_path = Path(name)
        try:
            build(tmp_path)
            with open(tmp_path, "rb") as f:
                os.fsync(f.fileno())
            self._commit(tmp_path, final)
        except BaseException:
            tmp_path.unlink(missing_ok=True)
            raise
        return final
