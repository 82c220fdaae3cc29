"""Issue 3, acceptance item 3: PhotonVision LifeCam checkerboard set vs the published mrcal result.

Prints one table row per (corner source, model): fx, fy, cx, cy, their errors vs mrcal
(LENSMODEL_OPENCV8, ../shared/realdata/INDEX.md §3) and the reprojection RMS; and the median
distance of each corner detector's corners to the mrgingham reference corners (INDEX.md §11).

Acceptance: |fx/fx_mrcal - 1| and |fy/fy_mrcal - 1| <= 0.5 %, principal point within 6 px
(distance; rows meeting it only per axis are marked). Corner sources: "project" = the
project's detector (findChessboardCorners + cornerSubPix sized from the local square size on a
smoothed image), "SB" = cv2.findChessboardCornersSB, "mrgingham" = the reference corners mrcal
was run on (12 of the 14 images). Outlier rules: "kalibr" = the calibrator's default (Kalibr's
4-sigma rule, applied only with more than 20 views: off here), "4sig" = the rule forced on.

    python benchmarks/lifecam_check.py [--realdata ../shared/realdata]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

MRCAL = {"fx": 1131.171517, "fy": 1129.437477, "cx": 609.574878, "cy": 349.7414005}
SET = "PhotonVision_photonvision/test-resources/calibrationSquaresImg/lifecam/2024-01-02_lifecam_1280"
VNL = "wpilibsuite_allwpilib/tools/wpical/src/main/native/assets/lifecam_1280p_10x10.vnl"
W, H = 1280, 720
N = 10  # inner corners per side


def read_vnl(path: Path) -> dict[str, np.ndarray]:
    """mrgingham corners per image file name: (100, 2) [px], in the file's order."""
    out: dict[str, list] = {}
    for line in path.read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        f, x, y, _lvl = line.split()[:4]
        if x == "-":
            continue
        out.setdefault(Path(f).name, []).append((float(x), float(y)))
    return {k: np.array(v) for k, v in out.items() if len(v) == N * N}


def detect_sb(gray):
    ok, c = cv2.findChessboardCornersSB(gray, (N, N), flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
    return c.reshape(-1, 2).astype(float) if ok else None


def dist_to_ref(c: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """(N,) distance [px] from each reference corner to its nearest detected corner."""
    return np.linalg.norm(ref[:, None, :] - c[None, :, :], axis=2).min(1)


def median_to_ref(c: np.ndarray, ref: np.ndarray) -> float:
    """Median distance [px] from each reference corner to its nearest detected corner."""
    return float(np.median(dist_to_ref(c, ref)))


def order_like(c: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """c re-ordered so that c[i] is the nearest corner to ref[i] (same board, any start corner)."""
    return c[np.linalg.norm(ref[:, None, :] - c[None, :, :], axis=2).argmin(1)]


def cv_rational(img_pts: list[np.ndarray], obj: np.ndarray):
    flags = cv2.CALIB_RATIONAL_MODEL
    rms, K, dist, _, _ = cv2.calibrateCamera([obj.astype(np.float32)] * len(img_pts),
                                             [p.astype(np.float32).reshape(-1, 1, 2) for p in img_pts],
                                             (W, H), None, None, flags=flags)
    return (K[0, 0], K[1, 1], K[0, 2], K[1, 2]), rms, dist.ravel()[:8]


def row(src: str, model: str, f4, rms: float) -> str:
    fx, fy, cx, cy = f4
    efx = 100 * (fx / MRCAL["fx"] - 1)
    efy = 100 * (fy / MRCAL["fy"] - 1)
    ecx, ecy = cx - MRCAL["cx"], cy - MRCAL["cy"]
    f_ok = abs(efx) <= 0.5 and abs(efy) <= 0.5
    # "principal point within 6 px": read strictly as the distance; per-axis reading noted
    verdict = ("MET" if f_ok and np.hypot(ecx, ecy) <= 6.0 else
               "f only, pp per-axis<=6 (dist %.1f)" % np.hypot(ecx, ecy)
               if f_ok and max(abs(ecx), abs(ecy)) <= 6.0 else
               "f only" if f_ok else "not met")
    return (f"{src:<14} {model:<16} {fx:9.2f} {fy:9.2f} {cx:8.2f} {cy:8.2f} {efx:+7.2f}% {efy:+7.2f}% "
            f"{ecx:+7.2f} {ecy:+7.2f} {rms:6.3f}  {verdict}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--realdata", type=Path,
                    default=Path(__file__).resolve().parents[2] / "shared" / "realdata")
    ap.add_argument("--models", default="pinhole-radtan,pinhole-equi,ds,eucm,pinhole-radtan8",
                    help="the project's calibrator (Kalibr-style 4-sigma outlier rejection) per model; "
                         "a cv2.calibrateCamera CALIB_RATIONAL_MODEL row (no outlier rejection) is always added")
    a = ap.parse_args(argv)
    d = a.realdata / SET
    if not d.exists():
        print(f"realdata not found: {d}", file=sys.stderr)
        return 2

    from mocap_gt.calib.calibrate import CalibrationOptions, calibrate_observations
    from mocap_gt.calib.target_detect import TargetDetector, TargetObservation
    from mocap_gt.io.kalibr import CheckerboardTarget
    from mocap_gt.io.video import read_image

    board = CheckerboardTarget(N, N, 0.0254, 0.0254)
    obj = board.object_points()
    ref = read_vnl(a.realdata / VNL)
    det = TargetDetector(board)
    names = [f"img{i}.png" for i in range(14)]
    grays = {n: cv2.cvtColor(read_image(d / n), cv2.COLOR_BGR2GRAY) if read_image(d / n).ndim == 3
             else read_image(d / n) for n in names}

    ours = {n: det.detect(grays[n], frame=i) for i, n in enumerate(names)}
    sb = {n: detect_sb(grays[n]) for n in names}

    print("corner detectors vs mrgingham reference corners (median distance [px] over images with both):")
    for label, cs in (("project (findChessboardCorners+cornerSubPix)", {n: o.image_points for n, o in ours.items() if o.usable}),
                      ("findChessboardCornersSB (EXHAUSTIVE|ACCURACY)", {n: c for n, c in sb.items() if c is not None})):
        common = [n for n in names if n in cs and n in ref]
        per = [median_to_ref(cs[n], ref[n]) for n in common]
        d = np.concatenate([dist_to_ref(cs[n], ref[n]) for n in common]) if common else np.full(1, np.nan)
        # per-image mean offset (detected - reference) of nearest pairs: a bias, not noise
        bias = np.array([(order_like(cs[n], ref[n]) - ref[n]).mean(0) for n in common]) if common \
            else np.full((1, 2), np.nan)
        print(f"  {label:<48} boards {len(cs):2d}/14, compared {len(common):2d}, median {np.median(d):.3f} px, "
              f"p90 {np.percentile(d, 90):.3f} px, mean |per-image bias| ({np.abs(bias[:, 0]).mean():.3f}, "
              f"{np.abs(bias[:, 1]).mean():.3f}) px, per image {' '.join(f'{p:.2f}' for p in per)}")

    def obs_from(cs: dict) -> list:
        out = []
        for i, n in enumerate(names):
            if n not in cs or cs[n] is None:
                continue
            c = cs[n]
            # same point order as the project's detector (object points row-major from the first corner)
            out.append(TargetObservation(i, 0.0, (W, H), np.arange(N * N), c, obj, n_found=1, usable=True))
        return out

    acceptance = None
    sources = {"project": {n: o.image_points for n, o in ours.items() if o.usable},
               "SB": {n: c for n, c in sb.items() if c is not None},
               "mrgingham": ref}
    hdr = (f"{'corners/rule':<14} {'model':<16} {'fx':>9} {'fy':>9} {'cx':>8} {'cy':>8} {'dfx':>8} {'dfy':>8} "
           f"{'dcx':>7} {'dcy':>7} {'rms':>6}  acceptance")
    print(f"\nmrcal OPENCV8: fx {MRCAL['fx']} fy {MRCAL['fy']} cx {MRCAL['cx']} cy {MRCAL['cy']}\n")
    print(hdr)
    print("-" * len(hdr))
    for src, cs in sources.items():
        if src != "project":
            # the checkerboard has a 4-fold symmetric corner order: orient like ours for the same file
            cs = {n: (order_like(c, ours[n].image_points) if ours[n].usable else c) for n, c in cs.items()}
        obs = obs_from(cs)
        for model in a.models.split(","):
            # "kalibr": the default rule (4 sigma only with > 20 views, as Kalibr's
            # --min-views-outlier; off for these 14 views); "4sig": the 4-sigma rule forced on
            for rule, mvo in (("kalibr", 20), ("4sig", 0)):
                label = f"{src}/{rule}"
                try:
                    r = calibrate_observations(obs, board, (W, H),
                                               CalibrationOptions(model=model, min_views_outlier=mvo))
                except Exception as e:  # report and go on with the next model
                    print(f"{label:<14} {model:<16} failed: {e}")
                    continue
                line = row(label, model, r.camera.fu_fv_pu_pv, r.reproj_rms)
                print(line)
                if src == "project" and rule == "kalibr" and model == "pinhole-radtan8":
                    acceptance = line
                if model == "pinhole-radtan8":
                    si = r.sigma_intrinsics
                    print(f"{'':<14} {'  (1-sigma)':<16} {si[0]:9.2f} {si[1]:9.2f} {si[2]:8.2f} {si[3]:8.2f}"
                          f"   outlier rule: {r.outlier_rule}, {r.n_outliers} corners removed")
        f4, rms, dist = cv_rational([o.image_points for o in obs], obj)
        print(row(src, "cv2 rational8", f4, rms))
        sys.stdout.flush()
    if acceptance:
        print("\nacceptance row (the real pipeline: project corners, default outlier rule, "
              "pinhole-radtan8):\n" + acceptance)
        # how well does this set fix the principal point? leave one view out at a time
        obs = obs_from(sources["project"])
        f4s, failed = [], []
        for k in range(len(obs)):
            try:
                r = calibrate_observations(obs[:k] + obs[k + 1:], board, (W, H),
                                           CalibrationOptions(model="pinhole-radtan8"))
            except Exception as e:  # report and go on
                failed.append(f"without {names[obs[k].frame]}: {e}")
                continue
            f4s.append(r.camera.fu_fv_pu_pv)
        for f in failed:
            print("  leave-one-view-out run failed:", f)
        f4s = np.array(f4s)
        dpp = np.hypot(f4s[:, 2] - MRCAL["cx"], f4s[:, 3] - MRCAL["cy"])
        print(f"leave-one-view-out ({len(f4s)} runs, same pipeline): fx {f4s[:, 0].min():.1f}.."
              f"{f4s[:, 0].max():.1f}, cx {f4s[:, 2].min():.1f}..{f4s[:, 2].max():.1f} (std "
              f"{f4s[:, 2].std():.1f}), cy {f4s[:, 3].min():.1f}..{f4s[:, 3].max():.1f} (std "
              f"{f4s[:, 3].std():.1f}) px; principal point within 6 px of mrcal in "
              f"{int(np.sum(dpp <= 6))}/{len(f4s)} runs (distance {dpp.min():.1f}..{dpp.max():.1f} px)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
