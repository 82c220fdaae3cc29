"""Target detection: corner accuracy and pixel convention on exact synthetic frames, Kalibr's
rules (border, minimum tags), real EuRoC / TUM VI / LifeCam frames."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocap_gt.calib.target_detect import TargetDetector
from mocap_gt.core.camera import Camera
from mocap_gt.io.kalibr import AprilGridTarget, CheckerboardTarget

REAL = Path(__file__).resolve().parents[2] / "shared" / "realdata"
EUROC_K = {  # EuRoC mav0 sensor.yaml (INDEX.md §7)
    "cam0": ((458.654, 457.296, 367.215, 248.375), (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)),
    "cam1": ((457.587, 456.134, 379.999, 255.238), (-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05)),
}


def _real(rel: str) -> Path:
    p = REAL / rel
    if not p.exists():
        pytest.skip(f"../shared/realdata not found: {p}")
    return p


def _pose(rx, ry, rz, centre, dist):
    """T_cam_target: the board rotated by (rx, ry, rz) [deg], its point ``centre`` (3,) [m]
    (target frame) at ``dist`` [m] on the optical axis."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [rx, ry, rz], degrees=True).as_matrix()
    T[:3, 3] = np.array([0, 0, dist]) - T[:3, :3] @ np.asarray(centre, float)
    return T


def render_target(cam: Camera, target, T_cam_target, seed=0):
    """One exact synthetic frame (mocap_gt.synth) of ``target`` at T_cam_target, no motion."""
    from mocap_gt.core.geometry import invert
    from mocap_gt.synth.calibration import target_texture
    from mocap_gt.synth.frames import FrameSynth, SensorConfig
    from mocap_gt.synth.render import Patch

    patch = Patch(target_texture(target), name="target", shaded=True)
    synth = FrameSynth(cam, seed, SensorConfig(exposure_s=0.0), samples=21)
    img, _ = synth.frame(lambda t: (invert(T_cam_target), [(patch, T_cam_target)], []), 0.0)
    return img


GRID = AprilGridTarget(6, 6, 0.083, 0.3)
CAM = Camera("pinhole-radtan", (500.0, 499.0, 319.3, 180.6), (-0.2, 0.05, 0.0, 0.0), (640, 360))
T_VIEW = _pose(180 + 10, 15, 5, (0.27, 0.25, 0), 1.15)  # board facing the camera, tilted


@pytest.fixture(scope="module")
def grid_frame():
    return render_target(CAM, GRID, T_VIEW)


def _true_uv(cam, obs, T):
    p = obs.object_points @ T[:3, :3].T + T[:3, 3]
    return cam.project(p)[0]


def test_aprilgrid_synthetic_corners_exact(grid_frame):
    obs = TargetDetector(GRID).detect(grid_frame)
    assert len(obs.tag_ids) == 36 and obs.usable and obs.n_points == 144
    err = obs.image_points - _true_uv(CAM, obs, T_VIEW)
    # OpenCV pixel centres: a 0.5 px convention slip would show as a mean of 0.5 px
    assert np.all(np.abs(err.mean(0)) < 0.03), err.mean(0)
    assert np.sqrt(np.mean(np.sum(err ** 2, 1))) < 0.08
    # point ids follow Kalibr: 4 * tag + corner, object points from the target
    obj = GRID.object_points()
    for pid, P in zip(obs.point_ids, obs.object_points):
        assert np.allclose(obj[pid // 4][pid % 4], P)


def test_aprilgrid_decimated_detection_refined_at_full_resolution(grid_frame):
    big = cv2.resize(grid_frame, (1280, 720), interpolation=cv2.INTER_CUBIC)
    cam2 = CAM.scaled((1280, 720))
    obs = TargetDetector(GRID, detect_max_side=640).detect(big)  # detection at 0.5x
    assert len(obs.tag_ids) == 36
    err = obs.image_points - _true_uv(cam2, obs, T_VIEW)
    assert np.all(np.abs(err.mean(0)) < 0.05), err.mean(0)
    assert np.sqrt(np.mean(np.sum(err ** 2, 1))) < 0.2


def test_border_rule_and_min_tags(grid_frame):
    det = TargetDetector(GRID)
    full = det.detect(grid_frame)
    xmax = full.image_points[:, 0].max()
    # crop so that the right-most tag corners come within 4 px of the border
    w = int(np.floor(xmax)) + 3
    crop = np.ascontiguousarray(grid_frame[:, :w])
    obs = det.detect(crop)
    assert obs.n_found > len(obs.tag_ids)           # found, but dropped by the border rule
    assert np.all(obs.image_points[:, 0] <= w - 1 - 4)
    # minimum tags: Kalibr's max(rows, cols) + 1 = 7 by default
    assert det.min_tags == 7
    few = np.full_like(grid_frame, 255)
    x0, y0 = full.tag_corners_px[0].min(0).astype(int) - 8
    x1, y1 = full.tag_corners_px[2].max(0).astype(int) + 8
    few[y0:y1, x0:x1] = grid_frame[y0:y1, x0:x1]   # only tags 0..2 (and neighbours' parts)
    o2 = det.detect(few)
    assert 1 <= len(o2.tag_ids) < 7 and not o2.usable


def test_no_target_in_noise():
    rng = np.random.default_rng(3)
    img = (rng.random((360, 640)) * 255).astype(np.uint8)
    obs = TargetDetector(GRID).detect(img)
    assert obs.n_points == 0 and not obs.usable


def test_checkerboard_synthetic():
    board = CheckerboardTarget(6, 8, 0.04, 0.04)
    T = _pose(180 + 10, -12, 3, (0.14, 0.1, 0), 0.6)
    img = render_target(CAM, board, T)
    obs = TargetDetector(board).detect(img)
    assert obs.n_points == 48 and obs.usable
    # OpenCV numbers a symmetric board from whichever end it likes (the labelling is still a
    # rigid board, possibly flipped over): compare each corner with the nearest true corner
    true = _true_uv(CAM, obs, T)
    d = np.linalg.norm(obs.image_points[:, None] - true[None], axis=2)
    assert len(set(d.argmin(1))) == 48
    err = d.min(1)
    assert np.sqrt(np.mean(err ** 2)) < 0.1, np.sqrt(np.mean(err ** 2))


# ---------------------------------------------------------------------------- real frames
@pytest.mark.parametrize("rel,cam", [
    ("chutsu_yac/yac/tests/test_data/calib/aprilgrid/aprilgrid.png", "cam0"),
    ("chutsu_yac/yac/tests/test_data/calib/stereo/cam0_1403709395937837056.png", "cam0"),
    ("chutsu_yac/yac/tests/test_data/calib/stereo/cam1_1403709395937837056.png", "cam1"),
    ("powei-lin_aprilgrid-rs/tests/data/EuRoC.png", "cam0"),
])
def test_euroc_all_tags_and_pnp_rms(rel, cam):
    from mocap_gt.io.video import read_image

    img = read_image(_real(rel))
    tgt = AprilGridTarget(6, 6, 0.088, 0.3)
    obs = TargetDetector(tgt).detect(img)
    assert obs.tag_ids == tuple(range(36))
    K = np.array([[EUROC_K[cam][0][0], 0, EUROC_K[cam][0][2]], [0, EUROC_K[cam][0][1], EUROC_K[cam][0][3]], [0, 0, 1]])
    D = np.array(EUROC_K[cam][1])
    ok, rv, tv = cv2.solvePnP(obs.object_points, obs.image_points, K, D)
    rv, tv = cv2.solvePnPRefineLM(obs.object_points, obs.image_points, K, D, rv, tv)
    e = cv2.projectPoints(obs.object_points, rv, tv, K, D)[0].reshape(-1, 2) - obs.image_points
    rms = float(np.sqrt(np.mean(np.sum(e ** 2, 1))))
    assert rms <= 0.25, rms


def test_tum_vi_16bit_all_tags():
    from mocap_gt.io.video import read_image

    p = _real("powei-lin_aprilgrid-rs/tests/data/TUM_VI.png")
    assert cv2.imread(str(p), cv2.IMREAD_UNCHANGED).dtype == np.uint16
    obs = TargetDetector(AprilGridTarget(6, 6, 0.088, 0.3)).detect(read_image(p))
    assert obs.tag_ids == tuple(range(36))


def test_lifecam_checkerboard_all_boards():
    from mocap_gt.io.video import read_image

    d = _real("PhotonVision_photonvision/test-resources/calibrationSquaresImg/lifecam/2024-01-02_lifecam_1280")
    det = TargetDetector(CheckerboardTarget(10, 10, 0.0254, 0.0254))
    for i in range(14):
        obs = det.detect(read_image(d / f"img{i}.png"))
        assert obs.n_points == 100, i


def _render_board(rows, cols, H, size, gap=0.0, noise=2.0, ss=6, seed=0):
    """(h, w) uint8 checkerboard of (cols+1) x (rows+1) squares (board units: 1 = one square)
    mapped to the image by the homography H (3, 3) (board -> px, OpenCV centres), white
    surround, optional grey gap lines of width ``gap`` squares between squares (as a phone or
    monitor draws them), supersampled ``ss`` x ss, optics blur sigma 1 px, Gaussian noise."""
    w, h = size
    ys, xs = np.mgrid[0:h * ss, 0:w * ss]
    q = np.linalg.inv(H) @ np.stack([((xs + 0.5) / ss - 0.5).ravel(), ((ys + 0.5) / ss - 0.5).ravel(),
                                     np.ones(xs.size)])
    u, v = (q[0] / q[2]).reshape(xs.shape), (q[1] / q[2]).reshape(xs.shape)
    inside = (u >= 0) & (u <= cols + 1) & (v >= 0) & (v <= rows + 1)
    img = np.where(inside & ((np.floor(u) + np.floor(v)) % 2 == 0), 20.0, 200.0)
    if gap:
        line = inside & ((np.abs(u - np.round(u)) < gap / 2) | (np.abs(v - np.round(v)) < gap / 2))
        img = np.where(line, 110.0, img)
    img = cv2.GaussianBlur(img.reshape(h, ss, w, ss).mean((1, 3)), (0, 0), 1.0)
    img += np.random.default_rng(seed).normal(0, noise, img.shape)
    uv = np.array([(c, r, 1.0) for r in range(1, rows + 1) for c in range(1, cols + 1)]).T
    p = H @ uv
    return np.clip(img, 0, 255).astype(np.uint8), (p[:2] / p[2]).T


@pytest.mark.parametrize("gap,noise,scale,persp,rot,rms_max,err_max", [
    (0.0, 2.0, 40.0, (0.0, 0.0), 0.1, 0.05, 0.15),
    (0.1, 2.0, 38.0, (4e-3, -2e-3), 0.4, 0.05, 0.15),   # grey gap lines between the squares
    # small squares, strong noise: measured 0.074 / 0.15 px (the former fixed window on the
    # raw image: 0.12 / 0.27 px)
    (0.1, 6.0, 22.0, (5e-3, 3e-3), -0.3, 0.1, 0.25),
])
def test_checkerboard_corners_window_from_square_size(gap, noise, scale, persp, rot, rms_max, err_max):
    """Refinement window and smoothing sized from the local square size: corner accuracy on
    sharp and on 'screen' boards (grey gap lines), large and small squares, noise."""
    c, s = np.cos(rot), np.sin(rot)
    H = np.array([[scale * c, -scale * s, 120.0], [scale * s, scale * c, 60.0], [persp[0], persp[1], 1.0]])
    img, true = _render_board(7, 9, H, (960, 540), gap=gap, noise=noise)
    obs = TargetDetector(CheckerboardTarget(7, 9, 0.03, 0.03)).detect(img)
    assert obs.usable and obs.n_points == 63
    d = np.linalg.norm(obs.image_points[:, None] - true[None], axis=2)
    assert len(set(d.argmin(1))) == 63
    err = d.min(1)
    assert np.sqrt(np.mean(err ** 2)) < rms_max and err.max() < err_max, (np.sqrt(np.mean(err ** 2)), err.max())


def test_lifecam_corners_close_to_mrgingham():
    """Real LifeCam boards: the project's corners vs mrgingham's reference corners (the ones the
    published mrcal result used), 12 images: median distance < 0.25 px (measured 0.20; 0.40
    with the former fixed window on the raw image) and mean per-image offset < 0.1 px per axis
    (measured 0.04, 0.05; former 0.18, 0.22)."""
    from mocap_gt.io.video import read_image

    d = _real("PhotonVision_photonvision/test-resources/calibrationSquaresImg/lifecam/2024-01-02_lifecam_1280")
    vnl = _real("wpilibsuite_allwpilib/tools/wpical/src/main/native/assets/lifecam_1280p_10x10.vnl")
    ref = {}
    for line in vnl.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            f, x, y = line.split()[:3]
            if x != "-":
                ref.setdefault(f.rsplit("/", 1)[-1], []).append((float(x), float(y)))
    det = TargetDetector(CheckerboardTarget(10, 10, 0.0254, 0.0254))
    dist, bias = [], []
    for name, r in sorted(ref.items()):
        r = np.array(r)
        assert len(r) == 100
        obs = det.detect(read_image(d / name))
        nn = np.linalg.norm(r[:, None] - obs.image_points[None], axis=2).argmin(1)
        assert len(set(nn)) == 100
        e = obs.image_points[nn] - r
        dist.append(np.linalg.norm(e, axis=1))
        bias.append(e.mean(0))
    assert len(dist) == 12
    assert np.median(np.concatenate(dist)) < 0.25
    assert np.all(np.abs(np.array(bias)).mean(0) < 0.1), np.abs(np.array(bias)).mean(0)
