#!/usr/bin/env python
"""Peer baseline for the benchmark: the aprilcube detector (PyPI ``aprilcube`` 0.3.1) on a video.

  python benchmarks/aprilcube_baseline.py --video V.mp4 --camera camchain.yaml --rig rig.yaml \\
      --gt gt.json [--venv DIR] [--max-frames N] [--no-filter | --independent] [--fast] \\
      --json OUT.json

aprilcube needs opencv-contrib-python < 5, which conflicts with mocap_gt's OpenCV 5, so it runs
in its own venv (default ``../.aprilcube-venv`` next to the repository, never inside it),
created here on first use with ``python -m venv`` + ``pip install aprilcube==0.3.1`` and reused
afterwards. When the venv cannot be made (offline, no pip, ...) the JSON says
``{"skipped": "<reason>"}`` and the script exits 0, so that the benchmark can report it.

Steps (this file runs in OUR environment; benchmarks/aprilcube_runner.py runs in aprilcube's):

1. Write an aprilcube ``config.json`` for OUR cube: explicit ``markers[].corners_mm`` (its
   generator cannot make a 130 mm tag on a 150 mm cube: whole 16.25 mm cells only), expressed
   in OUR cube frame, so the pose aprilcube returns is T_cam_cube directly (in mm).
2. Run the runner in the venv as a subprocess; it times aprilcube's ``process_frame`` per frame
   (decode excluded) and writes every frame's pose.
3. Compose T_cam_object = T_cam_cube @ inv(T_object_cube) (the rig's mount) and compare with
   gt.json: translation error [mm], rotation error [deg], labelled share, per distance band of
   the object from the camera (default mocap_gt.synth.truth.BANDS: 1-2, 2-4, 4-6 m, plus "all").

Settings: aprilcube's defaults for video (accurate detector preset, Kalman filter on, video
timestamps); ``--no-filter`` / ``--fast`` switch to its other modes; ``--independent`` resets
its state before every frame (each frame as a single image: fair when the camera moves faster
than its 100 mm / 45 deg per-frame jump gate, e.g. a short synthetic sweep over 1-6 m).
KF-predicted frames (``predicted``: no measurement) count as labelled, as aprilcube reports them
as successes; their number is reported per band.

Output JSON: settings and versions, ``fps`` (frames / summed process_frame wall time), ms per
frame, ``cpu_s_per_frame`` (CPU time of all its threads per frame: less disturbed by a busy
machine; the machine's load average is in ``machine``),
``accuracy`` {band: {frames, frames_visible, labelled, predicted, labelled_share,
labelled_share_visible, t_median_mm, t_p90_mm, t_max_mm, t_median_pct, r_median_deg, r_p90_deg,
r_max_deg}}, and ``poses`` {frame index: T_cam_object, 16 floats row-major [m]} so that the
benchmark can band the same poses its own way. Prints a Markdown table.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from mocap_gt.core import geometry as geo
from mocap_gt.core.camera import Rectifier, output_camera
from mocap_gt.core.errors import ConfigError, InputError, MocapGtError, ProcessingError
from mocap_gt.io.kalibr import load_camera
from mocap_gt.io.video import VideoReader
from mocap_gt.marker.inputs import camera_for_video
from mocap_gt.marker.rig import load_rig
from mocap_gt.synth.truth import BANDS, band_stats, frame_errors, read_gt

APRILCUBE_VERSION = "0.3.1"
REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_VENV = REPO_ROOT.parent / ".aprilcube-venv"
RUNNER = Path(__file__).resolve().parent / "aprilcube_runner.py"

# Corner order. Our rigs list corners in pupil-apriltags order on the official tag image: BL, BR,
# TR, TL (tag frame (-s,-s), (s,-s), (s,s), (-s,s), y up). aprilcube uses cv2.aruco's order, which
# it calls [TL, TR, BR, BL]; but OpenCV's DICT_APRILTAG_* codes are the official tags rotated by
# 180 degrees, so on a printed (official) tag cv2.aruco's "TL" is the official BOTTOM-RIGHT:
# aruco corner k = pupil corner ARUCO_FROM_PUPIL[k] (checked with both detectors on the same
# images for tag36h11, tag25h9 and tag16h5; tests/test_aprilcube_baseline.py re-checks it for
# tag36h11 with cv2.aruco + solvePnP on a rendered cube).
ARUCO_FROM_PUPIL = (1, 0, 3, 2)
# our rig tag_family -> aprilcube "dict" (families cv2.aruco has; others cannot be compared)
DICT_OF_FAMILY = {"tag36h11": ("apriltag_36h11", 6), "tag25h9": ("apriltag_25h9", 5),
                  "tag16h5": ("apriltag_16h5", 4)}  # (name, data bits per side)
# aprilcube's face names and their outward normals in its object frame (its FACE_DEFS); it
# rejects a pose when the normal of a visible face named so points away from the camera.
_FACE_NORMALS = {"+X": (1, 0, 0), "-X": (-1, 0, 0), "+Y": (0, 1, 0), "-Y": (0, -1, 0),
                 "+Z": (0, 0, 1), "-Z": (0, 0, -1)}
_FACE_COS = np.cos(np.radians(20.0))


# ---------------------------------------------------------------------------- config writer
def face_name(normal) -> str | None:
    """aprilcube face name ("+X".."-Z") of a unit outward normal (3,) within 20 deg of a cube
    axis, else None."""
    n = np.asarray(normal, float)
    for name, axis in _FACE_NORMALS.items():
        if float(n @ np.asarray(axis, float)) >= _FACE_COS:
            return name
    return None


def aprilcube_config(rig) -> dict:
    """aprilcube config.json (a dict; lengths in mm) for a mocap_gt Rig, in OUR cube frame.

    Each tag becomes ``markers[]: {id, face, normal, corners_mm}`` with corners_mm (4, 3) [mm] =
    the tag's corners in the cube frame in cv2.aruco order (see ARUCO_FROM_PUPIL). aprilcube
    then uses the corners verbatim, so its object frame is our cube frame and its pose result
    ``T`` is T_cam_cube [mm]. ``face`` is the aprilcube face name of the tag's normal when that
    is within 20 deg of a cube axis (so its flipped-solution check applies), else "tag<id>"
    (check skipped for that tag). ConfigError for a family cv2.aruco lacks.
    """
    if rig.tag_family not in DICT_OF_FAMILY:
        raise ConfigError(f"aprilcube (cv2.aruco) has no dictionary for tag family "
                          f"'{rig.tag_family}' (supported: {', '.join(DICT_OF_FAMILY)})",
                          file=rig.path, key="tag_family")
    dict_name, bits = DICT_OF_FAMILY[rig.tag_family]
    markers, all_corners = [], []
    for tag in rig.tags:
        corners_m = tag.corners_cube()[list(ARUCO_FROM_PUPIL)]
        all_corners.append(corners_m)
        normal = tag.T_cube_tag[:3, 2]
        markers.append({"id": int(tag.id), "face": face_name(normal) or f"tag{tag.id}",
                        "normal": [float(v) for v in normal],
                        "corners_mm": (corners_m * 1000.0).tolist()})
    sizes_mm = sorted(t.size * 1000.0 for t in rig.tags)
    tag_size_mm = sizes_mm[len(sizes_mm) // 2]  # only used by aprilcube for drawing
    pts = np.concatenate(all_corners)
    if rig.cube_edge:
        box = [rig.cube_edge * 1000.0] * 3
    else:
        box = (2000.0 * np.abs(pts).max(axis=0)).tolist()  # symmetric about the cube origin
    return {
        "schema_version": 2,
        "generator": "mocap_gt benchmarks/aprilcube_baseline.py (explicit corners, our cube frame)",
        "dict": dict_name,
        "grid": "1x1x1",
        "tag_ids": [int(t.id) for t in rig.tags],
        "tag_size_mm": tag_size_mm,
        "marker_pixels": bits + 2,
        "cell_size_mm": tag_size_mm / (bits + 2),
        "margin_cells": 0,
        "border_cells": 0,
        "box_dims": [float(v) for v in box],
        "markers": markers,
    }


def corners_from_config(cfg: dict) -> dict[int, np.ndarray]:
    """Inverse of :func:`aprilcube_config`'s corners: {id: (4, 3) [m] cube frame, pupil order}."""
    inv = np.argsort(ARUCO_FROM_PUPIL)
    return {int(m["id"]): np.asarray(m["corners_mm"], float)[inv] / 1000.0 for m in cfg["markers"]}


# ---------------------------------------------------------------------------- camera for aprilcube
def camera_for_aprilcube(camera, work: Path) -> dict:
    """What the runner needs for the camera: {"K", "dist_coeffs", "undistort_maps", "handling"}.

    pinhole / pinhole-radtan: K and (k1, k2, p1, p2, 0) as they are (aprilcube passes them to
    solvePnP and detects on the raw image, its intended use). equi / ds / eucm: OpenCV's solvePnP
    has no such model, so frames are remapped to a pinhole camera of the same size and optical
    axis (mocap_gt.core.camera.Rectifier, "keep-fov" so that no tag near the border is cut off;
    "fit" when the field of view is too wide for a pinhole) and aprilcube gets that K, no
    distortion; the pose holds unchanged (identity rotation).
    """
    if camera.model in ("pinhole", "pinhole-radtan"):
        K, d = camera.cv_K_dist()
        return {"K": K.tolist(), "dist_coeffs": [float(v) for v in d] + [0.0],
                "undistort_maps": None, "handling": "dist_coeffs (raw frames)"}
    try:
        dst = output_camera(camera, camera.resolution, "keep-fov")
        policy = "keep-fov"
    except InputError:
        dst = output_camera(camera, camera.resolution, "fit")
        policy = "fit"
    rect = Rectifier(camera, dst)
    mx, my = work / "map_x.npy", work / "map_y.npy"
    np.save(mx, rect.map_x)
    np.save(my, rect.map_y)
    return {"K": dst.K.tolist(), "dist_coeffs": [0.0] * 5,
            "undistort_maps": {"map_x": str(mx), "map_y": str(my)},
            "handling": f"frames remapped {camera.model} -> pinhole ({policy}), no distortion"}


# ---------------------------------------------------------------------------- comparison
def compare(estimates: dict, truth, T_object_cube: np.ndarray, bands=BANDS,
            predicted: set | None = None) -> dict:
    """Accuracy of cube poses against the truth, per distance band.

    estimates: {frame index: T_cam_cube (4, 4) [m]} (frames without a pose are absent);
    truth: a ``GroundTruth`` (``mocap_gt.synth.truth.read_gt``) or the TruthFrames to compare;
    T_object_cube (4, 4) [m]: the rig's mount; predicted: frame indices whose pose is a filter
    prediction (counted separately). The band of a frame is the true distance ||t_cam_object||
    [m], lo <= d < hi; "all" holds every truth frame.

    Returns {band: {"frames", "frames_visible" (the truth lists a visible tag), "labelled",
    "predicted", "labelled_share", "labelled_share_visible", "t_median_mm", "t_p90_mm",
    "t_max_mm", "t_median_pct" (of the distance), "r_median_deg", "r_p90_deg", "r_max_deg"}};
    error keys are None when nothing in the band is labelled.
    """
    predicted = predicted or set()
    T_cube_object = geo.invert(np.asarray(T_object_cube, float))
    poses = {i: np.asarray(T, float) @ T_cube_object for i, T in estimates.items() if T is not None}
    out = {}
    for b in band_stats(frame_errors(poses, truth), bands):
        out[b.name] = {"frames": b.frames, "frames_visible": b.frames_visible, "labelled": b.labelled,
                       "predicted": sum(int(i) in predicted for i in b.index),
                       "labelled_share": b.labelled_share, "labelled_share_visible": b.labelled_share_visible,
                       "t_median_mm": b.t_median_mm, "t_p90_mm": b.t_percentile_mm(90),
                       "t_max_mm": b.t_max_mm, "t_median_pct": b.t_median_pct,
                       "r_median_deg": b.r_median_deg, "r_p90_deg": b.r_percentile_deg(90),
                       "r_max_deg": b.r_max_deg}
    return out


def markdown_table(result: dict) -> str:
    """The result as Markdown (speed line + accuracy per band), or the skip reason."""
    if "skipped" in result:
        return f"aprilcube: skipped: {result['skipped']}"
    s = result["settings"]
    lines = [f"aprilcube {result['aprilcube_version']} (cv2 {result['cv2_version']}, "
             f"{result['cv2_threads']} threads; filter {'on' if s['enable_filter'] else 'off'}, "
             f"{'state reset every frame, ' if s.get('independent') else ''}"
             f"{'fast' if s['fast'] else 'accurate'} preset; camera: {s['camera_handling']}) on "
             f"{result['video']['resolution'][0]}x{result['video']['resolution'][1]}, "
             f"{result['frames']} frames: **{result['fps']:.2f} frames/s** (process_frame only, "
             f"median {result['ms_per_frame']['median']:.1f} ms/frame, "
             f"{result['cpu_s_per_frame']:.3f} CPU-s/frame; load avg "
             f"{(result.get('machine') or {}).get('loadavg_1_5_15', ['?'])[0]}), labelled "
             f"{result['labelled']}/{result['frames']}", ""]
    acc = result.get("accuracy")
    if acc:
        lines += ["| band | frames | labelled (pred.) | share | share (tag visible) | "
                  "t median [mm] | t p90 [mm] | t median [% dist] | r median [deg] | r p90 [deg] |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]

        def f(v, fmt):
            return "-" if v is None else format(v, fmt)
        for band, e in acc.items():
            lines.append(f"| {band} | {e['frames']} | {e['labelled']} ({e['predicted']}) | "
                         f"{f(e['labelled_share'], '.3f')} | {f(e['labelled_share_visible'], '.3f')} | "
                         f"{f(e['t_median_mm'], '.2f')} | {f(e['t_p90_mm'], '.2f')} | "
                         f"{f(e['t_median_pct'], '.3f')} | {f(e['r_median_deg'], '.3f')} | "
                         f"{f(e['r_p90_deg'], '.3f')} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- venv
def venv_python(venv: Path) -> Path:
    return venv / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def _probe(py: Path) -> str | None:
    """aprilcube's version in the venv, or None when it does not import."""
    try:
        p = subprocess.run([str(py), "-I", "-c", "import aprilcube, cv2; print(aprilcube.__version__)"],
                           capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return p.stdout.strip() if p.returncode == 0 else None


def _tail(text: str, n: int = 3) -> str:
    lines = [ln for ln in (text or "").strip().splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.lstrip().startswith("ERROR")]
    lines = errors or lines  # pip: the ERROR lines say why, its WARNINGs rarely do
    return " | ".join(lines[-n:]) or "(no output)"


def ensure_venv(venv: Path, *, timeout: float = 1200.0) -> tuple[Path | None, str | None]:
    """(python of a venv with aprilcube==APRILCUBE_VERSION, None) or (None, reason it failed).
    Creates the venv and installs into it when needed; reuses it otherwise."""
    py = venv_python(venv)
    if py.exists() and _probe(py) == APRILCUBE_VERSION:
        return py, None
    print(f"aprilcube baseline: setting up {venv} (python -m venv + pip install "
          f"aprilcube=={APRILCUBE_VERSION}) ...", file=sys.stderr)
    steps = []
    if not py.exists():
        steps.append(("python -m venv", [sys.executable, "-m", "venv", str(venv)]))
    steps.append(("pip install", [str(py), "-m", "pip", "install", "--disable-pip-version-check",
                                  "-q", f"aprilcube=={APRILCUBE_VERSION}"]))
    for what, cmd in steps:
        try:
            p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            return None, f"{what} timed out after {timeout:.0f} s (offline?)"
        except OSError as e:
            return None, f"{what} could not start: {e}"
        if p.returncode != 0:
            return None, f"{what} failed (exit {p.returncode}): {_tail(p.stderr)}"
    version = _probe(py)
    if version != APRILCUBE_VERSION:
        return None, f"aprilcube {APRILCUBE_VERSION} does not import in {venv} (found {version})"
    return py, None


# ---------------------------------------------------------------------------- driver
def _machine() -> dict:
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {"platform": platform.platform(), "python": platform.python_version(),
            "cpus": os.cpu_count(), "processor": platform.processor(),
            "loadavg_1_5_15": None if load is None else [round(v, 2) for v in load]}


def run_baseline(video: Path, camera_file: Path, rig_file: Path, gt_file: Path | None = None, *,
                 venv: Path = DEFAULT_VENV, max_frames: int | None = None, enable_filter: bool = True,
                 fast: bool = False, independent: bool = False, bands=BANDS,
                 work: Path | None = None) -> dict:
    """The whole baseline; returns the result dict (``{"skipped": reason, ...}`` when the venv
    cannot be set up). Raises mocap_gt errors for bad inputs, ProcessingError when the runner
    fails on valid input."""
    camera = load_camera(Path(camera_file))
    rig = load_rig(Path(rig_file))
    with VideoReader(video) as r:
        info = r.info
    camera = camera_for_video(camera, (info.width, info.height), Path(video))
    truth = None if gt_file is None else read_gt(gt_file)
    cfg = aprilcube_config(rig)
    base = {"method": "aprilcube", "aprilcube_version": APRILCUBE_VERSION, "venv": str(venv)}

    py, reason = ensure_venv(Path(venv))
    if py is None:
        return {**base, "skipped": reason}

    with tempfile.TemporaryDirectory(prefix="aprilcube_") as tmp:
        wd = Path(work) if work else Path(tmp)
        wd.mkdir(parents=True, exist_ok=True)
        (wd / "config.json").write_text(json.dumps(cfg, indent=1) + "\n")
        cam = camera_for_aprilcube(camera, wd)
        job = {"video": str(Path(video).resolve()), "cube_config": str(wd / "config.json"),
               "K": cam["K"], "dist_coeffs": cam["dist_coeffs"], "undistort_maps": cam["undistort_maps"],
               "max_frames": max_frames, "enable_filter": enable_filter, "fast": fast,
               "independent": independent, "out": str(wd / "result.json")}
        (wd / "job.json").write_text(json.dumps(job, indent=1) + "\n")
        env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
        p = subprocess.run([str(py), "-I", str(RUNNER), str(wd / "job.json")], env=env,
                           stdout=subprocess.PIPE, stderr=None, text=True)
        if p.stdout.strip():
            print(p.stdout.rstrip(), file=sys.stderr)
        if p.returncode != 0 or not (wd / "result.json").exists():
            raise ProcessingError(f"aprilcube runner failed (exit {p.returncode}); see its "
                                  "output above", file=video)
        res = json.loads((wd / "result.json").read_text())

    ms = np.array(res["process_ms"], float)
    if ms.size == 0:
        raise ProcessingError("aprilcube runner decoded no frame", file=video)
    estimates = {f["index"]: np.array(f["T_cam_cube_mm"], float).reshape(4, 4)
                 for f in res["frames"] if f["T_cam_cube_mm"] is not None}
    for T in estimates.values():
        T[:3, 3] /= 1000.0  # aprilcube's mm -> m
    predicted = {f["index"] for f in res["frames"] if f["predicted"] and f["T_cam_cube_mm"]}
    T_cube_object = geo.invert(rig.T_object_cube)
    out = {
        **base,
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": _machine(),
        "cv2_version": res["cv2_version"], "cv2_threads": res["cv2_threads"],
        "settings": {"enable_filter": enable_filter, "fast": fast, "independent": independent,
                     "camera_handling": cam["handling"],
                     "store_latest": False, "timestamps": "frame index / video fps"},
        "video": {"path": str(video), "resolution": [info.width, info.height], "codec": info.codec},
        "frames": int(ms.size),
        "labelled": len(estimates),
        "predicted": len(predicted),
        "fps": float(ms.size / (ms.sum() / 1000.0)),
        "cpu_s_per_frame": float(np.sum(res["cpu_ms"]) / 1000.0 / ms.size),
        "ms_per_frame": {"mean": float(ms.mean()), "median": float(np.median(ms)),
                         "p90": float(np.percentile(ms, 90)), "max": float(ms.max())},
        "remap_ms_mean": res["remap_ms_mean"],
        "poses": {str(i): (T @ T_cube_object).reshape(-1).tolist() for i, T in sorted(estimates.items())},
        "predicted_frames": sorted(predicted),
    }
    if truth is not None:
        n = int(ms.size)
        if max_frames is None and n != len(truth.frames):
            print(f"aprilcube baseline: warning: decoded {n} frames, gt.json lists "
                  f"{len(truth.frames)}; comparing the first {n}", file=sys.stderr)
        used = [f for i, f in truth.frames.items() if i < n]
        out["accuracy"] = compare(estimates, used, rig.T_object_cube, bands, predicted)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--video", type=Path, required=True, help="the recording (e.g. synth rig video.mp4)")
    ap.add_argument("--camera", type=Path, required=True, help="Kalibr camchain YAML of the video (cam0)")
    ap.add_argument("--rig", type=Path, required=True, help="rig YAML (tags in the cube frame, mount)")
    ap.add_argument("--gt", type=Path, help="gt.json (synth format) for the accuracy; optional")
    ap.add_argument("--venv", type=Path, default=DEFAULT_VENV,
                    help=f"aprilcube's venv, created if missing (default: {DEFAULT_VENV.name} next to "
                         "the repository)")
    ap.add_argument("--max-frames", type=int, help="only the first N frames (default: all)")
    ap.add_argument("--no-filter", action="store_true", help="aprilcube without its Kalman filter "
                    "(default: on, as it runs on video)")
    ap.add_argument("--fast", action="store_true", help="aprilcube's fast detector preset "
                    "(default: its accurate preset)")
    ap.add_argument("--independent", action="store_true",
                    help="reset aprilcube's state before every frame (each frame as a single "
                         "image: no previous-pose guess, jump gate or optical flow; implies "
                         "--no-filter)")
    ap.add_argument("--bands", default="1-2,2-4,4-6",
                    help="distance bands of the object from the camera [m] (default 1-2,2-4,4-6)")
    ap.add_argument("--work", type=Path, help="keep config.json/job.json/result.json here "
                    "(default: a temporary folder)")
    ap.add_argument("--json", type=Path, help="write the result JSON here")
    a = ap.parse_args(argv)

    try:
        bands = tuple(tuple(float(x) for x in b.split("-")) for b in a.bands.split(","))
        if any(len(b) != 2 or b[0] >= b[1] for b in bands):
            raise ValueError
    except ValueError:
        ap.error(f"--bands must look like 1-2,2-4,4-6, got {a.bands!r}")
    if a.max_frames is not None and a.max_frames <= 0:
        ap.error("--max-frames must be > 0")
    try:
        out = run_baseline(a.video, a.camera, a.rig, a.gt, venv=a.venv, max_frames=a.max_frames,
                           enable_filter=not (a.no_filter or a.independent), fast=a.fast,
                           independent=a.independent, bands=bands, work=a.work)
    except MocapGtError as e:
        print(f"error: {e}", file=sys.stderr)
        return e.exit_code
    print(markdown_table(out))
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        tmp = a.json.with_name(a.json.name + ".part")
        tmp.write_text(json.dumps(out, indent=1) + "\n")
        os.replace(tmp, a.json)
        print(f"wrote {a.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
