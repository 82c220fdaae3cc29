#!/usr/bin/env python
"""Flat-board rig calibration: planar gauge, print scale, labels (issue 16).

Renders (once per seed, into --cache) two hand-held 640x480 recordings of a 4x3 board of
0.0955 m tags along the same camera path (``benchmarks/board_search.py``'s, with its hand
jerks): one printed exactly (0.12 m pitch), one with a printer's per-axis scale error (--scale,
default +1.3 % along the rows, -0.7 % between them; the tags themselves at their size). Then,
per seed, side by side:

- calibrations of the nominal rig from the mis-printed recording (``rigcal.detect_in_videos``
  + ``rigcal.calibrate_rig``, as ``rig calibrate``): the default (motion-smeared ECC template,
  Huber scale from the residuals, bad detections screened out, the printed-sheet layout
  prior), the previous default (neither screening nor prior), screening alone, the one before
  (still template, Huber 1 px), and ``--tag-motion free``: convergence, evaluations, detections
  screened out, tags off the print, largest distance
  of a tag from the best-fit plane of all tag corners [mm], largest tilt against its normal
  [deg], the board scale found and its error, the calibrated layout against the true one (tag
  centres [mm], turns [deg]) and the gauge offset (the rigid motion that best aligns the
  calibrated tag corners with the true ones: what a frame mismatch would add to every label);
- labels (detect -> track, as ``process``, default detector) against gt.json, median / 95 %
  translation [mm] and rotation [deg]: the exact board with the nominal rig (the acceptance's
  reference), the mis-printed board with its true layout (the same images: the best any
  calibration can do), with the nominal rig and with each calibration; and held out: the
  mis-printed recording of every other seed labelled with this seed's calibrations (calibrate
  once, use on new footage, as a user would).
- with ``--glued MM,DEG``: per seed also a board with the exact pitch whose tags are glued
  off their nominal poses (``synth rig``'s placement errors: shifts MM/2..MM, turns
  DEG/2..DEG), calibrated with the default and without the printed-sheet prior: the layout
  against the truth after the best rigid alignment (the frame of a glued board is a
  convention) and the labels with the calibrated layout put in the truth's frame.

  python benchmarks/board_calibration.py --cache ../bench_cache/board --seeds 2,3 [--glued 1,0.5]
"""
from __future__ import annotations

import argparse
import json
import time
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
from mocap_gt.marker.rigcal import LAYOUT_PRIOR, calibrate_rig, detect_in_videos
from mocap_gt.tags.detect import TagDetector

from board_search import JERKS

# name: (motion-smeared template, Huber scale [px] or None = from the residuals, tag motion,
# screening of bad detections, printed-sheet layout prior)
PREVIOUS = "previous default (no screening, no print prior)"
BEFORE = "before (still template, Huber 1 px)"
CALIBRATIONS = {"default": (True, None, "in-plane", True, LAYOUT_PRIOR),
                PREVIOUS: (True, None, "in-plane", False, None),
                "screening, no print prior": (True, None, "in-plane", True, None),
                BEFORE: (False, 1.0, "in-plane", False, None),
                "--tag-motion free": (True, None, "free", True, None)}


def render(cache: Path, name: str, rig: Rig, seed: int, frames: int, glued=(0.0, 0.0)) -> Path:
    out = cache / name
    if not (out / "gt.json").exists():
        from mocap_gt.synth.rig import render_rig_recording   # only to render

        cache.mkdir(parents=True, exist_ok=True)
        save_rig(rig, cache / f"{name}.yaml")
        cam = pinhole_camera(600.0, 600.0, 319.5, 239.5, (640, 480))
        render_rig_recording(out, rig=cache / f"{name}.yaml", camera=cam, frames=frames,
                             distance=(0.5, 1.0), seed=seed, jerks=JERKS, progress=False,
                             placement_error=glued)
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


def against_truth(rig: Rig, true: Rig) -> dict:
    """The calibrated layout against the true one: tag centre distances [mm] and turns [deg]
    (median, largest), and the gauge offset: translation [mm] / rotation [deg] of the rigid
    motion that best aligns the calibrated tag corners with the true ones."""
    d = [geo.pose_error(t.T_cube_tag, true.tag(t.id).T_cube_tag) for t in rig.tags]
    dt, dr = np.array(d).T
    src = np.vstack([t.corners_cube() for t in rig.tags])
    dst = np.vstack([true.tag(t.id).corners_cube() for t in rig.tags])
    cs, cd = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
    R = (U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt).T
    return {"centre_mm": [float(np.median(dt) * 1e3), float(dt.max() * 1e3)],
            "turn_deg": [float(np.degrees(np.median(dr))), float(np.degrees(dr.max()))],
            "gauge_mm": float(np.linalg.norm(cd - R @ cs) * 1e3),
            "gauge_deg": float(np.degrees(geo.rotation_angle(R)))}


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


def calibrate(cam, nominal: Rig, true: Rig, dets: dict, name: str, true_scale) -> tuple[dict, Rig]:
    motion_tpl, huber, tag_motion, screen, prior = CALIBRATIONS[name]
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        res = calibrate_rig(cam, nominal, dets[motion_tpl], huber_px=huber, tag_motion=tag_motion,
                            screen=screen, layout_prior=prior)
    d_mm, ang = flatness(res.rig)
    sc = res.board_scale
    row = {"gauge": res.gauge, "tag_motion": res.tag_motion, "converged": res.converged,
           "nfev": res.nfev, "huber_px": res.huber_px, "plane_mm": d_mm, "tilt_deg": ang,
           "board_scale": sc, "rms_px": [res.rms_before_px, res.rms_after_px],
           "layout": against_truth(res.rig, true), "warnings": [str(x.message) for x in w],
           "screened": res.n_screened, "observations": res.n_observations,
           "off_print": list(res.off_print)}
    lay = row["layout"]
    scale = (f"scale x {100 * (sc[0] - 1):+.3f} % (error {100 * (sc[0] - true_scale[0]):+.4f} %), "
             f"y {100 * (sc[1] - 1):+.3f} % (error {100 * (sc[1] - true_scale[1]):+.4f} %)"
             if sc else "no scale")
    print(f"  calibrate [{name}]: gauge {res.gauge}, converged {res.converged} ({res.nfev} "
          f"evaluations), Huber {res.huber_px:.3f} px, screened {res.n_screened} of "
          f"{res.n_observations} detections, off the print {list(res.off_print)}, RMS {res.rms_before_px:.3f} -> "
          f"{res.rms_after_px:.3f} px, plane {d_mm:.3f} mm, tilt {ang:.3f} deg, {scale}; layout "
          f"vs truth: centres {lay['centre_mm'][0]:.3f} / {lay['centre_mm'][1]:.3f} mm, turns "
          f"{lay['turn_deg'][0]:.4f} / {lay['turn_deg'][1]:.4f} deg (median / largest), gauge "
          f"offset {lay['gauge_mm']:.4f} mm / {lay['gauge_deg']:.5f} deg; warnings: {row['warnings']}")
    return row, res.rig


def glued_board(cache: Path, nominal: Rig, seed: int, frames: int, glued, ref: dict) -> dict:
    """A board of the exact pitch with tags glued off (``glued`` = mm, deg of synth rig's
    placement errors): the default calibration and the one without the printed-sheet prior,
    layout against the truth after the best rigid alignment and labels in the truth's frame."""
    rec = render(cache, f"board_glued{glued[0]:g}_{glued[1]:g}_s{seed}_{frames}", nominal, seed, frames, glued)
    gt = json.loads((rec / "gt.json").read_text())
    err = {int(k): np.array(v["T_true_nominal"], float).reshape(4, 4)
           for k, v in gt["tag_placement_errors"].items()}
    true = nominal.replace_tags([type(t)(t.id, t.size, t.T_cube_tag @ geo.invert(err[t.id]))
                                 for t in nominal.tags])
    cam = read_camchain(rec / "camchain.yaml")
    dets = detect_in_videos([rec / "video.mp4"], cam, nominal)
    print(f"seed {seed}, board with tags glued off by {glued[0]:g} mm / {glued[1]:g} deg:")
    out = {"true layout": labels(rec, true)}
    print_labels("its true layout", out["true layout"], ref)
    for name, prior in (("default", LAYOUT_PRIOR), ("no print prior", None)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = calibrate_rig(cam, nominal, dets, layout_prior=prior)
        src = np.vstack([t.corners_cube() for t in res.rig.tags])
        dst = np.vstack([true.tag(t.id).corners_cube() for t in res.rig.tags])
        cs, cd = src.mean(0), dst.mean(0)
        U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
        R = (U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt).T
        G = geo.make_T(R, cd - R @ cs)
        moved = res.rig.replace_tags([type(t)(t.id, t.size, G @ t.T_cube_tag) for t in res.rig.tags])
        lay = against_truth(moved, true)
        r = labels(rec, moved)
        out[name] = {"layout": lay, "labels": r, "off_print": list(res.off_print),
                     "screened": res.n_screened}
        print(f"  calibrate [{name}]: off the print {list(res.off_print)}, layout vs truth (rigidly "
              f"aligned): centres {lay['centre_mm'][0]:.3f} / {lay['centre_mm'][1]:.3f} mm, turns "
              f"{lay['turn_deg'][0]:.4f} / {lay['turn_deg'][1]:.4f} deg (median / largest)")
        print_labels(f"calibrated [{name}], in the truth's frame", r, ref)
    return out


def print_labels(name: str, r: dict, ref: dict | None) -> None:
    ratio = (f"  ({r['t_med_mm'] / ref['t_med_mm']:.2f} x / {r['r_med_deg'] / ref['r_med_deg']:.2f} x "
             "the exact board)" if ref else "")
    print(f"  {name:>58}: labelled {r['labelled']}, t {r['t_med_mm']:.3f} / {r['t_p95_mm']:.3f} mm, "
          f"r {r['r_med_deg']:.4f} / {r['r_p95_deg']:.3f} deg (median / 95 %){ratio}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", type=Path, required=True)
    ap.add_argument("--seeds", default="2", help="comma-separated render seeds (two or more: "
                    "also held-out labels)")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--scale", default="1.013,0.993", help="true pitch / nominal along x, y")
    ap.add_argument("--glued", default=None, metavar="MM,DEG",
                    help="also a board with tags glued this far off (shift MM/2..MM, turn DEG/2..DEG)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    sx, sy = (float(v) for v in args.scale.split(","))
    seeds = [int(s) for s in args.seeds.split(",")]
    nominal = Rig(None, "tag36h11", board_tags(3, 4, 0.0955, 0.12), np.eye(4))
    true = Rig(None, "tag36h11", board_tags(3, 4, 0.0955, (0.12 * sx, 0.12 * sy)), np.eye(4))
    recs = {s: (render(args.cache, f"board_exact_s{s}_{args.frames}", nominal, s, args.frames),
                render(args.cache, f"board_scaled_s{s}_{args.frames}", true, s, args.frames))
            for s in seeds}
    out = {"true_scale": [sx, sy]}
    rigs, refs = {}, {}
    for s in seeds:
        exact_rec, bad_rec = recs[s]
        print(f"seed {s}:")
        cam = read_camchain(bad_rec / "camchain.yaml")
        dets, secs = {}, {}
        for motion_tpl in (False, True):
            t0 = time.process_time()
            dets[motion_tpl] = detect_in_videos([bad_rec / "video.mp4"], cam, nominal,
                                                motion_blur=motion_tpl)
            secs[motion_tpl] = time.process_time() - t0
        out[f"s{s}/detect_cpu_ratio_motion_over_still"] = secs[True] / secs[False]
        print(f"  detection CPU time, motion template / still template: {secs[True] / secs[False]:.2f}")
        for name in CALIBRATIONS:
            out[f"s{s}/calibrate/{name}"], rigs[s, name] = calibrate(cam, nominal, true, dets, name, (sx, sy))
        refs[s] = labels(exact_rec, nominal)
        rows = [("exact board, nominal rig (reference)", exact_rec, nominal),
                ("mis-printed, its true layout (same images)", bad_rec, true),
                ("mis-printed, nominal rig", bad_rec, nominal)]
        rows += [(f"mis-printed, calibrated [{n}]", bad_rec, rigs[s, n]) for n in CALIBRATIONS]
        for name, rec, rig in rows:
            r = refs[s] if rig is nominal and rec == exact_rec else labels(rec, rig)
            out[f"s{s}/labels/{name}"] = r
            print_labels(name, r, refs[s])
    for s in seeds:
        for e in seeds:
            if e == s:
                continue
            print(f"held out: calibrated on seed {s}, labels of seed {e}'s mis-printed recording:")
            for name in ("default", PREVIOUS, BEFORE):
                r = labels(recs[e][1], rigs[s, name])
                out[f"heldout/s{s}->s{e}/{name}"] = r
                print_labels(f"calibrated [{name}]", r, refs[e])
    if args.glued:
        glued = tuple(float(v) for v in args.glued.split(","))
        for s in seeds:
            out[f"glued/s{s}"] = glued_board(args.cache, nominal, s, args.frames, glued, refs[s])
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
