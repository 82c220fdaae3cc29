"""Rolling-shutter pose fitting (``pnp.refine_rs``, ``PoseTracker(readout_s=...)``) on corners
generated exactly: a cube under a constant twist, each corner seen at its own row's time."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from helpers import CAM_4K as CAM, make_rig
from mocap_gt.core import geometry as geo
from mocap_gt.core import pnp
from mocap_gt.marker.fusion import PoseTracker
from mocap_gt.tags.detect import TagDetection

READOUT = 0.020                                        # [s], row 0 to row H-1
H = CAM.resolution[1]
# hand-held-like motion of the cube in the camera frame: 90 deg/s, 1 m/s
TWIST = np.concatenate([np.radians([40.0, -75.0, 30.0]), [0.6, -0.5, 0.6]])


def _pose(T0, t):
    """T_cam_cube at time t [s] under the constant twist (a one-parameter group)."""
    return geo.se3_exp(t * TWIST) @ T0


def _rs_detections(rig, T0, t_frame):
    """Detections of a frame starting at t_frame: each corner at the time of the row it lands
    on, t = t_frame + v / (H - 1) * READOUT (fixed point; exact to 1e-12 px)."""
    out = []
    for tag in rig.tags:
        X = tag.corners_cube()
        T_mid = _pose(T0, t_frame + READOUT / 2)
        T_cam_tag = T_mid @ tag.T_cube_tag
        if T_cam_tag[:3, 2] @ (T_cam_tag[:3, 3] / np.linalg.norm(T_cam_tag[:3, 3])) > -0.15:
            continue
        uv = np.zeros((4, 2))
        for i, x in enumerate(X):
            t = t_frame + READOUT / 2
            for _ in range(60):
                p = geo.transform_points(_pose(T0, t), x[None])
                uv_i, _ = CAM.project(p)
                t_new = t_frame + uv_i[0, 1] / (H - 1) * READOUT
                if abs(t_new - t) < 1e-15:
                    break
                t = t_new
            uv[i] = uv_i[0]
        xy, _ = CAM.normalize(uv)
        out.append(TagDetection(tag.id, uv, xy, 0, 60.0))
    return out


def _T0():
    return geo.make_T(Rotation.from_euler("xyz", [25, -35, 10], degrees=True).as_matrix(), [0.15, -0.1, 1.6])


def test_refine_rs_recovers_the_pose_at_the_reference_time():
    rng = np.random.default_rng(0)
    obj = rng.uniform(-0.075, 0.075, (16, 3))
    T = _T0()
    dt = rng.uniform(-READOUT / 2, READOUT / 2, len(obj))
    p = pnp.rs_points(T, obj, dt, TWIST)
    norm = p[:, :2] / p[:, 2:]
    T_gs, _ = pnp.joint_pnp(obj, norm)
    T_rs = pnp.refine_rs(T_gs, obj, norm, dt, TWIST)
    gs_t, gs_r = geo.pose_error(T_gs, T)
    rs_t, rs_r = geo.pose_error(T_rs, T)
    assert rs_t < 1e-9 and rs_r < 1e-9, (rs_t, rs_r)
    assert gs_t > 1e-3, gs_t                  # the global-shutter fit is millimetres off
    assert pnp.rs_rss(T_rs, obj, norm, dt, TWIST) < 1e-20


def test_refine_rs_velocity_recovers_the_cubes_velocity_across_the_image():
    rig, T0 = make_rig(), _T0()
    dets = _rs_detections(rig, T0, 0.0)
    uv = np.vstack([d.corners_px for d in sorted(dets, key=lambda d: d.tag_id)])
    norm = np.vstack([d.corners_norm for d in sorted(dets, key=lambda d: d.tag_id)])
    obj = np.vstack([next(t for t in rig.tags if t.id == d.tag_id).corners_cube()
                     for d in sorted(dets, key=lambda d: d.tag_id)])
    dt = uv[:, 1] / (H - 1) * READOUT - READOUT / 2
    wrong = TWIST + np.r_[0, 0, 0, 0.4, -0.3, 0]          # the track's velocity 0.5 m/s off
    T_true = _pose(T0, READOUT / 2)
    T_fixed = pnp.refine_rs(T_true, obj, norm, dt, wrong)
    assert max(geo.pose_error(T_fixed, T_true)) > 1e-4    # a wrong velocity shears the fit
    T, tw = pnp.refine_rs_velocity(T_true, obj, norm, dt, wrong, 1e-4, np.array([10.0, 10.0]))
    np.testing.assert_allclose(tw, TWIST, atol=2e-3)      # noise-free: the shear gives it back
    assert max(geo.pose_error(T, T_true)) < 1e-5
    # a tight prior keeps the track's velocity (and the fixed-twist fit)
    T, tw = pnp.refine_rs_velocity(T_true, obj, norm, dt, wrong, 1e-4, np.array([1e-9, 1e-9]))
    np.testing.assert_allclose(tw, wrong, atol=1e-6)
    assert max(geo.pose_error(T, T_fixed)) < 1e-6


def test_rs_jacobian_matches_finite_differences():
    rng = np.random.default_rng(1)
    obj = rng.uniform(-0.075, 0.075, (12, 3))
    T, dt = _T0(), rng.uniform(-0.01, 0.01, 12)
    norm = rng.normal(0, 0.05, (12, 2))
    r0, J = pnp._rs_jacobian(T, obj, norm, dt, TWIST)
    e = 1e-7
    Jn = np.stack([(pnp.rs_residuals(pnp.perturb(T, e * np.eye(6)[k]), obj, norm, dt, TWIST) - r0) / e
                   for k in range(6)], axis=1)
    np.testing.assert_allclose(J, Jn, atol=1e-6 * np.abs(J).max())


def test_se3_exp_log_round_trip_and_group():
    rng = np.random.default_rng(2)
    for scale in (1e-7, 1e-3, 0.3, 2.0):
        xi = rng.normal(size=6) * scale
        np.testing.assert_allclose(geo.se3_log(geo.se3_exp(xi)), xi, atol=1e-12 + 1e-9 * scale)
        half = geo.se3_exp(0.5 * xi)
        np.testing.assert_allclose(half @ half, geo.se3_exp(xi), atol=1e-12)


def _track(readout_s, n=24):
    rig = make_rig()
    T0 = _T0()
    tr = PoseTracker(CAM, rig, readout_s=readout_s)
    ests = [tr.update(k, k / 30.0, _rs_detections(rig, T0, k / 30.0)) for k in range(n)]
    ests = tr.refine_rolling_shutter(ests)
    return [(e, _pose(T0, e.time_s + READOUT / 2)) for e in ests]


def test_tracker_models_the_rolling_shutter_exactly():
    rs = _track(READOUT)
    gs = _track(0.0)
    assert all(e.gate == "ok" for e, _ in rs + gs)
    err_rs = np.array([geo.pose_error(e.T_cam_cube, T) for e, T in rs])
    err_gs = np.array([geo.pose_error(e.T_cam_cube, T) for e, T in gs])
    assert np.all(err_rs[:, 0] < 1e-6) and np.all(err_rs[:, 1] < 1e-6), err_rs
    assert np.median(err_gs[:, 0]) > 2e-3, np.median(err_gs[:, 0])     # ignoring it: mm off
    assert np.all(err_rs[1:, 0] < err_gs[1:, 0])
    # the fit's residuals vanish under the model (reported RMS in px)
    assert max(e.reproj_rms_px for e, _ in rs) < 1e-4
    assert min(e.reproj_rms_px for e, _ in gs) > 0.05


def test_labels_move_to_the_cubes_rows_time_exactly():
    from mocap_gt.marker.passes import to_label_time

    rs = _track(READOUT)
    labelled = to_label_time([e for e, _ in rs])
    rows = np.array([e.label_dt_s for e in labelled])
    # the cube's corners sit above the middle row by a different amount in every frame
    assert np.all(rows < 0) and np.ptp(rows) > 1e-2
    for (e_mid, _), e in zip(rs, labelled):
        T_true = _pose(_T0(), e.time_s + READOUT / 2 + e.label_dt_s)
        assert max(geo.pose_error(e.T_cam_cube, T_true)) < 1e-6
        np.testing.assert_allclose(e.T_cam_object, e.T_cam_cube @ geo.invert(e.T_object_cube), atol=1e-12)
        assert e.time_s == e_mid.time_s and e.label_dt_s == e_mid.label_dt_s
    # the label time is the corners' mean row time: a frame's own detections give it back
    rig, T0 = make_rig(), _T0()
    dets = _rs_detections(rig, T0, 5 / 30.0)
    v = np.concatenate([d.corners_px[:, 1] for d in dets if d.tag_id in labelled[5].tags_used])
    assert labelled[5].label_dt_s == pytest.approx(v.mean() / (H - 1) * READOUT - READOUT / 2, abs=1e-12)


def test_readout_zero_is_the_global_shutter_path():
    rig = make_rig()
    T0 = _T0()
    a, b = PoseTracker(CAM, rig), PoseTracker(CAM, rig, readout_s=0.0)
    for k in range(6):
        dets = _rs_detections(rig, T0, k / 30.0)
        ea, eb = a.update(k, k / 30.0, dets), b.update(k, k / 30.0, dets)
        assert np.array_equal(ea.T_cam_cube, eb.T_cam_cube) and np.array_equal(ea.cov, eb.cov)
        assert ea.reproj_rms_px == eb.reproj_rms_px
    assert b.refine_rolling_shutter([eb]) == [eb]


def test_readout_option_is_hashed_only_when_set_and_checked(synth_rig_small):
    from mocap_gt.core.errors import InputError
    from mocap_gt.marker.inputs import input_hash
    from mocap_gt.marker.options import ProcessOptions

    c, r = synth_rig_small / "camchain.yaml", synth_rig_small / "rig.yaml"
    h = input_hash("0" * 64, c, r, ProcessOptions())
    assert "readout_ms" in ProcessOptions().to_dict()
    assert h != input_hash("0" * 64, c, r, ProcessOptions(readout_ms=0.0))   # explicit: a choice
    assert input_hash("0" * 64, c, r, ProcessOptions(readout_ms=20.0)) != \
        input_hash("0" * 64, c, r, ProcessOptions(readout_ms=10.0))
    with pytest.raises(InputError, match="--readout-ms"):
        ProcessOptions(readout_ms=-1.0)


@pytest.mark.e2e
def test_process_records_the_readout_and_the_label_time(tmp_path):
    import json

    from mocap_gt.cli import main
    from mocap_gt.io.bop import read_scene
    from mocap_gt.synth.truth import frame_errors, read_gt, truth_at

    rec = tmp_path / "rec"
    assert main(["synth", "rig", "--out", str(rec), "--preset", "tripod-rs", "--resolution", "640x360",
                 "--frames", "24", "--distance", "0.8,1.2", "--exposure", "0.001"]) == 0
    errs = {}
    for ro in ("0", "20"):
        out = tmp_path / f"ds{ro}"
        assert main(["process", str(rec / "video.mp4"), "--camera", str(rec / "camchain.yaml"),
                     "--rig", str(rec / "rig.yaml"), "--out", str(out), "--no-progress",
                     "--size", "160x90", "--no-masks", "--readout-ms", ro]) == 0
        sd = out / "train" / "000001"
        src = json.loads((sd / "scene_source.json").read_text())
        assert src["rolling_shutter"]["readout_s"] == float(ro) / 1000
        assert src["rolling_shutter"]["source"] == "--readout-ms"
        q = json.loads((sd / "scene_quality.json").read_text())
        for v in q.values():   # the cube's rows' time: inside the read-out, at 0 the frame's time
            assert v["time_s"] <= v["label_time_s"] <= v["time_s"] + float(ro) / 1000
            assert ro == "20" or v["label_time_s"] == v["time_s"]
        assert ro == "0" or len({round(v["label_time_s"] - v["time_s"], 6) for v in q.values()}) > 3
        gt = read_gt(rec)
        frame_of = {f["index"]: f for f in json.loads((rec / "gt.json").read_text())["frames"]}
        assert len(frame_of[3]["readout_times_s"]) == 21
        np.testing.assert_allclose(frame_of[3]["T_cam_object_readout"][10], frame_of[3]["T_cam_object_mid"])
        if ro == "0":   # ignored: against the mid read-out (the fairest single time)
            truth = {i: replace(g, T_cam_object=np.asarray(g.data["T_cam_object_mid"]).reshape(4, 4))
                     for i, g in gt.frames.items()}
        else:           # modelled: against the truth at each label's own time
            truth = truth_at(gt, {int(k): v["label_time_s"] for k, v in q.items()})
        e = [x.t_m for x in frame_errors(read_scene(sd).poses, truth) if x.labelled]
        assert len(e) >= 16
        errs[ro] = float(np.median(e))
    assert errs["20"] < errs["0"], errs     # modelling the read-out brings the labels closer


def test_readout_default_comes_from_the_gopro_metadata_then_the_sidecar(tmp_path):
    from types import SimpleNamespace

    from mocap_gt.io.gopro import write_calibration_sidecar
    from mocap_gt.marker.options import ProcessOptions
    from mocap_gt.marker.pipeline import _readout

    srot = SimpleNamespace(readout_s=0.0206)
    assert _readout(ProcessOptions(), srot, None) == (0.0206, "video (GPMF SROT)")
    assert _readout(ProcessOptions(readout_ms=0.0), srot, None) == (0.0, "--readout-ms")
    assert _readout(ProcessOptions(readout_ms=24.0), None, None) == (0.024, "--readout-ms")
    assert _readout(ProcessOptions(), None, None)[0] == 0.0          # not a GoPro file
    camchain = tmp_path / "gopro-camchain.yaml"
    camchain.write_text("cam0: {}\n")
    cal = SimpleNamespace(path=str(tmp_path / "calib.mp4"), camera="HERO11", firmware="x", lens_mode="W",
                          lens_mode_name="Wide", fov_diag_deg=120.0, projection=None, readout_s=0.024,
                          stabilised=False, eis_applied=False)
    write_calibration_sidecar(camchain, cal, (3840, 2160))
    ro, src = _readout(ProcessOptions(), SimpleNamespace(readout_s=None), camchain)
    assert ro == 0.024 and "calibration recording" in src


def test_neighbour_twist_follows_a_swaying_motion():
    """A cube swaying at 3 Hz (a walking robot) seen at 30 fps: the five-point difference of the
    track's poses follows the velocity to < 1 %, the plain central difference misses ~7 %; and
    the velocity at an offset (the cube's rows' time) to < 1 % of its amplitude."""
    from mocap_gt.marker.rs_track import neighbour_twist

    f, fps = 3.0, 30.0
    amp = np.array([0.0, 0.02, 0.0])                    # +-2 cm vertical sway
    def pose(t):
        return geo.make_T(np.eye(3), np.array([0.1, 0.0, 1.5]) + amp * np.sin(2 * np.pi * f * t))
    times = [k / fps for k in range(9)]
    poses = [pose(t) for t in times]
    i = 4
    v_true = amp[1] * 2 * np.pi * f * np.cos(2 * np.pi * f * times[i])
    v5 = neighbour_twist(times, poses, i, 0.1)[4]
    v_cd = (poses[5][1, 3] - poses[3][1, 3]) * fps / 2
    assert abs(v5 - v_true) < 0.01 * abs(v_true), (v5, v_true)
    assert abs(v_cd - v_true) > 0.05 * abs(v_true)
    # at the cube's rows' time, 5 ms after the frame's (mid read-out) time
    for k in (2, 4, 5):
        v_at = amp[1] * 2 * np.pi * f * np.cos(2 * np.pi * f * (times[k] + 0.005))
        got = neighbour_twist(times, poses, k, 0.1, at_s=0.005)[4]
        assert abs(got - v_at) < 0.01 * amp[1] * 2 * np.pi * f, (k, got, v_at)
    # a gap two frames away: the central difference (no uneven five-point stencil)
    poses_gap = list(poses)
    poses_gap[6] = None
    v3 = neighbour_twist(times, poses_gap, i, 0.1)[4]
    assert v3 == pytest.approx(v_cd, rel=1e-9)
    # at the ends of the track: one-sided with the frame's own pose
    assert neighbour_twist(times, poses, 0, 0.1)[4] == pytest.approx((poses[1][1, 3] - poses[0][1, 3]) * fps)


def test_velocity_refit_leaves_single_tag_frames_alone(monkeypatch):
    """One tag's 4 corners determine pose + velocity exactly (8 numbers, 8 unknowns): the
    refit would hand their noise to the pose, so frames with fewer than 8 corners keep theirs
    (the shear gate opened for every frame here)."""
    from mocap_gt.marker import rs_track
    from mocap_gt.marker.rs_track import RS_REFIT_MIN_CORNERS, refit_velocity

    monkeypatch.setattr(rs_track, "RS_SHEAR_NOISE", 0.0)

    rig = make_rig()
    rng = np.random.default_rng(4)
    poses, twists, corners = [], [], []
    for k in range(12):
        T = _pose(_T0(), k / 30.0)
        dets = _rs_detections(rig, T, 0.0)[:1 if k % 2 else None]
        obj = np.concatenate([rig.tag(d.tag_id).corners_cube() for d in dets])
        norm = np.concatenate([d.corners_norm for d in dets]) + rng.normal(0, 1e-4, (len(obj), 2))
        dt = np.concatenate([d.corners_px[:, 1] for d in dets]) / (H - 1) * READOUT - READOUT / 2
        poses.append(T.copy())
        twists.append(TWIST + rng.normal(0, 0.05, 6))
        corners.append((obj, norm, dt))
    before = [p.copy() for p in poses]
    refit_velocity(poses, twists, corners)
    single = [k for k in range(12) if len(corners[k][0]) == 4]
    assert RS_REFIT_MIN_CORNERS > 4
    assert single and all(np.array_equal(poses[k], before[k]) for k in single)
    assert any(not np.array_equal(poses[k], before[k]) for k in range(12) if k not in single)
