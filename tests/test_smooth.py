"""RTS smoothing on SE(3): better than the raw track, no invented poses, outliers and flips removed."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.spatial.transform import Rotation

from mocap_gt.core import geometry as geo
from mocap_gt.marker.fusion import PoseTracker
from mocap_gt.core.camera import pinhole_camera
from mocap_gt.marker.rig import Rig, board_tags
from mocap_gt.marker.smooth import smooth_track

from helpers import CAM_4K as CAM, detections, errors, make_rig, trajectory


def _track(dist, n=150, sigma=0.3, seed=0, drop=()):
    rig = make_rig()
    rng = np.random.default_rng(seed)
    truth = trajectory(n, dist, seed=seed)
    tr = PoseTracker(CAM, rig)
    ests = []
    for k, (t, T) in enumerate(truth):
        dets = [] if k in drop else detections(rig, T, sigma, rng)
        ests.append(tr.update(k, t, dets))
    return truth, ests


def test_smoothing_improves_accuracy():
    for dist in (1.5, 4.0):
        truth, ests = _track(dist)
        sm = smooth_track(ests)
        dt0, dr0 = errors(ests, truth)
        dt1, dr1 = errors(sm, truth)
        assert np.median(dt1) < 0.85 * np.median(dt0), dist
        assert np.median(dr1) < 0.9 * np.median(dr0), dist
        assert dr1.max() < 5.0
        assert len(dt1) >= len(dt0)     # the smoother may label uncertain frames, never fewer here
        assert all(e.smoothed for e in sm if e.T_cam_cube is not None)


def test_frames_without_tags_stay_unlabelled():
    truth, ests = _track(2.0, n=90, drop=set(range(40, 46)))
    sm = smooth_track(ests)
    for k in range(40, 46):
        assert sm[k].T_cam_object is None and sm[k].gate == "no-tags"
    assert sm[39].T_cam_object is not None and sm[46].T_cam_object is not None
    # T_cam_object follows T_cam_cube with the rig's mount
    np.testing.assert_allclose(sm[50].T_cam_object, sm[50].T_cam_cube @ geo.invert(make_rig().T_object_cube),
                               atol=1e-12)


def test_outlier_is_rejected():
    truth, ests = _track(2.0, n=90)
    e = ests[45]
    bad = e.T_cam_cube.copy()
    bad[:3, 3] += [0.05, 0.0, 0.0]          # 5 cm off, far outside its covariance
    bad_obj = bad @ geo.invert(make_rig().T_object_cube)
    ests[45] = replace(e, T_cam_cube=bad, T_cam_object=bad_obj, hypotheses=())
    sm = smooth_track(ests)
    assert sm[45].gate == "outlier" and sm[45].T_cam_object is None
    dt, dr = errors(sm, truth)
    assert dt.max() < 0.01


def test_single_face_flips_resolved_along_the_track():
    """A long single-face stretch between two-face frames: per frame the two minima fit about
    equally; along the track the smoother keeps the continuous branch."""
    rig = make_rig()
    rng = np.random.default_rng(3)
    base = Rotation.from_euler("x", 180, degrees=True)
    truth, ests = [], []
    tr = PoseTracker(CAM, rig)
    for k in range(120):
        t = k / 30.0
        tilt = 35.0 * np.cos(2 * np.pi * t / 4.0)     # swings: two faces -> one face -> two faces
        R = base * Rotation.from_euler("y", tilt, degrees=True) * Rotation.from_euler("x", 5, degrees=True)
        T = geo.make_T(R.as_matrix(), [0.05 * np.sin(t), 0.0, 3.5])
        truth.append((t, T))
        ests.append(tr.update(k, t, detections(rig, T, 0.3, rng, min_cos=0.45)))
    single = [e for e in ests if len(e.tags_used) == 1]
    assert len(single) > 20
    raw_labelled = sum(e.T_cam_cube is not None for e in ests)
    sm = smooth_track(ests)
    dt, dr = errors(sm, truth)
    assert dr.max() < 5.0
    labelled = sum(e.T_cam_cube is not None for e in sm)
    # the tracker alone leaves the ambiguous/uncertain single-face frames out; the smoother labels them
    assert labelled > 0.9 * len(sm) and labelled > raw_labelled + 30


def test_track_without_a_decisive_frame_stays_ambiguous():
    """Only near-frontal single-face frames: the two minima fit equally in every frame and no
    frame decides; the smoother must not pick a branch by luck."""
    rig = make_rig()
    rng = np.random.default_rng(11)
    base = Rotation.from_euler("x", 180, degrees=True)
    tr = PoseTracker(CAM, rig)
    ests = []
    for k in range(30):
        R = base * Rotation.from_euler("y", 6.0 + 0.1 * k, degrees=True)
        T = geo.make_T(R.as_matrix(), [0.0, 0.0, 2.5])
        ests.append(tr.update(k, k / 30.0, detections(rig, T, 0.3, rng)))
    assert all(e.tags_used == (4,) and e.gate == "ambiguous" and len(e.hypotheses) >= 2 for e in ests)
    sm = smooth_track(ests)
    assert all(e.T_cam_object is None and e.gate == "ambiguous" for e in sm)
    # one decisive frame (a second face) anchors the track: then the frames are labelled
    T = geo.make_T((base * Rotation.from_euler("y", 40.0, degrees=True)).as_matrix(), [0.0, 0.0, 2.5])
    anchor = PoseTracker(CAM, rig).update(30, 1.0, detections(rig, T, 0.3, rng, min_cos=0.3))
    assert anchor.T_cam_cube is not None and len(anchor.tags_used) == 2
    sm = smooth_track(ests + [anchor])
    assert sum(e.T_cam_object is not None for e in sm) > 25


def test_line_of_sight_frame_removes_camera_shake():
    """A still cube far away (one ~40 px face) seen by a panning, shaking camera: the object
    rotates quickly in the camera frame, but with the line of sight; smoothing in the
    line-of-sight frame is more accurate than in the camera frame."""
    from mocap_gt.marker.smooth import _los_frames, _to_frames

    rig = make_rig()
    rng = np.random.default_rng(5)
    R_obj = Rotation.from_euler("x", 180, degrees=True) * Rotation.from_euler("y", 35, degrees=True)
    T_world_cube = geo.make_T(R_obj.as_matrix(), [0.0, 0.0, 5.5])
    truth, ests = [], []
    tr = PoseTracker(CAM, rig)
    for k in range(90):
        t = k / 30.0
        shake = np.radians(0.3) * np.array([np.sin(2 * np.pi * 3.1 * t), np.sin(2 * np.pi * 4.3 * t + 1), 0.0])
        pan = np.array([0.0, 0.15 * np.sin(2 * np.pi * 0.3 * t), 0.0])
        T_cam_world = geo.make_T(Rotation.from_rotvec(shake + pan).as_matrix(), [0.0, 0.0, 0.0])
        T = T_cam_world @ T_world_cube
        truth.append((t, T))
        ests.append(tr.update(k, t, detections(rig, T, 0.3, rng, only={4})))   # one ~42 px face
    # the branch is known here (as after the track's choice): keep the minimum nearest the truth,
    # so that only the rotation fusion is compared
    assert all(len(e.tags_used) == 1 and e.hypotheses for e in ests)
    ests = [replace(e, hypotheses=(min(e.hypotheses, key=lambda h: geo.pose_error(h.T_cam_cube, T)[1]),))
            for e, (_, T) in zip(ests, truth)]
    los = smooth_track(ests)
    cam = smooth_track(ests, q_tilt=None)
    _, dr_los = errors(los, truth)
    _, dr_cam = errors(cam, truth)
    assert len(dr_los) >= 0.95 * len(truth) and len(dr_cam) >= 0.9 * len(truth)
    assert dr_los.max() < 5.0
    assert np.median(dr_los) < 0.8 * np.median(dr_cam), (np.median(dr_los), np.median(dr_cam))
    # the change of frame is exact: there and back
    p = np.array([[0.3, -0.2, 5.0], [0.0, 0.0, 2.0]])
    A = _los_frames(p)
    np.testing.assert_allclose(A[:, :, 2], p / np.linalg.norm(p, axis=1, keepdims=True), atol=1e-12)
    C = np.diag([1e-4, 4e-4, 9e-4, 1e-6, 1e-6, 4e-6])[None].repeat(2, 0)
    R = np.array([Rotation.random(random_state=i).as_matrix() for i in range(2)])
    R2, C2 = _to_frames(A, R, C)
    np.testing.assert_allclose(np.einsum("nij,njk->nik", A, R2), R, atol=1e-12)
    np.testing.assert_allclose(np.linalg.eigvalsh(C2[0][:3, :3]), [1e-4, 4e-4, 9e-4], rtol=1e-9)


# -- hand jerks: real motion the constant-velocity model did not expect ------------------------

BOARD_CAM = pinhole_camera(600.0, 600.0, 319.5, 239.5, (640, 480))


def _board():
    """The issue's flat board: 4 x 3 tags of 0.0955 m at 0.12 m pitch."""
    return Rig(None, "tag36h11", board_tags(3, 4, 0.0955, 0.12), np.eye(4))


def _jerk_truth(speed, rot_rad=0.0, n=99, start=60, frames=3):
    """A board ~1 m away drifting slowly; at ``start`` the hand jerks: ``frames`` frames of
    ``speed`` [m/frame] sideways (and a turn of rot_rad [rad] in all), then the slow drift
    again (the displacement stays)."""
    R0 = Rotation.from_euler("x", 180, degrees=True) * Rotation.from_euler("xy", [15, -10], degrees=True)
    out = []
    for k in range(n):
        t = k / 30.0
        s = np.clip((k - start) / frames, 0.0, 1.0)
        p = np.array([0.1 * np.sin(t), 0.05 * np.cos(1.3 * t), 1.0 + 0.1 * np.sin(0.7 * t)])
        p = p + s * frames * speed * np.array([0.958, 0.287, 0.0])
        R = Rotation.from_rotvec([0.0, s * rot_rad, 0.0]) * Rotation.from_rotvec(
            [0.05 * np.sin(t), 0.2 * np.sin(0.5 * t), 0.02 * t]) * R0
        out.append((t, geo.make_T(R.as_matrix(), p)))
    return out


def _board_track(truth, seed=1, wrong_decode=(), flip=()):
    """Tracker output on the board; at ``wrong_decode`` frames only tag 5 is seen and read as
    6 (the pose jumps by one pitch), at ``flip`` frames only tag 5 is seen and the tracker's
    pose is its mirrored planar minimum with no alternative kept."""
    rig = _board()
    rng = np.random.default_rng(seed)
    tr = PoseTracker(BOARD_CAM, rig)
    ests = []
    for k, (t, T) in enumerate(truth):
        if k in wrong_decode:
            dets = [replace(d, tag_id=6) for d in detections(rig, T, 0.3, rng, cam=BOARD_CAM, only={5})]
        else:
            dets = detections(rig, T, 0.3, rng, cam=BOARD_CAM)
        ests.append(tr.update(k, t, dets))
    for k in flip:
        t, T = truth[k]
        e = PoseTracker(BOARD_CAM, rig).update(k, t, detections(rig, T, 0.3, rng, cam=BOARD_CAM, only={5}))
        h = max(e.hypotheses, key=lambda h: geo.pose_error(h.T_cam_cube, T)[1])
        assert np.degrees(geo.pose_error(h.T_cam_cube, T)[1]) > 20.0   # a real flip
        ests[k] = replace(e, T_cam_cube=h.T_cam_cube, T_cam_object=h.T_cam_cube, cov=h.cov,
                          hypotheses=(), gate="ok")
    return ests


def test_hand_jerks_are_not_outliers():
    """30-60 mm/frame jerks (with turns of up to 9 deg) of a well-fitted board: every frame
    stays labelled; the fixed model (no maneuver test) rejected real frames there."""
    for speed, rot in ((0.032, 0.0), (0.045, np.radians(6.0)), (0.06, np.radians(-9.0))):
        truth = _jerk_truth(speed, rot)
        ests = _board_track(truth)
        assert all(e.gate == "ok" for e in ests)
        sm = smooth_track(ests)
        assert [e.frame for e in sm if e.gate != "ok"] == [], (speed, rot)
        dt, dr = errors(sm, truth)
        assert dt.max() < 0.01 and dr.max() < 1.0
        fixed = smooth_track(ests, maneuver_rounds=0)
        assert any(e.gate == "outlier" for e in fixed), (speed, rot)


def test_wrong_decodes_and_flips_are_still_rejected_beside_jerks():
    truth = _jerk_truth(0.045, np.radians(6.0))
    bad = {30: "decode", 45: "flip", 75: "decode", 94: "flip"}
    ests = _board_track(truth, wrong_decode=[k for k, v in bad.items() if v == "decode"],
                        flip=[k for k, v in bad.items() if v == "flip"])
    sm = smooth_track(ests)
    assert sorted(e.frame for e in sm if e.gate != "ok") == sorted(bad)
    assert all(sm[k].gate == "outlier" for k in bad)
    dt, dr = errors(sm, truth)
    assert dt.max() < 0.01 and dr.max() < 1.0
