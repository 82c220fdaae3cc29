"""Video and image-sequence input/output through PyAV (its wheels ship FFmpeg).

Frames are numbered from 0 in decode order; ``time_s`` is the presentation time [s].
Grey frames are the luma plane (uint8, H x W) read straight from the decoder, without a
colour conversion and without level changes: the Y code values as the file stores them
(limited-range video keeps its 16-235, full-range its 0-255; a swscale grey conversion would
stretch limited to full range). 10/12-bit luma is scaled to 8 bits by its bit depth only
(x / 4 for 10-bit limited range, x * 255 / 1023 for full range, rounded): the same grey levels
as an 8-bit encode of the same pictures, within one level. Colour frames are BGR uint8
(H x W x 3), OpenCV's order.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Iterator

import av
import cv2
import numpy as np

from ..core.errors import InputError, VideoError
from .fileio import check_regular_file

VIDEO_EXTS = {".mp4", ".mov", ".avi", ".mkv", ".m4v", ".webm"}
IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm"}


@dataclass(frozen=True)
class VideoInfo:
    path: str
    width: int
    height: int
    fps: float
    n_frames: int  # as reported by the container (0 if unknown)
    codec: str
    pix_fmt: str = ""              # decoder pixel format, e.g. yuv420p, yuvj420p, yuv420p10le
    color_range: str = "unknown"   # "limited" (16-235), "full" (0-255) or "unknown"


@dataclass(frozen=True)
class Frame:
    index: int
    time_s: float
    image: np.ndarray  # grey (H, W) uint8 or BGR (H, W, 3) uint8


def is_video(path: Path) -> bool:
    return Path(path).suffix.lower() in VIDEO_EXTS


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


# pixel formats whose first plane is 8-bit luma, and those with 16-bit words of N-bit luma
Y8_FORMATS = frozenset({"yuv420p", "yuvj420p", "yuv422p", "yuvj422p", "yuv444p", "yuvj444p",
                        "nv12", "nv21", "gray"})
Y16_FORMATS = {"yuv420p10le": 10, "yuv422p10le": 10, "yuv444p10le": 10, "gray10le": 10,
               "yuv420p12le": 12, "yuv422p12le": 12, "yuv444p12le": 12, "gray12le": 12,
               "p010le": 16}   # p010: 10 bits in the high bits of each 16-bit word
FULL_RANGE = 2                  # av.VideoFrame.color_range of full-range (JPEG) video


def is_full_range(frame_or_format, color_range: int | None = None) -> bool:
    """Full-range (0-255) luma: a yuvj* format or a frame tagged full range."""
    name = getattr(getattr(frame_or_format, "format", None), "name", frame_or_format)
    if color_range is None:
        color_range = getattr(frame_or_format, "color_range", 0)
    return str(name).startswith("yuvj") or int(color_range or 0) == FULL_RANGE


def luma(frame: "av.VideoFrame") -> np.ndarray:
    """The Y plane as (H, W) uint8, code values without level changes (module docstring): a
    view of the decoder's buffer for 8-bit formats, one scaling pass (cv2.convertScaleAbs:
    rounded, saturated) for 10/12/16-bit ones; other formats through FFmpeg's grey conversion."""
    name = frame.format.name
    plane = frame.planes[0]
    if name in Y8_FORMATS:
        buf = np.frombuffer(plane, np.uint8).reshape(frame.height, plane.line_size)
        return buf[:, : frame.width]
    bits = Y16_FORMATS.get(name)
    if bits:
        y = np.frombuffer(plane, "<u2").reshape(frame.height, plane.line_size // 2)[:, : frame.width]
        alpha = 255.0 / ((1 << bits) - 1) if is_full_range(frame) else 2.0 ** (8 - bits)
        return cv2.convertScaleAbs(y, alpha=alpha)
    return frame.to_ndarray(format="gray")


class VideoReader:
    """Read a video with threaded decoding. Damage after some frames is recorded, not raised.

    >>> r = VideoReader("a.mp4"); for f in r.frames(gray=True): ...; r.damage  # None or a message
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.exists():
            raise VideoError("video not found", file=self.path)
        try:
            check_regular_file(self.path, "video")   # a FIFO would block av.open forever
        except InputError as e:
            raise VideoError(e.message, file=self.path) from None
        try:
            self._container = av.open(str(self.path))
        except av.error.FFmpegError as e:
            raise VideoError(f"cannot open video ({e})", file=self.path) from None
        if not self._container.streams.video:
            kinds = sorted({s.type for s in self._container.streams})
            self._container.close()
            raise VideoError("file has no video stream"
                             + (f" (only {', '.join(kinds)})" if kinds else ""), file=self.path)
        self._stream = self._container.streams.video[0]
        s = self._stream
        rate = s.average_rate or s.guessed_rate or Fraction(30)
        cc = s.codec_context
        pix = cc.pix_fmt or ""
        rng = int(getattr(cc, "color_range", 0) or 0)
        color_range = "full" if is_full_range(pix, rng) else "limited" if rng == 1 else "unknown"
        self.info = VideoInfo(str(self.path), int(cc.width), int(cc.height), float(rate),
                              int(s.frames or 0), cc.name, pix, color_range)
        self.damage: str | None = None

    def frames(self, gray: bool = True, stride: int = 1, threads: bool = True,
               start: int = 0) -> Iterator[Frame]:
        """Yield frames (every ``stride``-th from ``start``) as grey luma or BGR arrays. Stops at
        the first decode error, recording it in ``self.damage``."""
        for idx, t, fr in self.raw_frames(stride=stride, threads=threads, start=start):
            yield Frame(idx, t, luma(fr) if gray else fr.to_ndarray(format="bgr24"))

    def raw_frames(self, stride: int = 1, threads: bool = True,
                   start: int = 0) -> Iterator[tuple[int, float, "av.VideoFrame"]]:
        """Like :meth:`frames` but yield ``(index, time_s, av.VideoFrame)`` without converting,
        for callers that read the planes themselves (e.g. luma for detection, chroma for a
        small colour output). Damage is recorded in ``self.damage`` the same way."""
        s = self._stream
        if threads:
            s.thread_type = "AUTO"
        idx, t = -1, None
        tb = float(s.time_base) if s.time_base else 1.0 / self.info.fps
        try:
            for packet in self._container.demux(s):
                for fr in packet.decode():
                    idx += 1
                    t = float(fr.pts * tb) if fr.pts is not None else idx / self.info.fps
                    if idx < start or (idx - start) % stride:
                        continue
                    yield idx, t, fr
        except av.error.FFmpegError as e:
            self.damage = f"decode error after frame {idx}: {e}"
        if idx < 0 and self.damage is None:
            self.damage = "no frame could be decoded"
        elif self.info.n_frames and idx + 1 < self.info.n_frames and self.damage is None:
            self.damage = f"video ends after {idx + 1} of {self.info.n_frames} frames (truncated?)"
        elif self.damage is None:
            self.damage = self.truncation(t)

    def duration_s(self) -> float | None:
        """Duration [s] the file's header states: the video stream's, else the container's."""
        s = self._stream
        if s.duration and s.time_base:
            return float(s.duration * s.time_base)
        c = self._container.duration
        return c / 1e6 if c else None

    def truncation(self, last_t: float | None, slack_frames: float = 1.5) -> str | None:
        """A damage message when the last decoded frame (time ``last_t`` [s]) ends well before
        the duration the header states: containers without a frame count (MKV, ...) still
        state their duration, so a cut-off file is found there. None when it looks complete."""
        dur = self.duration_s()
        if last_t is None or not dur or last_t + slack_frames / self.info.fps >= dur:
            return None
        return f"video ends at {last_t:.2f} s of the {dur:.2f} s its header states (truncated?)"

    def close(self):
        self._container.close()

    def __enter__(self):
        return self

    def __exit__(self, *a):
        self.close()


def list_images(folder: Path) -> list[Path]:
    """Images of a folder sorted by name (Kalibr's nanosecond names sort by time)."""
    files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_EXTS)
    if not files:
        raise VideoError("no images in folder", file=folder)
    return files


def read_image(path: Path, gray: bool = True) -> np.ndarray:
    """Read an image as uint8 (16-bit input scaled by >> 8)."""
    try:
        check_regular_file(path, "image")
    except InputError as e:
        raise VideoError(e.message, file=path) from None
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise VideoError("cannot read image", file=path)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if gray and img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    elif not gray and img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    return img


class EncodedVideo:
    """Base of the video writers: the output container opened with one clear error, frames
    encoded into the stream ``self._s`` and muxed, flushed on ``close`` (a context manager)."""

    def _open(self, path: str | Path):
        self.path = Path(path)
        if self.path.is_dir():
            raise VideoError("is a folder; give the video file to write", file=self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._c = av.open(str(self.path), "w")
        except (ValueError, av.error.FFmpegError) as e:  # e.g. "Could not determine output format"
            raise VideoError(f"cannot create video ({e}); name it .mp4, .mkv or .mov",
                             file=self.path) from None

    def _encode(self, frame):
        for p in self._s.encode(frame):
            self._c.mux(p)

    def close(self):
        self._encode(None)   # flush the encoder
        self._c.close()

    def __enter__(self):
        return self

    def __exit__(self, *a):
        self.close()


class VideoWriter(EncodedVideo):
    """Write BGR uint8 frames to H.264 (libx264, yuv420p) or another PyAV codec."""

    def __init__(self, path: str | Path, fps: float, size: tuple[int, int], codec: str = "libx264",
                 crf: int = 18, preset: str = "veryfast"):
        self._open(path)
        self._s = self._c.add_stream(codec, rate=Fraction(fps).limit_denominator(1001))
        self._s.width, self._s.height = size
        self._s.pix_fmt = "yuv420p"
        if codec in ("libx264", "libx265"):
            self._s.options = {"crf": str(crf), "preset": preset}

    def write(self, bgr: np.ndarray):
        self._encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(bgr), format="bgr24"))
