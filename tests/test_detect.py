"""Tag detection: corner convention, undistortion, id/hamming filtering, region-of-interest tracking."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from helpers import render_tags as render
from mocap_gt.core.camera import Camera, pinhole_camera
from mocap_gt.tags.detect import TagDetector
from mocap_gt.marker.rig import Rig, cube_tags

def _rig(ids=(0, 1, 2, 3, 4, 5)):
    faces = dict(zip(("+x", "-x", "+y", "-y", "+z", "-z"), ids))
    return Rig(None, "tag36h11", cube_tags(0.15, faces, 0.13), np.eye(4), cube_edge=0.15)


def square(cx, cy, half, angle_deg=0.0):
    """Corners BL, BR, TR, TL (image y down) of a square tag centred at (cx, cy) [px]."""
    a = np.radians(angle_deg)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    base = np.array([[-half, half], [half, half], [half, -half], [-half, -half]], float)
    return base @ R.T + [cx, cy]


CAM = pinhole_camera(700.0, 700.0, 479.5, 269.5, (960, 540))


def test_corners_in_opencv_convention_and_order():
    truth = square(300.3, 220.7, 40.0, angle_deg=17.0)
    img = render((960, 540), [(3, truth)], blur=0.6, noise=1.0)
    dets = TagDetector(CAM, _rig(), roi=False).detect(img)
    assert [d.tag_id for d in dets] == [3]
    err = np.linalg.norm(dets[0].corners_px - truth, axis=1)
    # the 0.5 px shift of pupil's convention would give ~0.7 px; order BL, BR, TR, TL
    assert err.max() < 0.15, err
    xy_expected = (truth - [479.5, 269.5]) / 700.0
    np.testing.assert_allclose(dets[0].corners_norm, xy_expected, atol=0.15 / 700.0)


def test_corners_undistorted_with_the_camera_model():
    cam = Camera("pinhole-radtan", (700.0, 700.0, 479.5, 269.5), (-0.2, 0.05, 0.0, 0.0), (960, 540))
    truth = square(700.0, 400.0, 35.0)
    img = render((960, 540), [(1, truth)])
    d = TagDetector(cam, _rig(), roi=False).detect(img)[0]
    xy_true, _ = cam.normalize(truth)
    np.testing.assert_allclose(d.corners_norm, xy_true, atol=0.2 / 700.0)
    # and it differs from the pinhole normalisation by far more than that
    assert np.abs(d.corners_norm - (truth - [479.5, 269.5]) / 700.0).max() > 5 / 700.0


def test_unknown_ids_and_hamming_are_rejected():
    img = render((960, 540), [(2, square(200, 200, 40)), (77, square(500, 200, 40)),
                              (4, square(750, 300, 40), (3, 4))])
    ids = [d.tag_id for d in TagDetector(CAM, _rig(), roi=False).detect(img)]
    assert ids == [2]            # 77 is not in the rig, 4 has one corrected bit
    det = TagDetector(CAM, _rig(), roi=False, max_hamming=1).detect(img)
    assert sorted(d.tag_id for d in det) == [2, 4]
    assert {d.tag_id: d.hamming for d in det}[4] == 1


def test_roi_tracking_and_fallback_to_full_frame():
    det = TagDetector(CAM, _rig(), decimate_px=30.0, max_decimate=4.0, upsample_below_px=60.0,
                      align_track=False)   # the pupil search cascade
    a = render((960, 540), [(0, square(300, 250, 46)), (5, square(420, 250, 46))])
    first = det.detect(a)
    assert det.stats.mode == "full" and {d.tag_id for d in first} == {0, 5}
    # small motion: found in the predicted region, decimated 3x for 92 px tags (30 px per step)
    b = render((960, 540), [(0, square(310, 255, 46)), (5, square(430, 255, 46))])
    second = det.detect(b)
    assert det.stats.mode == "roi" and det.stats.decimate == 3.0
    x0, y0, x1, y1 = det.stats.roi
    assert (x1 - x0) * (y1 - y0) < 0.35 * 960 * 540   # cube extent 212 px + 60 % margin
    truth = {0: square(310, 255, 46), 5: square(430, 255, 46)}
    for d in second:
        assert np.abs(d.corners_px - truth[d.tag_id]).max() < 0.2
    # the cube jumps far away: ROI misses it, the full frame finds it
    c = render((960, 540), [(5, square(800, 100, 45))])
    third = det.detect(c)
    assert det.stats.mode == "roi+full" and [d.tag_id for d in third] == [5]
    # nothing at all: the last region (90 px tag: searched decimated 3x) is still searched for
    # keep_lost frames, the full frame on every full_every-th of them
    empty = np.full((540, 960), 200, np.uint8)
    for k in range(det.keep_lost):
        det.detect(empty)
        assert det.stats.mode == ("roi+full" if k % det.full_every == 0 else "roi"), k
    det.detect(empty)
    det.detect(a)
    assert det.stats.mode == "full"


def test_blurred_small_tag_found_by_the_decimated_region_and_velocity_kept():
    """A small tag the upsampled region misses (strong motion blur) is searched again in the
    same region decimated 2x before any full-frame search; after a reacquisition the region
    moves with the tag (velocity from the displacement since it was last seen)."""
    det = TagDetector(CAM, _rig())
    sharp = render((960, 540), [(0, square(300, 250, 22))])
    assert [d.tag_id for d in det.detect(sharp)] == [0] and det.stats.mode == "full"
    moved = render((960, 540), [(0, square(330, 250, 22))])
    assert [d.tag_id for d in det.detect(moved)] == [0] and det.stats.mode == "roi"
    assert np.allclose(det._velocity, [30, 0], atol=0.5)
    # a 9 px motion smear of a 44 px tag: the upsampled search misses it (measured), the
    # decimated one finds it
    blurred = cv2.blur(render((960, 540), [(0, square(360, 250, 22))]), (9, 1))
    found = det.detect(blurred)
    assert det.stats.mode == "roi+dec" and [d.tag_id for d in found] == [0]
    assert np.allclose(det._velocity, [30, 0], atol=3.0)
    # lost for two frames, then found by a full-frame search 3 x 30 px further: the velocity is
    # the displacement per frame, not zero
    empty = np.full((540, 960), 200, np.uint8)
    det.detect(empty)
    det.detect(empty)
    again = det.detect(render((960, 540), [(0, square(450, 250, 22))]))
    assert [d.tag_id for d in again] == [0]
    assert np.allclose(det._velocity, [30, 0], atol=3.0)


def test_small_tags_are_searched_upsampled():
    """Small tags: the ROI is upsampled 2x; corners come back in full-frame OpenCV pixels."""
    det = TagDetector(CAM, _rig(), align_track=False)   # the pupil search
    truth = {1: square(400.3, 300.2, 14.0, 10.0), 3: square(436.8, 300.9, 13.0, 10.0)}
    img = render((960, 540), list(truth.items()), blur=0.7, noise=1.0)
    det.detect(img)
    found = det.detect(img)
    assert det.stats.mode == "roi" and det.stats.decimate == 0.5
    assert {d.tag_id for d in found} == {1, 3}
    for d in found:
        assert np.linalg.norm(d.corners_px - truth[d.tag_id], axis=1).max() < 0.3


def test_bad_image_raises():
    with pytest.raises(ValueError):
        TagDetector(CAM, _rig()).detect(np.zeros((10, 10, 3), np.uint8))


def test_subpix_option_keeps_corners_accurate():
    truth = square(480.2, 270.9, 50.0, angle_deg=-8.0)
    img = render((960, 540), [(4, truth)], blur=0.8, noise=1.5, seed=3)
    d = TagDetector(CAM, _rig(), roi=False, subpix=True).detect(img)[0]
    assert np.linalg.norm(d.corners_px - truth, axis=1).max() < 0.5


def test_detector_is_destroyed_without_crash():
    """pupil's own destructor frees the family before the detector and segfaults after a busy
    4K frame; ours frees in the right order (run in a subprocess: a crash would kill pytest)."""
    import subprocess
    import sys

    code = ("import gc, numpy as np\n"
            "from mocap_gt.tags.detect import pupil_detector\n"
            "img = np.random.default_rng(0).integers(0, 255, (2160, 3840), dtype=np.uint8)\n"
            "d = pupil_detector(families='tag36h11', quad_decimate=2.0)\n"
            "d.detect(img)\n"
            "del d\n"
            "gc.collect()\n"
            "print('done')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "done" in r.stdout, (r.returncode, r.stderr[-500:])


# ------------------------------------------------------------------ contrast-adaptive threshold
REAL = Path(__file__).resolve().parents[2] / "shared" / "realdata"


def test_quad_thresh_params_are_apriltags_and_reach_the_detector():
    """The qtp struct read through ctypes holds apriltag's defaults, and writing its
    min_white_black_diff changes what pupil finds: a tag of contrast 40 is found at 5 and
    missed at 60 (its tiles' grey-level range is below the threshold)."""
    from mocap_gt.tags.detect import pupil_detector, quad_thresh_params

    det = pupil_detector(families="tag36h11")
    q = quad_thresh_params(det)
    assert q is not None and q.min_white_black_diff == 5 and q.min_cluster_pixels == 5
    img = render((320, 240), [(0, square(160, 120, 40))])
    dim = (np.round(100 + (img.astype(float) - 15) * 40 / 230)).astype(np.uint8)  # black 100, white 140
    assert [d.tag_id for d in det.detect(dim)] == [0]
    q.min_white_black_diff = 60
    assert det.detect(dim) == []


def test_tag_contrast_measures_white_minus_black():
    from mocap_gt.tags.detect import tag_contrast

    c = square(200, 150, 40, 20.0)
    img = render((400, 300), [(3, c)])                    # the renderer's black 15, white 245
    assert tag_contrast(img, c, 3) == pytest.approx(230, abs=3)
    assert np.isnan(tag_contrast(img, c + [300, 0], 3))  # cells outside the image


def test_region_threshold_from_contrast_keeps_detections_identical():
    """Tracking with the contrast-derived threshold finds the same tags with bit-identical
    corners as pupil's default on a noisy synthetic sequence, and uses the raised threshold."""
    base = TagDetector(CAM, _rig(), roi_contrast_frac=0.0)
    fast = TagDetector(CAM, _rig())
    thresholds = []
    run = fast._run

    def spy(img, scale, x0=0, y0=0, min_diff=5):
        thresholds.append(min_diff)
        return run(img, scale, x0, y0, min_diff)

    fast._run = spy
    for k in range(12):
        img = render((960, 540), [(0, square(300 + 6 * k, 250, 40, 3 * k)), (5, square(400 + 6 * k, 260, 30))],
                     blur=0.8, noise=4.0, seed=k)
        a, b = base.detect(img), fast.detect(img)
        assert [d.tag_id for d in a] == [d.tag_id for d in b] == [0, 5], k
        for da, db in zip(a, b):
            assert np.array_equal(da.corners_px, db.corners_px)
    assert fast._contrast == pytest.approx(230, abs=25)
    assert max(thresholds) >= 60 and thresholds[0] == fast.first_min_diff   # first full search: the probe


def test_region_search_repeated_at_default_threshold_when_contrast_drops():
    """The tag's contrast falls from 230 to 40 between two frames: the region search at the
    old contrast's threshold misses it and is repeated at pupil's default, which finds it."""
    det = TagDetector(CAM, _rig(), align_track=False)   # the pupil search
    c = square(300, 250, 40)
    det.detect(render((960, 540), [(0, c)]))
    det.detect(render((960, 540), [(0, c)]))
    assert det._roi_threshold() > 40   # (also counts as a region search: fine here)
    img = render((960, 540), [(0, c)]).astype(float)
    dim = np.round(100 + (img - 15) * 40 / 230).astype(np.uint8)
    found = det.detect(dim)
    assert det.stats.mode == "roi" and [d.tag_id for d in found] == [0]


@pytest.mark.parametrize("folder", ["PhotonVision_photonvision/test-resources/testimages/2024",
                                    "AprilRobotics_apriltag/test/data"])
def test_contrast_threshold_on_real_photos(folder):
    """Real photos (FRC 2024 field tags, NASA Swarmathon rovers): around every tag pupil finds
    at its defaults, a region search with the threshold at 0.3 x (and 0.7 x) the tag's measured
    contrast finds the same tag with bit-identical corners."""
    from mocap_gt.tags.detect import pupil_detector, quad_thresh_params, tag_contrast

    d = REAL / folder
    if not d.exists():
        pytest.skip(f"../shared/realdata not found: {d}")
    det = pupil_detector(families="tag36h11", quad_decimate=1.0, refine_edges=1)
    q = quad_thresh_params(det)
    n = 0
    for f in sorted(d.glob("*.jpg")):
        g = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        q.min_white_black_diff = 5
        for t in [t for t in det.detect(g) if t.hamming == 0]:
            c = np.asarray(t.corners) - 0.5
            con = tag_contrast(g, c, t.tag_id)
            if not np.isfinite(con):
                continue
            m = max(0.2 * np.ptp(c, 0).max(), 32)
            x0, y0 = (int(max(0, v)) for v in c.min(0) - m)
            x1, y1 = (int(v) for v in c.max(0) + m)
            roi = np.ascontiguousarray(g[y0:y1, x0:x1])
            q.min_white_black_diff = 5
            ref = [e for e in det.detect(roi) if e.tag_id == t.tag_id and e.hamming == 0]
            if not ref:
                continue
            for frac in (0.3, 0.7):
                q.min_white_black_diff = int(max(5, frac * con))
                got = [e for e in det.detect(roi) if e.tag_id == t.tag_id and e.hamming == 0]
                assert got, (f.name, t.tag_id, frac, con)
                assert np.array_equal(np.asarray(got[0].corners), np.asarray(ref[0].corners)), (f.name, t.tag_id)
            n += 1
    assert n >= 3


def test_lost_cube_in_dimmer_light_is_found_by_a_default_full_search():
    """After the region is given up, full-frame searches use the last contrast's threshold,
    and every full_default_every-th one pupil's default: a tag back at a sixth of its contrast
    is found within full_default_every frames."""
    det = TagDetector(CAM, _rig())
    bright = render((960, 540), [(0, square(300, 250, 40))])
    det.detect(bright)
    det.detect(bright)
    empty = np.full((540, 960), 200, np.uint8)
    for _ in range(det.keep_lost + 1):
        det.detect(empty)
    assert det.predicted_roi(empty.shape) is None and det._contrast > 200
    dim = np.round(100 + (render((960, 540), [(0, square(700, 300, 40))]).astype(float) - 15) * 40 / 230)
    dim = dim.astype(np.uint8)
    found_at = None
    for k in range(det.full_default_every):
        if det.detect(dim):
            found_at = k
            break
    assert found_at is not None and det.stats.mode == "full"


def test_velocity_kept_when_the_cube_shows_another_face():
    """Frame to frame the cube moves 30 px right and turns: tag 0 is replaced by tag 5. The
    centroids of different tags say nothing about the motion, so the last velocity is kept
    (reset to zero, the region stayed behind a fast cube and lost it)."""
    det = TagDetector(CAM, _rig())
    det.detect(render((960, 540), [(0, square(300, 250, 30))]))
    det.detect(render((960, 540), [(0, square(330, 250, 30))]))
    assert np.allclose(det._velocity, [30, 0], atol=0.5)
    found = det.detect(render((960, 540), [(5, square(360, 252, 30))]))
    assert [d.tag_id for d in found] == [5] and det.stats.mode == "roi"
    assert np.allclose(det._velocity, [30, 0], atol=0.5)
    (x0, y0, x1, y1), _ = det.predicted_roi((540, 960))
    assert x1 >= 470   # the region leads the tag by the velocity (at rest it would end at ~422)


def test_first_frame_probe_threshold_falls_back_to_the_default():
    """No tag seen yet: the whole frame decimated by discover_decimate at first_min_diff locates
    the tag, then its region is searched at full resolution (as a tracked region); a tag of
    contrast 12 (below the threshold) is missed by both probes and found by the full-frame
    search at pupil's default. Only before the first detection: a reset keeps it off."""
    calls = []
    det = TagDetector(CAM, _rig())
    run = det._run

    def spy(img, scale, x0=0, y0=0, min_diff=5):
        out = run(img, scale, x0, y0, min_diff)
        calls.append((min_diff, scale, img.shape, len(out)))
        return out

    det._run = spy
    img = render((960, 540), [(2, square(400, 300, 40))]).astype(float)
    dim = np.round(120 + (img - 15) * 12 / 230).astype(np.uint8)
    assert [d.tag_id for d in det.detect(dim)] == [2]
    f, full = det.first_min_diff, 1.0 / det.full_decimate
    assert [(c[0], c[1], c[3]) for c in calls] == [(f, 1.0 / det.discover_decimate, 0), (f, full, 0), (5, full, 1)]
    calls.clear()
    det = TagDetector(CAM, _rig())
    run = det._run
    det._run = spy
    assert [d.tag_id for d in det.detect(img.astype(np.uint8))] == [2]
    (d0, s0, sh0, n0), (d1, s1, sh1, n1) = calls
    assert (d0, s0, sh0, n0) == (f, 1.0 / det.discover_decimate, (540, 960), 1)
    assert d1 == f and s1 == 1.0 and n1 == 1                     # an 80 px tag: the region at full resolution
    assert sh1[0] < 200 and sh1[1] < 200                         # the region, not the frame
    det.reset()
    det._contrast = None
    calls.clear()
    assert [d.tag_id for d in det.detect(img.astype(np.uint8))] == [2]
    assert [(c[0], c[1]) for c in calls] == [(f, full)]          # seen before: no probe


def test_first_probe_without_contrast_threshold_and_ecc_iterations_reach_the_refinement():
    """With the contrast threshold off (first_min_diff 5) the first frame is still probed,
    and ``ecc_max_iter`` reaches every tag's EccConfig."""
    det = TagDetector(CAM, _rig(), roi_contrast_frac=0.0, ecc_max_iter=3)
    assert {c.max_iter for c in det._ecc_config.values()} == {3}
    scales = []
    run = det._run
    det._run = lambda img, scale, x0=0, y0=0, min_diff=5: scales.append((scale, min_diff)) or run(
        img, scale, x0, y0, min_diff)
    img = render((960, 540), [(2, square(400, 300, 40))])
    assert [d.tag_id for d in det.detect(img)] == [2]
    assert scales == [(1.0 / det.discover_decimate, 5), (1.0, 5)]


def test_tag_motion_extrapolated_and_exposure_from_the_tag_fits():
    """The template's motion: the tag centre's displacement since the last frame plus half its
    change (the backward difference is the motion half a frame earlier) times the exposure
    share -- given, or the median of the tags' fits once there are enough (fewer: tags fast
    enough to tell it are fitted, slower ones get a still template)."""
    c0 = square(300, 250, 60)
    det = TagDetector(CAM, _rig(), exposure_frac=0.5)
    det._last, det._prev_v = {0: c0}, {0: np.array([10.0, 0.0])}
    m, fr = det._tag_motion(0, c0 + [20.0, 0.0])
    np.testing.assert_allclose(m, [12.5, 0.0])          # (20 + (20 - 10) / 2) x 0.5
    assert fr is None
    det = TagDetector(CAM, _rig(), exposure_frac=0.5, motion_accel=False)
    det._last, det._prev_v = {0: c0}, {0: np.array([10.0, 0.0])}
    np.testing.assert_allclose(det._tag_motion(0, c0 + [20.0, 0.0])[0], [10.0, 0.0])
    det = TagDetector(CAM, _rig())                       # exposure unknown: fitted
    det._last = {0: c0}
    m, fr = det._tag_motion(0, c0 + [20.0, 0.0])
    assert fr is not None and np.allclose(m, [20.0, 0.0])   # fast: fitted over the candidates
    assert det._tag_motion(0, c0 + [3.0, 0.0]) == (None, None)   # slow, nothing fitted yet
    det._fracs = [0.0, 0.25, 0.5, 0.25]
    assert det.fitted_exposure_frac() == 0.25
    m, fr = det._tag_motion(0, c0 + [4.0, 0.0])
    assert fr is None and np.allclose(m, [1.0, 0.0])       # slow: the fits' median
    assert TagDetector(CAM, _rig(), motion_blur=False)._tag_motion(0, c0) == (None, None)


def test_ecc_template_resolution_reaches_the_refinement():
    det = TagDetector(CAM, _rig(), ecc_max_px_per_bit=12)
    assert {c.max_px_per_bit for c in det._ecc_config.values()} == {12}
