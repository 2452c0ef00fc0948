"""Rendered episodes as GIF / MP4 files.

Frames are ``(F, H, W, 3)`` uint8 RGB arrays, as recorded by the closed loop
with ``render=True`` (``EpisodeResult.trajectory["frames"]``, F = S + 1).
GIFs need Pillow; MP4s need imageio and imageio-ffmpeg (``pip install
torchprobe[plots] imageio-ffmpeg``). Both are imported only when used.

:func:`ensure_runtime_dir` is called before the first frame is rendered (by
``torchprobe run`` and ``torchprobe eval``): highway-env renders with pygame,
whose SDL prints ``error: XDG_RUNTIME_DIR is invalid or not set`` when that
variable is unset (containers, cron, ssh without a login session).
"""
from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Optional, Sequence, Union

import numpy as np

PathLike = Union[str, Path]


def ensure_runtime_dir() -> str:
    """Give SDL (pygame, which highway-env renders with) a runtime folder where
    ``XDG_RUNTIME_DIR`` is unset or not a folder: a private one (mode 0700, made
    by ``tempfile.mkdtemp``, removed at exit) is put in ``os.environ``. Call it
    before pygame initialises its display (the first ``env.render()``); it
    leaves ``SDL_VIDEODRIVER`` alone (``dummy`` renders black frames). Returns
    the folder in use. Idempotent.
    """
    current = os.environ.get("XDG_RUNTIME_DIR")
    if current and os.path.isdir(current):
        return current
    import atexit
    import shutil
    import tempfile

    path = tempfile.mkdtemp(prefix="torchprobe-xdg-")  # mode 0700
    os.environ["XDG_RUNTIME_DIR"] = path
    atexit.register(shutil.rmtree, path, ignore_errors=True)
    return path


def check_frames(frames, name: str = "frames") -> np.ndarray:
    """``frames`` as a C-contiguous ``(F, H, W, 3)`` uint8 array with F >= 1, or a
    ValueError / TypeError naming ``name``. Never converts the dtype: a float
    array in [0, 1] silently cast to uint8 would be all black."""
    if not isinstance(frames, np.ndarray):
        raise TypeError(f"{name}: expected a numpy array (F, H, W, 3) uint8, got {type(frames).__name__}")
    if frames.dtype != np.uint8:
        raise TypeError(f"{name}: expected dtype uint8, got {frames.dtype}")
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (F, H, W, 3), got {tuple(frames.shape)}")
    if frames.shape[0] < 1 or frames.shape[1] < 1 or frames.shape[2] < 1:
        raise ValueError(f"{name}: expected at least one non-empty frame, got shape {tuple(frames.shape)}")
    return np.ascontiguousarray(frames)


def _check_fps(fps: float) -> float:
    fps = float(fps)
    if not fps > 0:
        raise ValueError(f"fps: expected a positive frame rate, got {fps}")
    return fps


def _pil():
    try:
        from PIL import Image, ImageDraw
    except ImportError as e:  # pragma: no cover - Pillow comes with matplotlib
        raise ImportError("torchprobe.report.video needs Pillow: pip install torchprobe[plots]") from e
    return Image, ImageDraw


def gif_bytes(frames: np.ndarray, fps: float = 10.0, scale: float = 1.0) -> bytes:
    """An animated GIF (looping) of ``frames (F, H, W, 3)`` uint8 as bytes.

    ``scale`` < 1 shrinks each frame (e.g. for a TensorBoard copy). GIF delays
    are whole centiseconds, so 10 fps plays exactly. Pillow merges consecutive
    identical frames into one (their delays summed): playback time is kept, the
    stored frame count can be smaller.
    """
    frames = check_frames(frames)
    fps = _check_fps(fps)
    Image, _ = _pil()
    images = [Image.fromarray(f) for f in frames]
    if scale != 1.0:
        if not 0 < scale <= 1:
            raise ValueError(f"scale: expected a value in (0, 1], got {scale}")
        size = (max(1, round(frames.shape[2] * scale)), max(1, round(frames.shape[1] * scale)))
        images = [im.resize(size, Image.BILINEAR) for im in images]
    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], duration=1000.0 / fps, loop=0)
    return buf.getvalue()


def write_gif(frames: np.ndarray, path: PathLike, fps: float = 10.0) -> Path:
    """Write ``frames (F, H, W, 3)`` uint8 as a looping GIF at ``fps`` [1/s];
    returns the path (parent folders are created)."""
    data = gif_bytes(frames, fps)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


def mp4_available() -> bool:
    """Whether :func:`write_mp4` can run (imageio and imageio-ffmpeg importable)."""
    from importlib.util import find_spec

    return find_spec("imageio") is not None and find_spec("imageio_ffmpeg") is not None


def write_mp4(frames: np.ndarray, path: PathLike, fps: float = 10.0) -> Path:
    """Write ``frames (F, H, W, 3)`` uint8 as an H.264 MP4 at ``fps`` [1/s].

    Odd heights / widths are padded by one black row / column (yuv420p needs
    even sizes). Raises ImportError when imageio or imageio-ffmpeg is missing.
    """
    frames = check_frames(frames)
    fps = _check_fps(fps)
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (imageio's ffmpeg plugin needs it)
    except ImportError as e:
        raise ImportError("write_mp4 needs imageio and imageio-ffmpeg: "
                          "pip install torchprobe[plots] imageio-ffmpeg (or use write_gif)") from e
    F, H, W, _ = frames.shape
    if H % 2 or W % 2:
        frames = np.pad(frames, ((0, 0), (0, H % 2), (0, W % 2), (0, 0)))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # macro_block_size=1: imageio would otherwise rescale to multiples of 16
    imageio.mimwrite(str(path), list(frames), fps=fps, codec="libx264", pixelformat="yuv420p",
                     macro_block_size=1)
    return path


def annotate(frames: np.ndarray, texts: Union[str, Sequence[Optional[str]]], position: tuple[int, int] = (6, 4),
             color: tuple[int, int, int] = (255, 255, 255), background: Optional[tuple[int, int, int]] = (0, 0, 0)
             ) -> np.ndarray:
    """A copy of ``frames (F, H, W, 3)`` uint8 with a text drawn on each frame.

    ``texts``: one string for every frame, or one per frame (None / "" leaves
    that frame as it is). ``position``: top-left corner in pixels (x, y);
    ``background``: a box behind the text for contrast, None for none.
    """
    frames = check_frames(frames)
    F = frames.shape[0]
    per_frame = [texts] * F if isinstance(texts, str) else list(texts)
    if len(per_frame) != F:
        raise ValueError(f"texts: expected one string or {F} (one per frame), got {len(per_frame)}")
    Image, ImageDraw = _pil()
    out = frames.copy()
    for i, text in enumerate(per_frame):
        if not text:
            continue
        im = Image.fromarray(out[i])
        draw = ImageDraw.Draw(im)
        if background is not None:
            box = draw.textbbox(position, str(text))
            draw.rectangle((box[0] - 2, box[1] - 2, box[2] + 2, box[3] + 2), fill=tuple(background))
        draw.text(position, str(text), fill=tuple(color))
        out[i] = np.asarray(im)
    return out
