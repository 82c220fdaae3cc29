#!/usr/bin/env python
"""Why the corner pipeline loses to plain full-frame undistortion under motion blur (issue 14):
one factor at a time on exact synthetic renders (docs/decisions/accuracy-blur.md).

For every frame of a ``mocap-gt synth rig`` recording and every rig tag detected, the tag's
corners by each variant are compared with the truth (the true tag corners, gt.json T_cam_cube
and the true tag placement, in undistorted normalised coordinates, reported in px = x f):

- ``pupil``: pupil on the distorted image (the production detector's region search, no ECC, no
  curvature correction), corners normalised with the camera model;
- ``curv``: the same corners corrected for the lens's edge curvature (tags/curvature.py);
- ``prod``: the production detector as ``mocap-gt process`` runs it (ECC below 110 px, curvature
  correction above and where ECC refuses); ``prod:k=v;...`` with DetectorConfig overrides,
  ``prod:k=v|k=v;...`` also with EccConfig overrides;
- ``ecc:k=v;...``: ECC forced on every tag with EccConfig overrides (on pupil's corners);
- ``und``: the strong baseline's corners (pupil at decimate 1 on the OpenCV-undistorted frame).

Per tag-size band and blur band (true image motion of the tag centre during the exposure [px],
from the truth at neighbouring frames x exposure x fps) it prints the median corner error [px],
the mean signed "size" error (corner offset along the outward direction from the tag centre
[px]: < 0 = the tag seen too small = range too long), and per distance band the median joint-PnP
translation error [mm] and the mean signed range error [% of distance] of the frames where
every variant found the same tags (the pose from the variant's corners alone: no tracker).

  python studies/accuracy_blur.py REC --exposure 0.008333 [--frames N] [--variants pupil,curv,prod,und]
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from mocap_gt.core import geometry as geo
from mocap_gt.core import pnp
from mocap_gt.io.kalibr import read_camchain
from mocap_gt.io.video import VideoReader
from mocap_gt.marker.rig import load_rig
from mocap_gt.synth.truth import BANDS, read_gt
from mocap_gt.tags.curvature import correct_edge_curvature
from mocap_gt.tags.detect import TagDetector, _ecc_config, _longest_edge
from mocap_gt.tags.family import tag36h11_bits
from mocap_gt.tags.refine import EccConfig, refine_tag_ecc
from mocap_gt.tools.baseline import StrongBaseline

SIZE_BANDS = ((0, 60), (60, 110), (110, 300), (300, 1e9))
BLUR_BANDS = ((0, 1), (1, 3), (3, 6), (6, 1e9))


def parse_ecc(spec: str, base: EccConfig) -> EccConfig:
    kw = {}
    for item in filter(None, spec.split(";")):
        k, v = item.split("=")
        t = type(getattr(base, k))
        kw[k] = (v if t is str else (None if v == "None" else t(float(v)) if t is int else t(v)))
    return replace(base, **kw)


def true_corners(gt, rig, camera):
    """{frame: {id: (norm (4, 2), px (4, 2))}} of every tag facing the camera."""
    tags = gt.true_tag_poses(rig)
    out = {}
    for i, f in gt.frames.items():
        d = {}
        for t in rig.tags:
            X = geo.transform_points(f.T_cam_cube @ tags[t.id], t.corners_tag())
            if np.all(X[:, 2] > 0):
                px, ok = camera.project(X)
                d[t.id] = (X[:, :2] / X[:, 2:3], px)
        out[i] = d
    return out


def blur_px(truth: dict, i: int, tid: int, exposure: float, fps: float) -> float:
    """Image motion of the tag centre during the exposure [px] (central difference)."""
    a, b = truth.get(i - 1, {}).get(tid), truth.get(i + 1, {}).get(tid)
    if a is None or b is None:
        a, b = truth.get(i, {}).get(tid), (b or a)
        if a is None or b is None:
            return float("nan")
        return float(np.linalg.norm(b[1].mean(0) - a[1].mean(0))) * exposure * fps
    return float(np.linalg.norm(b[1].mean(0) - a[1].mean(0))) / 2 * exposure * fps


def outward(err: np.ndarray, true: np.ndarray) -> float:
    """Mean signed corner offset along the outward direction from the tag centre."""
    d = true - true.mean(0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return float(np.mean(np.sum(err * d, 1)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("rec", type=Path)
    ap.add_argument("--exposure", type=float, required=True, help="shutter time of the render [s]")
    ap.add_argument("--frames", type=int, default=0, help="first N frames (0 = all)")
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--variants", default="pupil,curv,prod,und")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    camera = read_camchain(a.rec / "camchain.yaml")
    rig = load_rig(a.rec / "rig.yaml")
    gt = read_gt(a.rec)
    f_px = camera.fu_fv_pu_pv[0]
    truth = true_corners(gt, rig, camera)
    variants = [v for v in a.variants.split(",") if v]
    det_raw = TagDetector(camera, rig, refine="none", curvature=False)
    prods = {}
    for v in variants:
        if v.startswith("prod"):
            det_spec, _, ecc_spec = v[5:].partition("|")
            kw = {}
            for item in filter(None, det_spec.split(";")):
                k, val = item.split("=")
                kw[k] = {"True": True, "False": False, "None": None}.get(val, val)
                if isinstance(kw[k], str):
                    kw[k] = float(val)
            prods[v] = TagDetector(camera, rig, **kw)
            if ecc_spec:   # EccConfig overrides of every tag's refinement
                prods[v]._ecc_config = {k: parse_ecc(ecc_spec, c) for k, c in prods[v]._ecc_config.items()}
    base = StrongBaseline(camera, rig) if "und" in variants else None
    Kinv = np.linalg.inv(camera.K)
    obj = {t.id: t.corners_cube() for t in rig.tags}
    rows = []      # (variant, frame, id, size px, blur px, err px (4, 2), true norm (4, 2))
    frames_poses = {v: {} for v in variants}
    cpu = {}       # detector CPU seconds per prod variant
    n = 0
    with VideoReader(a.rec / "video.mp4") as r:
        for fr in r.frames(gray=True, stride=a.stride):
            if a.frames and fr.index >= a.frames:
                break
            n += 1
            g = fr.image
            i = fr.index
            per = {}
            raw = det_raw.detect(g)
            for v in variants:
                if v == "pupil":
                    per[v] = {d.tag_id: d.corners_norm for d in raw}
                elif v == "curv":
                    if raw:
                        _, xy = correct_edge_curvature(camera, np.array([d.corners_px for d in raw]))
                        per[v] = {d.tag_id: x for d, x in zip(raw, xy)}
                    else:
                        per[v] = {}
                elif v.startswith("prod"):
                    t0 = time.process_time()
                    per[v] = {d.tag_id: d.corners_norm for d in prods[v].detect(g)}
                    cpu[v] = cpu.get(v, 0.0) + time.process_time() - t0
                elif v == "und":
                    dd = {}
                    for d in base.det.detect(np.ascontiguousarray(base.undistort(g))):
                        if d.tag_id in obj and d.hamming == 0:
                            p = np.asarray(d.corners, float) - 0.5
                            dd[d.tag_id] = (np.column_stack([p, np.ones(4)]) @ Kinv.T)[:, :2]
                    per[v] = dd
                elif v.startswith("ecc"):
                    cfg_over = v[4:] if ":" in v else ""
                    dd = {}
                    for d in raw:
                        cfg = parse_ecc(cfg_over, _ecc_config(rig, rig.tag(d.tag_id)))
                        res = refine_tag_ecc(g, d.corners_px, tag36h11_bits(d.tag_id), camera=camera,
                                             undistort=_longest_edge(d.corners_px) >= 110, config=cfg)
                        if res is not None:
                            dd[d.tag_id] = res.corners_norm
                    per[v] = dd
            for v, dd in per.items():
                for tid, xy in dd.items():
                    if tid not in truth[i]:
                        continue
                    tn, tp = truth[i][tid]
                    rows.append((v, i, tid, _longest_edge(tp), blur_px(truth, i, tid, a.exposure, gt.fps),
                                 (xy - tn) * f_px, tn * f_px))
                ids = sorted(dd)
                if ids:
                    o = np.vstack([obj[t] for t in ids])
                    x = np.vstack([dd[t] for t in ids])
                    T, _ = pnp.joint_pnp(o, x)
                    frames_poses[v][i] = (tuple(ids), T @ geo.invert(rig.T_object_cube))
    print(f"{a.rec}: {n} frames, exposure {a.exposure:.4g} s; detector CPU ms/frame: "
          + ", ".join(f"{v} {1000 * t / max(n, 1):.0f}" for v, t in cpu.items()))
    print("\ncorners: median |err| px / mean outward px (count), by tag size [px] x blur [px]")
    for lo, hi in SIZE_BANDS:
        for blo, bhi in BLUR_BANDS:
            line = []
            for v in variants:
                sel = [rw for rw in rows if rw[0] == v and lo <= rw[3] < hi and blo <= rw[4] < bhi]
                if not sel:
                    line.append(f"{v} -")
                    continue
                e = np.concatenate([np.linalg.norm(rw[5], axis=1) for rw in sel])
                o = np.mean([outward(rw[5], rw[6]) for rw in sel])
                line.append(f"{v} {np.median(e):.3f}/{o:+.3f} ({len(sel)})")
            print(f"  size {lo}-{hi:g} blur {blo}-{bhi:g}: " + " | ".join(line))
    print("\nposes from each variant's corners alone (frames where all variants saw the same tags)")
    common = set.intersection(*[set(frames_poses[v]) for v in variants])
    common = [i for i in common if len({frames_poses[v][i][0] for v in variants}) == 1]
    out = {}
    for lo, hi in BANDS:
        sel = [i for i in common if lo <= gt.frames[i].distance_m < hi]
        line = []
        for v in variants:
            if not sel:
                continue
            t = [geo.pose_error(frames_poses[v][i][1], gt.frames[i].T_cam_object) for i in sel]
            rng = [(np.linalg.norm(frames_poses[v][i][1][:3, 3]) - gt.frames[i].distance_m) / gt.frames[i].distance_m * 100
                   for i in sel]
            tm, rd = np.median([x[0] for x in t]) * 1e3, np.degrees(np.median([x[1] for x in t]))
            out.setdefault(f"{lo:g}-{hi:g} m", {})[v] = {"t_mm": tm, "r_deg": rd, "range_pct": float(np.mean(rng)),
                                                       "n": len(sel)}
            line.append(f"{v} {tm:.2f} mm {rd:.3f} deg range {np.mean(rng):+.3f} %")
        print(f"  {lo:g}-{hi:g} m ({len(sel)} frames): " + " | ".join(line))
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
