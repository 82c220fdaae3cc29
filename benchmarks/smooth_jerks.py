#!/usr/bin/env python
"""The smoother on hand jerks: real frames rejected, injected wrong decodes and flips (issue 16).

On the board recordings of ``benchmarks/board_search.py`` (hand jerks of 32-45 mm/frame of the
camera, rendered once into --cache) and optionally a 4K cube recording (--cube4k), the pipeline's
detect -> track loop runs once; then, side by side:

- fixed: ``smooth_track(..., maneuver_rounds=0)`` (the constant-velocity model's gate alone);
- adaptive: ``smooth_track`` (default: rejected frames tested again under the maneuver model);

each on the clean track and on the track with injected outliers: at --inject frames spread over
the recording a wrong decode (only one tag kept and read as a neighbouring id: the pose jumps by
a tag pitch) or a flip (only one tag kept, the tracker's pose replaced by its mirrored planar
minimum, no alternative kept), alternating. Prints frames rejected ("outlier"), how many of them
are real (pose error < 2 cm / 2 deg against gt.json), injected ones caught, the largest frame-to-
frame motion of the object in the camera [mm/frame], and median errors.

The injected frames are caught when they end unlabelled (the smoother's "outlier", or the
tracker's own "jump" gate for a wrong decode that jumps too far).

  python benchmarks/smooth_jerks.py --cache ../bench_cache/board [--cube4k REC]
"""
from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from mocap_gt.core import geometry as geo
from mocap_gt.io.kalibr import read_camchain
from mocap_gt.io.video import VideoReader
from mocap_gt.marker.fusion import PoseTracker
from mocap_gt.marker.passes import resolve_backward
from mocap_gt.marker.rig import load_rig
from mocap_gt.marker.smooth import smooth_track
from mocap_gt.tags.detect import TagDetector

from board_search import board_recording


def detect(rec: Path):
    cam = read_camchain(rec / "camchain.yaml")
    with VideoReader(rec / "video.mp4") as vr:
        cam = cam.scaled((vr.info.width, vr.info.height))
    rig = load_rig(rec / "rig.yaml")
    det, tr = TagDetector(cam, rig), PoseTracker(cam, rig)
    frames = []
    with VideoReader(rec / "video.mp4") as vr:
        for fr in vr.frames(gray=True):
            d = det.detect(fr.image, T_cam_cube_pred=tr.predict(fr.time_s))
            tr.update(fr.index, fr.time_s, d)
            frames.append((fr.index, fr.time_s, d))
    return cam, rig, frames


def flip_of(cam, rig, i, t, d, T_true):
    """The mirrored planar minimum of one tag of the frame (PoseEstimate), or None when no tag
    of it has a minimum more than 10 deg off the truth."""
    for a in d:
        one = PoseTracker(cam, rig).update(i, t, [a])
        if not one.hypotheses:
            continue
        h = max(one.hypotheses, key=lambda h: geo.pose_error(h.T_cam_cube, T_true)[1])
        if geo.pose_error(h.T_cam_cube, T_true)[1] > np.radians(10.0):
            return replace(one, T_cam_cube=h.T_cam_cube, T_cam_object=h.T_cam_cube @ geo.invert(rig.T_object_cube),
                           cov=h.cov, hypotheses=(), gate="ok")
    return None


def pick_outliers(cam, rig, frames, truth, n):
    """{frame: "decode" | "flip"}: n frames spread over the recording, alternating; a flip goes
    to the next frame from its place that has a real one (a minimum > 10 deg off)."""
    with_tags = [k for k, (i, t, d) in enumerate(frames) if d]
    out = {}
    for m, j in enumerate(np.linspace(5, len(with_tags) - 6, n)):
        k = with_tags[int(j)]
        if m % 2 == 0:
            out[frames[k][0]] = "decode"
            continue
        for kk in range(k, len(frames)):
            i, t, d = frames[kk]
            if d and i not in out and flip_of(cam, rig, i, t, d, truth[i]) is not None:
                out[i] = "flip"
                break
    return out


def track(cam, rig, frames, truth, inject):
    """Tracker estimates; at the frames in ``inject`` ({frame: "decode" | "flip"}) the outlier."""
    ids = sorted(rig.ids)
    tr = PoseTracker(cam, rig)
    ests = []
    for i, t, d in frames:
        kind = inject.get(i)
        if kind == "decode" and d:
            a = d[0]
            wrong = ids[(ids.index(a.tag_id) + 1) % len(ids)]
            ests.append(tr.update(i, t, [replace(a, tag_id=wrong)]))
            continue
        e = tr.update(i, t, d)
        if kind == "flip":
            e = flip_of(cam, rig, i, t, d, truth[i])
        ests.append(e)
    return resolve_backward(ests)


def report(name, sm, truth, inject):
    rej = [e.frame for e in sm if e.gate == "outlier"]
    real = [k for k in rej if k not in inject]
    # an injected frame is caught when it is not labelled (rejected by the smoother, or already
    # gated by the tracker's jump test)
    caught = [k for k in inject if sm[k].T_cam_cube is None]
    errs = np.array([geo.pose_error(e.T_cam_cube, truth[e.frame]) for e in sm if e.T_cam_cube is not None])
    bad = int(((errs[:, 0] > 0.02) | (errs[:, 1] > np.radians(2))).sum())
    print(f"{name:>28} labelled {sum(e.T_cam_cube is not None for e in sm):>4}  rejected {len(rej):>3} "
          f"(real {len(real):>3}: {real[:12]})  injected caught {len(caught)}/{len(inject)}  "
          f"labels off >2cm/2deg {bad}  median {np.median(errs[:, 0]) * 1e3:.2f} mm "
          f"{np.degrees(np.median(errs[:, 1])):.3f} deg")
    return {"labelled": sum(e.T_cam_cube is not None for e in sm), "rejected": rej, "real_rejected": real,
            "injected": len(inject), "caught": len(caught), "bad_labels": bad,
            "t_med_mm": float(np.median(errs[:, 0]) * 1e3), "r_med_deg": float(np.degrees(np.median(errs[:, 1])))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", type=Path, required=True)
    ap.add_argument("--seeds", default="1,2")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--cube4k", type=Path, default=None)
    ap.add_argument("--inject", type=int, default=8, help="outliers injected per recording (default 8)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    recs = [board_recording(args.cache, int(s), args.frames) for s in args.seeds.split(",") if s]
    if args.cube4k:
        recs.append(args.cube4k)
    out = {}
    for rec in recs:
        gt = json.loads((rec / "gt.json").read_text())
        truth = {int(f["index"]): np.array(f["T_cam_cube"], float).reshape(4, 4) for f in gt["frames"]}
        ks = sorted(truth)
        step = max(np.linalg.norm(truth[b][:3, 3] - truth[a][:3, 3]) for a, b in zip(ks, ks[1:]))
        cam, rig, frames = detect(rec)
        inject = pick_outliers(cam, rig, frames, truth, args.inject)
        print(f"\n{rec.name}: largest object motion in the camera {step * 1e3:.0f} mm/frame; "
              f"injected {dict(sorted(inject.items()))}")
        row = {"max_step_mm": step * 1e3}
        for label, inj in (("clean", {}), ("injected", inject)):
            ests = track(cam, rig, frames, truth, inj)
            for name, kw in (("fixed", {"maneuver_rounds": 0}), ("adaptive", {})):
                row[f"{label}/{name}"] = report(f"{label}, {name}", smooth_track(ests, **kw), truth, inj)
        out[rec.name] = row
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
