"""Tag tracking by template alignment without a pupil detection (tags/align_track.py): tags are
followed through frames where pupil is skipped and through smears pupil cannot detect, with
accurate corners; a wrong place, another tag or an occluded tag is refused."""
from __future__ import annotations

import cv2
import numpy as np
from helpers import render_tags

from mocap_gt.core.camera import pinhole_camera
from mocap_gt.marker.rig import Rig, cube_tags
from mocap_gt.tags.align_track import AlignConfig, coarse_align, identity_check
from mocap_gt.tags.detect import TagDetector
from mocap_gt.tags.family import tag36h11_bits
from mocap_gt.tags.refine import motion_kernel

W, H = 560, 320
CAM = pinhole_camera(400.0, 400.0, (W - 1) / 2, (H - 1) / 2, (W, H))


def _rig():
    faces = dict(zip(("+x", "-x", "+y", "-y", "+z", "-z"), range(6)))
    return Rig(None, "tag36h11", cube_tags(0.15, faces, 0.13), np.eye(4), cube_edge=0.15)


def _quad(centre, half, angle):
    """BL, BR, TR, TL of an upright tag (image y down) turned by angle [rad] about centre."""
    R = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    return np.array([[-half, half], [half, half], [half, -half], [-half, -half]], float) @ R.T + centre


def _frame(tags, smear=(0.0, 0.0), seed=0):
    """Grey uint8 image of tags [(id, quad (4, 2))] smeared by ``smear`` (2,) [px] during the
    exposure, lens blur 0.6 px, 1 grey level of noise."""
    img = render_tags((W, H), tags, blur=0.0).astype(np.float32)
    ker = motion_kernel(smear)
    if ker is not None:
        img = cv2.filter2D(img, -1, ker, borderType=cv2.BORDER_REPLICATE)
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    img += np.random.default_rng(seed).normal(0.0, 1.0, img.shape).astype(np.float32)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def _err(a, b) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b), axis=1).mean())


def _run(frames, **kw):
    det = TagDetector(CAM, _rig(), **kw)
    out = []
    for quads, img in frames:
        d = {x.tag_id: x.corners_px for x in det.detect(img)}
        out.append((det.stats.mode, {i: _err(d[i], q) for i, q in quads.items() if i in d}))
    return out


def test_tracked_tags_skip_pupil_and_keep_pupils_accuracy():
    """Two well-resolved tags (>= 8 px per bit) moving 14 px per frame with a slight turn (smeared by half of it): with
    align_track most frames skip pupil ("align"), pupil still runs every pupil_every-th
    frame, every tag is found in every frame and the corners are as good as pupil + ECC's."""
    v = np.array([14.0, 4.0])
    frames = []
    for k in range(9):
        quads = {3: _quad(np.array([110.0, 110.0]) + k * v, 42.0, 0.2 + 0.01 * k),
                 4: _quad(np.array([215.0, 140.0]) + k * v, 38.0, 0.25 + 0.01 * k)}
        frames.append((quads, _frame(list(quads.items()), 0.5 * v, seed=k)))
    on = _run(frames, exposure_frac=0.5, align_track=True, pupil_every=4)
    off = _run(frames, exposure_frac=0.5, align_track=False)
    assert all(len(e) == 2 for _, e in on), on
    modes = [m for m, _ in on]
    assert modes[1:4] == ["align"] * 3 and modes[4] != "align" and modes.count("align") >= 6, modes
    e_on = np.mean([x for _, e in on[1:] for x in e.values()])
    e_off = np.mean([x for _, e in off[1:] for x in e.values()])
    assert e_on < 0.15 and e_on < 1.3 * e_off + 0.02, (e_on, e_off)


def test_a_smear_pupil_cannot_detect_is_tracked():
    """A 64 px tag speeding up from 10 to 18 px per frame, exposed for the whole frame: pupil
    loses it at 14 px of smear; the aligned template keeps it there within half a px (by default
    at 14 px of smear, 22 % of the tag; tracked from aligned frames also at 18 px, 28 %)."""
    frames, c = [], np.array([100.0, 150.0])
    for k, s in enumerate((10.0, 10.0, 14.0, 18.0)):
        v = np.array([s, 0.25 * s])
        c = c + v
        quads = {2: _quad(c, 32.0, 0.1)}
        frames.append((quads, _frame(list(quads.items()), v, seed=k)))
    off = _run(frames, exposure_frac=1.0, align_track=False)
    assert not any(e for _, e in off[2:]), off          # pupil misses the smeared frames
    on = _run(frames, exposure_frac=1.0, align_track=True)   # pupil every frame, alignment rescues
    assert 2 in on[2][1] and on[2][1][2] < 0.5, on
    skip = _run(frames, exposure_frac=1.0, align_track=True, pupil_every=3)
    assert all(2 in e and e[2] < 0.5 for _, e in skip[2:]), skip


def test_identity_check_refuses_other_tags_shifts_and_occlusion():
    """At the true corners the tag passes; the same place checked as another id, the corners one
    bit off, the tag half covered, or a place with no tag are refused."""
    q = _quad(np.array([150.0, 150.0]), 36.0, 0.3)
    img = _frame([(5, q)], (6.0, 1.0))
    ids = range(6)
    ok, f = identity_check(img, q, 5, ids, (6.0, 1.0), 0.6, quiet_bits=0.6)
    assert ok, f
    assert not identity_check(img, q, 1, ids, (6.0, 1.0), 0.6, quiet_bits=0.6)[0]
    bit = (q[1] - q[0]) / 8.0
    assert not identity_check(img, q + bit, 5, ids, (6.0, 1.0), 0.6, quiet_bits=0.6)[0]
    occluded = img.copy()
    cv2.fillConvexPoly(occluded, np.round(np.array([q[0], q[1], q.mean(0)])).astype(np.int32), 180)
    cv2.fillConvexPoly(occluded, np.round(np.array([q[1], q[2], q.mean(0)])).astype(np.int32), 180)
    assert not identity_check(occluded, q, 5, ids, (6.0, 1.0), 0.6, quiet_bits=0.6)[0]
    assert not identity_check(img, q + [250.0, 0.0], 5, ids, (6.0, 1.0), 0.6, quiet_bits=0.6)[0]
    # with a permissive correlation threshold the other rules still refuse: the other id by
    # the gap to the best alternative (the true tag's template), the shifted corners by that
    # gap or the better correlation of the template one bit over
    lax = AlignConfig(min_rho=0.3)
    assert not identity_check(img, q, 1, ids, (6.0, 1.0), 0.6, lax, quiet_bits=0.6)[0]
    assert not identity_check(img, q + bit, 5, ids, (6.0, 1.0), 0.6, lax, quiet_bits=0.6)[0]
    assert identity_check(img, q, 5, ids, (6.0, 1.0), 0.6, lax, quiet_bits=0.6)[0]


def test_coarse_search_reaches_beyond_eccs_basin():
    """Predicted 9 px off: the coarse search brings the corners within ~1 px."""
    q = _quad(np.array([150.0, 150.0]), 36.0, 0.3)
    img = _frame([(5, q)])
    out, v = coarse_align(img, q + [9.0, -6.0], tag36h11_bits(5), None, 16.0, AlignConfig(), 0.6)
    assert v > 0.8 and _err(out, q) < 1.2, (v, _err(out, q))


def test_a_tracked_tag_that_is_gone_or_replaced_is_not_reported():
    """Frames 0-2 show tag 3; in frame 3 tag 1 (another rig tag) sits where tag 3 would be, in
    frame 4 a grey card covers it: the detector reports tag 1 (found by pupil) and never tag 3."""
    v = np.array([8.0, 0.0])
    frames = []
    for k in range(5):
        c = np.array([150.0, 150.0]) + k * v
        tags = [(3, _quad(c, 34.0, 0.2))] if k < 3 else [(1, _quad(c, 34.0, 0.2))]
        img = _frame(tags, seed=k)
        if k == 4:
            cv2.rectangle(img, (int(c[0] - 60), int(c[1] - 60)), (int(c[0] + 60), int(c[1] + 60)), 120, -1)
        frames.append(img)
    det = TagDetector(CAM, _rig(), pupil_every=100)
    ids = [sorted(d.tag_id for d in det.detect(img)) for img in frames]
    assert ids[:3] == [[3]] * 3 and ids[3] == [1] and ids[4] == [], ids
