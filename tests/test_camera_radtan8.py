"""pinhole-radtan8 (OpenCV's 8-coefficient rational model, an extension Kalibr does not read):
projection against cv2.projectPoints, inverses, validity, camchain I/O, calibration end to end."""
import cv2
import numpy as np
import pytest
import yaml

from mocap_gt.core.camera import Camera, Rectifier, output_camera
from mocap_gt.core.errors import ConfigError, InputError
from mocap_gt.io.kalibr import read_camchain, write_camchain

# the published mrcal LENSMODEL_OPENCV8 result for the PhotonVision LifeCam (realdata INDEX.md §3)
LIFECAM = Camera("pinhole-radtan8", (1131.171517, 1129.437477, 609.574878, 349.7414005),
                 (0.1039356761, -1.133505033, 0.002868861125, 0.001091292882, 2.699775641,
                  -0.07902839361, 0.3027812824, -0.0003332983907), (1280, 720))
# a made-up rational lens with all denominator terms active and stronger tangential terms
WIDE = Camera("pinhole-radtan8", (600.0, 602.0, 481.3, 268.9),
              (0.4, -0.05, 1e-3, -2e-3, 0.01, 0.7, 0.02, 0.003), (960, 540))
CAMS = [LIFECAM, WIDE]
IDS = ["lifecam", "wide"]


def _pixels(cam, n, rng):
    return np.stack([rng.uniform(-0.5, cam.width - 0.5, n), rng.uniform(-0.5, cam.height - 0.5, n)], 1)


@pytest.mark.parametrize("cam", CAMS, ids=IDS)
def test_matches_cv2_projectPoints_rational(cam):
    rng = np.random.default_rng(11)
    rays, valid0 = cam.unproject(_pixels(cam, 5000, rng))
    assert valid0.all()
    p = rays * rng.uniform(0.3, 5.0, (len(rays), 1))
    uv, valid = cam.project(p)
    K, dist = cam.cv_K_dist()
    assert dist.shape == (8,)
    np.testing.assert_array_equal(dist, cam.distortion)
    ref, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), K, dist)
    assert valid.all()
    assert np.abs(ref.reshape(-1, 2) - uv).max() < 1e-9


@pytest.mark.parametrize("cam", CAMS, ids=IDS)
def test_unproject_project_round_trip_and_normalize(cam):
    rng = np.random.default_rng(12)
    uv = _pixels(cam, 20000, rng)
    rays, valid = cam.unproject(uv)
    assert valid.all()
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    uv2, valid2 = cam.project(rays * rng.uniform(0.2, 20.0, (len(rays), 1)))
    assert valid2.all() and np.abs(uv2 - uv).max() < 1e-9
    xy, vn = cam.normalize(uv)
    assert vn.all()
    np.testing.assert_allclose(xy, rays[:, :2] / rays[:, 2:], rtol=0, atol=1e-14)


def test_normalize_matches_cv2_undistortPoints_iterated():
    rng = np.random.default_rng(13)
    uv = _pixels(LIFECAM, 2000, rng)
    xy, valid = LIFECAM.normalize(uv)
    K, dist = LIFECAM.cv_K_dist()
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 1000, 1e-14)
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, dist, None, None, None, crit).reshape(-1, 2)
    assert valid.all()
    assert np.abs(ref - xy).max() < 1e-9


def test_reduces_to_radtan_with_zero_rational_terms():
    rt = Camera("pinhole-radtan", (500.0, 501.0, 320.2, 239.7), (-0.2, 0.05, 1e-3, -5e-4), (640, 480))
    r8 = Camera("pinhole-radtan8", rt.intrinsics, rt.distortion + (0.0, 0.0, 0.0, 0.0), rt.resolution)
    rng = np.random.default_rng(14)
    p = np.concatenate([rng.uniform(-0.5, 0.5, (500, 2)), np.ones((500, 1))], 1)
    a, va = rt.project(p)
    b, vb = r8.project(p)
    np.testing.assert_array_equal(va, vb)
    assert np.abs(a - b).max() < 1e-12


def test_validity_beyond_the_monotonic_range():
    # k1 < 0 alone: r (1 + k1 r^2) / 1 turns back at r^2 = -1 / (3 k1)
    cam = Camera("pinhole-radtan8", (500.0, 500.0, 320.0, 240.0), (-0.3, 0, 0, 0, 0, 0, 0, 0), (640, 480))
    s_max = 1.0 / 0.9
    r_in, r_out = np.sqrt(s_max) * 0.99, np.sqrt(s_max) * 1.01
    _, valid = cam.project(np.array([[r_in, 0, 1.0], [r_out, 0, 1.0], [0.1, 0.0, -1.0]]))
    np.testing.assert_array_equal(valid, [True, False, False])
    # denominator root: 1 + k4 r^2 = 0 at r^2 = 2
    cam2 = Camera("pinhole-radtan8", (500.0, 500.0, 320.0, 240.0), (0, 0, 0, 0, 0, -0.5, 0, 0), (640, 480))
    _, valid2 = cam2.project(np.array([[1.0, 0, 1.0], [1.5, 0, 1.0]]))
    assert valid2[0] and not valid2[1]


def test_bad_coefficient_count_and_opencv_rectify_map():
    with pytest.raises(InputError, match="needs 8 distortion"):
        Camera("pinhole-radtan8", (500.0, 500.0, 320.0, 240.0), (0.1, 0.0, 0.0, 0.0), (640, 480))
    out = output_camera(LIFECAM, (320, 180), "fit")
    rect = Rectifier(LIFECAM, out)
    vv, uu = np.mgrid[0:180, 0:320]
    rays, _ = out.unproject(np.stack([uu.ravel(), vv.ravel()], 1).astype(float))
    uv, _ = LIFECAM.project(rays)
    assert np.abs(rect.map_x.ravel() - uv[:, 0]).max() < 2e-3
    assert np.abs(rect.map_y.ravel() - uv[:, 1]).max() < 2e-3


def test_camchain_round_trip_as_radtan8(tmp_path):
    path = write_camchain(tmp_path / "camchain.yaml", [LIFECAM])
    d = yaml.safe_load(path.read_text())["cam0"]
    assert d["camera_model"] == "pinhole" and d["distortion_model"] == "radtan8"
    assert d["distortion_coeffs"] == list(LIFECAM.distortion)
    assert read_camchain(path) == LIFECAM
    d["distortion_coeffs"] = d["distortion_coeffs"][:4]
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump({"cam0": d}))
    with pytest.raises(ConfigError, match="distortion_coeffs"):
        read_camchain(tmp_path / "bad.yaml")


@pytest.mark.e2e  # a whole calibration run (not through the CLI)
def test_calibrate_radtan8_end_to_end_on_exact_corners():
    """Synthetic checkerboard views of the LifeCam lens: the joint refinement recovers the model."""
    from scipy.spatial.transform import Rotation

    from mocap_gt.calib.calibrate import CalibrationOptions, calibrate_observations
    from mocap_gt.calib.target_detect import TargetObservation
    from mocap_gt.io.kalibr import CheckerboardTarget

    board = CheckerboardTarget(10, 10, 0.0254, 0.0254)
    obj = board.object_points()
    rng = np.random.default_rng(15)
    obs = []
    while len(obs) < 25:
        R = Rotation.from_euler("xyz", rng.uniform(-35, 35, 3), degrees=True).as_matrix()
        uv0 = np.array([rng.uniform(150, 1130), rng.uniform(100, 620)])
        ray, _ = LIFECAM.unproject(uv0[None])
        t = ray[0] / ray[0, 2] * rng.uniform(0.35, 0.8) - R @ obj.mean(0)
        uv, valid = LIFECAM.project(obj @ R.T + t)
        if not (valid.all() and LIFECAM.in_image(uv).all()):
            continue
        uv = uv + rng.normal(0, 0.05, uv.shape)
        obs.append(TargetObservation(len(obs), 0.0, (1280, 720), np.arange(len(obj)), uv, obj,
                                     n_found=1, usable=True))
    res = calibrate_observations(obs, board, (1280, 720), CalibrationOptions(model="pinhole-radtan8"))
    assert res.camera.model == "pinhole-radtan8"
    f = np.array(res.camera.fu_fv_pu_pv)
    assert np.all(np.abs(f[:2] / LIFECAM.intrinsics[:2] - 1) < 2e-3), f
    assert np.all(np.abs(f[2:] - LIFECAM.intrinsics[2:]) < 1.0), f
    assert res.reproj_rms < 0.1
