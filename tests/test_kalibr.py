"""Kalibr camchain and target YAML files: exact format, round trips, checks with file + key."""
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from mocap_gt.core.camera import Camera
from mocap_gt.core.errors import ConfigError, InputError
from mocap_gt.io.kalibr import AprilGridTarget, CheckerboardTarget, read_camchain, read_camchain_entries, read_target, write_camchain, write_target

REPO = Path(__file__).resolve().parents[1]

EUROC_CAM0 = Camera("pinhole-radtan", (458.654, 457.296, 367.215, 248.375),
                    (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05), (752, 480))
CAMERAS = [
    EUROC_CAM0,
    Camera("pinhole-equi", (1736.4237580936963, 1736.1234, 1919.5000000000002, 1079.5),
           (0.0123456789012345, -0.00321, 1e-05, -3.3e-07), (3840, 2160)),
    Camera("pinhole", (500.0, 500.0, 319.5, 239.5), (), (640, 480)),
    Camera("ds", (-0.2113, 0.5893, 310.1, 310.2, 481.3, 270.9), (), (960, 540)),
    Camera("eucm", (0.63, 1.04, 350.0, 349.5, 480.0, 270.0), (), (960, 540)),
]


def _write(tmp_path, text, name="camchain.yaml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


@pytest.mark.parametrize("cam", CAMERAS, ids=[c.model for c in CAMERAS])
def test_camchain_write_read_is_identity(tmp_path, cam):
    p = write_camchain(tmp_path / "out" / "camchain.yaml", cam)
    back = read_camchain(p)
    assert back == cam  # exact: floats are written with repr precision
    assert back.intrinsics == cam.intrinsics and back.distortion == cam.distortion


def test_camchain_round_trip_is_exact_for_any_float(tmp_path):
    rng = np.random.default_rng(0)
    for i in range(100):
        dist = tuple(rng.choice([-1.0, 1.0], 4) * 10.0 ** rng.uniform(-300, 300, 4))
        cam = Camera("pinhole-radtan", tuple(rng.uniform(1, 5000, 2)) + tuple(rng.uniform(0, 5000, 2)),
                     dist, (4000, 3000))
        assert read_camchain(write_camchain(tmp_path / "c.yaml", cam)) == cam
    # extreme floats (focal lengths at the accepted bounds, 1 px .. 1e6 px)
    odd = Camera("pinhole-radtan", (999999.9999999999, 1.0, 0.0, 5e-324), (1e-5, 0.0, -0.0, 1e300), (4, 3))
    assert read_camchain(write_camchain(tmp_path / "c.yaml", odd)) == odd


def test_camchain_text_is_what_kalibr_writes(tmp_path):
    p = write_camchain(tmp_path / "c.yaml", EUROC_CAM0)
    assert p.read_text() == textwrap.dedent("""\
        cam0:
          cam_overlaps: []
          camera_model: pinhole
          distortion_coeffs: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
          distortion_model: radtan
          intrinsics: [458.654, 457.296, 367.215, 248.375]
          resolution: [752, 480]
          rostopic: /cam0/image_raw
        """)
    equi = write_camchain(tmp_path / "e.yaml", CAMERAS[1]).read_text()
    assert "camera_model: pinhole" in equi and "distortion_model: equidistant" in equi
    ds = yaml.safe_load(write_camchain(tmp_path / "d.yaml", CAMERAS[3]).read_text())["cam0"]
    assert ds["camera_model"] == "ds" and ds["distortion_model"] == "none"
    assert ds["intrinsics"] == [-0.2113, 0.5893, 310.1, 310.2, 481.3, 270.9]
    assert ds["distortion_coeffs"] == []


def test_read_kalibr_stereo_camchain(tmp_path):
    # the layout of a two-camera kalibr_calibrate_cameras output (EuRoC numbers, INDEX.md §7)
    p = _write(tmp_path, """\
        cam0:
          cam_overlaps: [1]
          camera_model: pinhole
          distortion_coeffs: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
          distortion_model: radtan
          intrinsics: [458.654, 457.296, 367.215, 248.375]
          resolution: [752, 480]
          rostopic: /cam0/image_raw
        cam1:
          T_cn_cnm1:
          - [0.9999972564778284, 0.002312067192432, 0.0003760081024, -0.110073808127187]
          - [-0.002317135723276, 0.999898048507103, 0.014089835846691, 0.000399121547014]
          - [-0.000343393120525, -0.014090668452714, 0.999900662638082, -0.000853702503357]
          - [0.0, 0.0, 0.0, 1.0]
          cam_overlaps: [0]
          camera_model: pinhole
          distortion_coeffs: [-0.28368365, 0.07451284, -0.00010473, -3.555907e-05]
          distortion_model: radtan
          intrinsics: [457.587, 456.134, 379.999, 255.238]
          resolution: [752, 480]
          rostopic: /cam1/image_raw
        """)
    entries = read_camchain_entries(p)
    assert [e.name for e in entries] == ["cam0", "cam1"]
    assert entries[0].camera == EUROC_CAM0 and entries[0].cam_overlaps == (1,)
    assert entries[1].rostopic == "/cam1/image_raw"
    assert entries[1].T_cn_cnm1[0, 3] == pytest.approx(-0.110073808127187)
    assert read_camchain(p, 1).intrinsics == (457.587, 456.134, 379.999, 255.238)
    assert read_camchain(p, "cam1") == entries[1].camera
    with pytest.raises(ConfigError, match="cam2"):
        read_camchain(p, 2)
    out = write_camchain(tmp_path / "again.yaml", entries)
    again = read_camchain_entries(out)
    assert [e.camera for e in again] == [e.camera for e in entries]
    np.testing.assert_array_equal(again[1].T_cn_cnm1, entries[1].T_cn_cnm1)
    assert again[0].cam_overlaps == (1,)


def test_old_wrapped_camchain_and_extra_keys(tmp_path):
    # pre-2022 Kalibr wrapped long lists; imu-cam tools add T_cam_imu, timeshift_cam_imu
    p = _write(tmp_path, """\
        cam0:
          T_cam_imu:
          - [1.0, 0.0, 0.0, 0.0]
          - [0.0, 1.0, 0.0, 0.0]
          - [0.0, 0.0, 1.0, 0.0]
          - [0.0, 0.0, 0.0, 1.0]
          cam_overlaps: []
          camera_model: pinhole
          distortion_coeffs: [-0.28340811, 0.07395907,
            0.00019359, 1.76187114e-05]
          distortion_model: radtan
          intrinsics: [458.654, 457.296, 367.215,
            248.375]
          resolution: [752, 480]
          rostopic: /cam0/image_raw
          timeshift_cam_imu: 0.001
        """)
    e = read_camchain_entries(p)[0]
    assert e.camera == EUROC_CAM0
    assert e.extra["timeshift_cam_imu"] == 0.001
    back = read_camchain_entries(write_camchain(tmp_path / "o.yaml", [e]))[0]
    assert back.extra == e.extra and back.camera == e.camera


GOOD = {"camera_model": "pinhole", "distortion_model": "radtan",
        "distortion_coeffs": [-0.28, 0.07, 0.0002, 1.7e-05],
        "intrinsics": [458.654, 457.296, 367.215, 248.375], "resolution": [752, 480],
        "rostopic": "/cam0/image_raw", "cam_overlaps": []}


@pytest.mark.parametrize("change, key, msg", [
    ({"intrinsics": [458, 457.296, 367.215, 248.375]}, "cam0.intrinsics", "float"),
    ({"intrinsics": [458.0, 457.296, -367.215, 248.375]}, "cam0.intrinsics", ">= 0"),
    ({"intrinsics": [458.0, 457.296, 367.215]}, "cam0.intrinsics", "4"),
    ({"intrinsics": "458 457 367 248"}, "cam0.intrinsics", ""),
    ({"camera_model": "kb4"}, "cam0.camera_model", "pinhole"),
    ({"camera_model": "omni", "intrinsics": [1.0, 458.0, 457.0, 367.0, 248.0]}, "cam0.camera_model",
     "not supported"),
    ({"distortion_model": "fov", "distortion_coeffs": [0.9]}, "cam0.distortion_model", "not supported"),
    ({"distortion_model": "plumb_bob"}, "cam0.distortion_model", "radtan"),
    ({"distortion_coeffs": [0.1, 0.2]}, "cam0.distortion_coeffs", "4"),
    ({"distortion_coeffs": [0.1, 0.2, "x", 0.0]}, "cam0.distortion_coeffs", ""),
    ({"resolution": [752.0, 480.0]}, "cam0.resolution", "ints"),
    ({"resolution": [752]}, "cam0.resolution", ""),
    ({"resolution": None}, "cam0.resolution", ""),
    ({"camera_model": "ds", "distortion_model": "none", "distortion_coeffs": [],
      "intrinsics": [0.1, 1.2, 300.0, 300.0, 480.0, 270.0]}, "cam0.intrinsics", "alpha"),
    ({"camera_model": "eucm", "distortion_model": "none", "distortion_coeffs": [],
      "intrinsics": [0.5, -1.0, 300.0, 300.0, 480.0, 270.0]}, "cam0.intrinsics", "beta"),
    ({"cam_overlaps": [0]}, "cam0.cam_overlaps", ""),
    ({"rostopic": 5}, "cam0.rostopic", ""),
])
def test_bad_camchain_names_file_and_key(tmp_path, change, key, msg):
    d = dict(GOOD, **change)
    d = {k: v for k, v in d.items() if v is not None}
    p = tmp_path / "bad-camchain.yaml"
    p.write_text(yaml.safe_dump({"cam0": d}, default_flow_style=None))
    with pytest.raises(ConfigError) as e:
        read_camchain(p)
    s = str(e.value)
    assert str(p) in s and f"key '{key}'" in s and msg in s, s


def test_bad_camchain_files(tmp_path):
    cases = {
        "missing.yaml": ({"cam0": {k: v for k, v in GOOD.items() if k != "intrinsics"}},
                         "cam0.intrinsics"),
        "nocam.yaml": ({"camera": GOOD}, "cam0"),
        "gap.yaml": ({"cam0": GOOD, "cam2": GOOD}, "cam2"),
        "notmap.yaml": ({"cam0": [1, 2]}, "cam0"),
    }
    for name, (data, key) in cases.items():
        p = tmp_path / name
        p.write_text(yaml.safe_dump(data))
        with pytest.raises(ConfigError, match=f"{name}.*key '{key}'"):
            read_camchain(p)
    p = tmp_path / "broken.yaml"
    p.write_text("cam0:\n  intrinsics: [1.0, 2.0\n")
    with pytest.raises(ConfigError, match="broken.yaml"):
        read_camchain(p)
    with pytest.raises(InputError, match="nothere.yaml.*cannot read"):
        read_camchain(tmp_path / "nothere.yaml")


def test_cli_style_one_line_error(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump({"cam0": dict(GOOD, intrinsics=[458, 457, 367, 248])}))
    with pytest.raises(ConfigError) as e:
        read_camchain(p)
    assert "\n" not in str(e.value) and e.value.exit_code == 2


# ------------------------------------------------------------------------------ targets
def test_shipped_aprilgrid_target():
    t = read_target(REPO / "calib/targets/aprilgrid_6x6_83mm.yaml")
    assert t == AprilGridTarget(6, 6, 0.083, 0.3)
    assert t.n_tags == 36
    pts = t.object_points()
    assert sorted(pts) == list(range(36))
    np.testing.assert_allclose(pts[0], [[0, 0, 0], [0.083, 0, 0], [0.083, 0.083, 0], [0, 0.083, 0]])
    pitch = 0.083 * 1.3
    # tag 7: column 1 (+x), row 1 (+y)
    np.testing.assert_allclose(pts[7][0], [pitch, pitch, 0.0], atol=1e-15)
    np.testing.assert_allclose(pts[35][2], [5 * pitch + 0.083, 5 * pitch + 0.083, 0.0], atol=1e-15)


def test_aprilgrid_matches_kalibr_grid_point_formula():
    # kalibr.md §2: grid point (r, c) of a 2R x 2C grid at x(c) = floor(c/2)(1+g)s + (c%2)s,
    # y(r) likewise; tag corner j of tag i is grid point point_index(i, j)
    t = AprilGridTarget(4, 5, 0.05, 0.25)
    C2 = 2 * t.tag_cols
    coord = lambda k: (k // 2) * (1 + t.tag_spacing) * t.tag_size + (k % 2) * t.tag_size
    seen = set()
    for i, corners in t.object_points().items():
        for j in range(4):
            idx = t.point_index(i, j)
            r, c = divmod(idx, C2)
            np.testing.assert_allclose(corners[j], [coord(c), coord(r), 0.0], atol=1e-15)
            seen.add(idx)
    assert seen == set(range(4 * t.n_tags))
    # the diagram of kalibr.md §2 (2 x 2 tags): tag 0 = points {0, 1, 5, 4}, tag 3 = {10, 11, 15, 14}
    t2 = AprilGridTarget(3, 2, 0.1, 0.3)
    assert [t2.point_index(0, j) for j in range(4)] == [0, 1, 5, 4]
    assert [t2.point_index(3, j) for j in range(4)] == [10, 11, 15, 14]
    with pytest.raises(KeyError):
        t.tag_corners(20)


@pytest.mark.parametrize("target", [AprilGridTarget(6, 6, 0.083, 0.3), AprilGridTarget(3, 7, 0.0123456789, 0.25),
                                    CheckerboardTarget(6, 9, 0.025, 0.0251)])
def test_target_write_read_identity(tmp_path, target):
    p = write_target(target, tmp_path / "t.yaml")
    assert read_target(p) == target
    d = yaml.safe_load(p.read_text())
    if isinstance(target, AprilGridTarget):
        assert d == {"target_type": "aprilgrid", "tagCols": target.tag_cols, "tagRows": target.tag_rows,
                     "tagSize": target.tag_size, "tagSpacing": target.tag_spacing}
    else:
        assert d == {"target_type": "checkerboard", "targetRows": 6, "targetCols": 9,
                     "rowSpacingMeters": 0.025, "colSpacingMeters": 0.0251}


def test_checkerboard_order_is_opencv_findChessboardCorners():
    t = read_target(REPO / "calib/targets/checkerboard_9x6_25mm.yaml")
    assert t == CheckerboardTarget(6, 9, 0.025, 0.025) and t.pattern_size == (9, 6)
    obj = t.object_points()
    assert obj.shape == (54, 3)
    # draw the board through a known homography (target metres -> pixels), a little tilted
    sq, px = 0.025, 1600.0
    H = np.array([[px, 0.08 * px, 120.0], [-0.05 * px, px * 0.95, 110.0], [0.0, 0.3, 1.0]])
    img = np.full((480, 640), 255, np.uint8)
    for r in range(-1, 6):
        for c in range(-1, 9):
            if (r + c) % 2 == 0:
                quad = np.array([[c, r], [c + 1, r], [c + 1, r + 1], [c, r + 1]], float) * sq
                q = cv2.perspectiveTransform(quad.reshape(-1, 1, 2), H).reshape(-1, 2)
                cv2.fillConvexPoly(img, np.round(q * 16).astype(np.int32), 0, cv2.LINE_AA, shift=4)
    found, corners = cv2.findChessboardCorners(img, t.pattern_size)
    assert found
    corners = cv2.cornerSubPix(img, corners, (5, 5), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)).reshape(-1, 2)
    expect = cv2.perspectiveTransform(obj[:, :2].reshape(-1, 1, 2), H).reshape(-1, 2)
    # OpenCV may start from either end of the board (180-degree symmetry of a 9 x 6 pattern)
    err = min(np.abs(corners - expect).max(), np.abs(corners[::-1] - expect).max())
    assert err < 0.3, err


@pytest.mark.parametrize("data, key, msg", [
    ({"target_type": "aprilgrid", "tagCols": 6, "tagRows": 6, "tagSize": 1, "tagSpacing": 0.3}, "tagSize", "float"),
    ({"target_type": "aprilgrid", "tagCols": 6, "tagRows": 6.0, "tagSize": 0.1, "tagSpacing": 0.3}, "tagRows", "integer"),
    ({"target_type": "aprilgrid", "tagCols": 2, "tagRows": 6, "tagSize": 0.1, "tagSpacing": 0.3}, "tagCols", ">= 3"),
    ({"target_type": "aprilgrid", "tagCols": 6, "tagRows": 6, "tagSize": -0.1, "tagSpacing": 0.3}, "tagSize", "> 0"),
    ({"target_type": "aprilgrid", "tagCols": 6, "tagRows": 6, "tagSize": 0.1, "tagSpacing": 0.0}, "tagSpacing", "> 0"),
    ({"target_type": "aprilgrid", "tagCols": 6, "tagRows": 6, "tagSize": 0.1, "tagSpacing": 26.4}, "tagSpacing", "ratio"),
    ({"target_type": "aprilgrid", "tagCols": 6, "tagRows": 6, "tagSize": 0.1}, "tagSpacing", "missing"),
    ({"tagCols": 6, "tagRows": 6, "tagSize": 0.1, "tagSpacing": 0.3}, "target_type", "missing"),
    ({"target_type": "charuco"}, "target_type", "aprilgrid or checkerboard"),
    ({"target_type": "circlegrid", "targetRows": 5, "targetCols": 5}, "target_type", "not supported"),
    ({"target_type": "checkerboard", "targetRows": 6, "targetCols": 9, "rowSpacingMeters": 0.025,
      "colSpacingMeters": 25}, "colSpacingMeters", "float"),
    ({"target_type": "checkerboard", "targetRows": True, "targetCols": 9, "rowSpacingMeters": 0.025,
      "colSpacingMeters": 0.025}, "targetRows", "integer"),
])
def test_bad_target_names_file_and_key(tmp_path, data, key, msg):
    p = tmp_path / "bad-target.yaml"
    p.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as e:
        read_target(p)
    s = str(e.value)
    assert str(p) in s and f"key '{key}'" in s and msg in s, s


def test_real_yac_target_file_uses_other_keys():
    root = Path(__file__).resolve().parents[2] / "shared" / "realdata"
    p = root / "chutsu_yac/yac/tests/test_data/calib/aprilgrid/target.yaml"
    if not p.exists():
        pytest.skip(f"../shared/realdata not found: {p}")
    # yac's snake_case keys are not Kalibr's: refused with the missing Kalibr key named
    with pytest.raises(ConfigError, match="key '(target_type|tagCols|tagRows|tagSize|tagSpacing)'"):
        with pytest.warns(UserWarning):
            read_target(p)


@pytest.mark.e2e
def test_cli_bad_target_and_camchain_one_line_errors(tmp_path, capsys):
    """End to end through the real CLI: exit code 2 and one stderr line naming file and key."""
    from mocap_gt.cli import main

    bad = tmp_path / "target.yaml"
    bad.write_text("target_type: aprilgrid\ntagCols: 6\ntagRows: 6\ntagSize: 83\ntagSpacing: 0.3\n")
    rc = main(["target", "detect", str(tmp_path / "img.png"), "--target", str(bad)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert str(bad) in err and "key 'tagSize'" in err, err

    cc = tmp_path / "camchain.yaml"
    cc.write_text(yaml.safe_dump({"cam0": dict(GOOD, resolution=[752.0, 480])}))
    rig = tmp_path / "rig.yaml"
    rig.write_text("tags:\n  - {id: 0, size: 0.1}\n")
    out = tmp_path / "out.yaml"
    rc = main(["rig", "calibrate", str(tmp_path / "v.mp4"), "--camera", str(cc), "--rig", str(rig),
               "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert str(cc) in err and "key 'cam0.resolution'" in err, err
    assert not out.exists()


def test_real_kalibr_checkerboard_image_pattern_size():
    """Kalibr's own test image: GridCalibrationTargetCheckerboard(8, 9) = targetRows 8, targetCols 9."""
    root = Path(__file__).resolve().parents[2] / "shared" / "realdata"
    p = root / "ethz-asl_kalibr/aslam_cv/aslam_cameras/test/testImageCheckerboard.jpg"
    if not p.exists():
        pytest.skip(f"../shared/realdata not found: {p}")
    t = CheckerboardTarget(8, 9, 0.1, 0.1)
    gray = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
    found, corners = cv2.findChessboardCorners(gray, t.pattern_size)
    assert found and len(corners) == len(t.object_points()) == 72
    # consecutive points of one row are neighbours; the row step is much larger
    c = corners.reshape(8, 9, 2)
    step_in_row = np.linalg.norm(np.diff(c, axis=1), axis=2).mean()
    jump = np.linalg.norm(c[1:, 0] - c[:-1, -1], axis=1).mean()
    assert jump > 3 * step_in_row


def test_binary_file_is_an_input_error(tmp_path):
    p = tmp_path / "camchain.yaml"
    p.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(40))
    with pytest.raises(InputError, match="not a text") as e:
        read_camchain(p)
    assert e.value.file == str(p)
