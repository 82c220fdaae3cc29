"""benchmarks/aprilcube_baseline.py: the parts that run in OUR environment (no venv is created here).

- the aprilcube config writer: corners in cv2.aruco order, OUR cube frame, mm; round trip;
  and the corner order checked for real: a rendered cube seen by cv2.aruco (the detector
  aprilcube uses) + solvePnP on the config's corners gives back the true T_cam_cube;
- the comparison/banding function on a made-up ground truth (a gt.json read back with
  mocap_gt.synth.truth) and estimates.
"""
from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from mocap_gt.core import geometry as geo
from mocap_gt.marker.rig import Rig, RigTag, rig_from_dict
from mocap_gt.synth.truth import read_gt
from mocap_gt.tags.family import tag36h11_bits

# a benchmark script, not a module of the package: loaded from its file
_SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "aprilcube_baseline.py"
_spec = importlib.util.spec_from_file_location("aprilcube_baseline", _SCRIPT)
ab = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ab)


def _rig(faces=None) -> Rig:
    return rig_from_dict({
        "tag_family": "tag36h11",
        "cube": {"edge": 0.15, "tag_size": 0.13,
                 "faces": faces or {"+x": 0, "-x": 1, "+y": 2, "-y": 3, "+z": 4,
                                    "-z": {"id": 5, "rot_deg": 90}}},
        "mount": {"xyz": [0.1, -0.05, 0.5], "quat_wxyz": [0.9238795, 0.0, 0.3826834, 0.0]},
    })


def _look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_cam_world (4, 4) [m] of an OpenCV camera at eye looking at target (world z up)."""
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_world_cam = np.stack([x, y, z], axis=1)
    return geo.invert(geo.make_T(R_world_cam, np.asarray(eye, float)))


def _render_cube(rig: Rig, K: np.ndarray, T_cam_cube: np.ndarray, size=(960, 540)) -> np.ndarray:
    """Grey image of the cube's tags (official orientation, 1 white cell around each tag),
    each face warped with the exact homography, 4x supersampled; faces facing the camera only."""
    ss = 4
    Ks = K.copy()
    Ks[:2] *= ss
    Ks[0, 2] = K[0, 2] * ss + (ss - 1) / 2.0  # pixel centres of the big image
    Ks[1, 2] = K[1, 2] * ss + (ss - 1) / 2.0
    W, H = size[0] * ss, size[1] * ss
    img = np.full((H, W), 110, np.uint8)
    cell_px = 32
    for tag in rig.tags:
        T_cam_tag = T_cam_cube @ tag.T_cube_tag
        n_cam, p_cam = T_cam_tag[:3, 2], T_cam_tag[:3, 3]
        if n_cam @ p_cam >= 0:  # back face
            continue
        tex = np.pad(tag36h11_bits(tag.id).astype(np.uint8) * 255, 1, constant_values=255)
        tex = np.kron(tex, np.ones((cell_px, cell_px), np.uint8))
        n = tex.shape[0]
        c = tag.size / 8.0
        # texture corners (pixel-edge coordinates) -> tag-frame points (x right, y up) [m]
        src = np.array([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]], np.float32)
        pts = np.array([[-5 * c, 5 * c, 0], [5 * c, 5 * c, 0], [5 * c, -5 * c, 0], [-5 * c, -5 * c, 0]])
        p = (pts @ T_cam_tag[:3, :3].T + T_cam_tag[:3, 3]) @ Ks.T
        dst = (p[:, :2] / p[:, 2:]).astype(np.float32)
        Hm = cv2.getPerspectiveTransform(src, dst)
        warped = cv2.warpPerspective(tex, Hm, (W, H), flags=cv2.INTER_LINEAR)
        mask = cv2.warpPerspective(np.full_like(tex, 255), Hm, (W, H), flags=cv2.INTER_NEAREST)
        img[mask > 0] = warped[mask > 0]
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


# ---------------------------------------------------------------------------- config writer
def test_config_round_trip_and_units():
    rig = _rig()
    cfg = ab.aprilcube_config(rig)
    assert cfg["dict"] == "apriltag_36h11" and cfg["marker_pixels"] == 8
    assert cfg["tag_ids"] == [0, 1, 2, 3, 4, 5]
    assert cfg["tag_size_mm"] == pytest.approx(130.0)
    assert cfg["box_dims"] == pytest.approx([150.0] * 3)
    json.dumps(cfg)  # a plain JSON file
    back = ab.corners_from_config(cfg)
    for tag in rig.tags:
        np.testing.assert_allclose(back[tag.id], tag.corners_cube(), atol=1e-12)
        mm = np.asarray(next(m for m in cfg["markers"] if m["id"] == tag.id)["corners_mm"])
        # mm, on the face plane 75 mm from the cube centre, 130 mm edges
        assert np.allclose(np.abs(mm @ tag.T_cube_tag[:3, 2]), 75.0)
        assert np.allclose(np.linalg.norm(np.diff(mm, axis=0, append=mm[:1]), axis=1), 130.0)


def test_config_corner_order_is_aruco_order():
    """aruco's corner k = pupil corner (1, 0, 3, 2)[k]: on the +z face (tag x = cube x, y = cube
    y) aruco's first corner is the official tag's bottom-right, (+s, -s)."""
    cfg = ab.aprilcube_config(_rig())
    m = next(m for m in cfg["markers"] if m["id"] == 4)
    assert m["face"] == "+Z" and m["normal"] == pytest.approx([0, 0, 1])
    np.testing.assert_allclose(m["corners_mm"], [[65, -65, 75], [-65, -65, 75], [-65, 65, 75],
                                                 [65, 65, 75]], atol=1e-9)
    faces = {m["id"]: m["face"] for m in cfg["markers"]}
    assert faces == {0: "+X", 1: "-X", 2: "+Y", 3: "-Y", 4: "+Z", 5: "-Z"}


def test_face_names_of_tilted_and_odd_tags():
    assert ab.face_name([0.0, math.sin(0.3), math.cos(0.3)]) == "+Z"    # 17 deg off: still +Z
    assert ab.face_name([0.0, math.sin(0.33), -math.cos(0.33)]) == "-Z"  # 19 deg off
    assert ab.face_name([math.sin(0.4), 0.0, -math.cos(0.4)]) is None    # 23 deg off: none
    tag = RigTag(9, 0.05, geo.make_T(cv2.Rodrigues(np.array([0.0, 0.6, 0.0]))[0], [0.0, 0.0, 0.05]))
    rig = Rig(None, "tag36h11", (tag,), np.eye(4))
    cfg = ab.aprilcube_config(rig)
    assert cfg["markers"][0]["face"] == "tag9"  # 34 deg off every axis: no face check
    assert cfg["tag_size_mm"] == pytest.approx(50.0)


def test_config_rejects_family_without_aruco_dictionary():
    from mocap_gt.core.errors import ConfigError

    rig = Rig(None, "tagStandard41h12", _rig().tags, np.eye(4))
    with pytest.raises(ConfigError, match="tagStandard41h12"):
        ab.aprilcube_config(rig)


@pytest.mark.parametrize("eye", [(0.45, -0.35, 0.30), (-0.40, 0.30, 0.45)])
def test_aruco_with_config_corners_recovers_cube_pose(eye):
    """The order and frame for real: cv2.aruco (aprilcube's detector) on a rendered cube, PnP on
    the config's corners_mm -> the true T_cam_cube (mm-level, 3 faces seen). The pupil order
    (no permutation) must fail, so the test would catch a wrong conversion."""
    rig = _rig()
    K = np.array([[800.0, 0, 479.5], [0, 800.0, 269.5], [0, 0, 1]])
    T_cam_cube = _look_at(np.array(eye), np.zeros(3))
    img = _render_cube(rig, K, T_cam_cube)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX  # as aprilcube's default preset
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11),
                                  params)
    corners, ids, _ = det.detectMarkers(img)
    assert ids is not None and len(ids) == 3
    cfg = ab.aprilcube_config(rig)
    obj = {m["id"]: np.asarray(m["corners_mm"]) / 1000.0 for m in cfg["markers"]}
    pupil = {t.id: t.corners_cube() for t in rig.tags}

    def solve(table):
        o = np.concatenate([table[int(i)] for i in ids.ravel()])
        p = np.concatenate([c.reshape(4, 2) for c in corners]).astype(np.float64)
        ok, rvec, tvec = cv2.solvePnP(o, p, K, None, flags=cv2.SOLVEPNP_SQPNP)
        assert ok
        T = geo.T_from_rvec(rvec.ravel(), tvec.ravel())
        proj, _ = cv2.projectPoints(o, rvec, tvec, K, None)
        return T, float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - p) ** 2, axis=1))))

    T, rms = solve(obj)
    t_err, r_err = geo.pose_error(T, T_cam_cube)
    print(f"rms {rms:.3f} px, t {t_err * 1e3:.3f} mm, r {math.degrees(r_err):.4f} deg")
    assert rms < 0.5
    assert t_err < 2e-3 and math.degrees(r_err) < 0.3
    _, rms_wrong = solve(pupil)
    assert rms_wrong > 5.0


# ---------------------------------------------------------------------------- comparison
def _frame(i, d, visible=True, yaw=0.0):
    R = cv2.Rodrigues(np.array([0.0, yaw, 0.0]))[0]
    T = geo.make_T(R, [0.1, 0.0, d])
    return {"index": i, "time_s": i / 30.0, "T_cam_object": T.reshape(-1).tolist(),
            "visible_tags": {"0": 40.0} if visible else {}}


def _truth(tmp_path, frames):
    (tmp_path / "gt.json").write_text(json.dumps({"frames": frames}))
    return read_gt(tmp_path)


def test_compare_bands_errors_and_shares(tmp_path):
    rig = _rig()
    T_oc = rig.T_object_cube
    dists = [0.5, 1.2, 1.8, 2.5, 3.5, 4.5, 5.5, 5.9]
    gt = {"frames": [_frame(i, d, visible=(i != 7), yaw=0.1 * i) for i, d in enumerate(dists)]}
    off = geo.make_T(cv2.Rodrigues(np.array([0.0, 0.0, math.radians(0.5)]))[0], [0.002, 0.0, 0.0])
    est = {}
    for f in gt["frames"]:
        i = f["index"]
        if i in (2, 6):  # unlabelled
            continue
        T_true = np.asarray(f["T_cam_object"]).reshape(4, 4)
        T_obj = T_true @ off if i in (3, 4) else T_true  # 2 mm + 0.5 deg in the 2-4 m band
        est[i] = T_obj @ T_oc  # the estimator's output is T_cam_cube
    acc = ab.compare(est, _truth(tmp_path, gt["frames"]), T_oc, predicted={7})
    assert list(acc) == ["1-2 m", "2-4 m", "4-6 m", "all"]
    b = acc["1-2 m"]
    assert (b["frames"], b["labelled"], b["labelled_share"]) == (2, 1, 0.5)
    assert b["t_median_mm"] == pytest.approx(0.0, abs=1e-9)
    b = acc["2-4 m"]
    assert (b["frames"], b["labelled"]) == (2, 2)
    assert b["t_median_mm"] == pytest.approx(2.0, abs=1e-9)
    assert b["r_median_deg"] == pytest.approx(0.5, abs=1e-9)
    assert b["t_median_pct"] == pytest.approx(np.median([0.2 / np.hypot(0.1, 2.5), 0.2 / np.hypot(0.1, 3.5)]), rel=1e-6)
    b = acc["4-6 m"]
    assert (b["frames"], b["frames_visible"], b["labelled"], b["predicted"]) == (3, 2, 2, 1)
    assert b["labelled_share_visible"] == pytest.approx(0.5)  # 4.5 m labelled, 5.5 m missed
    a = acc["all"]
    assert (a["frames"], a["labelled"]) == (8, 6)  # 0.5 m frame: in "all" only
    assert a["t_max_mm"] == pytest.approx(2.0, abs=1e-9)


def test_compare_empty_band_and_markdown(tmp_path):
    acc = ab.compare({}, _truth(tmp_path, [_frame(0, 1.5), _frame(1, 1.6)]), np.eye(4))
    assert acc["1-2 m"]["labelled"] == 0 and acc["1-2 m"]["t_median_mm"] is None
    assert acc["2-4 m"]["frames"] == 0 and acc["2-4 m"]["labelled_share"] is None
    result = {"aprilcube_version": "0.3.1", "cv2_version": "4.x", "cv2_threads": 2,
              "settings": {"enable_filter": True, "fast": False, "camera_handling": "dist"},
              "video": {"resolution": [640, 360]}, "frames": 2, "labelled": 0, "fps": 10.0,
              "ms_per_frame": {"median": 100.0}, "cpu_s_per_frame": 0.15,
              "machine": {"loadavg_1_5_15": [1.5, 1.0, 1.0]}, "accuracy": acc}
    md = ab.markdown_table(result)
    assert "10.00 frames/s" in md and "0.150 CPU-s/frame; load avg 1.5" in md and "| 2-4 m | 0 | 0 (0) | - |" in md
    assert ab.markdown_table({"skipped": "offline"}) == "aprilcube: skipped: offline"


def test_skip_when_venv_cannot_be_made(tmp_path, monkeypatch):
    """ensure_venv reports a reason instead of raising (no network used: pip is made to fail)."""
    import subprocess

    calls = []

    def fake_run(cmd, **kw):
        calls.append(cmd)
        return subprocess.CompletedProcess(cmd, 1, "", "ERROR: No matching distribution found\n")

    monkeypatch.setattr(ab.subprocess, "run", fake_run)
    py, reason = ab.ensure_venv(tmp_path / "venv")
    assert py is None and "python -m venv failed" in reason and "No matching distribution" in reason
    assert calls and calls[0][1:3] == ["-m", "venv"]


def test_main_writes_skip_json_and_exits_0(tmp_path, monkeypatch, capsys):
    """The CLI path when the venv cannot be set up: exit 0, {"skipped": reason} JSON, one line."""
    from mocap_gt.core.camera import pinhole_camera
    from mocap_gt.io.kalibr import write_camchain
    from mocap_gt.io.video import VideoWriter

    with VideoWriter(tmp_path / "v.mp4", 30.0, (320, 240)) as vw:
        for _ in range(3):
            vw.write(np.full((240, 320, 3), 128, np.uint8))
    write_camchain(tmp_path / "camchain.yaml", [pinhole_camera(300.0, 300.0, 159.5, 119.5, (320, 240))])
    (tmp_path / "rig.yaml").write_text("tag_family: tag36h11\ncube: {edge: 0.15, tag_size: 0.13, "
                                       "faces: {+x: 0, +z: 4}}\n")
    monkeypatch.setattr(ab, "ensure_venv", lambda venv, **kw: (None, "pip install failed: offline"))
    out = tmp_path / "res" / "ac.json"
    rc = ab.main(["--video", str(tmp_path / "v.mp4"), "--camera", str(tmp_path / "camchain.yaml"),
                  "--rig", str(tmp_path / "rig.yaml"), "--venv", str(tmp_path / "venv"),
                  "--json", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["skipped"] == "pip install failed: offline" and res["method"] == "aprilcube"
    assert "aprilcube: skipped: pip install failed: offline" in capsys.readouterr().out
    # bad input is an error, not a skip
    rc = ab.main(["--video", str(tmp_path / "missing.mp4"), "--camera", str(tmp_path / "camchain.yaml"),
                  "--rig", str(tmp_path / "rig.yaml"), "--json", str(tmp_path / "x.json")])
    assert rc == 2 and not (tmp_path / "x.json").exists()
