#!/usr/bin/env python3
"""Check `mocap-gt rig calibrate` against the truth of a `mocap-gt synth rig` recording.

    python benchmarks/rigcal_check.py REC [--clean CLEAN_REC] [--out DIR] [--perturb MM,DEG,SEED]
                                          [--cache-dir DIR] [--json OUT] [-- CALIBRATE_OPTIONS...]

REC: a recording whose rig.yaml is the NOMINAL rig and whose gt.json holds the true per-tag
placement errors ("tag_placement_errors"; true T_cube_tag = nominal @ inv(T_true_nominal)).
--perturb MM,DEG,SEED: instead of REC's own errors, give the calibrator a rig whose tags are
moved off the truth by in-plane gluing errors of that size (as `synth rig` draws them: shift
MM/2..MM [mm], turn DEG/2..DEG [deg] about the face normal) -- a way to check the calibration
on recordings rendered without placement errors.

Steps: 1. runs the real CLI `mocap-gt rig calibrate REC/video.mp4 --camera REC/camchain.yaml
--rig NOMINAL --out DIR/rig_calibrated.yaml` (options after `--` are passed on);
2. per tag: error of the nominal and of the calibrated pose against the true one (translation
[mm], rotation [deg], largest corner error [mm]) and the pairwise (tag-to-tag) rotation errors;
3. pose accuracy of the joint fusion without smoothing (benchmarks/eval_pose.py) on REC with the
nominal, the calibrated and the true rig, and on CLEAN_REC (same trajectory without placement
errors) with its own rig; prints per distance band (mocap_gt.synth.truth.FINE_BANDS) the median translation [mm] and rotation
[deg] errors and the ratios calibrated / clean (the acceptance asks <= 1.5) and true / clean
(what a perfect calibration would give on REC's own noise). --cache-dir keeps the detections of
step 3 (pickle per recording) for reruns.
"""
from __future__ import annotations

import argparse
import json
import pickle
import sys
import warnings
from pathlib import Path

import numpy as np

import eval_pose  # benchmarks/eval_pose.py, beside this file (the script's folder is on sys.path)
from mocap_gt.cli import main as cli_main
from mocap_gt.core import geometry as geo
from mocap_gt.marker.rig import load_rig, save_rig
from mocap_gt.synth.rig import placement_errors
from mocap_gt.synth.truth import FINE_BANDS, read_gt

BANDS = tuple(f"{lo:g}-{hi:g}" for lo, hi in FINE_BANDS)


def tag_errors(rig, true: dict) -> dict:
    """Per tag (translation [mm], rotation [deg], largest corner error [mm]) against the truth,
    and the pairwise rotation errors [deg] of the tag-to-tag poses."""
    per = {}
    for t in rig.tags:
        dt, dr = geo.pose_error(t.T_cube_tag, true[t.id])
        corner = np.linalg.norm(t.corners_cube() - geo.transform_points(true[t.id], t.corners_tag()), axis=1).max()
        per[t.id] = (dt * 1e3, float(np.degrees(dr)), float(corner * 1e3))
    pair = []
    ids = sorted(per)
    for a in ids:
        for b in ids:
            if a < b:
                A = geo.invert(rig.tag(a).T_cube_tag) @ rig.tag(b).T_cube_tag
                B = geo.invert(true[a]) @ true[b]
                pair.append(float(np.degrees(geo.pose_error(A, B)[1])))
    return {"tags": per, "pairwise_deg": pair}


def print_tag_table(rows: dict) -> None:
    ids = sorted(next(iter(rows.values()))["tags"])
    print(f"\n{'tag error vs truth':<20}" + "".join(f"{'tag ' + str(i):>21}" for i in ids)
          + f"{'pairwise max/med':>19}")
    print(f"{'':<20}" + "".join(f"{'mm / deg / corner mm':>21}" for _ in ids) + f"{'[deg]':>19}")
    for name, r in rows.items():
        cells = "".join(f"{r['tags'][i][0]:>7.2f}{r['tags'][i][1]:>7.3f}{r['tags'][i][2]:>7.2f}" for i in ids)
        pw = r["pairwise_deg"]
        print(f"{name:<20}{cells}{max(pw):>11.3f}/{np.median(pw):.3f}")


def detections(rec: Path, camera, rig, cache: Path | None) -> list:
    """eval_pose.detect_all of REC/video.mp4, read from / written to the pickle cache when given."""
    if cache is not None and cache.exists():
        return pickle.loads(cache.read_bytes())
    dets, _, _ = eval_pose.detect_all(rec / "video.mp4", camera, rig)
    if cache is not None:
        cache.write_bytes(pickle.dumps(dets))
    return dets


def pose_table(rec: Path, camera, dets: list, rig) -> dict:
    """Median translation [mm] / rotation [deg] error per band of joint fusion, no smoothing."""
    import contextlib
    import io

    ests = eval_pose.run_track(dets, camera, rig, "joint", "none")
    with contextlib.redirect_stdout(io.StringIO()):
        rows = eval_pose.table(ests, read_gt(rec), "", FINE_BANDS)
    return {r["band"]: (r.get("t_med_mm", float("nan")), r.get("r_med_deg", float("nan"))) for r in rows}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = []
    if "--" in argv:
        k = argv.index("--")
        argv, extra = argv[:k], argv[k + 1:]
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("rec", type=Path, help="synth rig recording with placement errors")
    ap.add_argument("--clean", type=Path, default=None, help="the same recording without placement errors")
    ap.add_argument("--out", type=Path, default=Path("rigcal_check_out"), help="output folder (default ./rigcal_check_out)")
    ap.add_argument("--perturb", default=None, metavar="MM,DEG,SEED",
                    help="calibrate from the truth moved by in-plane gluing errors of this size")
    ap.add_argument("--cache-dir", type=Path, default=None, help="keep the evaluation's detections here")
    ap.add_argument("--json", type=Path, default=None, help="write all figures as JSON")
    args = ap.parse_args(argv)

    rec = args.rec
    args.out.mkdir(parents=True, exist_ok=True)
    rig_file = load_rig(rec / "rig.yaml")
    true = read_gt(rec).true_tag_poses(rig_file)
    true_rig = rig_file.replace_tags([type(t)(t.id, t.size, true[t.id]) for t in rig_file.tags])
    nominal_path = rec / "rig.yaml"
    if args.perturb:
        mm, deg, seed = (float(x) for x in args.perturb.split(","))
        errs = placement_errors(true_rig, mm, deg, int(seed))
        nominal = true_rig.replace_tags([type(t)(t.id, t.size, t.T_cube_tag @ errs[t.id]) for t in true_rig.tags])
        nominal_path = save_rig(nominal, args.out / "rig_nominal.yaml")
    nominal = load_rig(nominal_path)
    cal_path = args.out / "rig_calibrated.yaml"
    cmd = ["rig", "calibrate", str(rec / "video.mp4"), "--camera", str(rec / "camchain.yaml"),
           "--rig", str(nominal_path), "--out", str(cal_path), "--no-progress", *extra]
    print("mocap-gt", " ".join(cmd))
    rc = cli_main(cmd)
    if rc != 0:
        print(f"rig calibrate failed (exit {rc})")
        return rc
    cal = load_rig(cal_path)
    tags = {"nominal": tag_errors(nominal, true), "calibrated": tag_errors(cal, true)}
    print_tag_table(tags)

    def cache(name):
        return args.cache_dir / f"{name}_dets.pkl" if args.cache_dir else None

    if args.cache_dir:
        args.cache_dir.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # the detector uses the rig's tag ids, sizes and cube edge only (not the tag poses), so
        # one detection run of REC serves all three rigs
        camera, _ = eval_pose.rec_camera(rec)
        dets = detections(rec, camera, nominal, cache(rec.name))
        poses = {"rec nominal": pose_table(rec, camera, dets, nominal),
                 "rec calibrated": pose_table(rec, camera, dets, cal),
                 "rec true rig": pose_table(rec, camera, dets, true_rig)}
        if args.clean:
            clean_rig = load_rig(args.clean / "rig.yaml")
            camera, _ = eval_pose.rec_camera(args.clean)
            dets = detections(args.clean, camera, clean_rig, cache(args.clean.name))
            poses["clean"] = pose_table(args.clean, camera, dets, clean_rig)
    print("\nmedian pose error (joint fusion, no smoothing): translation [mm] / rotation [deg]")
    print(f"{'band [m]':<16}" + "".join(f"{b:>16}" for b in BANDS))
    for name, p in poses.items():
        print(f"{name:<16}" + "".join(f"{p[b][0]:>8.2f}{p[b][1]:>8.3f}" if b in p else f"{'-':>16}" for b in BANDS))
    # the reference of the ratios: the clean recording, else REC with its true rig
    base = "clean" if args.clean else "rec true rig"
    ratios = {}
    for name in [n for n in ("rec nominal", "rec calibrated", "rec true rig") if n != base]:
        ratios[name] = {b: (poses[name][b][0] / poses[base][b][0], poses[name][b][1] / poses[base][b][1])
                        for b in BANDS if b in poses[name] and b in poses[base]}
    if ratios:
        print(f"\nratio to {base} (target <= 1.5): translation / rotation")
        for name, r in ratios.items():
            print(f"{name:<16}" + "".join(f"{r[b][0]:>8.2f}{r[b][1]:>8.2f}" if b in r else f"{'-':>16}" for b in BANDS))
    if args.json:
        args.json.write_text(json.dumps({"tags": {k: {"tags": {str(i): v for i, v in r["tags"].items()},
                                                      "pairwise_deg": r["pairwise_deg"]} for k, r in tags.items()},
                                         "poses": poses, "ratios": ratios}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
