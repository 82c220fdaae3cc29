#!/usr/bin/env python
"""How much a hand-held calibration depends on which frames were examined (issue 17,
docs/decisions/calib_trust.md): every frame of a ``benchmarks/calib_handheld.py`` recording is
scanned once (cached as DIR/scan_all.pkl), then ``calibrate_observations`` runs on interleaved
subsets of those frames (stride s, offset o: frames with index % s == o) with each set of
options, and the largest model disagreement against the true camera is printed over the area
the target covered (convex hulls of the corners found in every other frame) and the whole image.
``--oracle SIGMA`` replaces every usable view's detected corners by their true projections
(true camera, the recording's gt.json pose of that frame) plus white noise of SIGMA px (seed
``--oracle-seed``): what the same views would give if the corner errors were independent.

    python studies/calib_view_subsets.py ../bench_cache/calib_handheld/radtan1080 \\
        --subsets 1:0,2:0,2:1,4:0,4:1,4:2,4:3 --options '{}' '{"max_blur_px": 4.0}'
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import pickle
from pathlib import Path

import cv2
import numpy as np

from mocap_gt.calib.calibrate import CalibrationOptions, calibrate_observations
from mocap_gt.calib.scan import scan_recording
from mocap_gt.io.kalibr import read_camchain, read_target


def disagreement(est, true, uv: np.ndarray) -> np.ndarray:
    """(N,) |est.project(true.unproject(uv)) - uv| [px] (NaN outside the true model's domain)."""
    rays, ok = true.unproject(uv)
    uv2, ok2 = est.project(np.where(ok[:, None], rays, [0.0, 0.0, 1.0]))
    d = np.linalg.norm(uv2 - uv, axis=1)
    d[~ok2] = np.inf
    d[~ok] = np.nan
    return d


def oracle_views(obs: list, rec: Path, true, sigma: float, seed: int) -> list:
    """``obs`` with each usable view's image_points (N, 2) [px] replaced by the true camera's
    projection of its object points at the frame's true pose (gt.json T_cam_target, target ->
    camera [m]) plus N(0, sigma^2) per coordinate."""
    gt = {f["index"]: f for f in json.loads((rec / "gt.json").read_text())["frames"]}
    rng = np.random.default_rng(seed)
    out = []
    for o in obs:
        if o.usable:
            T = np.array(gt[o.frame]["T_cam_target"]).reshape(4, 4)
            uv, _ = true.project(o.object_points @ T[:3, :3].T + T[:3, 3])
            o = dataclasses.replace(o, image_points=uv + rng.normal(0.0, sigma, uv.shape))
        out.append(o)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recording", type=Path, help="folder with video.mp4, target.yaml, camchain.yaml")
    ap.add_argument("--subsets", default="1:0,2:0,2:1,4:0,4:1,4:2,4:3", help="stride:offset,...")
    ap.add_argument("--options", nargs="+", default=["{}"], help="CalibrationOptions as JSON")
    ap.add_argument("--oracle", type=float, default=None,
                    help="true corners + white noise of this sigma [px] instead of the detected")
    ap.add_argument("--oracle-seed", type=int, default=0)
    a = ap.parse_args(argv)
    rec = a.recording
    true = read_camchain(rec / "camchain.yaml")
    tgt = read_target(rec / "target.yaml")
    cache = rec / "scan_all.pkl"
    if cache.exists():
        scan = pickle.loads(cache.read_bytes())
    else:
        scan = scan_recording(rec / "video.mp4", tgt, every=1, progress=False)
        cache.write_bytes(pickle.dumps(scan))
    obs = sorted(scan.observations, key=lambda o: o.frame)
    w, h = true.resolution
    hull = np.zeros((h, w), np.uint8)
    for o in obs[::2]:
        if o.n_points >= 3:
            cv2.fillConvexPoly(hull, cv2.convexHull(o.image_points.round().astype(np.int32)), 1)
    us, vs = np.arange(0, w, 8.0), np.arange(0, h, 8.0)
    uu, vv = np.meshgrid(us, vs)
    uv = np.stack([uu.ravel(), vv.ravel()], 1)
    cov = hull[uv[:, 1].astype(int), uv[:, 0].astype(int)] > 0
    if a.oracle is not None:
        obs = oracle_views(obs, rec, true, a.oracle, a.oracle_seed)
    subsets = [tuple(int(x) for x in s.split(":")) for s in a.subsets.split(",")]
    model = true.model
    for text in a.options:
        kw = json.loads(text)
        rows = []
        for s, o in subsets:
            sub = [x for x in obs if x.frame % s == o]
            r = calibrate_observations(sub, tgt, scan.resolution, CalibrationOptions(model=model, **kw))
            d = disagreement(r.camera, true, uv)
            rows.append((np.nanmax(d[cov]), np.nanmax(d), len(r.views)))
        r = np.array(rows)
        print(json.dumps({"options": kw, "subsets": a.subsets, "oracle_px": a.oracle, "covered_px": r[:, 0].round(3).tolist(),
                          "covered_mean_px": round(float(r[:, 0].mean()), 3),
                          "whole_px": r[:, 1].round(3).tolist(), "views": r[:, 2].astype(int).tolist()}),
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
