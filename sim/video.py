"""Episode pictures: frames with the instruction and the outcome drawn on, written as MP4 (or GIF).

    from sim.video import annotate_episode, write_video
    frames = annotate_episode(result["renders"][seed], instruction, success=True, length=37)
    path = write_video("videos/seed1000000", frames)      # -> videos/seed1000000.mp4 (or .gif)

Frames are ``(H, W, 3)`` uint8 RGB arrays (row 0 at the top, as the env renders them).
Text is drawn with Pillow's default font (Pillow comes with matplotlib, the ``app`` extra);
without Pillow the outcome is still shown as a coloured border (green success, red failure).
MP4 needs ``imageio-ffmpeg`` (its bundled ffmpeg, H.264, yuv420p); without it the episode is an
animated GIF (Pillow).  Every file goes through :func:`safeio.atomic_write`.
"""
from __future__ import annotations

import functools
from pathlib import Path
from typing import Sequence

import numpy as np

import safeio

from .env import CONTROL_HZ

SUCCESS_RGB, FAILURE_RGB, BAND_RGB, TEXT_RGB = (40, 170, 70), (200, 50, 40), (24, 24, 28), (235, 235, 235)
BAND_PX = 18        # height of one text line's band (px) above / below a frame
FPS = CONTROL_HZ    # one frame per control step: real time

__all__ = ["annotate", "annotate_episode", "outcome_text", "write_video", "video_format", "has_text"]


def _pil():
    try:
        from PIL import Image, ImageDraw, ImageFont
    except ImportError:  # pragma: no cover - Pillow comes with matplotlib
        return None
    return Image, ImageDraw, ImageFont


def has_text() -> bool:
    """Whether text can be drawn (Pillow importable); otherwise only coloured borders."""
    return _pil() is not None


@functools.lru_cache(maxsize=32)
def _font(px: int):
    _, _, ImageFont = _pil()
    try:
        return ImageFont.load_default(size=px)     # Pillow >= 10.1 with FreeType
    except TypeError:  # pragma: no cover - older Pillow: the fixed bitmap font
        return ImageFont.load_default()


def outcome_text(success: bool, length: int) -> str:
    """``"success at step 37"`` or ``"failure after 120 steps"``."""
    return f"success at step {length}" if success else f"failure after {length} steps"


def annotate(frame: np.ndarray, top: Sequence[str] = (), bottom: Sequence[str] = (),
             border_rgb: tuple | None = None, border_px: int = 3) -> np.ndarray:
    """``frame`` (H, W, 3) uint8 with a dark band of ``BAND_PX`` rows per text line above (``top``)
    and below (``bottom``) it, and an optional ``border_px`` border of colour ``border_rgb``
    drawn inside the image.  Returns ``(H + BAND_PX * (len(top) + len(bottom)), W, 3)`` uint8;
    a long line is drawn in a smaller font (down to 7 px), then clipped at the right edge.
    Without Pillow the bands stay empty."""
    f = np.asarray(frame)
    if f.ndim != 3 or f.shape[2] != 3 or f.dtype != np.uint8:
        raise ValueError(f"frame must be (H, W, 3) uint8, got {f.shape} {f.dtype}")
    f = f.copy()
    if border_rgb is not None and border_px > 0:
        b = border_px
        f[:b], f[-b:], f[:, :b], f[:, -b:] = border_rgb, border_rgb, border_rgb, border_rgb
    W = f.shape[1]
    bands = [np.full((BAND_PX * len(lines), W, 3), BAND_RGB, np.uint8) for lines in (top, bottom)]
    pil = _pil()
    if pil is not None:
        Image, ImageDraw, _ = pil
        for i, lines in enumerate((top, bottom)):
            if not lines:
                continue
            im = Image.fromarray(bands[i])
            d = ImageDraw.Draw(im)
            for j, text in enumerate(lines):
                px = BAND_PX - 6      # shrink the font (down to 7 px) until the line fits
                while px > 7 and d.textlength(str(text), font=_font(px)) > W - 8:
                    px -= 1
                d.text((4, j * BAND_PX + (BAND_PX - px) // 2 - 1), str(text), fill=TEXT_RGB, font=_font(px))
            bands[i] = np.asarray(im)
    return np.concatenate([bands[0], f, bands[1]], axis=0)


def annotate_episode(frames: Sequence[np.ndarray], instruction: str, success: bool, length: int,
                     header: str = "") -> list[np.ndarray]:
    """The frames of one episode (reset frame + one per step, each (H, W, 3) uint8) with the
    instruction on top, ``header`` + the step counter below, and on the last frame the outcome
    (:func:`outcome_text`) in a green (success) or red (failure) border.  All frames get the
    same size, ``(H + 2 * BAND_PX, W, 3)``."""
    if not len(frames):
        raise ValueError("annotate_episode: no frames")
    out, last = [], len(frames) - 1
    colour = SUCCESS_RGB if success else FAILURE_RGB
    for t, fr in enumerate(frames):
        info = f"{header}step {t}/{length}" + (f"  {outcome_text(success, length)}" if t == last else "")
        out.append(annotate(fr, [instruction], [info], colour if t == last else None))
    return out


def video_format() -> str:
    """``"mp4"`` when imageio-ffmpeg is importable, else ``"gif"``."""
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        return "gif"
    return "mp4"


def _write_mp4(path: str, frames: list[np.ndarray], fps: int) -> None:
    import imageio_ffmpeg
    h, w = frames[0].shape[:2]
    gen = imageio_ffmpeg.write_frames(path, (w, h), fps=fps, codec="libx264", pix_fmt_out="yuv420p",
                                      macro_block_size=1, output_params=["-f", "mp4"],
                                      ffmpeg_log_level="error")
    gen.send(None)
    for f in frames:
        gen.send(np.ascontiguousarray(f))
    gen.close()


def _write_gif(path: str, frames: list[np.ndarray], fps: int) -> None:
    Image = _pil()[0]
    imgs = [Image.fromarray(f) for f in frames]
    imgs[0].save(path, format="GIF", save_all=True, append_images=imgs[1:], duration=round(1000 / fps), loop=0)


def write_video(stem, frames: Sequence[np.ndarray], fps: int = FPS, fmt: str | None = None) -> Path:
    """Write ``frames`` (each (H, W, 3) uint8, all one size; even H and W for MP4: odd sizes
    are padded by one row/column) to ``stem + ".mp4"`` (or ``".gif"``: ``fmt`` or
    :func:`video_format`), atomically.  Returns the path written."""
    fmt = fmt or video_format()
    if fmt not in ("mp4", "gif"):
        raise ValueError(f"fmt must be 'mp4' or 'gif', got {fmt!r}")
    frames = [np.asarray(f, np.uint8) for f in frames]
    if not frames or any(f.shape != frames[0].shape or f.ndim != 3 or f.shape[2] != 3 for f in frames):
        raise ValueError("write_video: need at least one frame, all (H, W, 3) of one size")
    if fmt == "mp4":   # yuv420p needs even sides
        h, w = frames[0].shape[:2]
        frames = [np.pad(f, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge") for f in frames]
    path = Path(f"{stem}.{fmt}")
    writer = _write_mp4 if fmt == "mp4" else _write_gif
    return safeio.atomic_write(path, lambda p: writer(p, frames, fps))
