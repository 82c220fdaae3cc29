"""Calibration core on exact corner observations (no rendering): accuracy at 4K for radtan and
equi, the model-disagreement measure, view selection, outlier rejection, bad inputs."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocap_gt.calib.calibrate import CalibrationOptions, calibrate_observations, model_disagreement, select_views
from mocap_gt.calib.target_detect import TargetObservation
from mocap_gt.core.camera import Camera
from mocap_gt.core.errors import CalibrationError
from mocap_gt.io.kalibr import AprilGridTarget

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


@pytest.mark.e2e  # a whole calibration run (not through the CLI)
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
    # without a near-duplicate distance every view is kept once, never twice
    assert select_views(obs, GRID, max_views=60, min_distance=0.0) == list(range(6))


@pytest.mark.e2e  # a whole calibration run (not through the CLI)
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


@pytest.mark.e2e  # a whole calibration run (not through the CLI)
def test_outlier_rule_needs_more_than_min_views_outlier_views():
    """Kalibr's rule runs only with more than --min-views-outlier (20) views: with 12 views the
    gross error stays in (and shows in the residuals); forced on (0) it is removed."""
    true = TRUE["pinhole-radtan"]
    obs = synthetic_views(true, 12, 0.1, seed=8)
    k = next(i for i, o in enumerate(obs) if o.usable)
    j = 5
    obs[k].image_points[j] += (6.0, -5.0)
    off = calibrate_observations(obs, GRID, (W, H))
    n = len(off.views)
    assert 5 <= n <= 12 and off.n_outliers == 0
    assert off.outlier_rule == f"off ({n} views <= 20, Kalibr's --min-views-outlier)"
    v = next(v for v in off.views if v.frame == obs[k].frame)
    assert v.inlier.all() and np.linalg.norm(v.residuals[j]) > 3.0
    on = calibrate_observations(obs, GRID, (W, H), CalibrationOptions(min_views_outlier=0))
    v = next(v for v in on.views if v.frame == obs[k].frame)
    assert on.outlier_rule == "applied" and not v.inlier[j] and on.n_outliers >= 1
    assert on.reproj_rms < off.reproj_rms


@pytest.mark.e2e  # a whole calibration run (not through the CLI)
def test_inconsistent_view_flagged():
    """A view with a smooth 1.5 px misfit (a wobble along the rows, as a shaking hand under a
    rolling shutter) is named in the summary; a clean calibration names none."""
    from mocap_gt.calib.report import inconsistent_views, summary_lines

    true = TRUE["pinhole-radtan"]
    obs = synthetic_views(true, 12, 0.1, seed=9)
    clean = calibrate_observations(obs, GRID, (W, H))
    assert inconsistent_views(clean) == []
    assert not any("fit much worse" in line for line in summary_lines(clean))
    k = next(i for i, o in enumerate(obs) if o.usable)
    y = obs[k].image_points[:, 1]
    obs[k].image_points[:, 0] += 1.5 * np.sin(2 * np.pi * (y - y.min()) / (y.max() - y.min()))
    res = calibrate_observations(obs, GRID, (W, H))
    bad = inconsistent_views(res)
    assert [f for f, _ in bad] == [obs[k].frame] and bad[0][1] > 0.3
    assert any(f"frame {obs[k].frame} (" in line for line in summary_lines(res))


def test_too_few_views():
    obs = synthetic_views(TRUE["pinhole-radtan"], 3, 0.1, seed=6)
    with pytest.raises(CalibrationError, match="too few usable views: [0-3] found, at least 5 needed"):
        calibrate_observations(obs, GRID, (W, H))


_LIFECAM = "PhotonVision_photonvision/test-resources/calibrationSquaresImg/lifecam/2024-01-02_lifecam_1280"
_LIFECAM_VNL = "wpilibsuite_allwpilib/tools/wpical/src/main/native/assets/lifecam_1280p_10x10.vnl"
_MRCAL = (1131.171517, 1129.437477, 609.574878, 349.7414005)  # fx, fy, cx, cy (INDEX.md §3)


def _realdata(rel):
    from pathlib import Path

    p = Path(__file__).resolve().parents[2] / "shared" / "realdata" / rel
    if not p.exists():
        pytest.skip(f"../shared/realdata not found: {p}")
    return p


def _lifecam_observations():
    """(board, the project's detections in the 14 LifeCam images img0..img13)."""
    from mocap_gt.calib.target_detect import TargetDetector
    from mocap_gt.io.kalibr import CheckerboardTarget
    from mocap_gt.io.video import read_image

    d = _realdata(_LIFECAM)
    board = CheckerboardTarget(10, 10, 0.0254, 0.0254)
    det = TargetDetector(board)
    return board, [det.detect(read_image(d / f"img{i}.png"), frame=i) for i in range(14)]


@pytest.mark.e2e  # a whole calibration run (not through the CLI)
def test_lifecam_radtan8_meets_acceptance():
    """Issue 3 item 3 with the real pipeline (the project's detector, default options = Kalibr's
    outlier rule, which needs more than 20 views and so is off for these 14), model
    pinhole-radtan8 (mrcal's OPENCV8): fx, fy within 0.5 % of mrcal, principal point within 6 px
    (measured -0.11 %, -0.10 %, (-3.9, +3.4) px). Kalibr's 4-coefficient pinhole-radtan does not
    fit this lens (fx +1.15 %): benchmarks/lifecam_check.py."""
    board, obs = _lifecam_observations()
    res = calibrate_observations(obs, board, (1280, 720), CalibrationOptions(model="pinhole-radtan8"))
    assert len(res.views) == 14 and res.n_outliers == 0
    assert res.outlier_rule.startswith("off (14 views <= 20")
    fx, fy, cx, cy = res.camera.fu_fv_pu_pv
    assert abs(fx / _MRCAL[0] - 1) < 5e-3, fx
    assert abs(fy / _MRCAL[1] - 1) < 5e-3, fy
    assert np.hypot(cx - _MRCAL[2], cy - _MRCAL[3]) < 6.0, (cx, cy)
    from mocap_gt.calib.report import inconsistent_views, radial_misfit

    assert radial_misfit(res) is None                   # radtan8 fits this lens radially
    assert [f for f, _ in inconsistent_views(res)] == [6, 7]   # img6, img7 fit 4x worse


@pytest.mark.e2e  # a whole calibration run (not through the CLI)
def test_radial_misfit_hint():
    """The summary suggests a richer model when the residuals vary with the radius: LifeCam with
    pinhole-radtan (ring means -0.26 .. +0.24 px); never on an exact synthetic radtan fit."""
    from mocap_gt.calib.report import radial_misfit, summary_lines

    syn = calibrate_observations(synthetic_views(TRUE["pinhole-radtan"], 30, 0.1, seed=10), GRID, (W, H))
    assert radial_misfit(syn) is None and not any("hint:" in line for line in summary_lines(syn))
    board, obs = _lifecam_observations()
    res = calibrate_observations(obs, board, (1280, 720), CalibrationOptions(model="pinhole-radtan"))
    mis = radial_misfit(res)
    assert mis is not None and mis > 0.2, mis
    assert any("hint:" in line and "try --model pinhole-radtan8" in line for line in summary_lines(res))


@pytest.mark.e2e  # a whole calibration run (not through the CLI)
def test_lifecam_radtan8_on_mrgingham_corners_meets_acceptance():
    """The calibrator alone, on the reference corners mrcal was run on (mrgingham, 12 images),
    with the 4-sigma outlier rule forced on (mrcal rejects outliers too; Kalibr's default would
    skip it for 12 views): pinhole-radtan8 reproduces mrcal's fx, fy within 0.5% and its
    principal point within 6 px (measured +0.20%, +0.22%, (+1.3, -3.5) px; without the rule
    (-5.6, +9.2) px: this set fixes the principal point only to about +-8 px)."""
    from mocap_gt.calib.target_detect import TargetObservation
    from mocap_gt.io.kalibr import CheckerboardTarget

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
    res = calibrate_observations(obs, board, (1280, 720),
                                 CalibrationOptions(model="pinhole-radtan8", min_views_outlier=0))
    assert res.outlier_rule == "applied" and res.n_outliers > 0
    fx, fy, cx, cy = res.camera.fu_fv_pu_pv
    assert abs(fx / _MRCAL[0] - 1) < 5e-3, fx
    assert abs(fy / _MRCAL[1] - 1) < 5e-3, fy
    assert np.hypot(cx - _MRCAL[2], cy - _MRCAL[3]) < 6.0, (cx, cy)


@pytest.mark.e2e  # a whole calibration run (not through the CLI)
@pytest.mark.parametrize("model", ["ds", "eucm"])
def test_ds_eucm(model):
    from mocap_gt.synth.frames import gopro_camera

    true = gopro_camera(model, (W, H))
    obs = synthetic_views(true, 160, 0.1, seed=7)
    res = calibrate_observations(obs, GRID, (W, H), CalibrationOptions(model=model, max_views=60))
    assert res.camera.model == model
    assert np.all(np.abs(np.array(res.camera.intrinsics[2:4]) / true.intrinsics[2:4] - 1) < 1e-3)
    assert model_disagreement(res.camera, true) < 0.3


@pytest.mark.e2e  # a whole calibration run (not through the CLI)
def test_fill_views_uses_near_duplicates_up_to_max_views():
    """12 poses, each seen in 4 frames (own corner noise, same pose: near-duplicates): the
    default selection keeps one frame per pose; ``fill_views`` adds the other frames up to
    ``max_views``, every pose still among the picks."""
    import dataclasses

    true = TRUE["pinhole-radtan"]
    rng = np.random.default_rng(3)
    base = synthetic_views(true, 12, 0.0, seed=9)
    obs = [dataclasses.replace(o, frame=4 * o.frame + c, time_s=(4 * o.frame + c) / 30,
                               image_points=o.image_points + rng.normal(0, 0.05, o.image_points.shape))
           for o in base for c in range(4)]
    off = calibrate_observations(obs, GRID, (W, H), CalibrationOptions(max_views=30))
    on = calibrate_observations(obs, GRID, (W, H), CalibrationOptions(max_views=30, fill_views=True))
    poses = {o.frame // 4 for o in obs if o.usable}
    assert len(off.views) == len({v.frame // 4 for v in off.views}) <= len(poses)
    assert len(on.views) == 30 and {v.frame // 4 for v in on.views} == {v.frame // 4 for v in off.views}
    # 2.5x the frames, each with its own noise: the focal lengths' 1-sigma shrinks
    assert np.all(np.array(on.sigma_intrinsics[:2]) < 0.7 * np.array(off.sigma_intrinsics[:2]))
