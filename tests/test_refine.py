"""Photometric corner refinement (ECC alignment of the tag bitmap): geometry, accuracy, rejection,
the TagDetector hook, an end-to-end run on a CLI-made recording and real images."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from mocap_gt.core.camera import Camera, pinhole_camera
from mocap_gt.core.geometry import invert, look_at
from mocap_gt.marker.rig import Rig, cube_tags
from mocap_gt.synth.render import Patch, Renderer
from mocap_gt.synth.rig import _cube_faces
from mocap_gt.synth.textures import UniformTexture, tag_texture
from mocap_gt.tags.detect import TagDetector
from mocap_gt.tags.family import tag36h11_bits
from mocap_gt.tags.refine import EccConfig, refine_tag_ecc, tag_template

REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"
# GoPro-like distortion on a small image (the tag edges bow by ~1 px over 200 px near the corners)
WIDE = Camera("pinhole-radtan", (450.0, 449.5, 480.95, 267.6), (-0.25, 0.07, 2e-4, -3e-4), (960, 540))


def _rig(edge=0.15, size=0.13):
    faces = dict(zip(("+x", "-x", "+y", "-y", "+z", "-z"), range(6)))
    return Rig(None, "tag36h11", cube_tags(edge, faces, size), np.eye(4), cube_edge=edge)


def _err(a, b) -> float:
    """Mean corner distance [px]."""
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b), axis=1).mean())


def _render_cube(cam, T_cam_cube, rig, blur=0.7, noise=1.5, seed=0):
    """Grey uint8 image of the rig's cube (exact ray-traced renderer) + true corners per id."""
    r = Renderer(cam)
    edge = rig.cube_edge
    patches = [(Patch(tag_texture(t.id, t.size), name=f"tag{t.id}", depth_bias=0.04),
                T_cam_cube @ t.T_cube_tag) for t in rig.tags]
    patches += [(Patch(UniformTexture((-edge / 2, edge / 2, -edge / 2, edge / 2), 0.82), name=n),
                 T_cam_cube @ T) for n, T in _cube_faces(edge)]
    img = np.full((cam.height, cam.width), 0.35, np.float32)
    res = r.render(img, patches, (), (0.3, 0.2, 1.0))
    x0, y0, x1, y1 = res.region
    img[y0:y1, x0:x1] = res.image
    g = cv2.GaussianBlur(img * 255.0, (0, 0), blur)
    g += np.random.default_rng(seed).normal(0.0, noise, g.shape).astype(np.float32)
    truth = {}
    for t in rig.tags:
        uv, _ = cam.project(t.corners_cube() @ T_cam_cube[:3, :3].T + T_cam_cube[:3, 3])
        truth[t.id] = uv
    return np.clip(g + 0.5, 0, 255).astype(np.uint8), truth


def _planar_tag(tag_id, quad, size=(200, 180), blur=0.8, noise=1.0, seed=0, ss=16):
    """A tag on white paper whose black corners are at quad (4, 2) [px, pupil order], pinhole
    (a plain homography), area-sampled by ss x ss supersampling."""
    tpl, c = tag_template(tag36h11_bits(tag_id), 64, 2.0)
    q = (np.asarray(quad, float) + 0.5) * ss - 0.5
    H = cv2.getPerspectiveTransform(c.astype(np.float32), q.astype(np.float32))
    w, h = size
    big = cv2.warpPerspective(tpl * 0.84 + 0.06, H, (w * ss, h * ss), flags=cv2.INTER_LINEAR,
                              borderValue=0.9)
    img = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA) * 255.0
    img = cv2.GaussianBlur(img, (0, 0), blur) if blur else img
    img += np.random.default_rng(seed).normal(0.0, noise, img.shape)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def _quad(centre, half, angle, squash=0.85):
    a = angle + np.array([0.75, 0.25, -0.25, -0.75]) * np.pi   # BL, BR, TR, TL (y down)
    return np.asarray(centre) + half * np.column_stack([np.cos(a), -np.sin(a) * squash])


# ------------------------------------------------------------------------------------ template
def test_template_geometry_bits_and_margin():
    bits = tag36h11_bits(7)
    tpl, c = tag_template(bits, 4, 0.5, margin_level=0.7)
    assert tpl.shape == (36, 36)                      # 8 bits x 4 px + 2 x 2 px margin
    # black-square corners on pixel boundaries, OpenCV centres: BL, BR, TR, TL of the upright tag
    np.testing.assert_allclose(c, [[1.5, 33.5], [33.5, 33.5], [33.5, 1.5], [1.5, 1.5]])
    centres = tpl[2 + 4 * np.arange(8)[:, None] + 2, 2 + 4 * np.arange(8)[None, :] + 2]
    np.testing.assert_array_equal(centres, np.where(bits, 1.0, 0.0))   # row 0 = top of the tag
    assert np.all(tpl[:2] == np.float32(0.7)) and np.all(tpl[:, -2:] == np.float32(0.7))


# ---------------------------------------------------------------------------------- accuracy
@pytest.mark.parametrize("half", [22.0, 40.0])
def test_recovers_a_known_homography_from_perturbed_corners(half):
    rng = np.random.default_rng(3)
    for trial in range(3):
        quad = _quad([100.3 + trial, 90.6], half, rng.uniform(0, 2 * np.pi))
        img = _planar_tag(11, quad, seed=trial)
        start = quad + rng.normal(0.0, 0.35, (4, 2))
        r = refine_tag_ecc(img, start, tag36h11_bits(11))
        assert r is not None
        assert _err(r.corners_px, quad) < 0.05, (trial, _err(r.corners_px, quad))
        assert _err(r.corners_px, quad) < 0.25 * _err(start, quad)
        assert r.rho > 0.95 and 0.5 < r.blur_px < 1.6   # image blur 0.8 px + pixel area


def test_undistorted_view_removes_the_lens_bias_of_a_big_tag():
    """Big tags (~140 px) through a wide lens: their edges are curved, a homography in the raw
    image cannot fit them; in the local undistorted view it is exact."""
    rig = _rig()
    T = invert(look_at([0.40, -0.05, 0.30], [0.0, 0.0, 0.0]))
    T[:3, 3] += [0.0, 0.10, 0.0]
    img, truth = _render_cube(WIDE, T, rig)
    det = TagDetector(WIDE, rig, roi=False, refine="none").detect(img)
    big = max(det, key=lambda d: np.ptp(d.corners_px, axis=0).max())
    assert np.ptp(big.corners_px, axis=0).max() > 90
    bits = tag36h11_bits(big.tag_id)
    cfg = EccConfig(quiet_bits=1.0 / 1.3)             # 1 cm of white around a 13 cm tag
    und = refine_tag_ecc(img, big.corners_px, bits, camera=WIDE, config=cfg)
    raw = refine_tag_ecc(img, big.corners_px, bits, config=cfg)
    assert und is not None and raw is not None
    e_und, e_raw = _err(und.corners_px, truth[big.tag_id]), _err(raw.corners_px, truth[big.tag_id])
    assert e_und < 0.06, e_und
    assert e_und < 0.5 * e_raw, (e_und, e_raw)
    # corners_norm are the undistorted coordinates of corners_px
    xy, _ = WIDE.normalize(und.corners_px)
    np.testing.assert_allclose(und.corners_norm, xy, atol=2e-3 / 450.0)


# --------------------------------------------------------------------------------- rejection
def test_rejects_what_it_cannot_fit():
    quad = _quad([100.0, 90.0], 30.0, 0.3)
    bits = tag36h11_bits(11)
    flat = np.full((180, 200), 128, np.uint8)
    assert refine_tag_ecc(flat, quad, bits) is None                     # nothing to align
    img = _planar_tag(11, quad, blur=0.0, noise=0.0)
    k = np.zeros((1, 15), np.float32)
    k[0, :] = 1.0 / 15                                                  # 15 px motion blur
    smeared = cv2.filter2D(img, -1, k)
    assert refine_tag_ecc(smeared, quad, bits) is None                  # blur model does not fit
    assert refine_tag_ecc(img[:100], quad, bits) is None                # tag leaves the image
    tiny = _quad([100.0, 90.0], 14.0, 0.3, squash=0.5)                  # 10 px sides
    assert refine_tag_ecc(_planar_tag(11, tiny), tiny, bits) is None
    ok = refine_tag_ecc(img, quad + 0.3, bits)
    assert ok is not None and ok.moved_px < 1.0
    far = refine_tag_ecc(img, quad + 0.3, bits, config=EccConfig(max_move_px=0.1))
    assert far is None                                                  # moved more than allowed


# ----------------------------------------------------------------------- TagDetector hook
@pytest.mark.parametrize("raw_below", [110.0, 0.0], ids=["raw", "view"])
def test_detector_refine_is_more_accurate_and_consistent(raw_below):
    rig = _rig()
    errs = {"none": [], "ecc": []}
    rng = np.random.default_rng(5)
    for trial in range(3):
        eye = np.array([1.0, rng.normal() * 0.4, 0.4 + rng.normal() * 0.2])
        T = invert(look_at(eye / np.linalg.norm(eye) * 1.6, rng.normal(size=3) * 0.02))
        img, truth = _render_cube(WIDE, T, rig, seed=trial)
        for mode in errs:
            dets = TagDetector(WIDE, rig, roi=False, refine=mode, curvature=False,
                               refine_raw_below_px=raw_below).detect(img)
            assert dets
            for d in dets:
                errs[mode].append(_err(d.corners_px, truth[d.tag_id]))
                xy, _ = WIDE.normalize(d.corners_px)
                np.testing.assert_allclose(d.corners_norm, xy, atol=3e-3 / 450.0)
    med = {m: float(np.median(v)) for m, v in errs.items()}
    assert med["ecc"] < 0.8 * med["none"], med
    assert med["ecc"] < 0.1, med
    with pytest.raises(ValueError):
        TagDetector(WIDE, rig, refine="subpixel")


def test_detector_default_is_ecc_and_big_tags_keep_pupil_corners():
    rig = _rig()
    assert TagDetector(WIDE, rig).refine == "ecc"
    T = invert(look_at([0.35, -0.2, 0.25], [0.0, 0.0, 0.0]))
    img, _ = _render_cube(WIDE, T, rig)
    a = TagDetector(WIDE, rig, roi=False, refine="none").detect(img)
    b = TagDetector(WIDE, rig, roi=False, refine="ecc", refine_below_px=1.0).detect(img)
    assert len(a) >= 2
    assert [d.tag_id for d in a] == [d.tag_id for d in b]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.corners_px, y.corners_px)


def test_detector_aligns_far_tags_on_their_inner_edges(monkeypatch):
    """Tags shorter than ``inner_edges_below_px`` (a cube's 0.615-bit quiet zone) are aligned on
    their inner edges (the surround beyond the quiet zone biased far tags' size: tripod 4-6 m
    range -0.26 %, accuracy-handheld.md); bigger tags, or the option at 0, use the full template."""
    import mocap_gt.tags.detect as D
    rig = _rig()
    used = []
    orig = D.refine_tag_ecc

    def spy(gray, c, bits, **kw):
        edge = float(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1).max())
        used.append((edge, kw["config"].inner_bits))
        return orig(gray, c, bits, **kw)

    monkeypatch.setattr(D, "refine_tag_ecc", spy)
    for dist, option in ((1.4, 60.0), (0.5, 60.0), (1.4, 0.0)):
        T = invert(look_at(np.array([0.6, -0.35, 0.45]) * dist, [0.0, 0.0, 0.0]))
        img, _ = _render_cube(WIDE, T, rig)
        used.clear()
        dets = TagDetector(WIDE, rig, roi=False, inner_edges_below_px=option).detect(img)
        assert len(dets) >= 2 and len(used) >= 2
        for edge, inner in used:
            assert inner == (0.5 if edge < option else 0.0), (dist, option, edge, inner)
        if dist > 1:
            assert all(edge < 60.0 for edge, _ in used)    # the far case is far
        else:
            assert all(edge > 60.0 for edge, _ in used)


# ------------------------------------------------------------------------------ end to end
@pytest.mark.e2e
def test_end_to_end_on_a_cli_recording(synth_rig_small):
    """Recording made by `mocap-gt synth rig` (640x360, noise, blur, H.264): the refined corners
    are closer to the truth than the detector's."""
    import json

    from mocap_gt.io.kalibr import read_camchain
    from mocap_gt.io.video import VideoReader
    from mocap_gt.marker.rig import load_rig

    rec = synth_rig_small
    cam = read_camchain(rec / "camchain.yaml")
    rig = load_rig(rec / "rig.yaml")
    gt = {f["index"]: f for f in json.loads((rec / "gt.json").read_text())["frames"]}
    dets = {m: TagDetector(cam, rig, refine=m) for m in ("none", "ecc")}
    errs = {m: [] for m in dets}
    refined = 0
    with VideoReader(rec / "video.mp4") as vr:
        for fr in vr.frames(gray=True):
            T = np.array(gt[fr.index]["T_cam_cube"], float).reshape(4, 4)
            out = {m: {d.tag_id: d for d in det.detect(fr.image)} for m, det in dets.items()}
            for tid in set(out["none"]) & set(out["ecc"]):
                uv, _ = cam.project(rig.tag(tid).corners_cube() @ T[:3, :3].T + T[:3, 3])
                for m in dets:
                    errs[m].append(_err(out[m][tid].corners_px, uv))
                refined += not np.array_equal(out["none"][tid].corners_px, out["ecc"][tid].corners_px)
    assert len(errs["none"]) >= 20 and refined >= 10
    assert np.median(errs["ecc"]) < np.median(errs["none"]), {m: np.median(v) for m, v in errs.items()}


# --------------------------------------------------------------------------------- real data
def test_real_rectified_images_converge_near_pupils_corners():
    """Real photos (pupil-labs rotation series, rectified, K known; no corner truth): the alignment
    is accepted on (almost) every frame, correlates well with the real tag and lands within a few
    tenths of a pixel of pupil's corners (measured median 0.42 px; a half-pixel convention error
    would put it above 0.6)."""
    folder = REALDATA / "pupil-labs_apriltags" / "test"
    if not folder.exists():
        pytest.skip(f"../shared/realdata not found: {folder}")
    cam = pinhole_camera(329.8729619143081, 332.94611303946357, 528.0, 396.0, (1056, 792))
    rig = Rig(None, "tag36h11", cube_tags(0.2, {"+x": 76}, 0.065), np.eye(4))
    moved, total = [], 0
    for deg in range(-70, 80, 10):
        img = cv2.imread(str(folder / f"test_image_rotation_{deg}.png"), cv2.IMREAD_GRAYSCALE)
        (d,) = TagDetector(cam, rig, roi=False, refine="none").detect(img)
        total += 1
        r = refine_tag_ecc(img, d.corners_px, tag36h11_bits(76), camera=cam)
        if r is None:
            continue
        assert r.rho > 0.95, (deg, r.rho)
        moved.append(r.moved_px)
    assert len(moved) >= total - 1, (len(moved), total)
    assert np.median(moved) < 0.6, moved


# ------------------------------------------------------------ motion blur and the quiet zone's surround
def _moving_tag(tag_id, quad, motion=(0.0, 0.0), quiet=2.0, surround=0.9, size=(160, 150), seed=0,
                ss=8, steps=17):
    """A tag (white 0.9, black 0.06) with a quiet zone of ``quiet`` bits, beyond it grey
    ``surround``, corners at quad (4, 2) [px, pupil order] in the middle of the exposure, moving by
    ``motion`` (2,) [px] during it (the mean of ``steps`` area-sampled renders along the motion),
    lens blur 0.6 px, 1 grey level of noise."""
    bits = tag36h11_bits(tag_id)
    n, ppb = 8, 16
    m = int(np.ceil(quiet * ppb)) + 2 * ppb
    tag = np.pad(np.where(bits, 0.9, 0.06).repeat(ppb, 0).repeat(ppb, 1), m, constant_values=surround)
    q = int(round(quiet * ppb))
    ring = np.zeros_like(tag, bool)
    ring[m - q:m + n * ppb + q, m - q:m + n * ppb + q] = True
    ring[m:m + n * ppb, m:m + n * ppb] = False
    tag[ring] = 0.9
    lo, hi = m - 0.5, m + n * ppb - 0.5
    c = np.array([[lo, hi], [hi, hi], [hi, lo], [lo, lo]], np.float32)
    w, h = size
    acc = np.zeros((h, w))
    for s in np.linspace(-0.5, 0.5, steps):
        qd = (np.asarray(quad, float) + s * np.asarray(motion) + 0.5) * ss - 0.5
        H = cv2.getPerspectiveTransform(c, qd.astype(np.float32))
        big = cv2.warpPerspective(tag.astype(np.float32), H, (w * ss, h * ss), flags=cv2.INTER_LINEAR,
                                  borderValue=surround)
        acc += cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)
    img = cv2.GaussianBlur(acc / steps * 255.0, (0, 0), 0.6)
    img += np.random.default_rng(seed).normal(0.0, 1.0, img.shape)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def _outward(est, true) -> float:
    d = true - true.mean(0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return float(np.mean(np.sum((np.asarray(est) - true) * d, 1)))


def test_motion_kernel_is_a_centred_segment():
    from mocap_gt.tags.refine import motion_kernel

    assert motion_kernel((0.2, 0.1)) is None
    k = motion_kernel((6.0, -3.0))
    assert k.shape[0] % 2 == 1 and abs(k.sum() - 1) < 1e-6
    r = k.shape[0] // 2
    y, x = np.mgrid[-r:r + 1, -r:r + 1]
    assert abs((k * x).sum()) < 1e-6 and abs((k * y).sum()) < 1e-6           # centred
    # second moment along the motion: a uniform segment of length L has L^2 / 12, plus at most
    # the 1/6 px^2 per axis of the bilinear splat; across the motion only the splat's
    u = (x * 6.0 - y * 3.0) / np.hypot(6.0, 3.0)
    v = (x * 3.0 + y * 6.0) / np.hypot(6.0, 3.0)
    assert 0.0 <= (k * u * u).sum() - 45.0 / 12.0 < 0.35
    assert (k * v * v).sum() < 0.35


def test_motion_template_aligns_a_moving_tag():
    """6 px of motion during the exposure: the smeared template (motion given, or its share of a
    frame's motion fitted) is markedly closer than the still template."""
    rng = np.random.default_rng(5)
    bits = tag36h11_bits(11)
    still, given, fitted = [], [], []
    for trial in range(3):
        quad = _quad([80.2, 75.4], 24.0, rng.uniform(0, 2 * np.pi))
        motion = 6.0 * np.array([np.cos(trial), np.sin(trial)])
        img = _moving_tag(11, quad, motion, seed=trial)
        start = quad + rng.normal(0.0, 0.3, (4, 2))
        for out, kw in ((still, {}), (given, {"motion_px": motion}),
                        (fitted, {"motion_px": 2 * motion, "exposure_fractions": tuple(np.arange(9) / 8)})):
            r = refine_tag_ecc(img, start, bits, config=EccConfig(max_blur_px=4.0), **kw)
            assert r is not None
            out.append(_err(r.corners_px, quad))
            if "exposure_fractions" in kw:
                assert abs(r.exposure_frac - 0.5) <= 0.125
    assert np.mean(given) < 0.6 * np.mean(still), (given, still)
    assert np.mean(fitted) < 0.6 * np.mean(still), (fitted, still)


def test_a_smeared_tag_may_move_by_half_its_smear():
    """A tag smeared by 12 px during the exposure, the start corners 3 px off along the motion
    (where a quad fitted to the blurred edges lands): aligned by the motion template and kept
    (the move limit grows by ``move_per_smear`` x the smear); with the fixed 1.5 px limit the
    same alignment is refused and the caller would keep the worse corners."""
    rng = np.random.default_rng(8)
    bits = tag36h11_bits(11)
    for trial in range(3):
        quad = _quad([90.3, 80.6], 34.0, rng.uniform(0, 2 * np.pi))
        d = np.array([np.cos(trial + 0.3), np.sin(trial + 0.3)])
        img = _moving_tag(11, quad, 12.0 * d, size=(180, 160), seed=trial)
        start = quad + 3.0 * d * np.array([[1], [1], [-1], [-1]]) * rng.uniform(0.8, 1.0, (4, 1))
        cfg = EccConfig(max_blur_px=4.0)
        r = refine_tag_ecc(img, start, bits, config=cfg, motion_px=12.0 * d)
        assert r is not None and r.moved_px > cfg.max_move_px
        # (from so far off the alignment stops short, the template's smear being taken at the
        # start's corners: 0.74-1.0 px; from the true corners 0.04-0.06 px)
        assert _err(r.corners_px, quad) < 0.4 * _err(start, quad), (trial, _err(r.corners_px, quad))
        fixed = replace(cfg, move_per_smear=0.0)
        assert refine_tag_ecc(img, start, bits, config=fixed, motion_px=12.0 * d) is None


@pytest.mark.parametrize("surround,blur", [(0.3, 4.0), (0.6, 4.0)])
def test_inner_template_removes_the_size_bias_of_the_surround(surround, blur):
    """A 0.615-bit quiet zone next to a surround darker than the paper (the background, a
    shaded neighbouring face), moving 4 px: the full template sees the tag too small; aligned on
    the inner edges only (inner_bits), the bias is mostly gone."""
    rng = np.random.default_rng(4)
    bits = tag36h11_bits(11)
    plain, inner = [], []
    for trial in range(3):
        quad = _quad([80.7, 75.2], 20.0, rng.uniform(0, 2 * np.pi))
        motion = blur * np.array([np.cos(2 * trial), np.sin(2 * trial)])
        img = _moving_tag(11, quad, motion, quiet=0.615, surround=surround, seed=trial)
        start = quad + rng.normal(0.0, 0.2, (4, 2))
        kw = {"motion_px": motion} if blur else {}
        r0 = refine_tag_ecc(img, start, bits, config=EccConfig(quiet_bits=0.615, max_blur_px=4.0), **kw)
        r1 = refine_tag_ecc(img, start, bits, config=EccConfig(quiet_bits=0.615, max_blur_px=4.0,
                                                                inner_bits=0.5), **kw)
        assert r0 is not None and r1 is not None
        plain.append(_outward(r0.corners_px, quad))
        inner.append(_outward(r1.corners_px, quad))
    assert abs(np.mean(plain)) > 0.03, plain
    assert abs(np.mean(inner)) < 0.3 * abs(np.mean(plain)), (inner, plain)


def test_detector_fits_the_exposure_and_aligns_moving_tags():
    """A tag moving 16 px per frame, exposed for half the frame interval (8 px of smear): the
    default detector fits the exposure share from the tracked tag and aligns a template smeared
    by the motion; its corners are markedly closer than with a still template (which ECC
    refuses on such blur: pupil's corners)."""
    from helpers import render_tags
    from mocap_gt.tags.refine import motion_kernel

    w, h, v = 480, 300, np.array([16.0, 3.0])
    cam = pinhole_camera(400.0, 400.0, (w - 1) / 2, (h - 1) / 2, (w, h))
    rig = _rig()
    ker = motion_kernel(0.5 * v)
    frames = []
    for k in range(7):
        a = 0.3   # BL, BR, TR, TL of the upright tag (image y down), turned by a
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        quad = np.array([[-36, 36], [36, 36], [36, -36], [-36, -36]], float) @ R.T + [110.0, 130.0] + k * v
        sharp = render_tags((w, h), [(3, quad)], blur=0.0).astype(np.float32)
        img = cv2.GaussianBlur(cv2.filter2D(sharp, -1, ker), (0, 0), 0.6)
        img += np.random.default_rng(k).normal(0.0, 1.0, img.shape).astype(np.float32)
        frames.append((quad, np.clip(img + 0.5, 0, 255).astype(np.uint8)))
    errs = {}
    for name, kw in (("motion", {}), ("still", {"motion_blur": False})):
        det = TagDetector(cam, rig, **kw)
        e = []
        for k, (quad, img) in enumerate(frames):
            d = det.detect(img)
            assert [x.tag_id for x in d] == [3], (name, k)
            if k >= 4:
                e.append(_err(d[0].corners_px, quad))
        errs[name] = float(np.mean(e))
        if name == "motion":
            assert abs(det.fitted_exposure_frac() - 0.5) <= 0.125, det._fracs
    assert errs["motion"] < 0.7 * errs["still"], errs   # measured 0.083 vs 0.137 px


def test_appearance_of_an_earlier_fit_is_reused():
    """Given (blur, margin level) of an earlier result, the fit is skipped: the result carries
    them and the corners are as close as with the fit."""
    rng = np.random.default_rng(4)
    quad = _quad([100.3, 90.6], 40.0, 0.7)
    img = _planar_tag(11, quad, seed=1)
    start = quad + rng.normal(0.0, 0.35, (4, 2))
    a = refine_tag_ecc(img, start, tag36h11_bits(11))
    b = refine_tag_ecc(img, start, tag36h11_bits(11), appearance=(1.2, 0.9))
    assert a is not None and b is not None
    assert (b.blur_px, b.margin_level) == (1.2, 0.9) and a.blur_px != 1.2
    c = refine_tag_ecc(img, start, tag36h11_bits(11), appearance=(a.blur_px, a.margin_level))
    assert _err(c.corners_px, quad) < 0.05 and abs(_err(c.corners_px, quad) - _err(a.corners_px, quad)) < 0.01


# ------------------------------------------------------------------------------ rolling shutter
def test_rolling_displacement_reads_each_point_on_its_own_row():
    from mocap_gt.tags.refine import rolling_displacement
    c = np.array([[100.0, 300.0], [300.0, 300.0], [300.0, 100.0], [100.0, 100.0]])
    v = np.array([[12.0, -30.0]] * 4)              # a tag translating 12 / -30 px per frame
    k = 0.6 / 1079                                  # 20 ms read-out of 1080 rows at 30 fps
    uv = np.array([[150.0, 120.0], [280.0, 290.0], [200.0, 200.0]])
    d = rolling_displacement(uv, c, v, k)
    y_read = uv[:, 1] + d[:, 1]
    # each point is where the tag was when its row was read (time relative to the centre row)
    np.testing.assert_allclose(d, v[:1] * (k * (y_read - 200.0))[:, None], atol=1e-12)
    np.testing.assert_allclose(d[2], 0.0, atol=1e-12)          # the centre row: no shift
    # an affine velocity field (a turning tag) is followed exactly at the corners
    w = 0.05                                         # rad per frame about the tag centre
    vc = w * np.column_stack([-(c[:, 1] - 200.0), c[:, 0] - 200.0])
    dc = rolling_displacement(c, c, vc, k)
    np.testing.assert_allclose(dc, vc * (k * (c[:, 1] + dc[:, 1] - 200.0))[:, None], atol=1e-12)


def _rolling_cube(cam, T0, twist, row_frames, rig, band=3):
    """A cube image read row by row: rows [r, r + band) rendered at the pose Exp(t twist) T0 of
    their time t = (r - centre) x row_frames [frames] (twist per frame), and the true corners
    (each on the row it is read on). Returns (image, truth, corner motion per frame at t=0)."""
    from mocap_gt.core.geometry import se3_exp
    H = cam.height
    pose = lambda t: se3_exp(t * np.asarray(twist, float)) @ T0
    _, truth0 = _render_cube(cam, T0, rig, noise=0.0)
    ys = np.concatenate([truth0[t.id][:, 1] for t in rig.tags if t.id in truth0])
    r0, r1 = max(int(ys.min()) - 40, 0), min(int(ys.max()) + 40, H)
    yc = 0.5 * (r0 + r1)
    img = None
    for r in range(r0, r1, band):
        im, _ = _render_cube(cam, pose((r + 0.5 * (band - 1) - yc) * row_frames), rig, noise=0.0)
        img = im.copy() if img is None else img
        img[r:r + band] = im[r:r + band]
    img = np.clip(img + np.random.default_rng(3).normal(0.0, 1.0, img.shape) + 0.5, 0, 255).astype(np.uint8)
    truth, motion = {}, {}
    for t in rig.tags:
        pc = t.corners_cube()
        uv = truth0[t.id].copy()
        for _ in range(5):          # the row each corner is read on
            uv = np.array([cam.project((pose((y - yc) * row_frames) @ np.r_[p, 1.0])[None, :3])[0][0]
                           for p, y in zip(pc, uv[:, 1])])
        truth[t.id] = uv
        a = cam.project(pc @ pose(-0.01)[:3, :3].T + pose(-0.01)[:3, 3])[0]
        b = cam.project(pc @ pose(0.01)[:3, :3].T + pose(0.01)[:3, 3])[0]
        motion[t.id] = (b - a) / 0.02           # the corners' velocity [px per frame] at t=0
    return img, truth, motion, yc


def test_rolling_view_aligns_a_tag_read_row_by_row():
    """A cube turning fast about the optical axis, read out over 0.9 frame intervals: no single
    homography maps its tags (each row saw another turn); aligned in a view resampled to the
    centre row's time the corners land on their own rows' positions."""
    rig = _rig()
    T0 = invert(look_at([0.38, -0.12, 0.32], [0.0, 0.0, 0.0]))
    twist = np.r_[0.0, 0.0, 0.12, 0.03, 0.0, 0.0]   # per frame: 0.25 rad about the view axis
    k = 0.9 / (WIDE.height - 1)
    img, truth, motion, yc = _rolling_cube(WIDE, T0, twist, k, rig)
    det = TagDetector(WIDE, rig, roi=False, refine="none").detect(img)
    big = max(det, key=lambda d: np.ptp(d.corners_px, axis=0).max())
    assert np.ptp(big.corners_px, axis=0).max() > 90
    bits = tag36h11_bits(big.tag_id)
    cfg = EccConfig(quiet_bits=1.0 / 1.3)
    plain = refine_tag_ecc(img, big.corners_px, bits, camera=WIDE, config=cfg)
    rolled = refine_tag_ecc(img, big.corners_px, bits, camera=WIDE, config=cfg,
                            rolling=(motion[big.tag_id], k))
    assert plain is not None and rolled is not None
    e_plain, e_rolled = _err(plain.corners_px, truth[big.tag_id]), _err(rolled.corners_px, truth[big.tag_id])
    assert e_rolled < 0.5 * e_plain, (e_rolled, e_plain)
    assert e_rolled < 0.08, e_rolled
    # corners_norm stay the undistorted coordinates of corners_px
    xy, _ = WIDE.normalize(rolled.corners_px)
    np.testing.assert_allclose(rolled.corners_norm, xy, atol=1e-9)
