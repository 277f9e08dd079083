"""Videos of rendered frames: views side by side, upscaling, captions, and GIF (Pillow) or MP4 (ffmpeg) files.

Every function takes uint8 RGB arrays and paths; none knows an env, a policy or a file name of its own.
MP4 is written by piping raw frames into an ffmpeg executable: imageio-ffmpeg's bundled one (a dependency),
else `ffmpeg` on PATH. GIF needs only Pillow.
"""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path
from typing import Sequence

import numpy as np

from diwa.atomic_files import replaced_atomically
from diwa.errors import DiwaError

VIDEO_SUFFIXES = (".gif", ".mp4")


class VideoError(DiwaError):
    """A video that cannot be written: an unknown suffix, no ffmpeg for MP4, frames of the wrong shape."""


def check_video_path(path: str | Path) -> Path:
    """`path` as a Path, after checking that its suffix is one this module writes (.gif or .mp4)."""
    path = Path(path)
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise VideoError(f"{path}: unknown video type {path.suffix or '(no suffix)'!r} "
                         f"(allowed: {', '.join(VIDEO_SUFFIXES)})")
    return path


def side_by_side(views: Sequence[np.ndarray]) -> np.ndarray:
    """Views of equal shape (..., H, W, 3), left to right in the given order → (..., H, len(views)*W, 3)."""
    if not views:
        raise ValueError("side_by_side needs at least one view")
    shapes = {v.shape for v in views}
    if len(shapes) != 1:
        raise ValueError(f"views must share one shape, got {sorted(shapes)}")
    return np.concatenate(list(views), axis=-2)


def upscale(frames: np.ndarray, factor: int) -> np.ndarray:
    """Nearest-neighbour upscaling of (..., H, W, 3) by an integer factor → (..., factor*H, factor*W, 3)."""
    if factor < 1:
        raise VideoError(f"scale: must be at least 1, got {factor}")
    if factor == 1:
        return frames
    return frames.repeat(factor, axis=-3).repeat(factor, axis=-2)


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)  # FreeType's scalable default
    except (TypeError, ValueError, OSError, ImportError):
        return ImageFont.load_default()  # the bitmap one, fixed size


def caption(frames: np.ndarray, text: str) -> np.ndarray:
    """A copy of frames (T, H, W, 3) with `text` written in their top-left corner, white on a dark outline."""
    from PIL import Image, ImageDraw

    size = max(8, frames.shape[1] // 16)
    font = _font(size)
    out = np.empty_like(frames)
    for i, frame in enumerate(frames):
        image = Image.fromarray(frame)
        ImageDraw.Draw(image).text((size // 2, size // 3), text, fill=(255, 255, 255), font=font,
                                   stroke_width=max(1, size // 10), stroke_fill=(0, 0, 0))
        out[i] = np.asarray(image)
    return out


def framed(frame: np.ndarray, rgb: tuple[int, int, int], width: int) -> np.ndarray:
    """A copy of one frame (H, W, 3) with a border of colour `rgb`, `width` pixels wide, drawn inside it."""
    out = frame.copy()
    out[:width], out[-width:], out[:, :width], out[:, -width:] = rgb, rgb, rgb, rgb
    return out


def write_video(frames: np.ndarray, path: str | Path, fps: float) -> Path:
    """Write frames (T, H, W, 3) uint8 to `path` (.gif or .mp4) at `fps`, atomically; returns the path."""
    path = check_video_path(path)
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise VideoError(f"{path}: frames must be a non-empty (T, H, W, 3) uint8 array, "
                         f"got {frames.shape} {frames.dtype}")
    if fps <= 0:
        raise VideoError(f"fps: must be positive, got {fps}")
    gif = path.suffix.lower() == ".gif"
    exe = None if gif else ffmpeg_executable()
    if not gif and exe is None:
        raise VideoError(f"{path}: MP4 needs ffmpeg (pip install imageio-ffmpeg, or put ffmpeg on PATH); "
                         "a .gif needs nothing more")
    with replaced_atomically(path) as tmp:
        failed = _write_gif(frames, tmp, fps) if gif else _write_mp4(frames, tmp, fps, exe)
        if failed:
            raise VideoError(f"{path}: ffmpeg failed ({failed})")
    return path


def _write_gif(frames: np.ndarray, path: Path, fps: float) -> None:
    """GIF frames at `fps` (in whole milliseconds); Pillow rounds each duration to its 10 ms unit."""
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]  # Pillow merges identical neighbours, adding their durations
    images[0].save(path, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / fps),
                   loop=0, optimize=False)


def ffmpeg_executable() -> str | None:
    """The ffmpeg that MP4s are written with: imageio-ffmpeg's bundled binary, else `ffmpeg` on PATH (None: none)."""
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError):
        return shutil.which("ffmpeg")


def _write_mp4(frames: np.ndarray, path: Path, fps: float, exe: str) -> str | None:
    """H.264 frames at `fps` through `exe`; ffmpeg's last error line, or None when it wrote the file."""
    _, height, width, _ = frames.shape
    cmd = [exe, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{width}x{height}",
           "-r", f"{fps:g}", "-i", "-", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2",  # H.264's 4:2:0 needs even sides
           "-c:v", "libx264", "-pix_fmt", "yuv420p", "-movflags", "+faststart", "-f", "mp4", str(path)]
    done = subprocess.run(cmd, input=np.ascontiguousarray(frames).tobytes(), capture_output=True)
    if done.returncode == 0:
        return None
    return (done.stderr.decode(errors="replace").strip().splitlines() or [f"exit code {done.returncode}"])[-1]
