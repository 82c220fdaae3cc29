"""Synthetic calibration recordings: a Kalibr aprilgrid (or checkerboard) moved in front of a
camera with a known lens.

Output folder: ``video.mp4`` (H.264), ``camchain.yaml`` (the true camera, Kalibr format),
``target.yaml`` (Kalibr target), ``gt.json``::

    {"camera": "camchain.yaml", "target": "target.yaml", "fps": 30.0, "resolution": [w, h],
     "frames": [{"index": 0, "time_s": 0.0, "T_cam_target": [16 floats, row-major, m]}]}

T_cam_target is the target frame of ``mocap_gt.io.kalibr`` (aprilgrid: origin at the outer
bottom-left corner of tag 0, x right, y up; checkerboard: CheckerboardTarget.object_points) in
the camera frame at the frame's time stamp (middle of the exposure).
"""
from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from ..core.camera import Camera
from ..core.errors import InputError
from ..core.geometry import invert, make_T
from ..io.bop import save_json
from ..io.kalibr import (
    AprilGridTarget,
    CheckerboardTarget,
    write_camchain,
    write_target,
)
from ..io.video import VideoWriter
from .frames import FrameSynth, SensorConfig, gopro_camera
from .render import Patch
from .textures import AprilGridTexture, CheckerboardTexture, lattice_texture
from .trajectory import KeyframePath, SmoothNoise, jitter


@dataclass(frozen=True)
class CalibrationRecording:
    """Paths of a written calibration recording and the true camera."""

    out: Path
    video: Path
    camchain: Path
    target: Path
    gt: Path
    camera: Camera
    n_frames: int
    seconds_per_frame: float   # wall time of rendering + encoding per frame [s]


def default_target(kind: str = "aprilgrid") -> AprilGridTarget | CheckerboardTarget:
    """aprilgrid: 6 x 6 tags of 0.083 m, spacing 0.3; checkerboard: 6 x 8 inner corners, 0.06 m."""
    if kind == "aprilgrid":
        return AprilGridTarget(6, 6, 0.083, 0.3)
    if kind == "checkerboard":
        return CheckerboardTarget(6, 8, 0.06, 0.06)
    raise InputError(f"unknown target '{kind}' (expected aprilgrid or checkerboard)")


def target_texture(target):
    """The exact texture of a Kalibr target with a white margin (half a tag / one square).

    Returned as a cell bitmap when all edges lie on one lattice (aprilgrid: tagSpacing a
    multiple of 0.1 = one bit; checkerboard: always), else the analytic aprilgrid texture.
    """
    if isinstance(target, AprilGridTarget):
        tex = AprilGridTexture(target.tag_rows, target.tag_cols, target.tag_size,
                               target.tag_spacing, margin=0.5 * target.tag_size)
        g10 = target.tag_spacing * 10.0
        if abs(g10 - round(g10)) < 1e-9:
            bit = target.tag_size / 10.0
            return lattice_texture(tex, bit, bit) or tex
        return tex
    if isinstance(target, CheckerboardTarget):
        tex = CheckerboardTexture(target.rows, target.cols, target.row_spacing,
                                  target.col_spacing, margin_squares=1)
        return lattice_texture(tex, target.col_spacing, target.row_spacing)
    raise InputError(f"unsupported target {target!r}")


def calibration_trajectory(camera: Camera, extent, duration: float, seed: int,
                           style: str = "sweep"):
    """A hand-held-like sweep of the target: t [s] -> T_cam_target (4, 4) [m].

    Keyframes every ~0.7 s put the target centre near each of 9 image spots (corners, edge
    midpoints, centre; shuffled), at distances where the board spans 30-70 % of the image
    width, tilted up to 50 deg about a random in-plane axis and turned up to 25 deg in-plane;
    eased motion between keyframes plus a small hand shake.
    style "handheld": a person holding the board (or the camera) still for 0.3-1.2 s at each
    keyframe and moving on to the next in 0.35-0.8 s, so the recording mixes sharp views with
    views smeared by several pixels at 1/120 s (the hand shake stays on during the holds).
    extent: (xmin, xmax, ymin, ymax) [m] of the board in the target frame.
    """
    if style not in ("sweep", "handheld"):
        raise InputError(f"unknown trajectory style '{style}' (expected sweep or handheld)")
    rng = np.random.default_rng(seed)
    w, h = camera.resolution
    fu = camera.fu_fv_pu_pv[0]
    x0, x1, y0, y1 = extent
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    board = max(x1 - x0, y1 - y0)
    spots = np.array([(-1, -1), (1, -1), (1, 1), (-1, 1), (0, 0), (-1, 0), (1, 0), (0, -1), (0, 1)],
                     float)
    period = 0.7 if style == "sweep" else 1.3
    n_key = max(3, int(round(duration / period)) + 1)
    order = np.concatenate([rng.permutation(len(spots)) for _ in range(n_key // len(spots) + 1)])
    poses = []
    for k in range(n_key):
        fx, fy = spots[order[k]] * 0.55 + rng.uniform(-0.08, 0.08, 2)
        q = rng.uniform(0.3, 0.7)
        dist = fu * board / (q * w)
        uv = np.array([[(w - 1) / 2 + fx * w / 2 * (1 - q * 0.5),
                        (h - 1) / 2 + fy * h / 2 * (1 - q * 0.5)]])
        ray, ok = camera.unproject(uv)
        if not ok[0]:
            ray = np.array([[0.0, 0.0, 1.0]])
        ray = ray[0]
        z_t = -ray
        x_t = np.array([1.0, 0.0, 0.0]) - z_t[0] * z_t
        x_t /= np.linalg.norm(x_t)
        y_t = np.cross(z_t, x_t)
        R0 = np.stack([x_t, y_t, z_t], axis=1)
        th = rng.uniform(0, 2 * np.pi)
        axis = np.cos(th) * x_t + np.sin(th) * y_t
        tilt = np.radians(rng.uniform(0.0, 50.0))
        spin = np.radians(rng.uniform(-25.0, 25.0))
        R = (Rotation.from_rotvec(axis * tilt).as_matrix() @ R0
             @ Rotation.from_rotvec([0.0, 0.0, spin]).as_matrix())
        poses.append(make_T(R, dist * ray - R @ centre))
    if style == "sweep":
        path = KeyframePath(np.linspace(0.0, max(duration, 1e-3), n_key), poses)
    else:
        path = _hold_and_move(poses, duration, rng)
    shake_r = SmoothNoise(rng, 3, 1.5, 5.0)
    shake_t = SmoothNoise(rng, 3, 1.5, 5.0)

    def T_cam_target(t: float) -> np.ndarray:
        # hand shake of the camera: T_cam'_target = inv(T_cam_cam') @ T_cam_target
        J = jitter(np.eye(4), np.radians(0.15) * shake_r(t), 0.0015 * shake_t(t))
        return invert(J) @ path(t)

    return T_cam_target


def _hold_and_move(poses: list, duration: float, rng) -> KeyframePath:
    """Keyframe path that holds each pose for 0.3-1.2 s and moves to the next in 0.35-0.8 s
    (durations scaled to fill ``duration`` [s])."""
    hold = rng.uniform(0.3, 1.2, len(poses))
    move = rng.uniform(0.35, 0.8, len(poses) - 1)
    seg = np.concatenate([[hold[0]], np.ravel(np.column_stack([move, hold[1:]]))])
    times = np.concatenate([[0.0], np.cumsum(seg)])
    times *= max(duration, 1e-3) / times[-1]
    return KeyframePath(times, [p for p in poses for _ in range(2)])  # hold = same pose twice


def _check_frames_fps(frames, fps) -> None:
    if not isinstance(frames, (int, np.integer)) or frames < 1:
        raise InputError(f"frames must be a positive integer, got {frames!r}")
    if not fps > 0:
        raise InputError(f"fps must be > 0, got {fps!r}")


def _resolve_camera(model: str, resolution, camera: Camera | None) -> Camera:
    if camera is not None:
        return camera
    return gopro_camera(model, resolution)


def _progress(n: int, desc: str, progress: bool | None):
    disable = (not sys.stderr.isatty()) if progress is None else not progress
    return tqdm(range(n), desc=desc, file=sys.stderr, disable=disable, unit="frame")


def _tmp(path: Path) -> Path:
    return path.with_name("." + path.name + ".tmp" + path.suffix)


def _output_paths(out, names: dict[str, str]) -> dict[str, Path]:
    """Create folder ``out``; ``{key: out / file name}``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return {k: out / n for k, n in names.items()}


def _encode_recording(tmp_video: Path, frames: int, fps: float, cam: Camera, synth: FrameSynth, scene,
                      record, *, desc: str, progress: bool | None, crf: int,
                      preset: str) -> tuple[list[dict], float]:
    """Render and encode ``frames`` frames of ``scene`` into ``tmp_video`` (removed on any
    error; the caller renames it once its other outputs are written).

    record(i, t, stats) -> the frame's gt.json entry. Returns (records, wall seconds per frame).
    """
    records = []
    t_start = time.perf_counter()
    try:
        with VideoWriter(tmp_video, fps, cam.resolution, crf=crf, preset=preset) as vw:
            for i in _progress(frames, desc, progress):
                t = i / fps
                img, stats = synth.frame(scene, t)
                vw.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
                records.append(record(i, t, stats))
    except BaseException:
        tmp_video.unlink(missing_ok=True)
        raise
    return records, (time.perf_counter() - t_start) / frames


def render_calibration_recording(out, *, model: str = "pinhole-radtan", resolution=(3840, 2160),
                                 frames: int = 300, fps: float = 30.0, seed: int = 0,
                                 target: str | AprilGridTarget | CheckerboardTarget = "aprilgrid",
                                 camera: Camera | None = None, sensor: SensorConfig | None = None,
                                 samples: int | None = None, crf: int = 18, preset: str = "ultrafast",
                                 style: str = "sweep",
                                 progress: bool | None = None) -> CalibrationRecording:
    """Render a calibration recording into folder ``out`` (see the module docstring).

    model/resolution: the GoPro-like default lens (:func:`gopro_camera`), or ``camera`` given
    explicitly; frames at ``fps`` [Hz]; ``target``: "aprilgrid" | "checkerboard" or a target;
    sensor: motion blur / lens blur / noise settings; samples: sub-pixel rays per edge pixel
    (default 21, 13 above 1920 px width); crf, preset: H.264 quality (lower crf = better);
    style: the motion, "sweep" or "handheld" (:func:`calibration_trajectory`).
    The outputs are written under temporary names and renamed at the end, so an interrupted
    run leaves earlier results in ``out`` intact.
    """
    _check_frames_fps(frames, fps)
    cam = _resolve_camera(model, resolution, camera)
    tgt = default_target(target) if isinstance(target, str) else target
    tex = target_texture(tgt)
    patch = Patch(tex, name="target", shaded=True)
    duration = frames / fps
    path = calibration_trajectory(cam, tex.extent, duration, seed, style)
    synth = FrameSynth(cam, seed, sensor or SensorConfig(), samples=samples)

    def scene(t):
        T_ct = path(t)
        return invert(T_ct), [(patch, T_ct)], []

    def record(i, t, _stats):
        return {"index": i, "time_s": t, "T_cam_target": [float(v) for v in path(t).ravel()]}

    out = Path(out)
    paths = _output_paths(out, {"video": "video.mp4", "camchain": "camchain.yaml",
                                "target": "target.yaml", "gt": "gt.json"})
    tmp_video = _tmp(paths["video"])
    records, spf = _encode_recording(tmp_video, frames, fps, cam, synth, scene, record,
                                     desc="synth calibration", progress=progress, crf=crf,
                                     preset=preset)
    write_camchain(paths["camchain"], cam)
    write_target(tgt, paths["target"])
    save_json(paths["gt"], {"camera": "camchain.yaml", "target": "target.yaml", "fps": float(fps),
                            "resolution": list(cam.resolution), "frames": records})
    os.replace(tmp_video, paths["video"])
    return CalibrationRecording(out, paths["video"], paths["camchain"], paths["target"],
                                paths["gt"], cam, frames, spf)
