#!/usr/bin/env python
"""Flat-board rig calibration: planar gauge, print scale, labels (issue 16).

Renders (once, into --cache) two hand-held 640x480 recordings of a 4x3 board of 0.0955 m tags
along the same camera path (``benchmarks/board_search.py``'s, with its hand jerks): one printed
exactly (0.12 m pitch), one with a printer's per-axis scale error (--scale, default +1.3 % along
the rows, -0.7 % between them; the tags themselves at their size). Then, side by side:

- ``rig calibrate``'s calibration (``rigcal.calibrate_rig`` on ``detect_in_videos``) of the
  nominal rig from the mis-printed recording, default (planar gauge) and ``--tag-motion free``
  (the old fallback): convergence, evaluations, largest distance of a tag from the best-fit
  plane of all tag corners [mm], largest tilt against its normal [deg], the board scale found;
- labels (detect -> track, as ``process``) of the mis-printed board with the nominal and with
  the calibrated rigs, and of the exact board with the nominal rig: median / 95 % translation
  [mm] and rotation [deg] errors against gt.json.

  python benchmarks/board_calibration.py --cache ../bench_cache/board
"""
from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import numpy as np

from mocap_gt.core import geometry as geo
from mocap_gt.core.camera import pinhole_camera
from mocap_gt.io.kalibr import read_camchain
from mocap_gt.io.video import VideoReader
from mocap_gt.marker.fusion import PoseTracker
from mocap_gt.marker.passes import resolve_backward
from mocap_gt.marker.rig import Rig, board_tags, save_rig
from mocap_gt.marker.rigcal import calibrate_rig, detect_in_videos
from mocap_gt.tags.detect import TagDetector

from board_search import JERKS


def render(cache: Path, name: str, rig: Rig, seed: int, frames: int) -> Path:
    out = cache / name
    if not (out / "gt.json").exists():
        from mocap_gt.synth.rig import render_rig_recording   # only to render

        cache.mkdir(parents=True, exist_ok=True)
        save_rig(rig, cache / f"{name}.yaml")
        cam = pinhole_camera(600.0, 600.0, 319.5, 239.5, (640, 480))
        render_rig_recording(out, rig=cache / f"{name}.yaml", camera=cam, frames=frames,
                             distance=(0.5, 1.0), seed=seed, jerks=JERKS, progress=False)
    return out


def flatness(rig: Rig) -> tuple[float, float]:
    """(largest distance [mm] of a tag corner from the best-fit plane of all corners, largest
    angle [deg] between a tag's normal and that plane's)."""
    P = np.vstack([t.corners_cube() for t in rig.tags])
    c = P.mean(0)
    n = np.linalg.svd(P - c)[2][2]
    d = np.abs((P - c) @ n).max()
    ang = max(np.degrees(np.arccos(min(1.0, abs(float(t.T_cube_tag[:3, 2] @ n))))) for t in rig.tags)
    return float(d * 1e3), float(ang)


def labels(rec: Path, rig: Rig) -> dict:
    cam = read_camchain(rec / "camchain.yaml")
    gt = json.loads((rec / "gt.json").read_text())
    truth = {int(f["index"]): np.array(f["T_cam_cube"], float).reshape(4, 4) for f in gt["frames"]}
    det, tr = TagDetector(cam, rig), PoseTracker(cam, rig)
    ests = []
    with VideoReader(rec / "video.mp4") as vr:
        for fr in vr.frames(gray=True):
            d = det.detect(fr.image, T_cam_cube_pred=tr.predict(fr.time_s))
            ests.append(tr.update(fr.index, fr.time_s, d))
    ests = resolve_backward(ests)
    e = np.array([geo.pose_error(x.T_cam_cube, truth[x.frame]) for x in ests if x.T_cam_cube is not None])
    return {"labelled": len(e), "t_med_mm": float(np.median(e[:, 0]) * 1e3),
            "t_p95_mm": float(np.percentile(e[:, 0], 95) * 1e3),
            "r_med_deg": float(np.degrees(np.median(e[:, 1]))),
            "r_p95_deg": float(np.degrees(np.percentile(e[:, 1], 95)))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", type=Path, required=True)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--scale", default="1.013,0.993", help="true pitch / nominal along x, y")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    sx, sy = (float(v) for v in args.scale.split(","))
    nominal = Rig(None, "tag36h11", board_tags(3, 4, 0.0955, 0.12), np.eye(4))
    true = Rig(None, "tag36h11", board_tags(3, 4, 0.0955, (0.12 * sx, 0.12 * sy)), np.eye(4))
    exact_rec = render(args.cache, f"board_exact_s{args.seed}_{args.frames}", nominal, args.seed, args.frames)
    bad_rec = render(args.cache, f"board_scaled_s{args.seed}_{args.frames}", true, args.seed, args.frames)
    cam = read_camchain(bad_rec / "camchain.yaml")
    frames = detect_in_videos([bad_rec / "video.mp4"], cam, nominal)
    out = {"true_scale": [sx, sy]}
    rigs = {}
    for motion in ("in-plane", "free"):
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            res = calibrate_rig(cam, nominal, frames, tag_motion=motion)
        d_mm, ang = flatness(res.rig)
        sc = res.board_scale
        row = {"gauge": res.gauge, "tag_motion": res.tag_motion, "converged": res.converged,
               "nfev": res.nfev, "plane_mm": d_mm, "tilt_deg": ang, "board_scale": sc,
               "rms_px": [res.rms_before_px, res.rms_after_px], "warnings": [str(x.message) for x in w]}
        out[f"calibrate/{motion}"] = row
        rigs[motion] = res.rig
        scale = (f"scale x {100 * (sc[0] - 1):+.3f} % (error {100 * (sc[0] - sx):+.3f} %), "
                 f"y {100 * (sc[1] - 1):+.3f} % (error {100 * (sc[1] - sy):+.3f} %)" if sc else "no scale")
        print(f"calibrate --tag-motion {motion}: gauge {res.gauge}, converged {res.converged} "
              f"({res.nfev} evaluations), RMS {res.rms_before_px:.3f} -> {res.rms_after_px:.3f} px, "
              f"plane {d_mm:.3f} mm, tilt {ang:.3f} deg, {scale}; warnings: {row['warnings']}")
    for name, rec, rig in (("exact board, nominal rig", exact_rec, nominal),
                           ("mis-printed, nominal rig", bad_rec, nominal),
                           ("mis-printed, calibrated (planar)", bad_rec, rigs["in-plane"]),
                           ("mis-printed, calibrated (free)", bad_rec, rigs["free"])):
        r = labels(rec, rig)
        out[f"labels/{name}"] = r
        print(f"{name:>34}: labelled {r['labelled']}, t {r['t_med_mm']:.3f} / {r['t_p95_mm']:.3f} mm, "
              f"r {r['r_med_deg']:.3f} / {r['r_p95_deg']:.3f} deg (median / 95 %)")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
