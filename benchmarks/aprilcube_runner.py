#!/usr/bin/env python
"""Run the aprilcube detector (PyPI ``aprilcube``) over a video; runs INSIDE aprilcube's own venv.

Started by ``benchmarks/aprilcube_baseline.py`` as ``<venv>/bin/python -I aprilcube_runner.py
JOB.json``. aprilcube needs opencv-contrib-python < 5, which conflicts with mocap_gt's OpenCV 5,
so this file imports only what that venv holds: numpy, cv2 (4.x), aprilcube and the standard
library; never mocap_gt.

JOB.json (written by the driver)::

    {"video": path, "cube_config": path to aprilcube config.json (lengths in mm),
     "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] [px], "dist_coeffs": [k1, k2, p1, p2, k3],
     "undistort_maps": null | {"map_x": npy path, "map_y": npy path},
     "max_frames": int | null, "enable_filter": bool, "fast": bool,
     "independent": bool (reset aprilcube's state before every frame), "out": result path}

Camera model: aprilcube hands ``dist_coeffs`` to solvePnP/projectPoints (OpenCV's radtan model;
no fisheye model) and detects on the raw, distorted image. For a Kalibr ``pinhole-radtan``
camera the driver therefore passes K and (k1, k2, p1, p2, 0) unchanged and frames go in as
decoded: that is aprilcube's intended use and costs no remap. For models OpenCV's solvePnP
cannot take (equi, ds, eucm) the driver sends remap tables to a pinhole camera (identity
rotation, so the pose is the same in both camera frames) plus that camera's K and zero
distortion, and this script remaps every frame first; the remap time is reported separately
and not counted in aprilcube's frames/s.

Decoding: cv2.VideoCapture (PyAV is not an aprilcube dependency and is not needed for this).
Frames go to ``process_frame`` as BGR, aprilcube's documented input; its own grey conversion
and CLAHE are part of the timed call. Decode time is excluded from frames/s.

Timing: ``time.perf_counter`` (and ``time.process_time``, CPU time of all threads, which a
shared machine disturbs less) around each ``process_frame`` call only, ``store_latest=False``
(that flag only draws a debug overlay). The video timestamp ``index / fps`` is passed so that
aprilcube's Kalman filter (on by default, as its authors run it on video) sees video time.

RESULT.json: {"aprilcube_version", "cv2_version", "cv2_threads", "fps_video", "resolution",
"frames": [{"index", "success", "predicted", "T_cam_cube_mm": 16 floats row-major | null,
"reproj_px", "n_tags", "tag_ids", "ms"}], "process_ms": [...] (wall), "cpu_ms": [...] (CPU time
of this process, all threads, during each call), "remap_ms_mean": float | null}
"""
from __future__ import annotations

import json
import os
import sys
import time


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: aprilcube_runner.py JOB.json", file=sys.stderr)
        return 2
    with open(argv[0]) as f:
        job = json.load(f)

    import cv2
    import numpy as np

    import aprilcube

    K = np.asarray(job["K"], dtype=np.float64).reshape(3, 3)
    dist = np.asarray(job["dist_coeffs"], dtype=np.float64).ravel()
    det = aprilcube.detector(job["cube_config"], K, dist_coeffs=dist,
                             enable_filter=bool(job.get("enable_filter", True)),
                             fast=bool(job.get("fast", False)))
    maps = None
    if job.get("undistort_maps"):
        maps = (np.load(job["undistort_maps"]["map_x"]), np.load(job["undistort_maps"]["map_y"]))

    cap = cv2.VideoCapture(job["video"])
    if not cap.isOpened():
        print(f"aprilcube runner: cannot open video {job['video']}", file=sys.stderr)
        return 3
    fps = float(cap.get(cv2.CAP_PROP_FPS)) or 30.0
    max_frames = job.get("max_frames")
    frames, process_ms, cpu_ms, remap_ms = [], [], [], []
    resolution = None
    idx = -1
    tty = sys.stderr.isatty()
    independent = bool(job.get("independent", False))
    while max_frames is None or idx + 1 < max_frames:
        ok, img = cap.read()
        if not ok:
            break
        idx += 1
        resolution = [int(img.shape[1]), int(img.shape[0])]
        if maps is not None:
            t0 = time.perf_counter()
            img = cv2.remap(img, maps[0], maps[1], cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            remap_ms.append((time.perf_counter() - t0) * 1e3)
        if independent:
            # each frame as a single image: forget the previous pose (PnP guess, jump gate,
            # rejected-candidate recovery) and the previous image (optical flow)
            det.prev_rvec = det.prev_tvec = None
            det._prev_gray = det._prev_corners_2d = det._prev_corners_3d = None
            if det.pose_filter is not None:
                det.pose_filter.reset()
        c0, t0 = time.process_time(), time.perf_counter()
        res = det.process_frame(img, timestamp=idx / fps, store_latest=False)
        dt_ms = (time.perf_counter() - t0) * 1e3
        process_ms.append(dt_ms)
        cpu_ms.append((time.process_time() - c0) * 1e3)
        T = res.get("T") if res.get("success") else None
        frames.append({
            "index": idx,
            "success": bool(res.get("success")),
            "predicted": bool(res.get("predicted", False)),
            "T_cam_cube_mm": None if T is None else np.asarray(T, float).reshape(-1).tolist(),
            "reproj_px": (float(res["reproj_error"]) if np.isfinite(res.get("reproj_error", np.inf))
                          else None),
            "n_tags": int(res.get("n_tags", 0)),
            "tag_ids": [int(t) for t in res.get("tag_ids", [])],
            "ms": dt_ms,
        })
        if tty and idx % 5 == 0:
            print(f"\raprilcube: frame {idx}, {dt_ms:.0f} ms", end="", file=sys.stderr, flush=True)
    cap.release()
    print(f"{chr(13) if tty else ''}aprilcube: {idx + 1} frames, "
          f"{sum(process_ms) / max(1, len(process_ms)):.1f} ms per process_frame", file=sys.stderr)
    out = {
        "aprilcube_version": aprilcube.__version__,
        "cv2_version": cv2.__version__,
        "cv2_threads": int(cv2.getNumThreads()),
        "fps_video": fps,
        "resolution": resolution,
        "frames": frames,
        "process_ms": process_ms,
        "cpu_ms": cpu_ms,
        "remap_ms_mean": (sum(remap_ms) / len(remap_ms)) if remap_ms else None,
    }
    tmp = job["out"] + ".part"
    with open(tmp, "w") as f:
        json.dump(out, f)
    os.replace(tmp, job["out"])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
