"""Pose fusion on projected cube corners with noise (exact ground truth)."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from helpers import CAM_4K as CAM, T_OBJECT_CUBE, detections, errors, make_rig, trajectory
from mocap_gt.core import geometry as geo
from mocap_gt.tags.detect import TagDetection
from mocap_gt.core.pnp import joint_pnp, planar_pnp
from mocap_gt.marker.fusion import PoseTracker
from mocap_gt.marker.passes import resolve_backward

def test_joint_pnp_exact_without_noise():
    rig = make_rig()
    rng = np.random.default_rng(0)
    T = geo.make_T(Rotation.from_euler("xyz", [30, -40, 10], degrees=True).as_matrix(), [0.2, -0.1, 2.0])
    dets = detections(rig, T, 0.0, rng)
    assert len(dets) >= 2
    obj = np.vstack([rig.tag(d.tag_id).corners_cube() for d in dets])
    norm = np.vstack([d.corners_norm for d in dets])
    T_est, rss = joint_pnp(obj, norm)
    dt, dr = geo.pose_error(T_est, T)
    assert dt < 1e-9 and dr < 1e-9 and rss < 1e-18


def test_planar_pnp_returns_both_solutions():
    rig = make_rig()
    tag = rig.tag(4)
    T_cam_tag = geo.make_T(Rotation.from_euler("x", 160, degrees=True).as_matrix(), [0.0, 0.0, 3.0])
    uv, _ = CAM.project(geo.transform_points(T_cam_tag, tag.corners_tag()))
    xy, _ = CAM.normalize(uv + np.random.default_rng(1).normal(0, 0.3, uv.shape))
    sols = planar_pnp(tag.corners_tag(), xy)
    assert len(sols) == 2
    errs = [np.degrees(geo.pose_error(T, T_cam_tag)[1]) for T, _ in sols]
    assert min(errs) < 3.0 and max(errs) > 5.0   # one is right, the other the mirrored minimum


def test_object_pose_is_composed_with_the_mount():
    rig = make_rig()
    T = geo.make_T(Rotation.from_euler("xyz", [20, 35, 5], degrees=True).as_matrix(), [0.0, 0.0, 1.2])
    est = PoseTracker(CAM, rig).update(0, 0.0, detections(rig, T, 0.0, np.random.default_rng(0)))
    assert est.gate == "ok"
    np.testing.assert_allclose(est.T_cam_object, T @ geo.invert(T_OBJECT_CUBE), atol=1e-9)
    assert est.reproj_rms_px < 1e-6 and est.cov.shape == (6, 6)


def test_joint_accuracy_and_no_flips_1_to_6_m():
    rig = make_rig()
    for dist, t_tol, r_tol in ((1.5, 2e-3, 0.2), (3.0, 0.005 * 3.0, 0.35), (6.0, 0.005 * 6.0, 0.6)):
        rng = np.random.default_rng(1)
        truth = trajectory(150, dist)
        tr = PoseTracker(CAM, rig)
        ests = [tr.update(k, t, detections(rig, T, 0.3, rng)) for k, (t, T) in enumerate(truth)]
        dt, dr = errors(ests, truth)
        assert np.median(dt) < t_tol and np.median(dr) < r_tol, (dist, np.median(dt), np.median(dr))
        assert dr.max() < 5.0, (dist, dr.max())     # no labelled flip
        assert len(dt) > 0.8 * len(truth)


def test_average_method_labels_and_is_less_accurate_than_joint():
    rig = make_rig()
    res = {}
    for method in ("joint", "average"):
        rng = np.random.default_rng(2)
        truth = trajectory(120, 2.0, seed=3)
        tr = PoseTracker(CAM, rig, method=method)
        ests = [tr.update(k, t, detections(rig, T, 0.3, rng)) for k, (t, T) in enumerate(truth)]
        dt, dr = errors(ests, truth)
        assert len(dt) > 0.7 * len(truth)
        res[method] = (np.median(dt), np.median(dr))
    assert res["average"][0] < 0.02 and res["average"][1] < 1.0
    assert res["joint"][0] < res["average"][0]


def test_single_face_without_history_is_ambiguous_and_unlabelled():
    rig = make_rig()
    # one face, nearly fronto-parallel: the two IPPE minima fit equally well
    T = geo.make_T(Rotation.from_euler("x", 180, degrees=True).as_matrix(), [0.0, 0.0, 2.5])
    T = T @ geo.make_T(Rotation.from_euler("y", 8, degrees=True).as_matrix(), [0, 0, 0])
    rng = np.random.default_rng(4)
    est = PoseTracker(CAM, rig).update(0, 0.0, detections(rig, T, 0.3, rng))
    assert est.tags_used == (4,)
    assert est.gate == "ambiguous" and est.ambiguous and est.T_cam_object is None
    assert len(est.hypotheses) >= 2
    err = sorted(np.degrees(geo.pose_error(h.T_cam_cube, T)[1]) for h in est.hypotheses)
    assert err[0] < 5.0 and err[1] > 10.0   # the truth is among them, next to its mirror


def test_single_face_resolved_by_motion_never_by_luck():
    rig = make_rig()
    wrong = 0
    for seed in range(20):
        rng = np.random.default_rng(seed)
        tr = PoseTracker(CAM, rig)
        # a few frames with two faces, then one face only (the +z tag, near frontal)
        base = Rotation.from_euler("x", 180, degrees=True)
        for k in range(12):
            tilt = 40.0 - 3.0 * k   # degrees: the second face turns away
            R = base * Rotation.from_euler("y", tilt, degrees=True)
            T = geo.make_T(R.as_matrix(), [0.0, 0.0, 2.0])
            est = tr.update(k, k / 30.0, detections(rig, T, 0.3, rng, min_cos=0.5))
            if est.T_cam_cube is not None:
                wrong += np.degrees(geo.pose_error(est.T_cam_cube, T)[1]) > 5.0
    assert wrong == 0


def test_leave_one_out_drops_a_bad_tag():
    rig = make_rig()
    T = geo.make_T(Rotation.from_euler("xyz", [25, -35, 40], degrees=True).as_matrix(), [0.1, 0.0, 1.5])
    dets = detections(rig, T, 0.2, np.random.default_rng(5))
    assert len(dets) == 3
    bad = dets[1]
    dets[1] = TagDetection(bad.tag_id, bad.corners_px + 15.0, bad.corners_norm + 15.0 / 1800.0, 0, 60.0)
    est = PoseTracker(CAM, rig).update(0, 0.0, dets)
    assert est.gate == "ok" and bad.tag_id not in est.tags_used and len(est.tags_used) == 2
    assert geo.pose_error(est.T_cam_cube, T)[0] < 3e-3


def test_unknown_and_duplicate_ids_are_ignored():
    rig = make_rig()
    T = geo.make_T(Rotation.from_euler("xyz", [25, -35, 40], degrees=True).as_matrix(), [0.1, 0.0, 1.5])
    dets = detections(rig, T, 0.0, np.random.default_rng(6))
    extra = TagDetection(99, dets[0].corners_px, dets[0].corners_norm, 0, 60.0)
    est = PoseTracker(CAM, rig).update(0, 0.0, dets + [extra])
    assert 99 not in est.tags_used and est.gate == "ok"
    none = PoseTracker(CAM, rig).update(1, 0.0, [extra])
    assert none.gate == "no-tags" and none.T_cam_object is None


def test_jump_is_gated():
    rig = make_rig()
    tr = PoseTracker(CAM, rig)
    rng = np.random.default_rng(7)
    T = geo.make_T(Rotation.from_euler("xyz", [25, -35, 40], degrees=True).as_matrix(), [0.1, 0.0, 1.5])
    for k in range(3):
        assert tr.update(k, k / 30.0, detections(rig, T, 0.2, rng)).gate == "ok"
    T2 = T.copy()
    T2[:3, 3] += [1.0, 0.0, 0.0]    # 1 m in 1/30 s
    est = tr.update(3, 3 / 30.0, detections(rig, T2, 0.2, rng))
    assert est.gate == "jump" and est.T_cam_object is None


def test_resolve_backward_labels_the_start_of_a_track():
    rig = make_rig()
    rng = np.random.default_rng(8)
    base = Rotation.from_euler("x", 180, degrees=True)
    truth, ests = [], []
    tr = PoseTracker(CAM, rig, max_rot_std=np.radians(5.0))
    for k in range(10):
        tilt = 2.0 + 4.0 * k   # starts near-frontal single face, a second face turns in
        T = geo.make_T((base * Rotation.from_euler("y", tilt, degrees=True)).as_matrix(), [0, 0, 3.0])
        truth.append((k / 30.0, T))
        ests.append(tr.update(k, k / 30.0, detections(rig, T, 0.3, rng, min_cos=0.3)))
    amb = [k for k, e in enumerate(ests) if e.gate == "ambiguous"]
    assert 0 in amb and len(amb) >= 3
    out = resolve_backward(ests, max_rot_std=np.radians(5.0))
    resolved = [k for k in amb if out[k].T_cam_object is not None]
    assert len(resolved) >= 3          # walking back from the first decisive frame
    dt, dr = errors(out, truth)
    assert dr.max() < 5.0
    # with the default limit (1 deg) such poorly determined frames stay unlabelled by the
    # backward walk alone ...
    assert all(resolve_backward(ests, from_track=False)[k].T_cam_object is None for k in amb)
    # ... and are labelled from the smoothed track by default (flagged smoothed and ambiguous)
    out = resolve_backward(ests)
    assert all(out[k].T_cam_object is not None and out[k].smoothed and out[k].ambiguous for k in amb)
    assert errors(out, truth)[1].max() < 5.0


def _far_swing(n=120, dist=5.5, seed=3):
    """A cube at ~dist m (tags ~42 px at 5.5 m) swinging between two faces and one face."""
    rig = make_rig()
    rng = np.random.default_rng(seed)
    base = Rotation.from_euler("x", 180, degrees=True)
    truth, ests = [], []
    tr = PoseTracker(CAM, rig)
    for k in range(n):
        t = k / 30.0
        tilt = 35.0 * np.cos(2 * np.pi * t / 4.0)
        R = base * Rotation.from_euler("y", tilt, degrees=True) * Rotation.from_euler("x", 5, degrees=True)
        T = geo.make_T(R.as_matrix(), [0.05 * np.sin(t), 0.0, dist])
        truth.append((t, T))
        ests.append(tr.update(k, t, detections(rig, T, 0.3, rng, min_cos=0.45)))
    return truth, ests


def test_far_single_face_labelled_from_the_track_without_flips():
    truth, ests = _far_swing()
    uncertain = [k for k, e in enumerate(ests) if e.gate in ("uncertain", "ambiguous")]
    assert len(uncertain) > 20 and all(ests[k].T_cam_object is None for k in uncertain)
    assert all(ests[k].hypotheses for k in uncertain)
    kept = resolve_backward(ests, from_track=False)
    assert sum(e.T_cam_object is not None for e in kept) < 0.9 * len(kept)
    out = resolve_backward(ests)
    assert sum(e.T_cam_object is not None for e in out) >= 0.99 * len(out)
    dt, dr = errors(out, truth)
    assert dr.max() < 5.0 and np.median(dt) < 0.005 * 5.5
    for k, e in enumerate(out):
        if k in uncertain:
            assert e.smoothed and e.gate == "ok"
        else:   # frames labelled by their own fit are not touched
            assert e is ests[k] or (e.T_cam_cube is not None and not e.smoothed)
            if ests[k].T_cam_cube is not None:
                np.testing.assert_array_equal(e.T_cam_cube, ests[k].T_cam_cube)


def test_every_gate_in_use_is_documented():
    from mocap_gt.marker.track import GATE_REASONS, GATES
    from mocap_gt.marker.smooth import smooth_track

    truth, ests = _far_swing(n=60)
    seen = {e.gate for e in ests} | {e.gate for e in resolve_backward(ests)}
    seen |= {e.gate for e in smooth_track(ests)}
    seen |= {PoseTracker(CAM, make_rig()).update(0, 0.0, []).gate}
    assert "uncertain" in seen and "no-tags" in seen
    assert seen <= set(GATES) and set(GATES) == set(GATE_REASONS)
    assert {"ok", "no-tags", "ambiguous", "reproj", "jump", "uncertain", "outlier"} <= set(GATES)
    assert all(len(v) > 20 for v in GATE_REASONS.values())


def test_pose_covariance_jacobian_matches_finite_differences():
    """The analytic Jacobian in pose_covariance equals central differences of the residuals in
    the (dtheta, dt) left perturbation."""
    from mocap_gt.core import geometry as geo
    from mocap_gt.core.pnp import perturb as _perturb, pose_covariance, residuals as _residuals

    rng = np.random.default_rng(7)
    for _ in range(5):
        obj = rng.uniform(-0.08, 0.08, (12, 3))
        T = geo.T_from_rvec(rng.normal(size=3) * 0.5, [*rng.uniform(-1, 1, 2), rng.uniform(1, 6)])
        p = geo.transform_points(T, obj)
        norm = p[:, :2] / p[:, 2:] + rng.normal(size=(12, 2)) * 1e-4
        J = np.empty((24, 6))
        for i in range(6):
            d = np.zeros(6)
            d[i] = 1e-6
            J[:, i] = (_residuals(_perturb(T, d), obj, norm) - _residuals(_perturb(T, -d), obj, norm)) / 2e-6
        ref = 1e-6 * np.linalg.inv(J.T @ J)
        cov = pose_covariance(T, obj, norm, 1e-6)
        assert np.allclose(cov, ref, rtol=1e-5, atol=1e-6 * np.abs(ref).max())


def test_multi_face_shortcut_gives_the_full_search_poses():
    """With two or more faces and a prediction that agrees with SQPnP, the planar flips are not
    searched: the same frames are labelled with the same poses as with the full candidate
    search, on a noisy 1-6 m trajectory: within 1e-4 m / 1e-3 deg (LM stopping; the pose
    errors themselves are 0.3-10 mm / 0.01-0.2 deg here; a flip is degrees)."""
    rig = make_rig()
    for dist in (1.5, 4.0, 6.0):
        truth = trajectory(60, dist, seed=int(dist * 10))
        rng_a, rng_b = np.random.default_rng(5), np.random.default_rng(5)
        full = PoseTracker(CAM, rig, multi_face_shortcut=False)
        fast = PoseTracker(CAM, rig)
        shortcuts = 0
        cands = fast._candidates

        def spy(obs, T_pred):
            nonlocal shortcuts
            out = cands(obs, T_pred)
            shortcuts += len(fast._faces(obs)) >= 2 and len(out) == 1 and T_pred is not None
            return out

        fast._candidates = spy
        for k, (t, T) in enumerate(truth):
            a = full.update(k, t, detections(rig, T, 0.3, rng_a))
            b = fast.update(k, t, detections(rig, T, 0.3, rng_b))
            assert (a.T_cam_cube is None) == (b.T_cam_cube is None), (dist, k)
            if a.T_cam_cube is not None:
                dt, dr = geo.pose_error(a.T_cam_cube, b.T_cam_cube)
                assert dt < 1e-4 and np.degrees(dr) < 1e-3, (dist, k, dt, np.degrees(dr))
        assert shortcuts > 20, dist


def _view_cos(T_cam_cube, tag):
    T = T_cam_cube @ tag.T_cube_tag
    return abs(float(T[:3, 2] @ T[:3, 3] / np.linalg.norm(T[:3, 3])))


def _biased(dets, rig, T_cam_cube, ids, shift_px):
    """dets with the corners of tags ``ids`` moved outward from their centre by shift_px (the
    size bias of a grazing tag's corners), renormalised."""
    out = []
    for d in dets:
        if d.tag_id in ids:
            uv, _ = CAM.project(geo.transform_points(T_cam_cube, rig.tag(d.tag_id).corners_cube()))
            out_dir = (uv - uv.mean(0)) / np.linalg.norm(uv - uv.mean(0), axis=1, keepdims=True)
            xy, _ = CAM.normalize(uv + shift_px * out_dir)
            d = TagDetection(d.tag_id, uv + shift_px * out_dir, xy, 0, 50.0)
        out.append(d)
    return out


def test_grazing_tags_leave_the_final_fit():
    """A frontal face and one seen at ~80 deg whose corners are biased (as measured on blurred
    renders): the pose from the frontal tag alone is closer; the grazing tag still took part in
    choosing the minimum, and is left in when the frontal tag alone cannot fix the rotation."""
    rig = make_rig()
    T = geo.make_T(Rotation.from_euler("x", 180 + 10, degrees=True).as_matrix(), [0.05, 0.02, 1.5])
    rng = np.random.default_rng(3)
    dets = detections(rig, T, 0.05, rng, min_cos=0.05)
    cos = {d.tag_id: _view_cos(T, rig.tag(d.tag_id)) for d in dets}
    grazing = [i for i, c in cos.items() if c < 0.3]
    frontal = [i for i, c in cos.items() if c >= 0.3]
    assert grazing and frontal, cos
    dets = _biased(dets, rig, T, grazing, 0.5)
    err = {}
    for name, cfg in (("all", None), ("frontal", 0.3)):
        est = PoseTracker(CAM, rig, min_view_cos=cfg).update(0, 0.0, dets)
        assert est.gate == "ok"
        err[name] = geo.pose_error(est.T_cam_cube, T)[0]
        if cfg:
            assert sorted(est.tags_used) == sorted(frontal)
    assert err["frontal"] < 0.5 * err["all"], err
    # far away one frontal tag alone leaves the rotation uncertain: every tag is kept
    T_far = geo.make_T(T[:3, :3], [0.05, 0.02, 9.0])
    dets = detections(rig, T_far, 0.3, rng, min_cos=0.05)
    est = PoseTracker(CAM, rig, max_rot_std=np.radians(0.05)).update(0, 0.0, dets)
    assert sorted(est.tags_used) == sorted(d.tag_id for d in dets)
