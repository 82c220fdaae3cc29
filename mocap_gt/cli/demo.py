"""The built-in demo: the whole product on synthetic recordings, end to end through the real CLI.

Each stage is a call of ``mocap_gt.cli.main`` with the arguments a user would type, so the demo
exercises exactly what users run. Figures are read back from the stages' own output files and
compared with the synthetic truth.
"""
from __future__ import annotations

import csv
import json
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from ..core.errors import InputError, ProcessingError
from ..core.geometry import pose_error
from ..io.bop import list_scenes, load_json, read_scene
from ..io.kalibr import read_camchain
from ..marker.rig import load_rig
from ..synth.truth import BANDS, band_stats, frame_errors, read_gt
from ..tools.baseline import strong_baseline_poses
from . import main


@dataclass
class Stage:
    name: str
    argv: list[str]
    seconds: float = 0.0
    code: int | None = None


@dataclass
class DemoRun:
    out: Path
    stages: list[Stage] = field(default_factory=list)
    figures: list[tuple[str, str]] = field(default_factory=list)
    plots: list[tuple[str, Path]] = field(default_factory=list)

    def cli(self, name: str, *argv: str) -> Stage:
        st = Stage(name, [str(a) for a in argv])
        print(f"\n=== [{len(self.stages) + 1}] mocap-gt {' '.join(st.argv)}", flush=True)
        t0 = time.perf_counter()
        st.code = main(st.argv)
        st.seconds = time.perf_counter() - t0
        self.stages.append(st)
        if st.code != 0:
            raise ProcessingError(f"demo stage '{name}' failed with exit code {st.code} "
                                  f"(command: mocap-gt {' '.join(st.argv)})")
        return st

    def figure(self, what: str, value: str):
        self.figures.append((what, value))


def _label_errors(dataset: Path, recordings: dict[int, Path]) -> dict:
    """Translation [mm] / rotation [deg] errors of the labels of every scene against gt.json,
    per distance band of the object from the camera (``synth.truth.BANDS``)."""
    errors = []
    for scene_dir in list_scenes(dataset):
        sid = int(scene_dir.name)
        if sid not in recordings:
            continue
        truth = read_gt(recordings[sid])
        sc = read_scene(scene_dir)
        errors += frame_errors(sc.poses, [truth.frames[i] for i in sc.im_ids if i in truth.frames])
    return _band_rows(errors)


def _baseline_errors(recordings: dict[int, Path], camera_yaml: Path, rig_yaml: Path) -> dict:
    """The strong baseline's (tools/baseline.py) errors on the same recordings, banded like
    :func:`_label_errors`."""
    camera, rig = read_camchain(camera_yaml), load_rig(rig_yaml)
    errors = []
    for rec in recordings.values():
        errors += frame_errors(strong_baseline_poses(rec / "video.mp4", camera, rig), read_gt(rec))
    return _band_rows(errors)


def _band_rows(errors) -> dict:
    return {b.name: {"frames": b.frames, "labelled": b.labelled, "median_t_mm": b.t_median_mm,
                     "median_r_deg": b.r_median_deg, "max_r_deg": b.r_max_deg}
            for b in band_stats(errors, BANDS, include_all=False) if b.frames}


def _write_laser_csv(rec: Path, path: Path, rng, noise_m=0.001, every=3):
    """What a user with a laser meter at the camera would measure: the distance to the cube
    centre at some frames, with 1 mm noise."""
    frames = list(read_gt(rec).frames.values())
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["frame", "distance_m", "target"])
        for fr in frames[::every]:
            d = np.linalg.norm(fr.T_cam_cube[:3, 3]) + rng.normal(0, noise_m)
            w.writerow([fr.index, f"{d:.4f}", "cube_center"])


def _write_predictions(dataset: Path, path: Path, rng, t_sigma_mm=15.0, r_sigma_deg=2.0, miss=0.05):
    """Perturbed 'network' predictions in the BOP results CSV format (R row-major, t in mm)."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scene_id", "im_id", "obj_id", "score", "R", "t", "time"])
        for scene_dir in list_scenes(dataset):
            sc = read_scene(scene_dir)
            for im_id, T in sorted(sc.poses.items()):
                if rng.random() < miss:
                    continue
                dR = Rotation.from_rotvec(rng.normal(0, np.radians(r_sigma_deg), 3)).as_matrix()
                R = dR @ T[:3, :3]
                t = T[:3, 3] * 1000 + rng.normal(0, t_sigma_mm, 3)
                w.writerow([int(scene_dir.name), im_id, 1, 1.0, " ".join(f"{v:.8f}" for v in R.ravel()),
                            " ".join(f"{v:.4f}" for v in t), -1])


DEMO_MARK = ".mocap-gt-demo"


def run_demo(args) -> int:
    out = Path(args.out).resolve()
    if out.exists() and not args.keep:
        if not out.is_dir():
            raise InputError("output exists and is not a folder", file=out, key="--out")
        if any(out.iterdir()) and not (out / DEMO_MARK).is_file():
            # only a folder an earlier demo made is emptied: never a user's folder
            raise InputError(f"output folder is not empty and was not made by mocap-gt demo (no "
                             f"{DEMO_MARK}): choose a new or empty folder", file=out, key="--out")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / DEMO_MARK).write_text("made by mocap-gt demo: the next demo run into this folder empties it\n")
    run = DemoRun(out)
    rng = np.random.default_rng(args.seed)
    res = args.resolution
    t_start = time.perf_counter()

    # 1. calibration recording and calibration
    cal = out / "calibration_recording"
    run.cli("synth calibration", "synth", "calibration", "--out", cal, "--resolution", res,
            "--frames", "120", "--seed", args.seed, "--model", "pinhole-radtan")
    run.cli("calibrate", "calibrate", cal / "video.mp4", "--target", cal / "target.yaml",
            "--model", "pinhole-radtan", "--out", out / "calib" / "camera.yaml",
            "--report", out / "calib" / "report", "--no-progress")
    _calibration_figures(run, cal / "camchain.yaml", out / "calib" / "camera.yaml")

    # 2. two robot recordings of the same cube, its tags glued up to 3 mm / 2 deg off
    videos = out / "videos"
    videos.mkdir(exist_ok=True)
    recs = {}
    for i in (1, 2):
        rec = out / f"robot_recording_{i}"
        run.cli(f"synth rig {i}", "synth", "rig", "--out", rec, "--resolution", res,
                "--frames", args.frames, "--seed", args.seed + i, "--placement-error", "3,2",
                "--placement-seed", args.seed)
        shutil.copy(rec / "video.mp4", videos / f"walk_{i}.mp4")
        recs[i] = rec
    rig = recs[1] / "rig.yaml"
    cam = out / "calib" / "camera.yaml"

    # 3. tag-bundle self-calibration, then labelling
    run.cli("rig calibrate", "rig", "calibrate", videos / "walk_1.mp4", videos / "walk_2.mp4",
            "--camera", cam, "--rig", rig, "--out", out / "rig_calibrated.yaml")
    nominal = out / "dataset_nominal_rig"
    run.cli("process (nominal rig)", "process", videos, "--camera", cam, "--rig", rig,
            "--out", nominal, "--smooth", "rts", "--no-masks", "--no-progress")
    dataset = out / "dataset"
    run.cli("process", "process", videos, "--camera", cam, "--rig", out / "rig_calibrated.yaml",
            "--out", dataset, "--smooth", "rts", "--no-progress")
    # the strong baseline a careful user writes (full-frame undistortion, pupil at decimate 1,
    # joint SQPnP + LM), with the same calibrated camera and rig, on the same frames
    errors = [(name, _label_errors(ds, recs)) for name, ds in (("nominal rig", nominal), ("calibrated rig", dataset))]
    errors.append(("strong baseline, calibrated rig", _baseline_errors(recs, cam, out / "rig_calibrated.yaml")))
    for name, errs in errors:
        for band, e in errs.items():
            if e["median_t_mm"] is not None:
                run.figure(f"label error, {name}, {band} (median t / median r / max r)",
                           f"{e['median_t_mm']:.2f} mm / {e['median_r_deg']:.3f}° / {e['max_r_deg']:.2f}° "
                           f"({e['labelled']}/{e['frames']} labelled)")

    # 4. split with blurred validation frames, laser check, evaluation, export, coverage
    run.cli("split", "split", dataset, "--blur-validation", "--rig", rig,
            "--blur-out", out / "dataset_val_blurred")
    laser = out / "laser.csv"
    _write_laser_csv(recs[1], laser, rng)
    run.cli("verify-laser", "verify-laser", dataset / "train" / "000001", laser, "--rig", rig,
            "--out", out / "laser_check")
    rep = load_json(out / "laser_check" / "report.json", keys_to_int=False)
    run.figure("laser check (1 mm meter noise)", _laser_text(rep))
    run.plots.append(("laser error vs distance", out / "laser_check" / "laser_error.png"))
    preds = out / "predictions.csv"
    _write_predictions(dataset, preds, rng)
    run.cli("eval", "eval", dataset, preds, "--out", out / "eval.json")
    ev = load_json(out / "eval.json", keys_to_int=False)
    run.figure("eval of perturbed predictions (15 mm, 2° noise, 5% missing)", _eval_text(ev))
    for fmt in ("linemod", "pvnet", "coco"):
        run.cli(f"export {fmt}", "export", dataset, "--format", fmt, "--out", out / f"export_{fmt}",
                "--overwrite")
    run.cli("coverage", "coverage", dataset, "--out", out / "coverage")
    for p in sorted((out / "coverage").glob("*.png")):
        run.plots.append((p.stem, p))
    for p in sorted((out / "calib" / "report").glob("*.png")):
        run.plots.append((f"calibration: {p.stem}", p))

    # 5. two robots in one video: one rig each, masks under their mutual occlusion
    two = out / "two_robots_recording"
    run.cli("synth robots", "synth", "robots", "--out", two, "--frames", "30", "--seed", args.seed)
    run.cli("process (two robots)", "process", two / "video.mp4", "--camera", two / "camchain.yaml",
            "--rig", two / "rig_1.yaml", "--rig", two / "rig_2.yaml", "--out", out / "dataset_two_robots",
            "--no-progress")
    _two_robot_figures(run, two, out / "dataset_two_robots")

    total = time.perf_counter() - t_start
    run.figure("total demo time", f"{total:.0f} s")
    _print_summary(run)
    _write_markdown(run)
    return 0


def _two_robot_figures(run: DemoRun, rec: Path, dataset: Path):
    """Per object: labelled frames and median errors against the truth; a frame with both
    objects' visible masks drawn over it (the plot)."""
    gt = json.loads((rec / "gt.json").read_text())
    sc = read_scene(dataset / "train" / "000001")
    for obj in (1, 2):
        err = []
        for f in gt["frames"]:
            labels = dict(sc.objects.get(f["index"], ()))
            o = next(o for o in f["objects"] if o["obj_id"] == obj)
            if obj in labels:
                err.append(pose_error(labels[obj], np.array(o["T_cam_object"]).reshape(4, 4)))
        e = np.array(err) if err else np.full((1, 2), np.nan)
        dist = np.median([np.linalg.norm(np.array(f["objects"][obj - 1]["T_cam_object"])[[3, 7, 11]])
                          for f in gt["frames"]])
        hidden = "; its cube hidden behind robot 1 in the others" if obj == 2 else ""
        run.figure(f"two robots in one video, robot {obj} (~{dist:.1f} m; median t / median r)",
                   f"{1000 * np.median(e[:, 0]):.2f} mm / {np.degrees(np.median(e[:, 1])):.3f}° "
                   f"({len(err)}/{len(gt['frames'])} labelled{hidden})")
    both = [i for i, objs in sorted(sc.objects.items()) if len(objs) == 2]
    if not both:
        return
    i = both[len(both) // 2]
    img = cv2.imread(str(sc.rgb_path(i)))
    for k, colour in ((0, (0, 0, 255)), (1, (255, 128, 0))):
        m = cv2.imread(str(sc.mask_path(i, visib=True, k=k)), cv2.IMREAD_GRAYSCALE) > 0
        img[m] = (0.5 * img[m] + 0.5 * np.array(colour)).astype(np.uint8)
    path = run.out / "two_robots_masks.png"
    cv2.imwrite(str(path), img)
    run.plots.append((f"two robots, frame {i}: visible masks (robot 1 red, robot 2 blue)", path))


def _calibration_figures(run: DemoRun, true_yaml: Path, est_yaml: Path):
    true, est = read_camchain(true_yaml), read_camchain(est_yaml)
    ft, fe = np.array(true.intrinsics[-4:]), np.array(est.intrinsics[-4:])
    run.figure("calibration focal error fu/fv", f"{100 * (fe[0] / ft[0] - 1):+.3f}% / {100 * (fe[1] / ft[1] - 1):+.3f}%")
    run.figure("calibration principal point error", f"{fe[2] - ft[2]:+.2f}, {fe[3] - ft[3]:+.2f} px")
    try:
        from ..calib.calibrate import model_disagreement
        run.figure("calibration max model disagreement over the image", f"{model_disagreement(est, true):.3f} px")
    except ImportError:
        pass


def _laser_text(rep: dict) -> str:
    o = rep.get("overall", rep)

    def mm(key):   # None: no laser reading fell on a labelled frame
        v = o.get(key)
        return "-" if v is None else f"{v:.2f} mm"

    return f"n={o.get('n')}, bias {mm('bias_mm')}, RMSE {mm('rmse_mm')}, max {mm('max_abs_mm')}"


def _eval_text(ev: dict) -> str:
    acc = ev.get("accuracy", {})
    parts = [f"ADD<{k}d {100 * v:.1f}%" for k, v in acc.items()]
    if ev.get("mean_error_mm") is not None:
        parts.append(f"mean {ev.get('metric', 'add').upper()} {ev['mean_error_mm']:.1f} mm")
    parts.append(f"{100 * ev.get('missing_share', 0):.0f}% without prediction")
    return ", ".join(parts)


def _print_summary(run: DemoRun):
    print("\n## mocap-gt demo: where everything is\n")
    print(f"output folder: {run.out}")
    print(f"summary with plots: {run.out / 'summary.md'}\n")
    print("| stage | seconds |\n|---|---:|")
    for st in run.stages:
        print(f"| {st.name} | {st.seconds:.1f} |")
    print("\n| figure | value |\n|---|---|")
    for k, v in run.figures:
        print(f"| {k} | {v} |")
    sys.stdout.flush()


def _write_markdown(run: DemoRun):
    lines = ["# mocap-gt demo summary", "", f"Output folder: `{run.out}`", "", "## Stages", "",
             "| # | command | seconds |", "|---|---|---:|"]
    for i, st in enumerate(run.stages, 1):
        lines.append(f"| {i} | `mocap-gt {' '.join(Path(a).name if '/' in a else a for a in st.argv)}` | {st.seconds:.1f} |")
    lines += ["", "## Figures", "", "| figure | value |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in run.figures]
    lines += ["", "## Plots", ""]
    for title, p in run.plots:
        if p.exists():
            lines += [f"### {title}", "", f"![{title}]({p.relative_to(run.out)})", ""]
    (run.out / "summary.md").write_text("\n".join(lines) + "\n")
