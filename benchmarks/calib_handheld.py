#!/usr/bin/env python
"""Issue 17 acceptance: calibration from hand-held aprilgrid recordings, ``mocap-gt calibrate``
at its defaults against a plain OpenCV calibration of the same recording, both against the truth.

Recordings (``mocap_gt.synth.calibration``, the hand-held style: a person holds the board,
pauses, moves on; exposure 1/120 s, sensor noise, H.264 crf 23, 30 fps): 1920x1080
pinhole-radtan and pinhole-equi (20 s), 3840x2160 pinhole-radtan (``--seconds-4k``, 10 s by
default because a 4K frame takes seconds to render).

The baseline is what a careful OpenCV user writes from the issue's description, independently
of the project's calibrator: every frame decoded with PyAV; 180 evenly spaced candidate frames;
the 30 % with the lowest variance of the Laplacian dropped; aprilgrid detections with the
``aprilgrid`` package's own ``Detector.detect`` (frames with at least 7 tags); 60 views evenly
spaced among the rest; ``cv2.calibrateCamera`` (k3 fixed: Kalibr's radtan has 4 coefficients) or
``cv2.fisheye.calibrate``; one outlier pass (corners with an error above 3x the RMS removed,
calibrated again).

Figures per recording and method: the largest model disagreement against the true camera (unproject
with the truth, project with the estimate, 8 px grid) over the area the target covered (union of
the convex hulls of the corners found in the 180 candidate frames) and over the whole image;
for the project also the honesty check: the fraction of image points whose true disagreement
is within 3x the predicted 1-sigma projection uncertainty (report.json, worst direction).

    python benchmarks/calib_handheld.py --work ../bench_cache/calib_handheld [--only radtan1080,equi1080,radtan4k]

Prints a table and one JSON line; exits 1 when an acceptance figure is not met.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

RECORDINGS = {  # name: (model, resolution, default seconds)
    "radtan1080": ("pinhole-radtan", (1920, 1080), 20.0),
    "equi1080": ("pinhole-equi", (1920, 1080), 20.0),
    "radtan4k": ("pinhole-radtan", (3840, 2160), 10.0),
}
GOAL = {"covered": 0.15, "whole": 0.3, "covered_4k": 0.1, "honest": 0.95}


# ---------------------------------------------------------------------------- recordings
def render(name: str, out: Path, seconds: float, seed: int) -> Path:
    from mocap_gt.synth.calibration import render_calibration_recording
    from mocap_gt.synth.frames import SensorConfig

    if (out / "video.mp4").exists():
        return out
    model, res, _ = RECORDINGS[name]
    print(f"rendering {name} ({res[0]}x{res[1]}, {seconds:.0f} s) into {out}", file=sys.stderr)
    render_calibration_recording(out, model=model, resolution=res, frames=int(round(30 * seconds)),
                                 fps=30.0, seed=seed, sensor=SensorConfig(exposure_s=1 / 120),
                                 crf=23, style="handheld", progress=False)
    return out


# ---------------------------------------------------------------------------- the baseline
def read_frames(video: Path, indices) -> dict[int, np.ndarray]:
    """Grey frames at the given indices (decoding the whole video, PyAV)."""
    import av

    want, out = set(int(i) for i in indices), {}
    with av.open(str(video)) as c:
        for k, fr in enumerate(c.decode(video=0)):
            if k in want:
                out[k] = fr.to_ndarray(format="gray")
    return out


def aprilgrid_points(rows: int, cols: int, size: float, spacing: float) -> dict[int, np.ndarray]:
    """Kalibr aprilgrid: tag id -> its 4 corners (BL, BR, TR, TL) [m] in the board frame."""
    pitch = size * (1 + spacing)
    out = {}
    for t in range(rows * cols):
        x0, y0 = (t % cols) * pitch, (t // cols) * pitch
        out[t] = np.array([[x0, y0, 0], [x0 + size, y0, 0], [x0 + size, y0 + size, 0],
                           [x0, y0 + size, 0]], np.float32)
    return out


def baseline(rec: Path, model: str, n_cand: int = 180, n_views: int = 60, drop: float = 0.3,
             min_tags: int = 7):
    """The plain OpenCV calibration of the module docstring. Returns (Camera, info, hull mask)."""
    import yaml
    from aprilgrid import Detector

    from mocap_gt.core.camera import Camera

    tgt = yaml.safe_load((rec / "target.yaml").read_text())
    obj_of = aprilgrid_points(tgt["tagRows"], tgt["tagCols"], tgt["tagSize"], tgt["tagSpacing"])
    gt = json.loads((rec / "gt.json").read_text())
    w, h = gt["resolution"]
    idx = np.linspace(0, len(gt["frames"]) - 1, n_cand).round().astype(int)
    frames = read_frames(rec / "video.mp4", idx)
    sharp = {k: cv2.Laplacian(g, cv2.CV_64F).var() for k, g in frames.items()}
    keep = sorted(frames, key=lambda k: sharp[k])[int(round(drop * len(frames))):]
    det = Detector("t36h11")
    hull = np.zeros((h, w), np.uint8)
    views = {}
    for k in sorted(frames):
        ds = [d for d in det.detect(frames[k]) if d.tag_id in obj_of]
        if not ds:
            continue
        img = np.concatenate([np.asarray(d.corners, np.float32).reshape(4, 2) for d in ds])
        cv2.fillConvexPoly(hull, cv2.convexHull(img.round().astype(np.int32)), 1)
        if k in keep and len(ds) >= min_tags:
            views[k] = (np.concatenate([obj_of[d.tag_id] for d in ds]), img)
    ks = sorted(views)
    ks = [ks[i] for i in np.unique(np.linspace(0, len(ks) - 1, min(n_views, len(ks))).round().astype(int))]
    obj = [views[k][0] for k in ks]
    img = [views[k][1] for k in ks]
    cam, rms1 = _cv_calibrate(model, obj, img, (w, h))
    # one outlier pass: corners whose error exceeds 3x the RMS
    n_out = 0
    for i in range(len(obj)):
        e = np.linalg.norm(_cv_project(model, cam, obj[i], img[i]) - img[i], axis=1)
        ok = e <= 3 * rms1
        n_out += int((~ok).sum())
        obj[i], img[i] = obj[i][ok], img[i][ok]
    cam, rms2 = _cv_calibrate(model, obj, img, (w, h))
    K, D = cam
    if model == "pinhole-radtan":
        c = Camera(model, (K[0, 0], K[1, 1], K[0, 2], K[1, 2]), tuple(D.ravel()[:4]), (w, h))
    else:
        c = Camera(model, (K[0, 0], K[1, 1], K[0, 2], K[1, 2]), tuple(D.ravel()[:4]), (w, h))
    return c, {"views": len(ks), "rms_px": round(float(rms2), 4), "outliers": n_out,
               "frames": [int(k) for k in ks]}, hull > 0


def _cv_calibrate(model, obj, img, size):
    if model == "pinhole-radtan":
        rms, K, D, _, _ = cv2.calibrateCamera([o.reshape(-1, 1, 3) for o in obj],
                                              [p.reshape(-1, 1, 2) for p in img], size, None, None,
                                              flags=cv2.CALIB_FIX_K3)
        return (K, D), rms
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-10)
    rms, K, D, _, _ = cv2.fisheye.calibrate([o.reshape(-1, 1, 3).astype(np.float64) for o in obj],
                                            [p.reshape(-1, 1, 2).astype(np.float64) for p in img],
                                            size, None, None, flags=flags, criteria=crit)
    return (K, D), rms


def _cv_project(model, cam, obj, img):
    K, D = cam
    if model == "pinhole-radtan":
        ok, rv, tv = cv2.solvePnP(obj, img, K, D)
        return cv2.projectPoints(obj, rv, tv, K, D)[0].reshape(-1, 2)
    und = cv2.fisheye.undistortPoints(img.reshape(-1, 1, 2).astype(np.float64), K, D)
    ok, rv, tv = cv2.solvePnP(obj, und.reshape(-1, 2), np.eye(3), None)
    return cv2.fisheye.projectPoints(obj.reshape(-1, 1, 3).astype(np.float64), rv, tv, K, D)[0].reshape(-1, 2)


# ---------------------------------------------------------------------------- figures
def grid(w, h, step=8.0):
    us = np.unique(np.concatenate([np.arange(0, w - 1, step), [w - 1]]))
    vs = np.unique(np.concatenate([np.arange(0, h - 1, step), [h - 1]]))
    uu, vv = np.meshgrid(us, vs)
    return np.stack([uu.ravel(), vv.ravel()], 1).astype(float)


def disagreement(est, true, uv) -> np.ndarray:
    """(N,) |est.project(true.unproject(uv)) - uv| [px]; inf where est cannot project."""
    rays, ok = true.unproject(uv)
    uv2, ok2 = est.project(np.where(ok[:, None], rays, [0.0, 0.0, 1.0]))
    d = np.linalg.norm(uv2 - uv, axis=1)
    d[~ok2] = np.inf
    d[~ok] = np.nan
    return d


def predicted_sigma(report: dict, uv: np.ndarray) -> np.ndarray:
    """(N,) predicted 1-sigma [px] (worst direction) at uv, bilinear in report.json's map."""
    from scipy.interpolate import RegularGridInterpolator

    m = report["projection_uncertainty"]
    f = RegularGridInterpolator((np.array(m["v"]), np.array(m["u"])), np.array(m["sigma_px"]),
                                bounds_error=False, fill_value=None)
    return f(uv[:, ::-1])


def run_project(rec: Path, model: str, work: Path) -> tuple:
    out = work / "project.yaml"
    rep = work / "report"
    cmd = [sys.executable, "-c", "import sys; from mocap_gt.cli import main; sys.exit(main())",
           "calibrate", str(rec / "video.mp4"), "--target", str(rec / "target.yaml"),
           "--model", model, "--out", str(out), "--report", str(rep), "--no-progress"]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"mocap-gt calibrate failed on {rec}: {p.stderr.strip() or p.stdout}")
    from mocap_gt.io.kalibr import read_camchain

    return read_camchain(out), json.loads((rep / "report.json").read_text()), wall, p.stdout


def evaluate(name: str, rec: Path, work: Path) -> dict:
    from mocap_gt.io.kalibr import read_camchain

    model = RECORDINGS[name][0]
    true = read_camchain(rec / "camchain.yaml")
    w, h = true.resolution
    est, report, wall, stdout = run_project(rec, model, work)
    t0 = time.perf_counter()
    base, binfo, hull = baseline(rec, model)
    bwall = time.perf_counter() - t0
    uv = grid(w, h)
    cov = hull[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    row = {"recording": name, "resolution": [w, h], "covered_fraction": round(float(cov.mean()), 3)}
    for tag, cam in (("project", est), ("opencv", base)):
        d = disagreement(cam, true, uv)
        row[tag] = {"covered_px": round(float(np.nanmax(d[cov])), 4),
                    "whole_px": round(float(np.nanmax(d)), 4),
                    "pp_err_px": [round(cam.fu_fv_pu_pv[k] - true.fu_fv_pu_pv[k], 3) for k in (2, 3)]}
    d = disagreement(est, true, uv)
    sig = predicted_sigma(report, uv)
    ok = np.isfinite(d)
    row["project"]["honest_fraction"] = round(float(np.mean(d[ok] <= 3 * sig[ok])), 4)
    row["project"]["sigma_p95_px"] = report["projection_uncertainty"]["p95_px"]
    row["project"]["seconds"] = round(wall, 1)
    row["opencv"].update(binfo, seconds=round(bwall, 1))
    row["project"]["verdict"] = report["projection_uncertainty"].get("verdict", "")
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=Path("calib_handheld_work"))
    ap.add_argument("--only", default=",".join(RECORDINGS), help="comma-separated recordings")
    ap.add_argument("--seconds", type=float, default=None, help="length of the 1080p recordings")
    ap.add_argument("--seconds-4k", type=float, default=None, help="length of the 4K recording")
    ap.add_argument("--seed", type=int, default=17)
    a = ap.parse_args(argv)
    rows = []
    for name in a.only.split(","):
        if name not in RECORDINGS:
            ap.error(f"unknown recording '{name}' (expected {', '.join(RECORDINGS)})")
        secs = (a.seconds_4k if "4k" in name else a.seconds) or RECORDINGS[name][2]
        rec = render(name, a.work / name, secs, a.seed + len(rows))
        wk = a.work / (name + "_out")
        wk.mkdir(parents=True, exist_ok=True)
        rows.append(evaluate(name, rec, wk))
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    met = True
    print(f"{'recording':12s} {'method':8s} {'covered px':>10s} {'whole px':>9s} {'pp err px':>16s} "
          f"{'3-sigma honest':>14s} {'sigma p95':>9s}")
    for r in rows:
        big = r["resolution"][0] > 2000
        for tag in ("project", "opencv"):
            m = r[tag]
            print(f"{r['recording']:12s} {tag:8s} {m['covered_px']:10.3f} {m['whole_px']:9.3f} "
                  f"{str(m['pp_err_px']):>16s} {str(m.get('honest_fraction', '')):>14s} "
                  f"{str(m.get('sigma_p95_px', '')):>9s}")
        p, o = r["project"], r["opencv"]
        goal_cov = GOAL["covered_4k"] if big else GOAL["covered"]
        r["met"] = {"covered": p["covered_px"] <= goal_cov,
                    "whole": big or p["whole_px"] <= GOAL["whole"],
                    "not_worse_than_opencv": p["covered_px"] <= o["covered_px"]
                    and p["whole_px"] <= o["whole_px"],
                    "honest": p["honest_fraction"] >= GOAL["honest"]}
        met &= all(r["met"].values())
    print(json.dumps({"rows": rows, "all_met": met}))
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
