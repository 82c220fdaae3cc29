"""Bundle self-calibration of tag poses: synthetic corners and an end-to-end CLI run on a small video."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocap_gt import geometry as geo
from mocap_gt.camera import pinhole_camera
from mocap_gt.cli import main
from mocap_gt.errors import CalibrationError
from mocap_gt.rig import RigTag, load_rig, save_rig
from mocap_gt.rigcal import calibrate_rig

from test_detect import render
from test_fusion import CAM, detections, make_rig


def perturbed(rig, rng, keep=(0,), t_mm=3.0, r_deg=2.0):
    """The 'true' rig: each tag moved by up to t_mm in its plane (1/3 of it out of plane) and
    turned by up to r_deg, except the tags in ``keep``."""
    tags = []
    for t in rig.tags:
        if t.id in keep:
            tags.append(t)
            continue
        axis = rng.normal(size=3)
        d = geo.make_T(Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(rng.uniform(1, r_deg))).as_matrix(),
                       rng.uniform(-t_mm, t_mm, 3) * 1e-3 * [1, 1, 0.3])
        tags.append(RigTag(t.id, t.size, t.T_cube_tag @ d))
    return rig.replace_tags(tags)


def relative_errors(rig_a, rig_b, ref):
    """Per tag (mm, deg) between the tag poses relative to the reference tag."""
    out = {}
    for t in rig_a.tags:
        A = geo.invert(rig_a.tag(ref).T_cube_tag) @ t.T_cube_tag
        B = geo.invert(rig_b.tag(ref).T_cube_tag) @ rig_b.tag(t.id).T_cube_tag
        dt, dr = geo.pose_error(A, B)
        out[t.id] = (dt * 1e3, np.degrees(dr))
    return out


def test_bundle_recovers_tag_placement():
    rng = np.random.default_rng(0)
    nominal = make_rig()
    true = perturbed(nominal, rng)
    frames = []
    for k in range(120):
        T = geo.make_T(Rotation.random(random_state=k).as_matrix(),
                       [rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(1.0, 2.5)])
        frames.append(detections(true, T, 0.3, rng))
    res = calibrate_rig(CAM, nominal, frames, reference=0, gauge="reference")
    before = relative_errors(nominal, true, 0)
    after = relative_errors(res.rig, true, 0)
    assert max(v[0] for v in before.values()) > 1.5 and max(v[1] for v in before.values()) > 1.0
    for tid, (mm, deg) in after.items():
        assert mm < 0.3 and deg < 0.1, (tid, mm, deg)
    # the reference keeps its nominal pose, so the cube frame stays the nominal one
    np.testing.assert_allclose(res.rig.tag(0).T_cube_tag, nominal.tag(0).T_cube_tag)
    assert res.rms_after_px < 0.5 < res.rms_before_px
    moved = {c.tag_id: c for c in res.corrections}
    for t in true.tags:
        exp_mm = np.linalg.norm(t.T_cube_tag[:3, 3] - nominal.tag(t.id).T_cube_tag[:3, 3]) * 1e3
        assert abs(moved[t.id].translation * 1e3 - exp_mm) < 0.3


def test_no_frames_with_two_tags_is_an_error():
    rig = make_rig()
    rng = np.random.default_rng(1)
    T = geo.make_T(Rotation.from_euler("x", 180, degrees=True).as_matrix(), [0, 0, 2.0])
    frames = [detections(rig, T, 0.3, rng, min_cos=0.9) for _ in range(5)]
    assert all(len(f) == 1 for f in frames)
    with pytest.raises(CalibrationError):
        calibrate_rig(CAM, rig, frames)


def _render_video(path, true_rig, cam, n=60):
    from mocap_gt.video import VideoWriter

    truth = []
    with VideoWriter(path, 30.0, cam.resolution, crf=12) as vw:
        for k in range(n):
            # tumble about a skew axis: every face is seen together with its neighbours
            R = Rotation.from_rotvec(np.array([0.7, 0.6, 0.4]) / np.linalg.norm([0.7, 0.6, 0.4])
                                     * (2 * np.pi * k / n)) * Rotation.from_euler("x", 20, degrees=True)
            T = geo.make_T(R.as_matrix(), [0.0, 0.0, 0.75])
            tags = []
            for t in true_rig.tags:
                T_cam_tag = T @ t.T_cube_tag
                ray = T_cam_tag[:3, 3] / np.linalg.norm(T_cam_tag[:3, 3])
                if T_cam_tag[:3, 2] @ ray < -0.25:
                    uv, _ = cam.project(geo.transform_points(T, t.corners_cube()))
                    tags.append((t.id, uv))
            grey = render(cam.resolution, tags, background=120, blur=0.5, noise=1.0, seed=k)
            vw.write(np.repeat(grey[:, :, None], 3, axis=2))
            truth.append(T)
    return truth


def test_rig_calibrate_cli_end_to_end(tmp_path, capsys):
    from mocap_gt.kalibr import write_camchain

    cam = pinhole_camera(520.0, 520.0, 319.5, 179.5, (640, 360))
    rng = np.random.default_rng(2)
    nominal = make_rig()
    true = perturbed(nominal, rng, keep=(4,))
    _render_video(tmp_path / "cube.mp4", true, cam)
    write_camchain(tmp_path / "camchain.yaml", cam)
    save_rig(nominal, tmp_path / "rig.yaml")
    rc = main(["rig", "calibrate", str(tmp_path / "cube.mp4"), "--camera", str(tmp_path / "camchain.yaml"),
               "--rig", str(tmp_path / "rig.yaml"), "--out", str(tmp_path / "cal.yaml"),
               "--reference", "4", "--gauge", "reference", "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "moved [mm]" in out and "(reference)" in out
    cal = load_rig(tmp_path / "cal.yaml")
    assert cal.ids == nominal.ids
    np.testing.assert_allclose(cal.T_object_cube, nominal.T_object_cube, atol=1e-12)
    before = relative_errors(nominal, true, 4)
    after = relative_errors(cal, true, 4)
    seen = [i for i in cal.ids if i != 4
            and not np.allclose(cal.tag(i).T_cube_tag, nominal.tag(i).T_cube_tag)]
    assert len(seen) >= 4
    worst_before = max(before[i][0] for i in seen)
    worst_after = max(after[i][0] for i in seen)
    assert worst_after < 0.5 * worst_before and worst_after < 1.0, (before, after)


def test_rig_calibrate_cli_errors(tmp_path, capsys):
    rc = main(["rig", "calibrate", str(tmp_path / "none.mp4"), "--camera", str(tmp_path / "c.yaml"),
               "--rig", str(tmp_path / "r.yaml"), "--out", str(tmp_path / "o.yaml")])
    err = capsys.readouterr().err
    assert rc == 2 and "camera file not found" in err
    assert not (tmp_path / "o.yaml").exists()


def test_gauge_all_aligns_the_layout_to_the_nominal_one():
    from mocap_gt.rigcal import _align

    rng = np.random.default_rng(3)
    nominal = make_rig()
    true = perturbed(nominal, rng, keep=())
    frames = []
    for k in range(80):
        T = geo.make_T(Rotation.random(random_state=100 + k).as_matrix(),
                       [rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(1.0, 2.0)])
        frames.append(detections(true, T, 0.2, rng))
    ref = calibrate_rig(CAM, nominal, frames, reference=0, gauge="reference")
    alln = calibrate_rig(CAM, nominal, frames, reference=0, gauge="all")
    # same layout (relative poses) ...
    for tid, (mm, deg) in relative_errors(alln.rig, ref.rig, 0).items():
        assert mm < 1e-6 and deg < 1e-6
    # ... but placed so that nominal and calibrated corners agree best overall
    cal_c = np.vstack([t.corners_cube() for t in alln.rig.tags])
    nom_c = np.vstack([t.corners_cube() for t in nominal.tags])
    G = _align(cal_c, nom_c)
    assert geo.pose_error(G, np.eye(4))[0] < 1e-9 and geo.pose_error(G, np.eye(4))[1] < 1e-9
    assert not np.allclose(alln.rig.tag(0).T_cube_tag, nominal.tag(0).T_cube_tag)


def test_gauge_planes_recovers_the_cube_frame_from_in_plane_gluing_errors():
    """Tags shifted/turned only within their faces: the face planes still define the true cube
    frame, which the 'planes' gauge recovers while 'reference' inherits its tag's error."""
    rng = np.random.default_rng(4)
    nominal = make_rig()
    tags = []
    for t in nominal.tags:
        d = geo.make_T(Rotation.from_euler("z", rng.uniform(1.0, 2.0) * rng.choice([-1, 1]), degrees=True).as_matrix(),
                       [*rng.uniform(-3e-3, 3e-3, 2), 0.0])
        tags.append(RigTag(t.id, t.size, t.T_cube_tag @ d))
    true = nominal.replace_tags(tags)
    frames = []
    for k in range(100):
        T = geo.make_T(Rotation.random(random_state=200 + k).as_matrix(),
                       [rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(1.0, 2.0)])
        frames.append(detections(true, T, 0.2, rng))
    for gauge, tol_mm, tol_deg in (("planes", 0.2, 0.05),):
        res = calibrate_rig(CAM, nominal, frames, reference=0, gauge=gauge)
        for t in true.tags:
            dt, dr = geo.pose_error(res.rig.tag(t.id).T_cube_tag, t.T_cube_tag)
            assert dt * 1e3 < tol_mm and np.degrees(dr) < tol_deg, (gauge, t.id, dt, dr)
    ref = calibrate_rig(CAM, nominal, frames, reference=0, gauge="reference")
    dt, dr = geo.pose_error(ref.rig.tag(1).T_cube_tag, true.tag(1).T_cube_tag)
    assert dt * 1e3 > 1.0 or np.degrees(dr) > 0.5
