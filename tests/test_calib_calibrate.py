"""Calibration core on exact corner observations (no rendering): accuracy at 4K for radtan and
equi, the model-disagreement measure, view selection, outlier rejection, bad inputs."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocap_gt.calib.calibrate import (CalibrationOptions, calibrate_observations,
                                      model_disagreement, select_views)
from mocap_gt.calib.target_detect import TargetObservation
from mocap_gt.camera import Camera
from mocap_gt.errors import CalibrationError
from mocap_gt.kalibr import AprilGridTarget

GRID = AprilGridTarget(6, 6, 0.083, 0.3)
W, H = 3840, 2160
TRUE = {
    "pinhole-radtan": Camera("pinhole-radtan", (1800.0, 1798.0, 1925.3, 1071.8),
                             (-0.25, 0.07, 2e-4, -3e-4), (W, H)),
    "pinhole-equi": Camera("pinhole-equi", (1650.0, 1649.0, 1925.3, 1071.8),
                           (0.03, -0.01, 0.002, -0.0005), (W, H)),
}


def synthetic_views(cam: Camera, n: int, noise_px: float, seed: int) -> list[TargetObservation]:
    """Corner observations of the grid at random poses whose board centre lands anywhere in
    the image (incl. corners); tags with a corner outside the image or within 4 px are dropped."""
    rng = np.random.default_rng(seed)
    obj = GRID.object_points()
    ctr = np.array([0.27, 0.27, 0.0])
    out = []
    while len(out) < n:
        R = Rotation.from_euler("xyz", [180 + rng.uniform(-40, 40), rng.uniform(-40, 40),
                                        rng.uniform(-180, 180)], degrees=True).as_matrix()
        uv0 = np.array([rng.uniform(0, W), rng.uniform(0, H)])
        ray, _ = cam.unproject(uv0[None])
        t = ray[0] / ray[0, 2] * rng.uniform(0.5, 1.4) - R @ ctr
        ids, ip, op = [], [], []
        for tid, c in obj.items():
            q, v = cam.project(c @ R.T + t)
            if v.all() and np.all((q >= 4) & (q <= np.array([W - 5, H - 5]))):
                for j in range(4):
                    ids.append(4 * tid + j)
                    ip.append(q[j] + rng.normal(0, noise_px, 2))
                    op.append(c[j])
        nt = len(ids) // 4
        if nt == 0:
            continue
        out.append(TargetObservation(len(out), len(out) / 30, (W, H), np.array(ids),
                                     np.array(ip), np.array(op), tuple(sorted({i // 4 for i in ids})),
                                     nt, nt >= 7))
    return out


@pytest.mark.parametrize("model", ["pinhole-radtan", "pinhole-equi"])
def test_accuracy_4k(model):
    true = TRUE[model]
    obs = synthetic_views(true, 250, 0.1, seed=1)
    res = calibrate_observations(obs, GRID, (W, H), CalibrationOptions(model=model, max_views=80))
    est = res.camera
    assert est.model == model
    f_err = np.abs(np.array(est.intrinsics[:2]) / np.array(true.intrinsics[:2]) - 1)
    assert np.all(f_err < 1e-3), f_err
    assert np.all(np.abs(np.array(est.intrinsics[2:4]) - true.intrinsics[2:4]) < 1.0)
    assert model_disagreement(est, true) < 0.3
    # the noise is recovered: per-axis std ~ 0.1 px, mean ~ 0
    assert np.all(np.abs(np.array(res.reproj_std) - 0.1) < 0.02)
    assert np.all(np.abs(res.reproj_mean) < 0.01)
    assert 10 <= len(res.views) <= 80
    # the +- are 1-sigma: the true focal length within 5 sigma
    assert abs(est.intrinsics[0] - true.intrinsics[0]) < 5 * res.sigma_intrinsics[0]


def test_model_disagreement_measures_pixels():
    cam = TRUE["pinhole-radtan"]
    assert model_disagreement(cam, cam) < 1e-6
    shifted = Camera(cam.model, (cam.intrinsics[0], cam.intrinsics[1], cam.intrinsics[2] + 0.7,
                                 cam.intrinsics[3]), cam.distortion, cam.resolution)
    assert abs(model_disagreement(shifted, cam) - 0.7) < 1e-6
    k = Camera(cam.model, cam.intrinsics, (-0.251,) + cam.distortion[1:], cam.resolution)
    d = model_disagreement(k, cam)
    assert 0.3 < d < 10  # a 0.4% change of k1 is visible at the image corners


def test_view_selection_drops_near_duplicates():
    obs = synthetic_views(TRUE["pinhole-radtan"], 6, 0.0, seed=2)
    dup = []
    for i in range(300):  # 50 near-identical copies of each view (0.05 px jitter)
        o = obs[i % 6]
        dup.append(TargetObservation(i, i / 30, o.image_size, o.point_ids,
                                     o.image_points + np.random.default_rng(i).normal(0, 0.05, o.image_points.shape),
                                     o.object_points, o.tag_ids, o.n_found, o.usable))
    sel = select_views(dup, GRID, max_views=60, min_distance=0.01)
    assert len(sel) == 6
    assert sorted(dup[i].frame % 6 for i in sel) == list(range(6))


def test_outlier_corners_removed():
    true = TRUE["pinhole-radtan"]
    obs = synthetic_views(true, 60, 0.1, seed=4)
    rng = np.random.default_rng(5)
    bad = {}
    for k in range(0, 60, 6):  # a gross error of 5 px in one corner of every 6th view
        j = int(rng.integers(obs[k].n_points))
        obs[k].image_points[j] += (5.0, -4.0)
        bad[obs[k].frame] = j
    res = calibrate_observations(obs, GRID, (W, H), CalibrationOptions(max_views=60))
    flagged = {v.frame: set(np.flatnonzero(~v.inlier)) for v in res.views}
    for f, j in bad.items():
        if f in flagged:
            assert j in flagged[f]
    assert res.n_outliers >= len([f for f in bad if f in flagged])
    assert np.all(np.abs(np.array(res.camera.intrinsics[:2]) / true.intrinsics[:2] - 1) < 1e-3)


def test_too_few_views():
    obs = synthetic_views(TRUE["pinhole-radtan"], 3, 0.1, seed=6)
    with pytest.raises(CalibrationError, match="too few usable views: [0-3] found, at least 5 needed"):
        calibrate_observations(obs, GRID, (W, H))


def test_lifecam_checkerboard_focal_vs_mrcal():
    """PhotonVision LifeCam set (INDEX.md §3): fx, fy within 0.5% of the published mrcal result.
    (The principal point of this lens is not recovered within 6 px by Kalibr's 4-parameter
    models; see the issue-3 report.)"""
    from pathlib import Path

    from mocap_gt.calib.target_detect import TargetDetector
    from mocap_gt.kalibr import CheckerboardTarget
    from mocap_gt.video import read_image

    d = (Path(__file__).resolve().parents[2] / "shared" / "realdata" / "PhotonVision_photonvision"
         / "test-resources/calibrationSquaresImg/lifecam/2024-01-02_lifecam_1280")
    if not d.exists():
        pytest.skip(f"../shared/realdata not found: {d}")
    board = CheckerboardTarget(10, 10, 0.0254, 0.0254)
    det = TargetDetector(board)
    obs = [det.detect(read_image(d / f"img{i}.png"), frame=i) for i in range(14)]
    res = calibrate_observations(obs, board, (1280, 720), CalibrationOptions(model="pinhole-radtan"))
    fx, fy = res.camera.intrinsics[:2]
    assert abs(fx / 1131.171517 - 1) < 5e-3, fx
    assert abs(fy / 1129.437477 - 1) < 5e-3, fy


_LIFECAM = "PhotonVision_photonvision/test-resources/calibrationSquaresImg/lifecam/2024-01-02_lifecam_1280"
_LIFECAM_VNL = "wpilibsuite_allwpilib/tools/wpical/src/main/native/assets/lifecam_1280p_10x10.vnl"
_MRCAL = (1131.171517, 1129.437477, 609.574878, 349.7414005)  # fx, fy, cx, cy (INDEX.md §3)


def _realdata(rel):
    from pathlib import Path

    p = Path(__file__).resolve().parents[2] / "shared" / "realdata" / rel
    if not p.exists():
        pytest.skip(f"../shared/realdata not found: {p}")
    return p


def test_lifecam_radtan8_focal_vs_mrcal():
    """pinhole-radtan8 (mrcal's own OPENCV8 model) on the project's detections: fx, fy within
    0.5% of mrcal (measured -0.12%, -0.13%). Its principal point is NOT within 6 px (measured
    (+4.6, -14.6) px): see scripts/lifecam_check.py and the issue-3 report."""
    from mocap_gt.calib.target_detect import TargetDetector
    from mocap_gt.kalibr import CheckerboardTarget
    from mocap_gt.video import read_image

    d = _realdata(_LIFECAM)
    board = CheckerboardTarget(10, 10, 0.0254, 0.0254)
    det = TargetDetector(board)
    obs = [det.detect(read_image(d / f"img{i}.png"), frame=i) for i in range(14)]
    res = calibrate_observations(obs, board, (1280, 720), CalibrationOptions(model="pinhole-radtan8"))
    fx, fy = res.camera.intrinsics[:2]
    assert abs(fx / _MRCAL[0] - 1) < 5e-3, fx
    assert abs(fy / _MRCAL[1] - 1) < 5e-3, fy


def test_lifecam_radtan8_on_mrgingham_corners_meets_acceptance():
    """The calibrator alone, on the reference corners mrcal was run on (mrgingham, 12 images):
    pinhole-radtan8 reproduces mrcal's fx, fy within 0.5% and its principal point within 6 px
    (measured +0.20%, +0.22%, (+1.3, -3.5) px)."""
    from mocap_gt.calib.target_detect import TargetObservation
    from mocap_gt.kalibr import CheckerboardTarget

    vnl = _realdata(_LIFECAM_VNL)
    board = CheckerboardTarget(10, 10, 0.0254, 0.0254)
    obj = board.object_points()
    per = {}
    for line in vnl.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            f, x, y = line.split()[:3]
            if x != "-":
                per.setdefault(f.rsplit("/", 1)[-1], []).append((float(x), float(y)))
    # mrgingham lists the corners row by row from the image top-left; our object points are row
    # major too, and a planar board's corner order only fixes the pose, not the intrinsics
    obs = [TargetObservation(k, 0.0, (1280, 720), np.arange(100), np.array(c), obj, n_found=1,
                             usable=True) for k, (n, c) in enumerate(sorted(per.items())) if len(c) == 100]
    assert len(obs) == 12
    res = calibrate_observations(obs, board, (1280, 720), CalibrationOptions(model="pinhole-radtan8"))
    fx, fy, cx, cy = res.camera.fu_fv_pu_pv
    assert abs(fx / _MRCAL[0] - 1) < 5e-3, fx
    assert abs(fy / _MRCAL[1] - 1) < 5e-3, fy
    assert np.hypot(cx - _MRCAL[2], cy - _MRCAL[3]) < 6.0, (cx, cy)


@pytest.mark.parametrize("model", ["ds", "eucm"])
def test_ds_eucm(model):
    from mocap_gt.synth.render import gopro_camera

    true = gopro_camera(model, (W, H))
    obs = synthetic_views(true, 160, 0.1, seed=7)
    res = calibrate_observations(obs, GRID, (W, H), CalibrationOptions(model=model, max_views=60))
    assert res.camera.model == model
    assert np.all(np.abs(np.array(res.camera.intrinsics[2:4]) / true.intrinsics[2:4] - 1) < 1e-3)
    assert model_disagreement(res.camera, true) < 0.3
