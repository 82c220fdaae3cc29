"""The renderer is exact: sub-pixel rays, covered areas, corner positions, tag orientation, PnP."""
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocap_gt.core.camera import Camera
from mocap_gt.core.geometry import invert, look_at, make_T, transform_points
from mocap_gt.io.kalibr import AprilGridTarget, CheckerboardTarget
from mocap_gt.marker.rig import load_rig
from mocap_gt.synth.calibration import target_texture
from mocap_gt.synth.render import Mesh, Patch, Renderer, fibonacci_offsets
from mocap_gt.synth.rig import _cube_faces
from mocap_gt.synth.textures import (
    BLACK,
    AprilGridTexture,
    BitsTexture,
    CheckerboardTexture,
    UniformTexture,
    lattice_texture,
    tag_texture,
)

ROOT = Path(__file__).resolve().parents[1]
# strongly distorted lenses of every model (small images keep the ray caches cheap)
RADTAN = Camera("pinhole-radtan", (1000.0, 999.0, 483.2, 266.9), (-0.3, 0.1, 3e-4, -2e-4), (960, 540))
WIDE = Camera("pinhole-radtan", (450.0, 449.5, 480.95, 267.6), (-0.25, 0.07, 2e-4, -3e-4), (960, 540))
EQUI = Camera("pinhole-equi", (420.0, 421.0, 479.3, 270.8), (0.05, -0.01, 0.002, -0.0003), (960, 540))
DS = Camera("ds", (-0.2, 0.6, 360.0, 361.0, 480.2, 269.7), (), (960, 540))
EUCM = Camera("eucm", (0.55, 1.0, 450.0, 449.0, 479.9, 270.3), (), (960, 540))


def _frame(renderer, base_value, patches, meshes=(), light=(0.0, 0.0, 1.0)):
    h, w = renderer.height, renderer.width
    img = np.full((h, w), base_value, np.float32)
    res = renderer.render(img, patches, meshes, light)
    if res is not None:
        x0, y0, x1, y1 = res.region
        img[y0:y1, x0:x1] = res.image
    return img, res


def _u8(img, blur=0.0):
    g = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return cv2.GaussianBlur(g, (0, 0), blur) if blur else g


@pytest.mark.parametrize("cam", [WIDE, EQUI, DS, EUCM], ids=lambda c: c.model)
def test_subpixel_rays_match_exact_unprojection(cam):
    r = Renderer(cam)
    rng = np.random.default_rng(0)
    gx = rng.integers(1, cam.width - 1, 3000)
    gy = rng.integers(1, cam.height - 1, 3000)
    off = fibonacci_offsets(21)
    xy = r._subpixel_xy(gx, gy, off)                        # (2, S, m)
    shift = _pixel_shift(r, gx, gy)
    a = np.mod(off[:, 0:1] + 0.5 + shift[0][None], 1.0) - 0.5
    b = np.mod(off[:, 1:2] + 0.5 + shift[1][None], 1.0) - 0.5
    uv = np.stack([gx[None, :] + a, gy[None, :] + b], axis=-1).reshape(-1, 2)
    exact, ok = cam.normalize(uv)
    assert ok.all()
    inner = ((np.abs(a) < 0.499) & (np.abs(b) < 0.499)).ravel()  # float32/64 wrap ties aside
    err_px = np.abs(xy.reshape(2, -1).T - exact)[inner].max() * cam.fu_fv_pu_pv[0]
    assert err_px < 2e-3                                    # vs a 1/21 px sampling step


def _pixel_shift(r, gx, gy):
    """The per-pixel lattice shift, read back from sample points of a pinhole twin camera."""
    from mocap_gt.core.camera import pinhole_camera

    twin = Renderer(pinhole_camera(1.0, 1.0, 0.0, 0.0, r.camera.resolution))
    p = twin._subpixel_xy(gx, gy, np.zeros((1, 2)))[:, 0]   # = (gx + a, gy + b) exactly
    return (np.mod(p[0] - gx, 1.0), np.mod(p[1] - gy, 1.0))


def test_fibonacci_lattice_resolves_every_edge_direction_finely():
    off = fibonacci_offsets(21)
    assert off.shape == (21, 2) and np.abs(off).max() < 0.5
    # distinct x and distinct y: an axis-aligned edge is resolved in 1/21 px steps
    assert len(np.unique(np.round(off[:, 0], 9))) == 21 and len(np.unique(np.round(off[:, 1], 9))) == 21


@pytest.mark.parametrize("cam", [RADTAN, EQUI, DS], ids=lambda c: c.model)
def test_covered_area_equals_exactly_projected_area(cam):
    """A black square seen through a distorted lens covers exactly the area inside its
    projected (curved) outline: sum of coverage vs shoelace area of 4000 projected points."""
    r = Renderer(cam)
    s = 0.2
    sq = Patch(BitsTexture(np.zeros((1, 1), bool), (s, s), -s / 2, s / 2), shaded=False)
    for k, (ang, pos) in enumerate([((175, 20, 10), (0.1, -0.05, 1.0)),
                                    ((150, -30, 40), (-0.12, 0.05, 0.9))]):
        T = make_T(Rotation.from_euler("xyz", ang, degrees=True).as_matrix(), pos)
        img, res = _frame(r, 1.0, [(sq, T)])
        covered = float((1.0 - img).sum()) / (1.0 - BLACK)
        t = np.linspace(0, 1, 1000, endpoint=False)
        h = s / 2
        edge = np.concatenate([np.stack([-h + s * t, -h + 0 * t], 1), np.stack([h + 0 * t, -h + s * t], 1),
                               np.stack([h - s * t, h + 0 * t], 1), np.stack([-h + 0 * t, h - s * t], 1)])
        uv, ok = cam.project(edge @ T[:3, :2].T + T[:3, 3])
        assert ok.all() and cam.in_image(uv).all()
        x, y = uv[:, 0], uv[:, 1]
        area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
        assert area > 5000
        assert abs(covered - area) / area < 3e-4, (k, covered, area)


def test_checkerboard_corners_are_where_the_lens_puts_them():
    """cornerSubPix on a rendered checkerboard (no noise) finds the exact projections."""
    r = Renderer(RADTAN)
    tgt = CheckerboardTarget(5, 7, 0.05, 0.05)
    tex = target_texture(tgt)
    centre = np.array([3 * 0.05, 2 * 0.05, 0.0])
    for ang, pos in [((170, 15, 5), (-0.1, -0.05, 0.8)), ((200, -25, -10), (0.12, 0.05, 0.7))]:
        R = Rotation.from_euler("xyz", ang, degrees=True).as_matrix()
        T = make_T(R, np.array(pos) - R @ centre)
        img, _ = _frame(r, 0.5, [(Patch(tex, shaded=False), T)])
        g = _u8(img, 0.7)
        found, corners = cv2.findChessboardCorners(g, tgt.pattern_size)
        assert found
        corners = cv2.cornerSubPix(g, corners, (5, 5), (-1, -1),
                                   (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4))
        truth, _ = RADTAN.project(transform_points(T, tgt.object_points()))
        c = corners.reshape(-1, 2)
        # the detector's corner order is ambiguous on a symmetric board: nearest true corner
        d = np.linalg.norm(c[:, None] - truth[None], axis=2).min(1)
        assert len(c) == tgt.n_points
        # cornerSubPix's own error on tilted corners is a few hundredths of a pixel; a wrong
        # lens model, pixel convention or texture geometry would be off by tenths or more
        assert np.sqrt(np.mean(d ** 2)) < 0.07, d


def test_lattice_textures_equal_the_analytic_ones():
    rng = np.random.default_rng(3)
    for ana, lat in [(AprilGridTexture(6, 6, 0.083, 0.3, margin=0.0415),
                      target_texture(AprilGridTarget(6, 6, 0.083, 0.3))),
                     (CheckerboardTexture(6, 8, 0.06, 0.05, 1),
                      target_texture(CheckerboardTarget(6, 8, 0.06, 0.05)))]:
        assert isinstance(lat, BitsTexture)
        assert np.allclose(ana.extent, lat.extent)
        x0, x1, y0, y1 = ana.extent
        x, y = rng.uniform(x0, x1, 200_000), rng.uniform(y0, y1, 200_000)
        assert np.array_equal(ana.lookup(x, y)[1], lat.lookup(x, y)[1])
    # a spacing that is not a whole number of bits keeps the analytic texture
    assert isinstance(target_texture(AprilGridTarget(3, 3, 0.1, 0.25)), AprilGridTexture)
    assert lattice_texture(UniformTexture((0.0, 0.1, 0.0, 0.1)), 0.03, 0.03) is None


def test_aprilgrid_has_kalibr_geometry():
    """The Kalibr-grid detector ``aprilgrid`` (2-bit border, sub-pixel corners) reads every id
    of a rendered aprilgrid at the corners AprilGridTarget.tag_corners gives (Kalibr order BL,
    BR, TR, TL; ids from the bottom-left, +x then +y); cv2.aruco with markerBorderBits=2 reads
    the same ids."""
    aprilgrid = pytest.importorskip("aprilgrid")
    tgt = AprilGridTarget(4, 5, 0.05, 0.3)
    r = Renderer(RADTAN)
    R = Rotation.from_euler("xyz", [165, 15, 4], degrees=True).as_matrix()
    centre = np.array([5 * tgt.pitch - 0.015, 4 * tgt.pitch - 0.015, 0.0]) / 2
    T = make_T(R, np.array([0.03, -0.02, 0.75]) - R @ centre)
    img, _ = _frame(r, 0.5, [(Patch(target_texture(tgt), shaded=False), T)])
    g = _u8(img, 0.7)
    dets = aprilgrid.Detector("t36h11").detect(g)
    assert sorted(int(d.tag_id) for d in dets) == list(range(20))
    errs = []
    for d in dets:
        truth, _ = RADTAN.project(transform_points(T, tgt.tag_corners(int(d.tag_id))))
        errs.append(np.asarray(d.corners).reshape(4, 2) - truth)
    assert np.abs(np.concatenate(errs)).max() < 0.15
    params = cv2.aruco.DetectorParameters()
    params.markerBorderBits = 2
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11), params)
    _, ids, _ = det.detectMarkers(g)
    assert ids is not None and sorted(ids.ravel().tolist()) == list(range(20))


def _cube_patches(rig, T_cam_cube, edge=0.15):
    tags = [(Patch(tag_texture(t.id, t.size), name=f"tag{t.id}", depth_bias=0.04), T_cam_cube @ t.T_cube_tag)
            for t in rig.tags]
    faces = [(Patch(UniformTexture((-edge / 2, edge / 2, -edge / 2, edge / 2), 0.82), name=n), T_cam_cube @ T)
             for n, T in _cube_faces(edge)]
    return tags + faces


@pytest.fixture(scope="module")
def detector():
    from mocap_gt.tags.detect import pupil_detector

    return pupil_detector(families="tag36h11", quad_decimate=1.0, refine_edges=1)


def test_cube_tags_detect_with_rig_ids_and_corner_order(detector):
    rig = load_rig(ROOT / "rigs" / "toybot_cube.yaml")
    r = Renderer(WIDE)
    T_cc = invert(look_at([0.35, -0.3, 0.28], [0.0, 0.0, 0.0]))
    img, res = _frame(r, 0.4, _cube_patches(rig, T_cc), light=(0.3, 0.2, 1.0))
    dets = detector.detect(_u8(img, 0.6))
    assert len(dets) == 3
    front = {t.id for t in rig.tags if (T_cc[:3, :3] @ t.T_cube_tag[:3, 2]) @ (T_cc @ t.T_cube_tag)[:3, 3] < 0}
    assert {d.tag_id for d in dets} == front
    for d in dets:
        truth, _ = WIDE.project(transform_points(T_cc, rig.tag(d.tag_id).corners_cube()))
        assert np.abs(d.corners - 0.5 - truth).max() < 0.5        # same order: BL, BR, TR, TL
    # faces turned away are not drawn
    assert sum(st.front_facing for n, st in res.stats.items() if n.startswith("face")) == 3


def test_one_pnp_on_detected_corners_is_sub_millimetre_at_1m(detector):
    rig = load_rig(ROOT / "rigs" / "toybot_cube.yaml")
    r = Renderer(RADTAN)
    rng = np.random.default_rng(4)
    for trial in range(3):
        eye = np.array([*rng.normal(size=2), 0.0])
        eye = eye / np.linalg.norm(eye) * 0.8 + [0, 0, 0.6]
        eye = eye / np.linalg.norm(eye) * 1.0                     # cube 1 m from the camera
        T_cc = invert(look_at(eye, rng.normal(size=3) * 0.05))
        img, _ = _frame(r, 0.4, _cube_patches(rig, T_cc), light=(0.3, 0.2, 1.0))
        dets = detector.detect(_u8(img, 0.6))
        assert len(dets) >= 2
        obj = np.concatenate([rig.tag(d.tag_id).corners_cube() for d in dets])
        xy, ok = RADTAN.normalize(np.concatenate([d.corners for d in dets]) - 0.5)
        assert ok.all()
        _, rv, tv = cv2.solvePnP(obj, xy, np.eye(3), None, flags=cv2.SOLVEPNP_SQPNP)
        rv, tv = cv2.solvePnPRefineLM(obj, xy, np.eye(3), None, rv, tv)
        err = np.linalg.norm(tv.ravel() - T_cc[:3, 3])
        assert np.linalg.norm(T_cc[:3, 3]) == pytest.approx(1.0, abs=0.1)
        assert err < 1e-3, (trial, err)


def test_mesh_occludes_the_tags_behind_it():
    r = Renderer(RADTAN)
    T_tag = make_T(Rotation.from_euler("x", 180, degrees=True).as_matrix(), [0.0, 0.0, 1.0])
    tag = Patch(tag_texture(0, 0.2), name="tag")
    # a square plate at 0.6 m covering the left half of the tag (in the camera frame)
    plate = Mesh.from_arrays([[-0.3, -0.3, 0.6], [0.0, -0.3, 0.6], [0.0, 0.3, 0.6], [-0.3, 0.3, 0.6]],
                             [[0, 1, 2], [0, 2, 3]], albedo=0.5, max_edge=None)
    img, res = _frame(r, 0.9, [(tag, T_tag)], [(plate, np.eye(4))])
    st = res.stats["tag"]
    assert 0.4 < st.pixels_drawn / st.pixels_total < 0.6
    u0 = int(round(RADTAN.project(np.array([[-0.05, 0.0, 1.0]]))[0][0, 0]))
    v0 = int(round(RADTAN.project(np.array([[-0.05, 0.0, 1.0]]))[0][0, 1]))
    assert 0.2 < img[v0, u0] < 0.6                                 # mesh grey, not tag black/white
    # the same plate behind the tag hides nothing
    behind = Mesh.from_arrays(plate.vertices + [0, 0, 1.0], plate.faces, albedo=0.5, max_edge=None)
    _, res2 = _frame(r, 0.9, [(tag, T_tag)], [(behind, np.eye(4))])
    assert res2.stats["tag"].pixels_drawn == res2.stats["tag"].pixels_total
    # the back of a patch is not drawn
    _, res3 = _frame(r, 0.9, [(tag, make_T(np.eye(3), [0.0, 0.0, 1.0]))])
    assert res3 is None or not res3.stats["tag"].front_facing


def test_motion_blur_smears_along_the_motion_and_keeps_the_centre():
    from mocap_gt.synth.frames import FrameSynth, SensorConfig

    s = 0.2
    sq = Patch(BitsTexture(np.zeros((1, 1), bool), (s, s), -s / 2, s / 2), name="sq", shaded=False)
    R = Rotation.from_euler("x", 180, degrees=True).as_matrix()

    def scene(t):  # a black square moving right at 1.5 m/s, 1 m in front of a static camera
        return np.eye(4), [(sq, make_T(R, [1.5 * t, 0.0, 1.0]))], []

    frames = {}
    for exp in (0.0, 1.0 / 60):
        fs = FrameSynth(RADTAN, 0, SensorConfig(exposure_s=exp, read_noise=0.0, shot_noise=0.0,
                                                blur_sigma_px=0.0))
        frames[exp] = fs.frame(scene, 0.0)[0].astype(float)
    uv, _ = RADTAN.project(np.array([[-s / 2, 0.0, 1.0], [s / 2, 0.0, 1.0]]))
    row = int(round(uv[0, 1]))
    for u in uv[:, 0]:  # at both vertical edges: a sharp step becomes a ~25 px ramp
        win = slice(int(u) - 20, int(u) + 21)
        g_sharp = np.abs(np.diff(frames[0.0][row, win])).max()
        g_blur = np.abs(np.diff(frames[1.0 / 60][row, win])).max()
        assert g_sharp > 40 and g_blur < 0.25 * g_sharp
    inner = slice(int(uv[0, 0]) + 30, int(uv[1, 0]) - 30)   # the middle stays black
    assert frames[1.0 / 60][row, inner].max() < 30
    ys, xs = np.nonzero(frames[0.0] < 128)
    yb, xb = np.nonzero(frames[1.0 / 60] < 128)
    assert abs(xs.mean() - xb.mean()) < 0.5 and abs(ys.mean() - yb.mean()) < 0.5


@pytest.mark.parametrize("res", [(642, 362), (638, 360), (640, 480)])
def test_gopro_camera_near_16_9_sizes(res):
    """Sizes near 16:9 that Camera.scaled refuses take the keep-focal-per-width path, not an error."""
    from mocap_gt.synth.frames import gopro_camera
    cam = gopro_camera("pinhole-radtan", res)
    assert cam.resolution == res
    assert cam.intrinsics[0] == pytest.approx(1800.0 * res[0] / 3840.0, rel=1e-9)
