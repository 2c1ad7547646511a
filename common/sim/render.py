"""Headless cameras (PyBullet's CPU TinyRenderer), text overlays and GIF/MP4 writing.

Image convention for every frame here: an (H, W, 3) uint8 RGB array, row 0 at the top.
The bird's-eye view is a true orthographic projection with +x to the right and +y up, so one pixel
is the same number of metres everywhere and ``birdseye_pixel`` maps world points onto it exactly.
"""

from __future__ import annotations

import math
import os
import secrets
from pathlib import Path
from types import MappingProxyType
from typing import Sequence

import numpy as np
from moddec.common.sim.bullet import p
from PIL import Image, ImageDraw, ImageFont

# --- cameras --------------------------------------------------------------------------------------
BIRDSEYE_SIZE_PX = (320, 320)  # (width, height)
CHASE_SIZE_PX = (320, 240)
BIRDSEYE_CAMERA_HEIGHT_M = 100.0  # anything lower than this is in view
CHASE_FOV_DEG = 60.0  # vertical field of view
CHASE_NEAR_M = 0.1
CHASE_FAR_M = 300.0
SKY_RGB = (178, 208, 235)  # TinyRenderer leaves empty pixels white; the chase view paints them sky

# Fixed light so colours are the same in every frame: mostly ambient, a little from above-front.
LIGHT = MappingProxyType(dict(
    lightDirection=(0.35, 0.45, 1.0), lightColor=(1.0, 1.0, 1.0), lightDistance=100.0,
    lightAmbientCoeff=0.6, lightDiffuseCoeff=0.4, lightSpecularCoeff=0.0, shadow=0))

# --- text overlay ---------------------------------------------------------------------------------
TEXT_SIZE_PX = 12
TEXT_MARGIN_PX = 4
TEXT_RGB = (255, 255, 255)
TEXT_BOX_DARKEN = 0.35  # the box behind the text keeps this fraction of the pixels' brightness

# --- video ----------------------------------------------------------------------------------------
VIDEO_SUFFIXES = (".gif", ".mp4")
GIF_COLORS = 256
MP4_QUALITY = 7  # imageio-ffmpeg's 0..10 scale


# --- cameras --------------------------------------------------------------------------------------

def _orthographic(half_w: float, half_h: float, depth_offset: float) -> list[float]:
    """Column-major orthographic projection that TinyRenderer does not clip away.

    computeProjectionMatrix only builds perspective frustums, and TinyRenderer derives its near/far
    fragment test from the matrix's z row as if it were perspective: with a textbook orthographic
    z row that test rejects every fragment. Here clip z = 0.5 * distance + depth_offset (w = 1),
    which TinyRenderer reads as near/far such that distances 0 .. 2 * depth_offset pass, and the
    z-buffer still keeps the nearest surface.
    """
    return [1.0 / half_w, 0.0, 0.0, 0.0,
            0.0, 1.0 / half_h, 0.0, 0.0,
            0.0, 0.0, -0.5, 0.0,
            0.0, 0.0, depth_offset, 1.0]


def _size(size_px: Sequence[int]) -> tuple[int, int]:
    w, h = int(size_px[0]), int(size_px[1])
    if w < 1 or h < 1:
        raise ValueError(f"image size must be positive, got {size_px}")
    return w, h


def _render(client: int, width: int, height: int, view: Sequence[float], proj: Sequence[float]
            ) -> tuple[np.ndarray, np.ndarray]:
    _, _, rgba, depth, _ = p.getCameraImage(
        width, height, viewMatrix=view, projectionMatrix=proj, renderer=p.ER_TINY_RENDERER,
        flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=client, **LIGHT)
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3].copy()
    return rgb, np.asarray(depth, dtype=np.float32).reshape(height, width)


def birdseye_metres_per_px(extent_m: float, size_px: Sequence[int] = BIRDSEYE_SIZE_PX) -> float:
    """The image's shorter side spans ``extent_m``; pixels are square."""
    w, h = _size(size_px)
    return float(extent_m) / min(w, h)


def birdseye_pixel(center_xy: Sequence[float], extent_m: float, xy, size_px: Sequence[int] = BIRDSEYE_SIZE_PX
                   ) -> np.ndarray:
    """(col, row) float pixel coordinates of world points ``xy`` (..., 2) in a bird's-eye frame.

    TinyRenderer samples pixel (col, row) at exactly the world point this maps onto it (checked
    against a rendered box), so rounding gives the pixel that shows a point.
    """
    w, h = _size(size_px)
    mpp = birdseye_metres_per_px(extent_m, size_px)
    xy = np.asarray(xy, dtype=float)
    col = (xy[..., 0] - center_xy[0]) / mpp + w / 2.0
    row = h / 2.0 - 1.0 - (xy[..., 1] - center_xy[1]) / mpp  # rows count down from the top
    return np.stack([col, row], axis=-1)


def birdseye_frame(client: int, center_xy: Sequence[float], extent_m: float,
                   size_px: Sequence[int] = BIRDSEYE_SIZE_PX) -> np.ndarray:
    """Top-down orthographic view centred on ``center_xy``: +x right, +y up, ``extent_m`` across
    the shorter side. Returns (H, W, 3) uint8."""
    if not extent_m > 0.0:
        raise ValueError(f"extent_m must be positive, got {extent_m}")
    w, h = _size(size_px)
    cx, cy = float(center_xy[0]), float(center_xy[1])
    mpp = birdseye_metres_per_px(extent_m, (w, h))
    view = p.computeViewMatrix([cx, cy, BIRDSEYE_CAMERA_HEIGHT_M], [cx, cy, 0.0], [0.0, 1.0, 0.0],
                               physicsClientId=client)
    proj = _orthographic(w * mpp / 2.0, h * mpp / 2.0, BIRDSEYE_CAMERA_HEIGHT_M)
    rgb, _ = _render(client, w, h, view, proj)
    return rgb


def chase_camera(x: float, y: float, yaw: float, distance: float = 9.0, height: float = 3.5,
                 pitch_deg: float = -15.0, z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Eye and target of a camera ``distance`` m behind and ``height`` m above a car, looking along
    its heading tilted by ``pitch_deg`` (negative looks down)."""
    heading = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    eye = np.array([x, y, z + height]) - distance * heading
    pitch = math.radians(pitch_deg)
    look = np.array([math.cos(pitch) * heading[0], math.cos(pitch) * heading[1], math.sin(pitch)])
    return eye, eye + look


def chase_frame(client: int, x: float, y: float, yaw: float, size_px: Sequence[int] = CHASE_SIZE_PX,
                distance: float = 9.0, height: float = 3.5, pitch_deg: float = -15.0,
                fov_deg: float = CHASE_FOV_DEG) -> np.ndarray:
    """Perspective view from behind and above a car at (x, y) heading ``yaw`` (rad). (H, W, 3) uint8."""
    w, h = _size(size_px)
    eye, target = chase_camera(x, y, yaw, distance, height, pitch_deg)
    view = p.computeViewMatrix(eye.tolist(), target.tolist(), [0.0, 0.0, 1.0], physicsClientId=client)
    proj = p.computeProjectionMatrixFOV(fov_deg, w / h, CHASE_NEAR_M, CHASE_FAR_M, physicsClientId=client)
    rgb, depth = _render(client, w, h, view, proj)
    rgb[depth >= 1.0] = SKY_RGB  # nothing was drawn there
    return rgb


# --- text overlay ---------------------------------------------------------------------------------

def _font(size: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    try:
        return ImageFont.load_default(size=size)  # scalable when Pillow has FreeType
    except (OSError, ImportError, TypeError):
        return ImageFont.load_default()


def annotate(frame: np.ndarray, lines: Sequence[str], corner: str = "top-left",
             size: int = TEXT_SIZE_PX) -> np.ndarray:
    """A copy of ``frame`` with ``lines`` of text on a darkened box in one corner
    (top-left, top-right, bottom-left or bottom-right)."""
    frame = _as_rgb(frame)
    if not lines:
        return frame.copy()
    if corner not in ("top-left", "top-right", "bottom-left", "bottom-right"):
        raise ValueError(f"unknown corner {corner!r}")
    text = "\n".join(str(line) for line in lines)
    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    font = _font(size)
    left, top, right, bottom = draw.multiline_textbbox((0, 0), text, font=font)
    tw, th = right - left, bottom - top
    h, w = frame.shape[:2]
    m = TEXT_MARGIN_PX
    x0 = m if corner.endswith("left") else max(0, w - tw - 3 * m)
    y0 = m if corner.startswith("top") else max(0, h - th - 3 * m)
    x1, y1 = min(w, x0 + tw + 2 * m), min(h, y0 + th + 2 * m)
    out = np.asarray(image).copy()
    out[y0:y1, x0:x1] = (out[y0:y1, x0:x1] * TEXT_BOX_DARKEN).astype(np.uint8)
    image = Image.fromarray(out)
    ImageDraw.Draw(image).multiline_text((x0 + m - left, y0 + m - top), text, fill=TEXT_RGB, font=font)
    return np.asarray(image).copy()


def _as_rgb(frame: np.ndarray) -> np.ndarray:
    arr = np.asarray(frame)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4):
        raise ValueError(f"a frame must be (H, W, 3) or (H, W, 4), got shape {arr.shape}")
    if arr.dtype != np.uint8:
        raise ValueError(f"a frame must be uint8, got {arr.dtype}")
    return np.ascontiguousarray(arr[..., :3])


# --- video ----------------------------------------------------------------------------------------

class VideoWriter:
    """Collects frames and writes a GIF or MP4 (by suffix) atomically.

    The file appears under its final name only after a successful ``close()``: frames go to a hidden
    temporary file in the same folder that is renamed at the end and deleted on any failure, so a
    crash never leaves a half-written video behind. Leaving a ``with`` block by an exception discards
    the video. GIF frames are held in memory palette-quantised (1 byte per pixel) until ``close()``;
    MP4 frames are streamed to ffmpeg (needs the imageio-ffmpeg package). GIF timing has 10 ms steps.
    """

    def __init__(self, path: str | os.PathLike, fps: float = 20):
        self.path = Path(path)
        self.suffix = self.path.suffix.lower()
        if self.suffix not in VIDEO_SUFFIXES:
            raise ValueError(f"cannot write video {str(self.path)!r}: unknown suffix {self.path.suffix!r}; "
                             f"use one of {', '.join(VIDEO_SUFFIXES)}")
        if not (fps > 0 and math.isfinite(fps)):
            raise ValueError(f"fps must be positive, got {fps}")
        if self.suffix == ".mp4":
            try:
                import imageio_ffmpeg  # noqa: F401
            except ImportError as exc:
                raise RuntimeError("writing .mp4 needs the imageio-ffmpeg package "
                                   "(pip install imageio-ffmpeg); .gif works without it") from exc
        self.fps = float(fps)
        self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp{self.suffix}")
        self._gif_frames: list[Image.Image] = []
        self._mp4 = None
        self._shape: tuple[int, int] | None = None
        self._count = 0
        self._closed = False

    @property
    def frame_count(self) -> int:
        return self._count

    def __enter__(self) -> "VideoWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False

    def add(self, frame: np.ndarray) -> None:
        """Append one (H, W, 3|4) uint8 frame; every frame must have the first one's size."""
        if self._closed:
            raise RuntimeError(f"VideoWriter for {self.path} is already closed")
        rgb = _as_rgb(frame)
        if self._shape is None:
            self._shape = rgb.shape[:2]
        elif rgb.shape[:2] != self._shape:
            raise ValueError(f"frame size {rgb.shape[:2]} differs from the first frame's {self._shape}")
        if self.suffix == ".gif":
            # exact when a frame has <= 256 colours, as flat-shaded renders usually do
            self._gif_frames.append(Image.fromarray(rgb).quantize(
                colors=GIF_COLORS, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE))
        else:
            if self._mp4 is None:
                import imageio.v2 as imageio
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._mp4 = imageio.get_writer(self._tmp, format="FFMPEG", mode="I", fps=self.fps,
                                               codec="libx264", quality=MP4_QUALITY, macro_block_size=2,
                                               pixelformat="yuv420p")
            self._mp4.append_data(rgb)
        self._count += 1

    def close(self) -> Path:
        """Write the file and return its path; refuses (ValueError) when no frame was added."""
        if self._closed:
            return self.path
        if self._count == 0:
            self.abort()
            raise ValueError(f"no frames were added: refusing to write an empty video {str(self.path)!r}")
        try:
            if self.suffix == ".gif":
                self.path.parent.mkdir(parents=True, exist_ok=True)
                first, *rest = self._gif_frames
                first.save(self._tmp, format="GIF", save_all=True, append_images=rest,
                           duration=max(10, round(1000.0 / self.fps)), loop=0, optimize=False)
            else:
                self._mp4.close()
                self._mp4 = None
            os.replace(self._tmp, self.path)
        except BaseException:
            self.abort()
            raise
        self._closed = True
        self._gif_frames = []
        return self.path

    def abort(self) -> None:
        """Discard everything: no file is written and the temporary file is removed."""
        self._closed = True
        self._gif_frames = []
        if self._mp4 is not None:
            try:
                self._mp4.close()
            except Exception:
                pass  # we are throwing the file away anyway
            self._mp4 = None
        self._tmp.unlink(missing_ok=True)
