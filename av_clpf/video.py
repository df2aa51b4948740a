"""Write H x W x 3 uint8 frames to an H.264 ``.mp4`` (imageio-ffmpeg) or a ``.gif``.

Writing is separate from drawing: any frame iterator (box-pushing or the AV scene) goes
through :func:`write_video`. The file appears atomically (temporary file, then rename).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from av_clpf.errors import InputError
from av_clpf.files import make_directory

SUFFIXES = (".mp4", ".gif")
"""Video containers :func:`write_video` writes."""
MACRO_BLOCK = 16
"""H.264 macro-block side [px]: frames are padded (edge pixels repeated) to multiples of it."""
CODEC = "libx264"
PIXEL_FORMAT = "yuv420p"
"""Chroma layout every common player decodes."""


def check_output(path: Path) -> Path:
    """Raise InputError (one line) unless ``path`` is a writable ``.mp4``/``.gif`` file path."""
    path = Path(path)
    if path.suffix.lower() not in SUFFIXES:
        raise InputError(f"{path}: video must end in {' or '.join(SUFFIXES)}")
    if path.is_dir():
        raise InputError(f"{path}: is a directory, not a video file")
    parent = path.parent
    existing = next((p for p in (parent, *parent.parents) if p.exists()), None)
    if existing is not None and not existing.is_dir():
        raise InputError(f"{path}: cannot write there ({existing} is not a directory)")
    try:
        make_directory(parent)
        with tempfile.NamedTemporaryFile(dir=parent, prefix=".probe", delete=True):
            pass
    except OSError as err:
        raise InputError(f"{path}: cannot write there ({err.strerror or err})") from None
    if path.exists() and not os.access(path, os.W_OK):
        raise InputError(f"{path}: cannot overwrite it (permission denied)")
    return path


def pad_frame(frame: np.ndarray, multiple: int = MACRO_BLOCK) -> np.ndarray:
    """Pad a uint8 [H, W, 3] frame on the bottom and right to multiples of ``multiple``."""
    h, w = frame.shape[:2]
    ph, pw = -h % multiple, -w % multiple
    return frame if not (ph or pw) else np.pad(frame, ((0, ph), (0, pw), (0, 0)), mode="edge")


def _checked(frames: Iterable[np.ndarray]) -> Iterator[np.ndarray]:
    shape = None
    for frame in frames:
        f = np.asarray(frame)
        if f.dtype != np.uint8 or f.ndim != 3 or f.shape[2] != 3:
            raise ValueError(f"frames must be uint8 [H, W, 3], got {f.dtype} {f.shape}")
        if shape is None:
            shape = f.shape
        elif f.shape != shape:
            raise ValueError(f"frame size changed from {shape} to {f.shape}")
        yield pad_frame(f)


def write_video(frames: Iterable[np.ndarray], path: Path, fps: float) -> int:
    """Encode frames to ``path`` (``.mp4``: H.264/yuv420p; ``.gif``: looping); returns the count.

    Raises:
        InputError: ``path`` is not a writable ``.mp4``/``.gif`` path, ``fps`` is not
            positive, or there are no frames.
    """
    import imageio.v2 as imageio

    path = check_output(Path(path))
    if not fps > 0:
        raise InputError(f"fps must be positive, got {fps}")
    suffix = path.suffix.lower()
    # Not mkstemp: ffmpeg creates the file, so it gets the usual umask mode, not 0600.
    tmp = path.parent / f".{path.stem}.{os.getpid()}.tmp{suffix}"
    count = 0
    try:
        if suffix == ".mp4":
            writer = imageio.get_writer(
                tmp,
                format="FFMPEG",
                fps=fps,
                codec=CODEC,
                pixelformat=PIXEL_FORMAT,
                macro_block_size=1,  # already padded; stops imageio resizing
                ffmpeg_log_level="error",
            )
        else:
            writer = imageio.get_writer(tmp, format="GIF", mode="I", duration=1000.0 / fps, loop=0)
        with writer:
            for frame in _checked(frames):
                writer.append_data(frame)
                count += 1
        if count == 0:
            raise InputError(f"{path}: no frames to write")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return count
