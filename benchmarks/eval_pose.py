#!/usr/bin/env python3
"""Accuracy of the pose core (detect -> fusion -> smoothing) on a `mocap-gt synth rig` recording.

    python benchmarks/eval_pose.py REC [--rig RIG] [--methods joint,average] [--smooth none,rts]
                                       [--max-frames N] [--compare-full] [--subpix] [--json OUT]
                                       [--cache DETS.pkl] [--bands fine|standard]

REC is the folder written by `mocap-gt synth rig --out REC` (video.mp4, camchain.yaml, rig.yaml,
gt.json). --rig replaces the nominal rig (e.g. the output of `mocap-gt rig calibrate`).
Prints per distance band (distance of the object origin from the camera [m]; mocap_gt.synth.truth's
FINE_BANDS 1-2, 2-3, 3-4, 4-6 m, or its standard BANDS with --bands standard): frames, share
labelled, share of frames with a tag >= 30 px that are labelled, median / 95 % translation error
[mm] (and median as % of the distance), median / 95 % rotation error [deg], flips (labelled frames
with rotation error > 5 deg). --cache stores the detections (pickle) and reuses them on the next
run with the same file (fusion/smoothing experiments without re-detecting). Also the detection time per frame [ms] (ROI tracking; with
--compare-full also full-frame detection on the same frames).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from mocap_gt.core import geometry as geo
from mocap_gt.io.kalibr import read_camchain
from mocap_gt.io.video import VideoReader
from mocap_gt.marker.fusion import PoseTracker
from mocap_gt.marker.inputs import camera_for_video
from mocap_gt.marker.passes import resolve_backward
from mocap_gt.marker.rig import load_rig
from mocap_gt.marker.smooth import smooth_track
from mocap_gt.synth.truth import BANDS, FINE_BANDS, GroundTruth, band_stats, frame_errors, read_gt
from mocap_gt.tags.detect import TagDetector

BAND_SETS = {"fine": FINE_BANDS, "standard": BANDS}


def rec_camera(rec: Path):
    """(REC's true camera at the video's resolution, (width, height) of REC/video.mp4)."""
    camera = read_camchain(rec / "camchain.yaml")
    with VideoReader(rec / "video.mp4") as vr:
        size = (vr.info.width, vr.info.height)
    return camera_for_video(camera, size, rec / "video.mp4"), size


def _placement(truth: GroundTruth) -> str:
    errs = [geo.pose_error(T, np.eye(4)) for T in truth.placement_errors.values()]
    if not errs or max(e[0] for e in errs) == 0 and max(e[1] for e in errs) == 0:
        return "none"
    return ", ".join(f"{e[0] * 1e3:.1f} mm/{np.degrees(e[1]):.2f} deg" for e in errs)


def detect_all(video, camera, rig, *, roi=True, subpix=False, max_frames=None, stride=1, options=None):
    """options: more TagDetector keyword arguments (e.g. {"refine": "none"}). As in the
    pipeline, a joint-fusion tracker runs along and gives the detector its predicted pose."""
    det = TagDetector(camera, rig, roi=roi, subpix=subpix, **(options or {}))
    tr = PoseTracker(camera, rig)
    out, times, modes = [], [], {}
    with VideoReader(video) as vr:
        for fr in vr.frames(gray=True, stride=stride):
            if max_frames and len(out) >= max_frames:
                break
            t0 = time.perf_counter()
            d = det.detect(fr.image, T_cam_cube_pred=tr.predict(fr.time_s))
            times.append(time.perf_counter() - t0)
            tr.update(fr.index, fr.time_s, d)
            modes[det.stats.mode] = modes.get(det.stats.mode, 0) + 1
            out.append((fr.index, fr.time_s, d))
    return out, np.array(times), modes


def _detector_options(spec: str) -> dict:
    """'a=1,b=none' -> {'a': 1.0, 'b': 'none'} (booleans: curvature/refine_edges/roi/subpix)."""
    out = {}
    for item in filter(None, (x.strip() for x in spec.split(","))):
        k, _, v = item.partition("=")
        if k in ("curvature", "refine_edges", "roi", "subpix", "rig_region"):
            out[k] = v.strip() not in ("0", "false", "no")
        else:
            try:
                out[k] = float(v)
            except ValueError:
                out[k] = v.strip()
            if k in ("discover_every",):
                out[k] = int(out[k])
    return out


def run_track(dets, camera, rig, method, smooth):
    tr = PoseTracker(camera, rig, method=method)
    ests = [tr.update(i, t, d) for i, t, d in dets]
    ests = resolve_backward(ests)
    if smooth == "rts":
        ests = smooth_track(ests)
    return ests


def table(ests, truth: GroundTruth, label, bands=FINE_BANDS):
    """Print and return the per-band rows of the estimates ``ests`` against the truth."""
    ests = [e for e in ests if e.frame in truth.frames]
    errs = frame_errors({e.frame: e.T_cam_object for e in ests}, [truth.frames[e.frame] for e in ests])
    rows = []
    print(f"\n== {label}")
    print(f"{'band [m]':>9} {'frames':>6} {'labelled':>8} {'lab|30px':>8} {'t med':>7} {'t 95%':>7} "
          f"{'t med %':>7} {'r med':>6} {'r 95%':>6} {'r max':>6} {'flips':>5}")
    for b in band_stats(errs, bands):
        if not b.frames:
            continue
        lab_big = b.labelled_share_tag30 if b.frames_tag30 else float("nan")
        name = "all" if b.name == "all" else f"{b.lo:g}-{b.hi:g}"
        if b.labelled:
            row = dict(band=name, frames=b.frames, labelled=b.labelled_share, labelled_30px=lab_big,
                       t_med_mm=b.t_median_mm, t_p95_mm=b.t_percentile_mm(95), t_med_pct=b.t_median_pct,
                       r_med_deg=b.r_median_deg, r_p95_deg=b.r_percentile_deg(95), r_max_deg=b.r_max_deg,
                       flips=b.flips)
            print(f"{name:>9} {b.frames:>6} {row['labelled']:>8.1%} {lab_big:>8.1%} {row['t_med_mm']:>7.2f} "
                  f"{row['t_p95_mm']:>7.2f} {row['t_med_pct']:>6.3f}% {row['r_med_deg']:>6.3f} "
                  f"{row['r_p95_deg']:>6.3f} {row['r_max_deg']:>6.2f} {row['flips']:>5}")
        else:
            row = dict(band=name, frames=b.frames, labelled=0.0, labelled_30px=lab_big)
            print(f"{name:>9} {b.frames:>6} {0:>8.1%} {lab_big:>8.1%}")
        rows.append(row)
    gates = {}
    for e in ests:
        gates[e.gate] = gates.get(e.gate, 0) + 1
    print("   gates:", ", ".join(f"{k} {v}" for k, v in sorted(gates.items())))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("rec", type=Path, help="synth rig recording folder")
    ap.add_argument("--rig", type=Path, default=None, help="rig YAML (default REC/rig.yaml)")
    ap.add_argument("--methods", default="joint,average", help="fusion methods (default joint,average)")
    ap.add_argument("--smooth", default="none,rts", help="smoothing variants (default none,rts)")
    ap.add_argument("--max-frames", type=int, default=None, help="only the first N frames")
    ap.add_argument("--stride", type=int, default=1, help="every N-th frame (default 1)")
    ap.add_argument("--compare-full", action="store_true",
                    help="also time full-frame detection (no ROI) on the same frames")
    ap.add_argument("--subpix", action="store_true", help="refine corners with cv2.cornerSubPix")
    ap.add_argument("--detector", default="", metavar="K=V,...",
                    help="TagDetector options, e.g. refine=none,curvature=0,upsample_below_px=60 "
                         "(numbers as float, 0/1 for booleans; default: the detector's defaults)")
    ap.add_argument("--bands", choices=sorted(BAND_SETS), default="fine",
                    help="distance bands: fine = 1-2,2-3,3-4,4-6 m (default), standard = 1-2,2-4,4-6 m")
    ap.add_argument("--json", type=Path, default=None, help="write the tables as JSON")
    ap.add_argument("--cache", type=Path, default=None,
                    help="detections pickle: read when it exists, else written after detecting")
    args = ap.parse_args(argv)

    rec = args.rec
    camera, size = rec_camera(rec)
    rig = load_rig(args.rig or rec / "rig.yaml")
    truth = read_gt(rec)
    print(f"recording {rec}: {size[0]}x{size[1]}, {len(truth.frames)} gt frames, rig {args.rig or 'nominal'}",
          "placement errors:", _placement(truth))

    if args.cache and args.cache.exists():
        import pickle

        dets = pickle.loads(args.cache.read_bytes())
        if args.max_frames:
            dets = dets[:args.max_frames]
        print(f"detections from {args.cache} ({len(dets)} frames)")
        out = {"tables": {}}
        _tables(args, dets, camera, rig, truth, out)
        return 0
    t0 = time.perf_counter()
    with VideoReader(rec / "video.mp4") as vr:
        n = 0
        for _ in vr.frames(gray=True, stride=args.stride):
            n += 1
            if args.max_frames and n >= args.max_frames:
                break
    decode_s = (time.perf_counter() - t0) / max(n, 1)
    dets, times, modes = detect_all(rec / "video.mp4", camera, rig, subpix=args.subpix,
                                    max_frames=args.max_frames, stride=args.stride,
                                    options=_detector_options(args.detector))
    print(f"decode only: {decode_s * 1e3:.1f} ms/frame; detection (ROI tracking): median "
          f"{np.median(times) * 1e3:.1f} ms, mean {times.mean() * 1e3:.1f} ms/frame; modes {modes}")
    out = {"decode_ms": decode_s * 1e3, "detect_roi_ms_mean": float(times.mean() * 1e3),
           "detect_roi_ms_median": float(np.median(times) * 1e3), "modes": modes, "tables": {}}
    if args.compare_full:
        _, tf, _ = detect_all(rec / "video.mp4", camera, rig, roi=False, subpix=args.subpix,
                              max_frames=args.max_frames, stride=args.stride)
        print(f"detection (full frame, decimate 2): median {np.median(tf) * 1e3:.1f} ms, "
              f"mean {tf.mean() * 1e3:.1f} ms/frame")
        out["detect_full_ms_mean"] = float(tf.mean() * 1e3)
    if args.cache:
        import pickle

        args.cache.write_bytes(pickle.dumps(dets))
    _tables(args, dets, camera, rig, truth, out)
    return 0


def _tables(args, dets, camera, rig, truth, out) -> None:
    for method in args.methods.split(","):
        for smooth in args.smooth.split(","):
            t1 = time.perf_counter()
            ests = run_track(dets, camera, rig, method, smooth)
            dt = (time.perf_counter() - t1) / max(len(ests), 1)
            label = f"fusion {method}, smooth {smooth} ({dt * 1e3:.1f} ms/frame)"
            out["tables"][f"{method}/{smooth}"] = table(ests, truth, label, BAND_SETS[args.bands])
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    sys.exit(main())
