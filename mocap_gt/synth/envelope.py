"""The envelope of real hand-held footage, for any synthetic recording: per-frame exposure
(fixed or an auto-exposure schedule), the output codec (H.264 / HEVC, 8 / 10 bit, full or
limited range YUV) and the motion statistics a recording reports (camera speeds).

The renderer (:class:`mocap_gt.synth.render.FrameSynth`) takes the exposure of each frame and
the rolling-shutter read-out from here; the writer :class:`GreyVideoWriter` encodes its grey
frames. Measurements and the choice of the schedules: docs/decisions/synth-envelope.md.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from ..core.errors import InputError
from ..io.video import EncodedVideo
from .trajectory import SmoothNoise

EXPOSURE_MODES = ("fixed", "auto-outdoor", "auto-indoor")
# auto-exposure ranges [s]: outdoors in daylight a GoPro picks 0.6-1.0 ms; indoors 1/60 s and
# longer, up to the frame period (issue 14 from real GPMF SHUT streams)
AUTO_RANGES = {"auto-outdoor": (0.6e-3, 1.0e-3), "auto-indoor": (1.0 / 60.0, None)}


@dataclass(frozen=True)
class ExposureSchedule:
    """Shutter time of every frame. mode: "fixed" (``seconds`` each frame) or an auto-exposure
    schedule ("auto-outdoor": 0.6-1.0 ms, "auto-indoor": 1/60 s up to the frame period), a
    seeded smooth wander between the range's ends (the camera following the light)."""

    mode: str = "fixed"
    seconds: float = 1.0 / 240.0     # shutter time of mode "fixed" [s]; 0 = sharp

    def __post_init__(self):
        if self.mode not in EXPOSURE_MODES:
            raise InputError(f"unknown exposure mode '{self.mode}' (expected a time in s or "
                             f"one of {', '.join(EXPOSURE_MODES[1:])})")
        if self.mode == "fixed" and not self.seconds >= 0:
            raise InputError(f"exposure must be >= 0 s, got {self.seconds}")

    @staticmethod
    def parse(text: str) -> "ExposureSchedule":
        """"0.00833", "1/120" (seconds) or an auto mode name."""
        t = str(text).strip().lower()
        if t in AUTO_RANGES:
            return ExposureSchedule(t, 0.0)
        try:
            if "/" in t:
                a, b = t.split("/")
                v = float(a) / float(b)
            else:
                v = float(t)
        except (ValueError, ZeroDivisionError):
            raise InputError(f"exposure must be seconds (e.g. 0.0083 or 1/120) or one of "
                             f"{', '.join(AUTO_RANGES)}, got {text!r}") from None
        return ExposureSchedule("fixed", v)

    def per_frame(self, n: int, fps: float, seed: int) -> np.ndarray:
        """(n,) shutter time [s] of each frame (never above the frame period 1/fps)."""
        period = 1.0 / float(fps)
        if self.mode == "fixed":
            if self.seconds > period + 1e-12:
                raise InputError(f"exposure {self.seconds:g} s is longer than the frame period "
                                 f"{period:g} s at {fps:g} fps")
            return np.full(n, float(self.seconds))
        lo, hi = AUTO_RANGES[self.mode]
        hi = period if hi is None else min(hi, period)
        lo = min(lo, hi)
        noise = SmoothNoise(np.random.default_rng(seed + 4409), 1, 0.05, 0.5)
        u = np.array([0.5 + 0.5 * np.tanh(noise(i / fps)[0]) for i in range(n)])
        return lo + (hi - lo) * u

    def describe(self) -> str:
        if self.mode == "fixed":
            return "sharp" if self.seconds == 0 else f"{self.seconds * 1e3:.3g} ms"
        return self.mode


CODECS = {"h264": "libx264", "hevc": "libx265"}


@dataclass(frozen=True)
class CodecConfig:
    """Output video coding. codec: "h264" | "hevc"; bit_depth: 8 | 10 (10 needs hevc);
    full_range: full-range YUV (GoPro) instead of limited (TV) range; crf: quality, lower =
    better; preset: encoder speed preset."""

    codec: str = "h264"
    bit_depth: int = 8
    full_range: bool = False
    crf: int = 18
    preset: str = "ultrafast"
    legacy: bool = False   # the pre-envelope coding (8-bit limited, no range flag): see ``GreyVideoWriter``

    def __post_init__(self):
        if self.legacy and (self.bit_depth != 8 or self.full_range):
            raise InputError("the legacy coding is 8-bit limited range")
        if self.codec not in CODECS:
            raise InputError(f"unknown codec '{self.codec}' (expected h264 or hevc)")
        if self.bit_depth not in (8, 10):
            raise InputError(f"bit depth must be 8 or 10, got {self.bit_depth}")
        if self.bit_depth == 10 and self.codec != "hevc":
            raise InputError("10-bit output needs --codec hevc")
        if not 0 <= int(self.crf) <= 51:
            raise InputError(f"crf must be in 0..51, got {self.crf}")

    def describe(self) -> str:
        return f"{self.codec} {self.bit_depth}-bit {'full' if self.full_range else 'limited'} range crf {self.crf}"


def luma_codes(grey: np.ndarray, bit_depth: int, full_range: bool) -> np.ndarray:
    """Luma code values of grey levels ``grey`` (any shape, float [0, 255] or uint8): full
    range Y = grey * (2^b - 1) / 255, limited range Y = (16 + 219 grey / 255) * 2^(b - 8);
    rounded, uint8 (b = 8) or uint16 (b = 10)."""
    g = np.clip(np.asarray(grey, np.float32), 0.0, 255.0)
    if full_range:
        y = g * np.float32(((1 << bit_depth) - 1) / 255.0)
    else:
        y = (np.float32(16.0) + g * np.float32(219.0 / 255.0)) * np.float32(1 << (bit_depth - 8))
    return np.rint(y).astype(np.uint8 if bit_depth == 8 else np.uint16)


class GreyVideoWriter(EncodedVideo):
    """Writes grey frames (H, W) with the coding of a :class:`CodecConfig` (PyAV).

    The luma plane is written directly (chroma neutral) and the stream's colour-range flag
    is set (full or limited). ``CodecConfig.legacy``: as the recordings before the envelope
    were written, bit for bit: the grey frame as BGR through swscale's BT.601 conversion
    (up to 1 level below 16 + 219 g / 255) and no range flag (limited by default).
    """

    def __init__(self, path: str | Path, fps: float, size: tuple[int, int], codec: CodecConfig):
        self.cfg = codec
        self.width, self.height = (int(v) for v in size)
        if self.width % 2 or self.height % 2:
            raise InputError(f"4:2:0 video needs an even size, got {self.width}x{self.height}")
        self._open(path)
        s = self._c.add_stream(CODECS[codec.codec], rate=Fraction(fps).limit_denominator(1001))
        s.width, s.height = self.width, self.height
        s.pix_fmt = "yuv420p10le" if codec.bit_depth == 10 else "yuv420p"
        opts = {"crf": str(int(codec.crf)), "preset": codec.preset}
        # the range is signalled with the colour description (BT.709, as GoPro writes), else
        # the encoders leave a limited range unsignalled
        # (x265 without B-frames: with them PyAV's mp4 muxing of a 2-frame clip fails)
        vui = "colorprim=bt709:transfer=bt709:colormatrix=bt709"
        if codec.codec == "hevc":
            opts["x265-params"] = "log-level=error:bframes=0" + (
                "" if codec.legacy else f":range={'full' if codec.full_range else 'limited'}:{vui}")
        elif not codec.legacy:
            opts["x264-params"] = f"range={'pc' if codec.full_range else 'tv'}:{vui}"
        s.options = opts
        s.codec_context.color_range = 2 if codec.full_range else 1   # AVCOL_RANGE_JPEG / MPEG
        if codec.codec == "hevc":
            s.codec_tag = "hvc1"   # plays in QuickTime; GoPro's tag
        self._s = s
        self._chroma = None

    def write(self, grey: np.ndarray):
        """grey: (H, W) uint8 grey levels, or float32 [0, 255] (10-bit output keeps the
        fraction; 8-bit output rounds)."""
        cfg = self.cfg
        if cfg.legacy:
            g = grey if grey.dtype == np.uint8 else np.clip(np.rint(grey), 0, 255).astype(np.uint8)
            fr = av.VideoFrame.from_ndarray(cv2.cvtColor(g, cv2.COLOR_GRAY2BGR), format="bgr24")
        else:
            fmt = "yuv420p10le" if cfg.bit_depth == 10 else "yuv420p"
            fr = av.VideoFrame(self.width, self.height, fmt)
            y = luma_codes(grey, cfg.bit_depth, cfg.full_range)
            if self._chroma is None:
                mid = 1 << (cfg.bit_depth - 1)
                self._chroma = np.full((self.height // 2, self.width // 2), mid, y.dtype)
            for plane, data in zip(fr.planes, (y, self._chroma, self._chroma)):
                _fill_plane(plane, data)
            fr.color_range = 2 if cfg.full_range else 1
        self._encode(fr)


def _fill_plane(plane, data: np.ndarray) -> None:
    """Copy (h, w) data into a frame plane whose rows may be padded (line_size)."""
    h, w = data.shape
    bpp = data.dtype.itemsize
    buf = np.frombuffer(plane, np.uint8).reshape(h, plane.line_size)
    buf[:, :w * bpp] = np.ascontiguousarray(data).view(np.uint8).reshape(h, w * bpp)


def read_luma(path: str | Path) -> tuple[list[np.ndarray], dict]:
    """All frames' luma of a video as grey levels: (list of (H, W) float32 [0, 255], info with
    ``bit_depth``, ``full_range``), undoing the coding's range and depth (tests, studies)."""
    out, info = [], {}
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        for fr in c.decode(s):
            name = fr.format.name
            depth = 10 if "10" in name else 8
            full = name.startswith("yuvj") or int(fr.color_range) == 2
            p = fr.planes[0]
            dt = np.uint16 if depth == 10 else np.uint8
            y = np.frombuffer(p, dt).reshape(fr.height, p.line_size // dt().itemsize)[:, :fr.width]
            y = y.astype(np.float32)
            if full:
                g = y * (255.0 / ((1 << depth) - 1))
            else:
                g = (y / (1 << (depth - 8)) - 16.0) * (255.0 / 219.0)
            out.append(g)
            info = {"bit_depth": depth, "full_range": full, "format": name}
    return out, info


# ----------------------------------------------------------------------------- motion


def _percentiles(v: np.ndarray) -> dict:
    return {"median": round(float(np.median(v)), 4), "p95": round(float(np.percentile(v, 95)), 4),
            "max": round(float(np.max(v)), 4)}


def pose_speeds(poses: np.ndarray, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """Speeds between consecutive poses (N, 4, 4) sampled at ``fps`` [Hz]: (translation
    speed (N-1,) [m/s], rotation speed (N-1,) [deg/s])."""
    P = np.asarray(poses, float)
    v = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1) * fps
    dR = np.einsum("nji,njk->nik", P[:-1, :3, :3], P[1:, :3, :3])
    w = np.degrees(Rotation.from_matrix(dR).magnitude()) * fps
    return v, w


def speed_report(poses: np.ndarray, fps: float) -> dict:
    """{"m_per_s": {median, p95, max}, "deg_per_s": {...}, "max_step_mm": largest move
    between two frames [mm]} of the poses (N, 4, 4) at ``fps``."""
    if len(poses) < 2:
        z = {"median": 0.0, "p95": 0.0, "max": 0.0}
        return {"m_per_s": z, "deg_per_s": z, "max_step_mm": 0.0}
    v, w = pose_speeds(poses, fps)
    return {"m_per_s": _percentiles(v), "deg_per_s": _percentiles(w),
            "max_step_mm": round(float(v.max() / fps * 1e3), 2)}


def encode_recording(tmp_video: Path, frames: int, fps: float, camera, synth, scene, record,
                     exposures: np.ndarray, codec: CodecConfig, *, desc: str,
                     progress: bool | None) -> tuple[list[dict], float]:
    """Render frame i of ``scene`` at t = i / fps with shutter ``exposures[i]`` [s] by
    ``synth`` (a FrameSynth) and encode it into ``tmp_video`` (removed on any error; the
    caller renames it once its other outputs are written).

    record(i, t, stats) -> the frame's gt.json entry. Returns (records, wall seconds per frame).
    """
    disable = (not sys.stderr.isatty()) if progress is None else not progress
    as_float = codec.bit_depth > 8
    records = []
    t_start = time.perf_counter()
    try:
        with GreyVideoWriter(tmp_video, fps, camera.resolution, codec) as vw:
            for i in tqdm(range(frames), desc=desc, file=sys.stderr, disable=disable, unit="frame"):
                t = i / fps
                img, stats = synth.frame(scene, t, exposure_s=float(exposures[i]), as_float=as_float)
                vw.write(img)
                records.append(record(i, t, stats))
    except BaseException:
        Path(tmp_video).unlink(missing_ok=True)
        raise
    return records, (time.perf_counter() - t_start) / frames
