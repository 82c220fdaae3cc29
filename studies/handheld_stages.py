#!/usr/bin/env python
"""Where ``mocap-gt process`` loses to the strong baseline on hand-held footage: per stage and
per corner source, on the same frames (issue 14 item 3; docs/decisions/accuracy-handheld.md).

One pass over a ``mocap-gt synth rig`` recording runs several *chains*, each a corner source
feeding its own ``PoseTracker`` exactly as ``process_video`` does (the tracker's prediction
passed to the detector):

- ``prod``: the production ``TagDetector`` (default ``DetectorConfig``);
- ``prod:k=v;k=v``: the same with DetectorConfig overrides (e.g. ``decimate_px=1e9``: no quad
  decimation of the region); ``prod:k=v|k=v``: also with EccConfig overrides of every tag;
- ``und``: the strong baseline's corners (``tools.baseline.StrongBaseline``: pupil at decimate 1
  on the OpenCV-undistorted frame), normalised with K.

Per frame it keeps the corners and the tracker's estimate (pickled to ``--cache``, so the
analysis reruns without decoding). Per chain and distance band it prints the median translation
[mm] / rotation [deg] error of

- (a) ``raw``: one joint PnP (SQPnP + LM, ``pnp.joint_pnp``) over all the frame's corners, no
  tracker, no gate;
- (b) ``tracker``: the tracker's per-frame estimate (gated frames unlabelled);
- (c) ``final``: after the whole-track passes ``process_video`` runs (``resolve_backward``);

on the frames where every chain and the baseline (``strong_baseline.json`` beside the video, as
``benchmarks/accuracy_envelope.py`` caches it) have a pose, and per tag size the median corner
error [px] against the true corners and the mean signed outward offset [px].

  python studies/handheld_stages.py REC --chains "prod,prod:decimate_px=1e9,und" --cache C.pkl
"""
from __future__ import annotations

import argparse
import json
import pickle
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from mocap_gt.core import geometry as geo
from mocap_gt.core import pnp
from mocap_gt.io.kalibr import read_camchain
from mocap_gt.io.video import VideoReader
from mocap_gt.marker.fusion import PoseTracker
from mocap_gt.marker.passes import resolve_backward
from mocap_gt.marker.rig import load_rig
from mocap_gt.synth.truth import BANDS, read_gt
from mocap_gt.tags.detect import DetectorConfig, TagDetection, TagDetector, _longest_edge
from mocap_gt.tags.refine import EccConfig
from mocap_gt.tools.baseline import StrongBaseline

SIZE_BANDS = ((0, 60), (60, 110), (110, 200), (200, 300), (300, 1e9))


@dataclass
class _Und:
    """The baseline's corners as a detector (normalised with K; corners_px in the pinhole image)."""

    base: StrongBaseline
    Kinv: np.ndarray

    def detect(self, gray, T_cam_cube_pred=None):
        out = []
        for d in self.base.det.detect(np.ascontiguousarray(self.base.undistort(gray))):
            if d.tag_id in self.base.obj and d.hamming == 0:
                p = np.asarray(d.corners, float) - 0.5
                xy = (np.column_stack([p, np.ones(4)]) @ self.Kinv.T)[:, :2]
                out.append(TagDetection(int(d.tag_id), p, xy, 0, float(d.decision_margin)))
        return out


def parse_detector(spec: str) -> DetectorConfig:
    kw = {}
    for item in filter(None, spec.split(";")):
        k, v = item.split("=")
        kw[k] = {"True": True, "False": False, "None": None}.get(v, v)
        if isinstance(kw[k], str):
            kw[k] = float(v)
    return replace(DetectorConfig(), **kw)


def parse_ecc(spec: str, base: EccConfig) -> EccConfig:
    kw = {}
    for item in filter(None, spec.split(";")):
        k, v = item.split("=")
        t = type(getattr(base, k))
        kw[k] = v if t is str else t(float(v))
    return replace(base, **kw)


def run_chains(rec: Path, chains: list[str], frames: int) -> dict:
    """{chain: {"dets": {frame: [(id, corners_px, corners_norm)]}, "ests": [PoseEstimate], "cpu_s"}}."""
    camera = read_camchain(rec / "camchain.yaml")
    rig = load_rig(rec / "rig.yaml")
    runs = {}
    for c in chains:
        if c == "und":
            det = _Und(StrongBaseline(camera, rig), np.linalg.inv(camera.K))
        else:
            det_spec, _, ecc_spec = (c[5:] if c.startswith("prod:") else "").partition("|")
            det = TagDetector(camera, rig, parse_detector(det_spec))
            if ecc_spec:   # EccConfig overrides of every tag's refinement
                det._ecc_config = {k: parse_ecc(ecc_spec, e) for k, e in det._ecc_config.items()}
        runs[c] = {"det": det, "tracker": PoseTracker(camera, rig), "dets": {}, "ests": [], "cpu_s": 0.0}
    with VideoReader(rec / "video.mp4") as r:
        for fr in r.frames(gray=True):
            if frames and fr.index >= frames:
                break
            for c, run in runs.items():
                t0 = time.thread_time()   # this thread only: not the decoder's
                dets = run["det"].detect(fr.image, T_cam_cube_pred=run["tracker"].predict(fr.time_s))
                run["cpu_s"] += time.thread_time() - t0
                run["dets"][fr.index] = [(d.tag_id, d.corners_px, d.corners_norm) for d in dets]
                run["ests"].append(run["tracker"].update(fr.index, fr.time_s, dets))
            print(f"frame {fr.index}", flush=True)
    for run in runs.values():
        run["fracs"] = list(getattr(run["det"], "_fracs", []))   # per-tag fitted exposure / frame interval
        fit = getattr(run["det"], "fitted_exposure_frac", None)
        run["frac_fit"] = fit() if fit else None                 # pooled over the tags
    return {c: {k: v for k, v in run.items() if k not in ("det", "tracker")} for c, run in runs.items()}


def true_corners(gt, rig):
    """{frame: {id: norm (4, 2)}} of the tags facing the camera (undistorted normalised)."""
    tags = gt.true_tag_poses(rig)
    out = {}
    for i, f in gt.frames.items():
        d = {}
        for t in rig.tags:
            X = geo.transform_points(f.T_cam_cube @ tags[t.id], t.corners_tag())
            if np.all(X[:, 2] > 0):
                d[t.id] = X[:, :2] / X[:, 2:3]
        out[i] = d
    return out


def stage_poses(run: dict, rig) -> dict:
    """{stage: {frame: T_cam_object}} of one chain: raw joint PnP, tracker, final."""
    obj = {t.id: t.corners_cube() for t in rig.tags}
    T_co = geo.invert(rig.T_object_cube)
    raw = {}
    for i, dets in run["dets"].items():
        if dets:
            T, _ = pnp.joint_pnp(np.vstack([obj[d[0]] for d in dets]), np.vstack([d[2] for d in dets]))
            raw[i] = T @ T_co
    trk = {e.frame: e.T_cam_object for e in run["ests"] if e.T_cam_object is not None}
    fin = {e.frame: e.T_cam_object for e in resolve_backward(run["ests"]) if e.T_cam_object is not None}
    return {"raw": raw, "tracker": trk, "final": fin}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("rec", type=Path)
    ap.add_argument("--chains", default="prod,und")
    ap.add_argument("--frames", type=int, default=0, help="first N frames (0 = all)")
    ap.add_argument("--cache", type=Path, help="pickle of the chains' corners and estimates (reused)")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    chains = [c for c in a.chains.split(",") if c]
    runs = {}
    if a.cache and a.cache.exists():
        runs = pickle.loads(a.cache.read_bytes())
    todo = [c for c in chains if c not in runs]
    if todo:
        runs.update(run_chains(a.rec, todo, a.frames))
        if a.cache:
            a.cache.write_bytes(pickle.dumps(runs))
    camera = read_camchain(a.rec / "camchain.yaml")
    rig = load_rig(a.rec / "rig.yaml")
    gt = read_gt(a.rec)
    f_px = float(camera.fu_fv_pu_pv[0])
    truth = true_corners(gt, rig)
    poses = {c: stage_poses(runs[c], rig) for c in chains}
    if (a.rec / "strong_baseline.json").exists():
        bl = json.loads((a.rec / "strong_baseline.json").read_text())["poses"]
        baseline = {int(k): np.asarray(v, float).reshape(4, 4) for k, v in bl.items()}
    elif "und" in poses:   # the baseline is the und chain's raw joint PnP (same corners, same solver)
        baseline = poses["und"]["raw"]
    else:
        raise SystemExit(f"no {a.rec / 'strong_baseline.json'}: add the und chain")
    n = len(runs[chains[0]]["ests"])
    print(f"{a.rec}: {n} frames; detector thread CPU ms/frame: "
          + ", ".join(f"{c} {1000 * runs[c]['cpu_s'] / n:.0f}" for c in chains))

    print("\ncorners: median |err| px / mean outward px (count) by tag size [px]")
    for lo, hi in SIZE_BANDS:
        line = []
        for c in chains:
            e, o = [], []
            for i, dets in runs[c]["dets"].items():
                for tid, px, xy in dets:
                    tn = truth[i].get(tid)
                    if tn is None:
                        continue
                    size = _longest_edge(tn * f_px)
                    if not lo <= size < hi:
                        continue
                    err = (xy - tn) * f_px
                    d = tn - tn.mean(0)
                    d /= np.linalg.norm(d, axis=1, keepdims=True)
                    e.extend(np.linalg.norm(err, axis=1))
                    o.append(float(np.mean(np.sum(err * d, 1))))
            line.append(f"{c} {np.median(e):.3f}/{np.mean(o):+.3f} ({len(o)})" if o else f"{c} -")
        print(f"  {lo}-{hi:g} px: " + " | ".join(line))

    sets = [set(baseline)] + [set(p) for c in chains for p in poses[c].values()]
    common = sorted(set.intersection(*sets))
    print(f"\nposes on the {len(common)} frames where every chain, stage and the baseline have one: "
          "median t mm / r deg (mean range %)")
    out = {}

    def stat(P, sel):
        err = [geo.pose_error(P[i], gt.frames[i].T_cam_object) for i in sel]
        rng = [(np.linalg.norm(P[i][:3, 3]) - gt.frames[i].distance_m) / gt.frames[i].distance_m * 100 for i in sel]
        return (float(np.median([x[0] for x in err]) * 1e3), float(np.degrees(np.median([x[1] for x in err]))),
                float(np.mean(rng)))

    for lo, hi in BANDS:
        sel = [i for i in common if lo <= gt.frames[i].distance_m < hi]
        if not sel:
            continue
        band = f"{lo:g}-{hi:g} m"
        b = stat(baseline, sel)
        out[band] = {"frames": len(sel), "baseline": b}
        print(f"  {band} ({len(sel)} frames): baseline {b[0]:.2f} / {b[1]:.3f} ({b[2]:+.3f})")
        for c in chains:
            row = {s: stat(P, sel) for s, P in poses[c].items()}
            out[band][c] = row
            print(f"    {c}: " + " | ".join(f"{s} {v[0]:.2f} / {v[1]:.3f} ({v[2]:+.3f})" for s, v in row.items()))
    for c in chains:
        if runs[c].get("fracs"):
            fit = runs[c].get("frac_fit")
            print(f"  {c}: exposure fraction fitted {float('nan') if fit is None else fit:.3f} "
                  f"(the median of {len(runs[c]['fracs'])} tag fits)")
    print("\nper-chain labelled frames and stage medians on each chain's own frames (all bands)")
    for c in chains:
        print(f"  {c}: " + " | ".join(f"{s} {len(P)} fr" for s, P in poses[c].items()))
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
