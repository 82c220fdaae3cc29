"""mocap_gt.tags.curvature: pupil's straight-edge corners through a distorting lens, and their inverse."""
import numpy as np

from mocap_gt.core.camera import Camera
from mocap_gt.core.geometry import make_T
from mocap_gt.synth.frames import gopro_camera
from mocap_gt.synth.render import Patch, Renderer
from mocap_gt.synth.textures import UniformTexture, tag_texture
from mocap_gt.tags.curvature import correct_edge_curvature, straight_fit_corners

GOPRO = gopro_camera("pinhole-radtan", (3840, 2160))


def _squares(rng, n, lo=50, hi=600):
    out = []
    for _ in range(n):
        ctr = rng.uniform([300, 300], [3500, 1900])
        L, a = rng.uniform(lo, hi), rng.uniform(0, np.pi)
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        out.append(np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * L / 2 @ R.T + ctr)
    return np.array(out)


def test_fit_of_curved_edges_is_off_and_the_inverse_recovers_the_corners():
    C = _squares(np.random.default_rng(0), 12)
    F = straight_fit_corners(GOPRO, C)
    assert np.abs(F - C).max() > 1.0            # big tags: pixels off (the effect exists)
    Cc, xy = correct_edge_curvature(GOPRO, F)
    assert np.abs(Cc - C).max() < 2e-3
    xy_true, _ = GOPRO.normalize(C.reshape(-1, 2))
    assert np.abs(xy.reshape(-1, 2) - xy_true).max() < 1e-5
    # one tag alone gives the same as in the batch
    c1, _ = correct_edge_curvature(GOPRO, F[3:4])
    assert np.allclose(c1[0], Cc[3], atol=1e-9)


def test_no_distortion_is_the_identity():
    pin = Camera("pinhole-radtan", GOPRO.intrinsics, (0.0, 0.0, 0.0, 0.0), GOPRO.resolution)
    C = _squares(np.random.default_rng(1), 5)
    assert np.abs(straight_fit_corners(pin, C) - C).max() < 1e-9
    c, xy = correct_edge_curvature(pin, C)
    assert np.array_equal(c, C)
    assert np.allclose(xy.reshape(-1, 2), pin.normalize(C.reshape(-1, 2))[0])


def test_empty():
    c, xy = correct_edge_curvature(GOPRO, np.zeros((0, 4, 2)))
    assert c.shape == (0, 4, 2) and xy.shape == (0, 4, 2)


def test_rendered_big_tag_through_the_gopro_lens():
    """A 300 px tag 800 px from the principal point, rendered exactly through the lens (crop of
    the 4K camera: same lens), detected by pupil-apriltags: its corners are ~0.5 px off outwards;
    corrected they are within 0.1 px of the truth."""
    from mocap_gt.tags.detect import pupil_detector

    size, ctr = 448, np.array([2630.0, 600.0])             # crop size, tag centre in the 4K frame
    fu, fv, pu, pv = GOPRO.intrinsics
    x0, y0 = int(ctr[0]) - size // 2, int(ctr[1]) - size // 2
    cam = Camera(GOPRO.model, (fu, fv, pu - x0, pv - y0), GOPRO.distortion, (size, size))
    Z = fu * 0.13 / 300.0
    ray, _ = cam.unproject(np.array([[size / 2, size / 2]]))
    R = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])   # tag faces the camera
    T = make_T(R, ray[0] / ray[0, 2] * Z)
    patches = [(Patch(tag_texture(0, 0.13), name="tag", depth_bias=0.04), T),
               (Patch(UniformTexture((-0.075, 0.075, -0.075, 0.075), 0.82), name="face"), T)]
    r = Renderer(cam)
    img = np.full((size, size), 0.3, np.float32)
    res = r.render(img, patches)
    a, b, c, d = res.region
    img[b:d, a:c] = res.image
    g = np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)
    dets = pupil_detector(families="tag36h11", quad_decimate=1.0, refine_edges=1).detect(g)
    assert len(dets) == 1
    det = np.asarray(dets[0].corners, float) - 0.5
    s = 0.065
    truth, _ = cam.project(np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]]) @ R.T + T[:3, 3])
    raw_err = np.linalg.norm(det - truth, axis=1)
    fixed, _ = correct_edge_curvature(cam, det[None])
    fixed_err = np.linalg.norm(fixed[0] - truth, axis=1)
    assert raw_err.mean() > 0.3, raw_err
    assert fixed_err.max() < 0.1, fixed_err
