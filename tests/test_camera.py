"""Camera models: round trips, OpenCV agreement, validity, scaling, output cameras, rectification."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from mocap_gt.core.camera import Camera, Rectifier, output_camera, pinhole_camera
from mocap_gt.core.errors import InputError

# EuRoC MAV cam0 (realdata INDEX.md §7, mav0/cam0/sensor.yaml): a real radtan calibration
EUROC_CAM0 = Camera("pinhole-radtan", (458.654, 457.296, 367.215, 248.375),
                    (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05), (752, 480))
EQUI = Camera("pinhole-equi", (400.0, 401.0, 479.3, 270.8), (0.05, -0.01, 0.002, -0.0003), (960, 540))
DS = Camera("ds", (-0.2, 0.57, 300.0, 301.0, 480.2, 269.7), (), (960, 540))
EUCM = Camera("eucm", (0.6, 1.1, 350.0, 349.0, 479.9, 270.3), (), (960, 540))
PINHOLE = pinhole_camera(500.0, 501.0, 319.5, 239.5, (640, 480))
ALL = [EUROC_CAM0, EQUI, DS, EUCM, PINHOLE]
IDS = [c.model for c in ALL]


def _image_pixels(cam, n, rng):
    return np.stack([rng.uniform(-0.5, cam.width - 0.5, n), rng.uniform(-0.5, cam.height - 0.5, n)], 1)


@pytest.mark.parametrize("cam", ALL, ids=IDS)
def test_unproject_project_round_trip_over_whole_image(cam):
    rng = np.random.default_rng(1)
    uv = _image_pixels(cam, 20000, rng)
    rays, valid = cam.unproject(uv)
    assert valid.all()
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    uv2, valid2 = cam.project(rays * rng.uniform(0.2, 20.0, (len(rays), 1)))  # any depth
    assert valid2.all()
    assert np.abs(uv2 - uv).max() < 1e-9


@pytest.mark.parametrize("cam", ALL, ids=IDS)
def test_project_unproject_round_trip(cam):
    rng = np.random.default_rng(2)
    rays, _ = cam.unproject(_image_pixels(cam, 5000, rng))
    p = rays * rng.uniform(0.1, 10.0, (len(rays), 1))
    uv, valid = cam.project(p)
    back, valid2 = cam.unproject(uv)
    assert valid.all() and valid2.all()
    assert np.abs(back - p / np.linalg.norm(p, axis=1, keepdims=True)).max() < 1e-9


@pytest.mark.parametrize("cam", ALL, ids=IDS)
def test_normalize_is_ray_over_z_and_pnp_coordinates(cam):
    rng = np.random.default_rng(3)
    uv = _image_pixels(cam, 2000, rng)
    xy, valid = cam.normalize(uv)
    rays, _ = cam.unproject(uv)
    assert valid.all()
    np.testing.assert_allclose(xy, rays[:, :2] / rays[:, 2:], rtol=0, atol=1e-14)
    uv2, _ = cam.project(np.concatenate([xy, np.ones((len(xy), 1))], 1))
    assert np.abs(uv2 - uv).max() < 1e-9


def test_radtan_matches_cv2_projectPoints():
    rng = np.random.default_rng(4)
    rays, _ = EUROC_CAM0.unproject(_image_pixels(EUROC_CAM0, 5000, rng))
    p = rays * rng.uniform(0.3, 5.0, (len(rays), 1))
    uv, valid = EUROC_CAM0.project(p)
    K, dist = EUROC_CAM0.cv_K_dist()
    np.testing.assert_array_equal(dist, [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05])
    ref, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), K, dist)
    assert valid.all()
    assert np.abs(ref.reshape(-1, 2) - uv).max() < 1e-9


def test_equi_matches_cv2_fisheye_projectPoints():
    rng = np.random.default_rng(5)
    rays, _ = EQUI.unproject(_image_pixels(EQUI, 5000, rng))
    p = rays * rng.uniform(0.3, 5.0, (len(rays), 1))
    p = np.concatenate([p, [[0.0, 0.0, 1.0], [1e-10, 0.0, 1.0]]])  # on-axis special case
    uv, valid = EQUI.project(p)
    K, D = EQUI.cv_K_dist()
    ref, _ = cv2.fisheye.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)
    assert valid.all()
    assert np.abs(ref.reshape(-1, 2) - uv).max() < 1e-9


def test_pinhole_and_radtan_with_zero_distortion_agree_with_K():
    cam = Camera("pinhole-radtan", PINHOLE.intrinsics, (0, 0, 0, 0), PINHOLE.resolution)
    p = np.array([[0.1, -0.2, 2.0], [-0.3, 0.25, 1.0]])
    uv, _ = cam.project(p)
    ref = (p @ PINHOLE.K.T)[:, :2] / p[:, 2:]
    np.testing.assert_allclose(uv, ref, atol=1e-12)
    np.testing.assert_allclose(PINHOLE.project(p)[0], ref, atol=1e-12)


def test_normalize_matches_cv2_undistortPoints_for_euroc():
    uv = np.array([[10.0, 10.0], [700.0, 20.0], [367.0, 248.0], [740.0, 470.0]])
    xy, valid = EUROC_CAM0.normalize(uv)
    K, dist = EUROC_CAM0.cv_K_dist()
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, dist, None, np.eye(3), np.eye(3),
                              (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-16))
    assert valid.all()
    # OpenCV's fixed-point iteration needs ~100 steps here to converge (default 5: 0.2 px off)
    assert np.abs(ref.reshape(-1, 2) - xy).max() < 1e-12


def test_validity_masks():
    behind = np.array([[0.0, 0.0, -1.0], [0.1, 0.1, 0.0]])
    for cam in (EUROC_CAM0, EQUI, PINHOLE):
        assert not cam.project(behind)[1].any()
    # double sphere / EUCM see past 90 degrees but not straight back
    side = np.array([[1.0, 0.0, -0.05]])
    assert DS.project(side)[1][0] and EUCM.project(side)[1][0]
    assert not DS.project(np.array([[0.0, 0.0, -1.0]]))[1][0]
    assert not EUCM.project(np.array([[0.0, 0.0, -1.0]]))[1][0]
    # radtan with k1 < 0: r (1 + k1 r^2) folds back beyond r^2 = -1 / (3 k1) (monotonic limit)
    fold = Camera("pinhole-radtan", (300.0, 300.0, 320.0, 240.0), (-0.4, 0.0, 0.0, 0.0), (640, 480))
    r_lim = np.sqrt(1.0 / 1.2)
    p = np.array([[0.99 * r_lim, 0.0, 1.0], [1.01 * r_lim, 0.0, 1.0], [1.5, 0.0, 1.0]])
    uv, valid = fold.project(p)
    assert valid.tolist() == [True, False, False]
    # the folded point lands inside the image: only the mask tells it apart
    assert fold.in_image(uv[2:3])[0]
    # pixels beyond the largest distorted radius have no ray
    rd_max = r_lim * (1 - 0.4 * r_lim ** 2)
    _, v = fold.unproject(np.array([[320.0 + 300.0 * rd_max * 1.01, 240.0]]))
    assert not v[0]
    rays, v = fold.unproject(np.array([[320.0 + 300.0 * rd_max * 0.99, 240.0]]))
    assert v[0] and np.isfinite(rays).all()
    # in_image uses OpenCV pixel centres: the image spans -0.5 .. w - 0.5
    assert PINHOLE.in_image(np.array([[-0.5, -0.5], [639.49, 479.49], [639.5, 0.0], [-0.51, 0]])).tolist() \
        == [True, True, False, False]


def test_ds_and_eucm_against_published_equations():
    # double sphere, Usenko et al. 2018 eq. (40)-(41), evaluated by hand for one point
    xi, alpha, fu, fv, pu, pv = DS.intrinsics
    x, y, z = 0.3, -0.2, 0.9
    d1 = np.sqrt(x * x + y * y + z * z)
    d2 = np.sqrt(x * x + y * y + (xi * d1 + z) ** 2)
    den = alpha * d2 + (1 - alpha) * (xi * d1 + z)
    np.testing.assert_allclose(DS.project(np.array([[x, y, z]]))[0][0],
                               [fu * x / den + pu, fv * y / den + pv], rtol=0, atol=1e-12)
    a, b, fu, fv, pu, pv = EUCM.intrinsics
    den = a * np.sqrt(b * (x * x + y * y) + z * z) + (1 - a) * z
    np.testing.assert_allclose(EUCM.project(np.array([[x, y, z]]))[0][0],
                               [fu * x / den + pu, fv * y / den + pv], rtol=0, atol=1e-12)


def test_K_and_cv_K_dist():
    np.testing.assert_array_equal(EUROC_CAM0.K, [[458.654, 0, 367.215], [0, 457.296, 248.375], [0, 0, 1]])
    np.testing.assert_array_equal(DS.K, [[300.0, 0, 480.2], [0, 301.0, 269.7], [0, 0, 1]])
    np.testing.assert_array_equal(PINHOLE.cv_K_dist()[1], np.zeros(4))
    with pytest.raises(InputError):
        DS.cv_K_dist()


@pytest.mark.parametrize("kwargs", [
    dict(model="kb4", intrinsics=(1, 1, 1, 1), distortion=(), resolution=(10, 10)),
    dict(model="pinhole", intrinsics=(1, 1, 1), distortion=(), resolution=(10, 10)),
    dict(model="pinhole-radtan", intrinsics=(1, 1, 1, 1), distortion=(0, 0), resolution=(10, 10)),
    dict(model="pinhole", intrinsics=(1, 1, 1, 1), distortion=(), resolution=(10.0, 10)),
    dict(model="pinhole", intrinsics=(1, 1, 1, 1), distortion=(), resolution=(0, 10)),
    dict(model="pinhole", intrinsics=(-1, 1, 1, 1), distortion=(), resolution=(10, 10)),
    dict(model="ds", intrinsics=(0, 1.0, 1, 1, 1, 1), distortion=(), resolution=(10, 10)),
    dict(model="eucm", intrinsics=(0.5, -1, 1, 1, 1, 1), distortion=(), resolution=(10, 10)),
    dict(model="pinhole", intrinsics=(np.nan, 1, 1, 1), distortion=(), resolution=(10, 10)),
])
def test_bad_camera_raises_input_error(kwargs):
    with pytest.raises(InputError):
        Camera(**kwargs)


def test_camera_is_frozen_and_hashable():
    c = Camera("pinhole-radtan", [1.0, 2.0, 3.0, 4.0], [0, 0, 0, 0], [10, 20])
    assert c.intrinsics == (1.0, 2.0, 3.0, 4.0) and c.resolution == (10, 20)
    assert hash(c) == hash(Camera("pinhole-radtan", (1, 2, 3, 4), (0, 0, 0, 0), (10, 20)))
    with pytest.raises(AttributeError):
        c.model = "pinhole"


@pytest.mark.parametrize("cam", [EQUI, DS, EUCM], ids=["equi", "ds", "eucm"])
def test_scaled_matches_resized_pixels(cam):
    # a resize maps the pixel extent [-0.5, w-0.5] onto [-0.5, w'-0.5]: u' = (u + 0.5) s - 0.5
    small = cam.scaled((480, 270))
    big = cam.scaled((3840, 2160))
    rng = np.random.default_rng(6)
    rays, _ = cam.unproject(_image_pixels(cam, 1000, rng))
    uv, _ = cam.project(rays)
    for c2, s in ((small, 0.5), (big, 4.0)):
        assert c2.model == cam.model and c2.distortion == cam.distortion
        assert c2.intrinsics[:-4] == cam.intrinsics[:-4]
        uv2, v2 = c2.project(rays)
        assert v2.all()
        np.testing.assert_allclose(uv2, (uv + 0.5) * s - 0.5, rtol=0, atol=1e-9)
    np.testing.assert_allclose(small.intrinsics[-4:], (200.0, 200.5, (479.3 + 0.5) / 2 - 0.5,
                                                       (270.8 + 0.5) / 2 - 0.5) if cam is EQUI
                               else small.intrinsics[-4:])
    back = big.scaled(cam.resolution)
    np.testing.assert_allclose(back.intrinsics, cam.intrinsics, rtol=1e-14)
    assert cam.scaled(cam.resolution) == cam


def test_scaled_one_pixel_rounding_and_aspect_errors():
    cam = pinhole_camera(1000.0, 1000.0, 1999.5, 1499.5, (4000, 3000))
    c = cam.scaled((1333, 1000))  # 4000 / 3 = 1333.3: accepted, per-axis scale
    assert c.intrinsics[0] == pytest.approx(1000.0 * 1333 / 4000)
    assert c.intrinsics[1] == pytest.approx(1000.0 / 3)
    for bad in ((1920, 1080), (3000, 4000), (2704, 1520)):
        with pytest.raises(InputError, match="aspect"):
            cam.scaled(bad)
    with pytest.raises(InputError):
        cam.scaled((0, 0))
    with pytest.raises(InputError, match="aspect"):
        pinhole_camera(1, 1, 1, 1, (3840, 2160)).scaled((2704, 1520))


@pytest.mark.parametrize("cam", [EUROC_CAM0, EQUI, DS, EUCM], ids=["radtan", "equi", "ds", "eucm"])
def test_output_camera_fit_is_the_largest_fully_valid_view(cam):
    size = (320, 180)
    out = output_camera(cam, size, "fit")
    assert out.model == "pinhole" and out.resolution == size
    fu, fv, pu, pv = out.intrinsics
    assert fu == fv and (pu, pv) == (159.5, 89.5)
    rect = Rectifier(cam, out)
    assert rect.valid_mask.all()
    # no black border, not even a half-dark outer pixel ring
    assert (rect.rectify(np.full((cam.height, cam.width), 200, np.uint8)) == 200).all()
    # 1 % wider field of view: some output pixels see no source pixel
    wider = pinhole_camera(fu * 0.99, fu * 0.99, pu, pv, size)
    assert not Rectifier(cam, wider).valid_mask.all()


@pytest.mark.parametrize("cam", [EUROC_CAM0, EQUI, Camera("eucm", (0.6, 1.1, 600.0, 600.0, 479.9, 270.3),
                                                          (), (960, 540))],
                         ids=["radtan", "equi", "eucm"])
def test_output_camera_keep_fov_holds_the_whole_source_image(cam):
    size = (400, 300)
    out = output_camera(cam, size, "keep-fov")
    w, h = cam.resolution
    edge = np.concatenate([np.stack([np.linspace(-0.5, w - 0.5, 500), np.full(500, v)], 1)
                           for v in (-0.5, h - 0.5)]
                          + [np.stack([np.full(500, u), np.linspace(-0.5, h - 0.5, 500)], 1)
                             for u in (-0.5, w - 0.5)])
    rays, _ = cam.unproject(edge)
    uv, valid = out.project(rays)
    assert valid.all()
    assert np.all((uv[:, 0] >= -0.5 - 1e-6) & (uv[:, 0] <= size[0] - 0.5 + 1e-6)
                  & (uv[:, 1] >= -0.5 - 1e-6) & (uv[:, 1] <= size[1] - 0.5 + 1e-6))
    f = out.intrinsics[0] * 1.01  # 1 % narrower view loses some of the source
    uv2, _ = pinhole_camera(f, f, out.intrinsics[2], out.intrinsics[3], size).project(rays)
    assert not pinhole_camera(f, f, 0, 0, size).in_image(uv2).all()


def test_output_camera_errors():
    with pytest.raises(InputError):
        output_camera(EQUI, (640, 360), "stretch")
    with pytest.raises(InputError):
        output_camera(EQUI, (0, 360))
    wide = Camera("ds", (-0.1, 0.6, 150.0, 150.0, 480.0, 270.0), (), (960, 540))  # > 170 deg
    with pytest.raises(InputError, match="keep-fov"):
        output_camera(wide, (640, 360), "keep-fov")


def _dot_image(cam, uv, sigma=1.5):
    yy, xx = np.mgrid[0:cam.height, 0:cam.width]
    return (200.0 * np.exp(-((xx - uv[0]) ** 2 + (yy - uv[1]) ** 2) / (2 * sigma ** 2))).astype(np.float32)


def _centroid(img):
    yy, xx = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    w = np.where(img > 0.02 * img.max(), img, 0.0)
    return np.array([(w * xx).sum() / w.sum(), (w * yy).sum() / w.sum()])


@pytest.mark.parametrize("cam", [EUROC_CAM0, EQUI, DS, EUCM], ids=["radtan", "equi", "ds", "eucm"])
def test_rectified_image_keeps_the_pose(cam):
    """A 3-D point seen by the source camera appears where the output camera projects it."""
    out = output_camera(cam, (480, 270), "fit")
    rect = Rectifier(cam, out)
    for p in ([0.05, -0.03, 1.0], [-0.4, 0.2, 1.0], [0.3, 0.25, 1.2]):
        p = np.array([p])
        uv_out, v = out.project(p)
        assert v[0] and out.in_image(uv_out)[0]
        uv_src, _ = cam.project(p)
        found = _centroid(rect.rectify(_dot_image(cam, uv_src[0])))
        # the dot is blurred by the local scale of the mapping; its centre stays put
        assert np.linalg.norm(found - uv_out[0]) < 0.05, (found, uv_out)


@pytest.mark.parametrize("cam", [EUROC_CAM0, EQUI], ids=["radtan", "equi"])
def test_opencv_maps_agree_with_our_projection(cam):
    out = output_camera(cam, (320, 180), "fit")
    rect = Rectifier(cam, out)
    vv, uu = np.mgrid[0:180, 0:320]
    rays, _ = out.unproject(np.stack([uu.ravel(), vv.ravel()], 1).astype(float))
    uv, _ = cam.project(rays)
    # float32 maps: ~1e-4 px at these coordinates
    assert np.abs(rect.map_x.ravel() - uv[:, 0]).max() < 2e-3
    assert np.abs(rect.map_y.ravel() - uv[:, 1]).max() < 2e-3


def test_rectifier_blanks_folded_region_and_checks_size():
    fold = Camera("pinhole-radtan", (300.0, 300.0, 319.5, 239.5), (-0.4, 0.0, 0.0, 0.0), (640, 480))
    wide = pinhole_camera(100.0, 100.0, 319.5, 239.5, (640, 480))
    rect = Rectifier(fold, wide)
    img = np.full((480, 640), 255, np.uint8)
    out = rect.rectify(img)
    # beyond the monotonic radius OpenCV's map would fold back onto real pixels: black here
    u = 319.5 + 100.0 * 1.2
    assert out[240, int(u)] == 0 and not rect.valid_mask[240, int(u)]
    assert out[240, 320] == 255 and rect.valid_mask[240, 320]
    with pytest.raises(InputError):
        rect.rectify(np.zeros((240, 320), np.uint8))


def test_real_euroc_frame_pnp_on_normalised_coordinates():
    """Real EuRoC aprilgrid frame + its EuRoC calibration: PnP on camera.normalize() with K = I."""
    root = Path(__file__).resolve().parents[2] / "shared" / "realdata"
    img_path = root / "chutsu_yac/yac/tests/test_data/calib/aprilgrid/aprilgrid.png"
    if not img_path.exists():
        pytest.skip(f"../shared/realdata not found: {img_path}")
    aprilgrid = pytest.importorskip("aprilgrid")
    gray = cv2.imread(str(img_path), cv2.IMREAD_GRAYSCALE)
    dets = aprilgrid.Detector("t36h11").detect(gray)
    from mocap_gt.io.kalibr import AprilGridTarget
    target = AprilGridTarget(6, 6, 0.088, 0.3)
    obj, px = [], []
    for d in dets:
        obj.append(target.tag_corners(d.tag_id))
        px.append(np.asarray(d.corners, float).reshape(4, 2))
    obj, px = np.concatenate(obj), np.concatenate(px)
    assert len(dets) >= 30
    xy, valid = EUROC_CAM0.normalize(px)
    assert valid.all()
    ok, rvec, tvec = cv2.solvePnP(obj, xy, np.eye(3), None, flags=cv2.SOLVEPNP_SQPNP)
    rvec, tvec = cv2.solvePnPRefineLM(obj, xy, np.eye(3), None, rvec, tvec)
    cam_pts = (cv2.Rodrigues(rvec)[0] @ obj.T).T + tvec.ravel()
    uv, _ = EUROC_CAM0.project(cam_pts)
    rms = float(np.sqrt(np.mean(np.sum((uv - px) ** 2, axis=1))))
    # INDEX.md §7 reports 0.18 px with cv2.solvePnP in pixels; a wrong model gives pixels
    print(f"EuRoC cam0 PnP RMS {rms:.3f} px")
    assert rms < 0.3, rms
