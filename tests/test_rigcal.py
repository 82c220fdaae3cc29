"""Bundle self-calibration of tag poses: synthetic corners and an end-to-end CLI run on a small video."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocap_gt.core import geometry as geo
from mocap_gt.core.camera import pinhole_camera
from mocap_gt.cli import main
from mocap_gt.core.errors import CalibrationError
from mocap_gt.marker.rig import RigTag, load_rig, save_rig
from mocap_gt.marker.rigcal import calibrate_rig

from helpers import CAM_4K as CAM, detections, make_rig, render_tags as render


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


def mm_deg(A, B):
    """(mm, deg) of pose_error(A, B)."""
    dt, dr = geo.pose_error(A, B)
    return dt * 1e3, np.degrees(dr)


def relative_errors(rig_a, rig_b, ref):
    """Per tag (mm, deg) between the tag poses relative to the reference tag."""
    return {t.id: mm_deg(geo.invert(rig_a.tag(ref).T_cube_tag) @ t.T_cube_tag,
                         geo.invert(rig_b.tag(ref).T_cube_tag) @ rig_b.tag(t.id).T_cube_tag)
            for t in rig_a.tags}


def views(true, n, rng, state0, sigma_px=0.3, dist=(1.0, 2.5)):
    """Detections of ``true`` in n random views: cube orientation Rotation.random(state0 + k),
    position and corner noise drawn from ``rng``."""
    frames = []
    for k in range(n):
        T = geo.make_T(Rotation.random(random_state=state0 + k).as_matrix(),
                       [rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(*dist)])
        frames.append(detections(true, T, sigma_px, rng))
    return frames


def test_bundle_recovers_tag_placement():
    rng = np.random.default_rng(0)
    nominal = make_rig()
    true = perturbed(nominal, rng)
    frames = views(true, 120, rng, 0)
    # the 'true' rig has out-of-plane errors too, so the tags must move freely
    res = calibrate_rig(CAM, nominal, frames, reference=0, gauge="reference", tag_motion="free",
                        view_weight=0.0)
    assert res.tag_motion == "free"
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


def cli_cube_recording(tmp_path, n=4):
    """(camera, nominal rig, `rig calibrate` arguments) of a small cube video in tmp_path."""
    from mocap_gt.io.kalibr import write_camchain

    cam = pinhole_camera(520.0, 520.0, 319.5, 179.5, (640, 360))
    nominal = make_rig()
    _render_video(tmp_path / "cube.mp4", nominal, cam, n=n)
    write_camchain(tmp_path / "camchain.yaml", cam)
    save_rig(nominal, tmp_path / "rig.yaml")
    return cam, nominal, ["rig", "calibrate", str(tmp_path / "cube.mp4"), "--camera",
                          str(tmp_path / "camchain.yaml"), "--rig", str(tmp_path / "rig.yaml"),
                          "--out", str(tmp_path / "cal.yaml"), "--no-progress"]


def _render_video(path, true_rig, cam, n=60):
    from mocap_gt.io.video import VideoWriter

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


@pytest.mark.e2e
def test_rig_calibrate_cli_end_to_end(tmp_path, capsys):
    from mocap_gt.io.kalibr import write_camchain

    cam = pinhole_camera(520.0, 520.0, 319.5, 179.5, (640, 360))
    rng = np.random.default_rng(2)
    nominal = make_rig()
    true = perturbed(nominal, rng, keep=(4,))
    _render_video(tmp_path / "cube.mp4", true, cam)
    write_camchain(tmp_path / "camchain.yaml", cam)
    save_rig(nominal, tmp_path / "rig.yaml")
    rc = main(["rig", "calibrate", str(tmp_path / "cube.mp4"), "--camera", str(tmp_path / "camchain.yaml"),
               "--rig", str(tmp_path / "rig.yaml"), "--out", str(tmp_path / "cal.yaml"),
               "--reference", "4", "--gauge", "reference", "--tag-motion", "free", "--no-progress"])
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


@pytest.mark.e2e
def test_rig_calibrate_cli_errors(tmp_path, capsys):
    rc = main(["rig", "calibrate", str(tmp_path / "none.mp4"), "--camera", str(tmp_path / "c.yaml"),
               "--rig", str(tmp_path / "r.yaml"), "--out", str(tmp_path / "o.yaml")])
    err = capsys.readouterr().err
    assert rc == 2 and "camera file not found" in err
    assert not (tmp_path / "o.yaml").exists()


def test_gauge_all_aligns_the_layout_to_the_nominal_one():
    from mocap_gt.marker.rigcal import _align

    rng = np.random.default_rng(3)
    nominal = make_rig()
    true = perturbed(nominal, rng, keep=())
    frames = views(true, 80, rng, 100, 0.2, (1.0, 2.0))
    ref = calibrate_rig(CAM, nominal, frames, reference=0, gauge="reference", tag_motion="free")
    alln = calibrate_rig(CAM, nominal, frames, reference=0, gauge="all", tag_motion="free")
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
    frames = views(true, 100, rng, 200, 0.2, (1.0, 2.0))
    for gauge, tol_mm, tol_deg in (("planes", 0.2, 0.05),):
        res = calibrate_rig(CAM, nominal, frames, reference=0, gauge=gauge)
        for t in true.tags:
            dt, dr = geo.pose_error(res.rig.tag(t.id).T_cube_tag, t.T_cube_tag)
            assert dt * 1e3 < tol_mm and np.degrees(dr) < tol_deg, (gauge, t.id, dt, dr)
    ref = calibrate_rig(CAM, nominal, frames, reference=0, gauge="reference")
    dt, dr = geo.pose_error(ref.rig.tag(1).T_cube_tag, true.tag(1).T_cube_tag)
    assert dt * 1e3 > 1.0 or np.degrees(dr) > 0.5


def in_plane_errors(rig, rng, mm=3.0, deg=2.0, keep=()):
    """The 'true' rig of tags glued on flat faces: each tag shifted by up to ``mm`` within its
    face and turned by up to ``deg`` about the face normal (tags in ``keep`` untouched)."""
    tags = []
    for t in rig.tags:
        if t.id in keep:
            tags.append(t)
            continue
        d = geo.make_T(Rotation.from_euler("z", rng.uniform(0.5, 1.0) * deg * rng.choice([-1, 1]),
                                           degrees=True).as_matrix(),
                       [*rng.uniform(-mm, mm, 2) * 1e-3, 0.0])
        tags.append(RigTag(t.id, t.size, t.T_cube_tag @ d))
    return rig.replace_tags(tags)


def random_views(true, n, seed, sigma_px=0.3, dist=(1.0, 2.5)):
    return views(true, n, np.random.default_rng(seed), seed * 1000, sigma_px, dist)


def in_plane_case(seed, n_views):
    """(nominal, true, frames): the nominal rig, in_plane_errors of it drawn from ``seed`` and
    n_views random_views of the true rig."""
    nominal = make_rig()
    true = in_plane_errors(nominal, np.random.default_rng(seed))
    return nominal, true, random_views(true, n_views, seed)


def absolute_errors(rig, true):
    """Per tag (mm, deg) of the calibrated tag pose against the true one (same cube frame)."""
    return {t.id: mm_deg(rig.tag(t.id).T_cube_tag, t.T_cube_tag) for t in true.tags}


def test_in_plane_tags_stay_on_their_faces_and_beat_free_tags():
    nominal, true, frames = in_plane_case(5, 150)
    inp = calibrate_rig(CAM, nominal, frames, view_weight=0.0)
    free = calibrate_rig(CAM, nominal, frames, tag_motion="free", view_weight=0.0)
    assert inp.tag_motion == "in-plane" and inp.gauge == "planes"
    for t in inp.rig.tags:
        n = nominal.tag(t.id).T_cube_tag
        # same face normal and same distance of the tag plane from the cube centre
        np.testing.assert_allclose(t.T_cube_tag[:3, 2], n[:3, 2], atol=1e-12)
        assert abs(n[:3, 2] @ (t.T_cube_tag[:3, 3] - n[:3, 3])) < 1e-12
    e_in, e_free = absolute_errors(inp.rig, true), absolute_errors(free.rig, true)
    # 0.3 px corner noise: in-plane 0.02 deg mean / 0.06 deg worst, free tags 0.04 / 0.07 deg
    assert max(v[1] for v in e_in.values()) < 0.08 and max(v[0] for v in e_in.values()) < 0.1, e_in
    mean_in = np.mean([v[1] for v in e_in.values()])
    mean_free = np.mean([v[1] for v in e_free.values()])
    assert mean_in < 0.6 * mean_free, (e_in, e_free)


def test_view_weight_discounts_foreshortened_tags():
    """Corners of tags seen at a grazing angle (cos < 0.35) carry a bias (here: a 0.6 px turn
    about the tag centre in the image); weighting by the viewing angle keeps it out of the
    calibration (0.095 -> 0.019 deg worst tag error)."""
    rng = np.random.default_rng(6)
    nominal = make_rig()
    true = in_plane_errors(nominal, rng)
    frames = []
    for k in range(80):
        T = geo.make_T(Rotation.random(random_state=600 + k).as_matrix(),
                       [rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(1.0, 2.5)])
        dets = []
        for d in detections(true, T, 0.2, rng):
            T_cam_tag = T @ true.tag(d.tag_id).T_cube_tag
            cos = -T_cam_tag[:3, 2] @ T_cam_tag[:3, 3] / np.linalg.norm(T_cam_tag[:3, 3])
            uv = d.corners_px
            if cos < 0.35:
                r = uv - uv.mean(0)
                uv = uv + 0.6 * np.stack([-r[:, 1], r[:, 0]], 1) / np.linalg.norm(r, axis=1, keepdims=True)
            dets.append(type(d)(d.tag_id, uv, CAM.normalize(uv)[0], 0, 60.0))
        frames.append(dets)
    plain = calibrate_rig(CAM, nominal, frames, view_weight=0.0)
    weighted = calibrate_rig(CAM, nominal, frames)   # default view_weight 2
    w_plain = max(v[1] for v in absolute_errors(plain.rig, true).values())
    w_weighted = max(v[1] for v in absolute_errors(weighted.rig, true).values())
    assert w_weighted < 0.4 * w_plain, (w_plain, w_weighted)


def test_reference_gauge_with_in_plane_tags_keeps_the_reference_nominal():
    nominal, true, frames = in_plane_case(7, 40)
    planes = calibrate_rig(CAM, nominal, frames, reference=2)
    ref = calibrate_rig(CAM, nominal, frames, reference=2, gauge="reference")
    np.testing.assert_allclose(ref.rig.tag(2).T_cube_tag, nominal.tag(2).T_cube_tag, atol=1e-12)
    # the same layout, moved as a whole
    for tid, (mm, deg) in relative_errors(ref.rig, planes.rig, 2).items():
        assert mm < 1e-6 and deg < 1e-6, (tid, mm, deg)
    assert geo.pose_error(ref.rig.tag(2).T_cube_tag, planes.rig.tag(2).T_cube_tag)[1] > np.radians(0.3)


def test_in_plane_needs_three_faces_else_falls_back_to_free_tags():
    nominal, true, frames = in_plane_case(8, 300)
    frames = [[d for d in f if d.tag_id in (0, 2)] for f in frames]
    with pytest.warns(RuntimeWarning, match="fewer than three"):
        res = calibrate_rig(CAM, nominal, frames, reference=0)
    assert res.tag_motion == "free" and res.gauge == "reference"
    np.testing.assert_allclose(res.rig.tag(0).T_cube_tag, nominal.tag(0).T_cube_tag)
    # the relative pose of the two tags is still recovered
    assert relative_errors(res.rig, true, 0)[2][1] < 0.1


@pytest.mark.e2e
def test_rig_calibrate_cli_defaults_recover_in_plane_gluing_errors(tmp_path, capsys):
    """End to end on a rendered video: every tag (none held) glued off by up to 3 mm / 2 deg
    within its face; the default in-plane adjustment with the planes gauge recovers the true
    tag poses in the nominal cube frame."""
    from mocap_gt.io.kalibr import write_camchain

    cam = pinhole_camera(520.0, 520.0, 319.5, 179.5, (640, 360))
    rng = np.random.default_rng(9)
    nominal = make_rig()
    true = in_plane_errors(nominal, rng)
    _render_video(tmp_path / "cube.mp4", true, cam)
    write_camchain(tmp_path / "camchain.yaml", cam)
    save_rig(nominal, tmp_path / "rig.yaml")
    rc = main(["rig", "calibrate", str(tmp_path / "cube.mp4"), "--camera", str(tmp_path / "camchain.yaml"),
               "--rig", str(tmp_path / "rig.yaml"), "--out", str(tmp_path / "cal.yaml"), "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "gauge: planes, tag motion: in-plane" in out
    cal = load_rig(tmp_path / "cal.yaml")
    seen = [i for i in cal.ids if not np.allclose(cal.tag(i).T_cube_tag, nominal.tag(i).T_cube_tag)]
    assert len(seen) >= 5
    before, after = absolute_errors(nominal, true), absolute_errors(cal, true)
    assert max(before[i][1] for i in seen) > 1.0
    assert max(after[i][0] for i in seen) < 0.5 and max(after[i][1] for i in seen) < 0.2, after


@pytest.mark.e2e
def test_rig_calibrate_cli_rejects_negative_view_weight(tmp_path, capsys):
    from mocap_gt.io.kalibr import write_camchain

    cam = pinhole_camera(520.0, 520.0, 319.5, 179.5, (640, 360))
    write_camchain(tmp_path / "camchain.yaml", cam)
    save_rig(make_rig(), tmp_path / "rig.yaml")
    (tmp_path / "v.mp4").write_bytes(b"")
    rc = main(["rig", "calibrate", str(tmp_path / "v.mp4"), "--camera", str(tmp_path / "camchain.yaml"),
               "--rig", str(tmp_path / "rig.yaml"), "--out", str(tmp_path / "o.yaml"), "--view-weight", "-1"])
    assert rc == 2 and "--view-weight" in capsys.readouterr().err
    assert not (tmp_path / "o.yaml").exists()


# -- flat boards: the planar gauge ------------------------------------------------------------

BOARD_CAM = pinhole_camera(600.0, 600.0, 319.5, 239.5, (640, 480))


def _board_views(true, n, rng, sigma_px=0.3):
    """Detections of a board rig ~0.8-1.3 m away, tilted up to 35 deg, turned up to 70 deg;
    tags partly outside the 640x480 image are not seen."""
    frames, Ts = [], []
    for _ in range(n):
        R = Rotation.from_euler("x", 180, degrees=True) * Rotation.from_euler(
            "xyz", rng.uniform(-35, 35, 3) * [1, 1, 2], degrees=True)
        T = geo.make_T(R.as_matrix(), [rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.08), rng.uniform(0.8, 1.3)])
        dets = detections(true, T, sigma_px, rng, cam=BOARD_CAM)
        frames.append([d for d in dets if BOARD_CAM.in_image(d.corners_px).all()])
        Ts.append(T)
    return frames, Ts


def _label_errors(rig, frames, Ts):
    from mocap_gt.marker.fusion import PoseTracker

    # independent views: one tracker each (no motion history to gate on)
    ests = [PoseTracker(BOARD_CAM, rig).update(k, 0.0, f) for k, f in enumerate(frames)]
    e = np.array([geo.pose_error(x.T_cam_cube, T) for x, T in zip(ests, Ts) if x.T_cam_cube is not None])
    assert len(e) > 0.9 * len(Ts)
    return np.median(e[:, 0]), np.median(e[:, 1])


def test_flat_board_gets_the_planar_gauge_and_its_print_scale():
    """4 x 3 tags of 0.0955 m at a nominal 0.12 m pitch, printed 1.3 % too wide and 0.7 % too
    short: the calibration keeps the tags on one plane, converges without a warning, finds the
    scale, and labels as well as a board printed exactly."""
    import warnings

    from mocap_gt.marker.rig import Rig, board_tags
    from mocap_gt.marker.rigcal import is_planar

    nominal = Rig(None, "tag36h11", board_tags(3, 4, 0.0955, 0.12), np.eye(4))
    true = Rig(None, "tag36h11", board_tags(3, 4, 0.0955, (0.12 * 1.013, 0.12 * 0.993)), np.eye(4))
    assert is_planar(nominal.tags) and not is_planar(make_rig().tags)
    frames, _ = _board_views(true, 80, np.random.default_rng(0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")          # no fallback, no convergence warning
        res = calibrate_rig(BOARD_CAM, nominal, frames)
    assert res.gauge == "plane" and res.tag_motion == "in-plane" and res.converged
    c = np.array([t.T_cube_tag[:3, 3] for t in res.rig.tags])
    n = np.array([t.T_cube_tag[:3, 2] for t in res.rig.tags])
    assert np.abs(c[:, 2]).max() < 0.5e-3 and np.degrees(np.arccos(n[:, 2].min())) < 0.2
    sx, sy = res.board_scale
    assert abs(sx - 1.013) < 0.0005 and abs(sy - 0.993) < 0.0005, (sx, sy)
    assert res.rms_after_px < 0.7 * res.rms_before_px
    # labels of new frames: the calibrated rig on the mis-printed board vs the nominal rig on an
    # exact board (same views, same noise)
    f_true, T_true = _board_views(true, 150, np.random.default_rng(5))
    f_exact, T_exact = _board_views(nominal, 150, np.random.default_rng(5))
    dt_cal, dr_cal = _label_errors(res.rig, f_true, T_true)
    dt_nom, dr_nom = _label_errors(nominal, f_true, T_true)
    dt_ex, dr_ex = _label_errors(nominal, f_exact, T_exact)
    assert dt_cal < 1.3 * dt_ex and dr_cal < 1.3 * dr_ex, (dt_cal, dt_ex, dr_cal, dr_ex)
    assert dt_nom > 3 * dt_cal                  # uncalibrated: the scale error shows
    # --tag-motion free stays available (6 unknowns per tag, reference held)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        free = calibrate_rig(BOARD_CAM, nominal, frames, tag_motion="free")
    assert free.tag_motion == "free" and free.gauge == "reference" and free.board_scale is None


def _stretched(frames, rng, share=0.05, px=(2.0, 4.0)):
    """Corners of a hand jerk's blurred tags: a ``share`` of the detections stretched along the
    image's y axis (the motion) by ``px`` [px]."""
    from mocap_gt.tags.detect import TagDetection

    out = []
    for f in frames:
        g = []
        for d in f:
            if rng.uniform() < share:
                c = d.corners_px.copy()
                m = c[:, 1].mean()
                c[:, 1] = m + (c[:, 1] - m) * (1 + rng.uniform(*px) / np.ptp(c[:, 1]))
                d = TagDetection(d.tag_id, c, BOARD_CAM.normalize(c)[0], 0, 60.0)
            g.append(d)
        out.append(g)
    return out


def test_flat_board_scale_survives_blurred_outliers_with_the_huber_scale_from_the_residuals():
    """Sharp corners (0.03 px) with 5 % of the tags stretched 2-4 px along the motion (a hand
    jerk's blur): a fixed 1 px Huber scale takes them almost as inliers and the layout scale
    is off by ~0.1 %; the scale from the plain fit's residuals (~0.1 px) keeps it within 0.03 %."""
    import warnings

    from mocap_gt.marker.rig import Rig, board_tags
    from mocap_gt.marker.rigcal import robust_scale

    nominal = Rig(None, "tag36h11", board_tags(3, 4, 0.0955, 0.12), np.eye(4))
    true = Rig(None, "tag36h11", board_tags(3, 4, 0.0955, (0.12 * 1.013, 0.12 * 0.993)), np.eye(4))
    rng = np.random.default_rng(0)
    frames, _ = _board_views(true, 80, rng, sigma_px=0.03)
    frames = _stretched(frames, rng)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        auto = calibrate_rig(BOARD_CAM, nominal, frames)
        fixed = calibrate_rig(BOARD_CAM, nominal, frames, huber_px=1.0)
    assert fixed.huber_px == 1.0 and 0.03 < auto.huber_px < 0.3, auto.huber_px
    err_auto = np.abs(np.array(auto.board_scale) - [1.013, 0.993]).max()
    err_fixed = np.abs(np.array(fixed.board_scale) - [1.013, 0.993]).max()
    assert err_auto < 0.0003 and err_fixed > 0.0005, (err_auto, err_fixed)
    # three robust standard deviations, floored
    r = np.random.default_rng(1).normal(0.0, 0.5, 20000)
    assert abs(robust_scale(r) - 1.5) < 0.05 and robust_scale(np.zeros(10)) == 0.01


@pytest.mark.e2e
def test_rig_calibrate_detects_with_the_motion_template_unless_told(tmp_path, monkeypatch, capsys):
    import mocap_gt.marker.rigcal as rigcal

    cam, nominal, args = cli_cube_recording(tmp_path)
    seen = []
    real = rigcal.TagDetector

    def spy(*a, **kw):
        seen.append(kw.get("motion_blur"))
        return real(*a, **kw)

    monkeypatch.setattr(rigcal, "TagDetector", spy)
    rigcal.detect_in_videos([tmp_path / "cube.mp4"], cam, nominal)
    main(args + ["--no-motion-blur"])
    assert seen == [True, False]
    assert main(args + ["--huber-px", "0"]) == 2 and "--huber-px" in capsys.readouterr().err
