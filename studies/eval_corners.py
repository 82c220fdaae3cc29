#!/usr/bin/env python3
"""Per-corner accuracy of the tag detector (and of the ECC refinement) on a `mocap-gt synth rig` recording.

    python studies/eval_corners.py REC [--crops CROPS.pkl] [--max-frames N] [--stride N]
                                       [--variants ecc,ecc-raw,curvature] [--json OUT]
    python studies/eval_corners.py REC --time-detect [--json OUT]

Detects every frame with the production ``TagDetector`` (ROI tracking; ECC refinement and
edge-curvature correction off, i.e. pupil-apriltags' corners) and compares
each detected corner with the truth: the true tag corners (gt.json T_cam_cube, true tag
placement) projected with the true camera. Prints per tag size band (longest edge of the true
tag outline [px]: 30-60, 60-110, 110-300, >300) the median / 90 % corner error [px], the mean
signed offset (du, dv) [px], for the detector's corners and for each refinement variant
(``ecc`` = ECC in a local undistorted view, ``ecc-raw`` = ECC on the raw image, see
mocap_gt/refine.py; ``ecc:key=value;...`` overrides EccConfig fields; ``curvature`` = the
detector's corners corrected for the lens's edge curvature, mocap_gt/curvature.py), the share of tags whose
refinement was rejected (then the detector's corners are kept), and the refinement time per
tag and per frame [ms].

--crops stores the detections with an image crop around each tag (pickle) and reuses them, so
refinement variants can be compared without decoding and detecting again. --time-detect instead
measures what the refinement costs per frame: TagDetector with refine none vs ecc on the same
frames, interleaved, CPU time of the detecting thread (decoder threads excluded).
"""
from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
from pathlib import Path

import numpy as np

BANDS = ((30.0, 60.0), (60.0, 110.0), (110.0, 300.0), (300.0, 1e9))


def extract(rec: Path, max_frames=None, stride=1):
    """[(frame, tag_id, corners_px (4,2), true corners (4,2), crop uint8, (x0, y0))]."""
    from mocap_gt.io.kalibr import read_camchain
    from mocap_gt.io.video import VideoReader
    from mocap_gt.marker.rig import load_rig
    from mocap_gt.synth.truth import read_gt
    from mocap_gt.tags.detect import TagDetector, _longest_edge

    camera = read_camchain(rec / "camchain.yaml")
    rig = load_rig(rec / "rig.yaml")
    truth = read_gt(rec)
    frames = truth.frames
    true_tag = truth.true_tag_poses(rig)
    corners_tag = {t.id: np.column_stack([t.corners_tag(), np.ones(4)]) for t in rig.tags}
    # the detector's own corners: no ECC refinement, no edge-curvature correction
    det = TagDetector(camera, rig, refine="none", curvature=False)
    out, n = [], 0
    with VideoReader(rec / "video.mp4") as vr:
        for fr in vr.frames(gray=True, stride=stride):
            if max_frames and n >= max_frames:
                break
            n += 1
            g = frames.get(fr.index)
            if g is None:
                continue
            T_cc = g.T_cam_cube
            for d in det.detect(fr.image):
                p = (T_cc @ true_tag[d.tag_id] @ corners_tag[d.tag_id].T).T[:, :3]
                uv, _ = camera.project(p)
                c = d.corners_px
                m = 0.6 * _longest_edge(c) + 24
                h, w = fr.image.shape
                x0, y0 = int(max(0, np.floor(c[:, 0].min() - m))), int(max(0, np.floor(c[:, 1].min() - m)))
                x1, y1 = int(min(w, np.ceil(c[:, 0].max() + m))), int(min(h, np.ceil(c[:, 1].max() + m)))
                out.append(dict(frame=fr.index, tag_id=d.tag_id, corners_px=c, true_px=uv,
                                crop=fr.image[y0:y1, x0:x1].copy(), origin=(x0, y0)))
    return camera, out, n


def time_detect(rec: Path, max_frames=None, stride=1, json_out=None) -> int:
    """Detection CPU time per frame [ms] (time.thread_time: the decoder threads excluded) with
    refine none vs ecc, on the same frames, interleaved frame by frame (so machine load affects
    all alike); with the edge-curvature correction off (the refinement's own cost) and on (the
    production default, where refined tags skip the correction)."""
    from mocap_gt.tags.detect import TagDetector
    from mocap_gt.io.kalibr import read_camchain
    from mocap_gt.marker.rig import load_rig
    from mocap_gt.io.video import VideoReader

    camera = read_camchain(rec / "camchain.yaml")
    rig = load_rig(rec / "rig.yaml")
    curv = [False, True]
    arms = [(m, c) for c in curv for m in ("none", "ecc")]
    dets = {a: TagDetector(camera, rig, refine=a[0], curvature=a[1]) for a in arms}
    times = {a: [] for a in arms}
    inside = {"s": 0.0, "tags": 0}      # thread CPU inside the refinement itself (curvature off)
    det_ecc = dets[("ecc", curv[0])]
    plain = det_ecc._refine_ecc

    def timed(*a):
        t0 = time.thread_time()
        try:
            return plain(*a)
        finally:
            inside["s"] += time.thread_time() - t0
            inside["tags"] += 1

    det_ecc._refine_ecc = timed
    n = 0
    with VideoReader(rec / "video.mp4") as vr:
        for fr in vr.frames(gray=True, stride=stride):
            if max_frames and n >= max_frames:
                break
            n += 1
            for a in (arms if n % 2 else arms[::-1]):
                t0 = time.thread_time()
                dets[a].detect(fr.image)
                times[a].append(time.thread_time() - t0)
    t = {a: np.array(v) * 1e3 for a, v in times.items()}
    out = {"frames": n, "refined_tags": inside["tags"],
           "inside_ms_per_frame": inside["s"] * 1e3 / max(n, 1)}
    print(f"{rec}: {n} frames, CPU time of the detecting thread per frame [ms]")
    for c in curv:
        d = t[("ecc", c)] - t[("none", c)]
        name = "curvature on" if c else "curvature off"
        print(f"  {name}: refine none {t[('none', c)].mean():.2f}, ecc {t[('ecc', c)].mean():.2f}; "
              f"refinement cost mean {d.mean():.2f} ms/frame (median {np.median(d):.2f})")
        out[f"cost_ms_{name}".replace(" ", "_")] = float(d.mean())
    print(f"  inside the refinement: {out['inside_ms_per_frame']:.2f} ms/frame, {inside['tags']} "
          f"tags, {inside['s'] * 1e3 / max(inside['tags'], 1):.2f} ms/tag")
    if json_out:
        json_out.write_text(json.dumps(out, indent=1))
    return 0


def shifted(camera, x0: int, y0: int):
    """The camera of a crop whose pixel (0, 0) is the full image's (x0, y0)."""
    from mocap_gt.core.camera import Camera

    intr = list(camera.intrinsics)
    intr[-2] -= x0
    intr[-1] -= y0
    return Camera(camera.model, tuple(intr), camera.distortion, camera.resolution)


def parse_variant(spec: str):
    """"ecc:key=value;..." -> ("ecc", {EccConfig field: value})."""
    from mocap_gt.tags.refine import EccConfig

    name, _, opts = spec.partition(":")
    kw = {}
    for item in filter(None, opts.split(";")):
        k, v = item.split("=")
        f = EccConfig.__dataclass_fields__[k]
        kw[k] = (v if "str" in str(f.type) else None if v == "none"
                 else int(v) if "int" in str(f.type) else float(v))
    return name, kw


def run_variant(camera, rig, tags, spec: str):
    """Refined corners (or the detector's when refused) per tag, refused flags, seconds. The
    configuration is the detector's for the rig's tag (quiet zone from the rig), overridden by
    the spec's fields."""
    from dataclasses import replace

    from mocap_gt.tags.detect import _ecc_config
    from mocap_gt.tags.refine import refine_tag_ecc
    from mocap_gt.tags.family import tag36h11_bits

    if spec == "curvature":
        return _curvature_variant(camera, tags)
    name, kw = parse_variant(spec)
    res, rej, secs = [], [], []
    for t in tags:
        cfg = replace(_ecc_config(rig, rig.tag(t["tag_id"])), **kw)
        x0, y0 = t["origin"]
        c = t["corners_px"] - np.array([x0, y0], float)
        t0 = time.perf_counter()
        if name == "ecc":
            r = refine_tag_ecc(t["crop"], c, tag36h11_bits(t["tag_id"]),
                               camera=shifted(camera, x0, y0), config=cfg)
        elif name == "ecc-raw":
            r = refine_tag_ecc(t["crop"], c, tag36h11_bits(t["tag_id"]), config=cfg)
        else:
            raise SystemExit(f"unknown variant {name}")
        secs.append(time.perf_counter() - t0)
        rej.append(r is None)
        res.append(t["corners_px"] if r is None else r.corners_px + np.array([x0, y0], float))
    return res, np.array(rej), np.array(secs)


def _curvature_variant(camera, tags):
    """The detector's corners corrected for the lens's edge curvature (mocap_gt.tags.curvature)."""
    from mocap_gt.tags.curvature import correct_edge_curvature

    res, secs = [], []
    for t in tags:
        t0 = time.perf_counter()
        c, _ = correct_edge_curvature(camera, t["corners_px"][None])
        secs.append(time.perf_counter() - t0)
        res.append(c[0])
    return res, np.zeros(len(tags), bool), np.array(secs)


def band_indices(tags) -> list:
    """[(lo, hi, indices of the tags in that size band)] of the non-empty BANDS (size: longest
    edge of the true tag outline [px])."""
    from mocap_gt.tags.detect import _longest_edge

    size = [_longest_edge(t["true_px"]) for t in tags]
    out = [(lo, hi, [i for i, s in enumerate(size) if lo <= s < hi]) for lo, hi in BANDS]
    return [b for b in out if b[2]]


def stats(tags, corners, rejected, bands):
    """bands: band_indices(tags)."""
    rows = []
    for lo, hi, idx in bands:
        d = np.concatenate([corners[i] - tags[i]["true_px"] for i in idx])
        e = np.linalg.norm(d, axis=1)
        row = dict(band=f"{lo:g}-{hi:g}" if hi < 1e8 else f">{lo:g}", tags=len(idx),
                   med_px=float(np.median(e)), p90_px=float(np.percentile(e, 90)),
                   mean_du=float(d[:, 0].mean()), mean_dv=float(d[:, 1].mean()))
        if rejected is not None:
            row["rejected"] = float(np.mean(rejected[idx]))
        rows.append(row)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("rec", type=Path, help="synth rig recording folder")
    ap.add_argument("--crops", type=Path, default=None, help="detections + crops pickle (read if it exists)")
    ap.add_argument("--max-frames", type=int, default=None, help="only the first N frames")
    ap.add_argument("--stride", type=int, default=1, help="every N-th frame (default 1)")
    ap.add_argument("--variants", default="ecc,ecc-raw,curvature",
                    help="comma-separated refinement variants (default ecc,ecc-raw,curvature)")
    ap.add_argument("--json", type=Path, default=None, help="write the tables as JSON")
    ap.add_argument("--time-detect", action="store_true",
                    help="instead: time TagDetector per frame with refine none vs ecc, interleaved "
                         "frame by frame (so machine load affects both alike)")
    args = ap.parse_args(argv)
    if args.time_detect:
        return time_detect(args.rec, args.max_frames, args.stride, args.json)

    if args.crops and args.crops.exists():
        camera, tags, nframes = pickle.loads(args.crops.read_bytes())
    else:
        camera, tags, nframes = extract(args.rec, args.max_frames, args.stride)
        if args.crops:
            args.crops.write_bytes(pickle.dumps((camera, tags, nframes)))
    print(f"{args.rec}: {nframes} frames, {len(tags)} detected tags")
    out = {"frames": nframes, "tags": len(tags), "variants": {}}
    from mocap_gt.marker.rig import load_rig

    rig = load_rig(args.rec / "rig.yaml")
    variants = [("pupil", [t["corners_px"] for t in tags], None, None)]
    for spec in filter(None, args.variants.split(",")):
        c, rej, secs = run_variant(camera, rig, tags, spec)
        variants.append((spec, c, rej, secs))
    bands = band_indices(tags)
    for name, c, rej, secs in variants:
        rows = stats(tags, c, rej, bands)
        line = f"\n== {name}"
        if secs is not None:
            line += (f"  ({secs.mean() * 1e3:.2f} ms/tag, {secs.sum() * 1e3 / max(nframes, 1):.2f} ms/frame "
                     f"if applied to all tags)")
        print(line)
        print(f"{'band [px]':>9} {'tags':>5} {'med':>6} {'p90':>6} {'du':>7} {'dv':>7} {'rej':>6}")
        for r in rows:
            print(f"{r['band']:>9} {r['tags']:>5} {r['med_px']:>6.3f} {r['p90_px']:>6.3f} "
                  f"{r['mean_du']:>+7.3f} {r['mean_dv']:>+7.3f} "
                  + (f"{r['rejected']:>6.1%}" if 'rejected' in r else ""))
        out["variants"][name] = dict(rows=rows, ms_per_tag=None if secs is None else float(secs.mean() * 1e3))
        if secs is not None:
            by_band = {f"{lo:g}-{hi:g}": float(secs[idx].mean() * 1e3) for lo, hi, idx in bands}
            out["variants"][name]["ms_per_tag_by_band"] = by_band
            print("   ms/tag by band:", ", ".join(f"{k} {v:.2f}" for k, v in by_band.items()))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
