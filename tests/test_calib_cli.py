"""End-to-end runs of ``mocap-gt calibrate`` / ``mocap-gt target detect`` on a small rendered
recording, and every bad input of issue 3 through the CLI."""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from mocap_gt.cli import main
from mocap_gt.io.kalibr import read_camchain


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    from mocap_gt.synth.calibration import render_calibration_recording

    out = tmp_path_factory.mktemp("synth_calib")
    r = render_calibration_recording(out, model="pinhole-radtan", resolution=(640, 360), frames=36,
                                     fps=3.0, seed=3, progress=False)
    return r


def _run(argv, capsys):
    code = main(argv)
    cap = capsys.readouterr()
    return code, cap.out, cap.err


@pytest.mark.e2e
def test_calibrate_video_end_to_end(rec, tmp_path, capsys):
    out = tmp_path / "calib" / "cam.yaml"
    code, so, se = _run(["calibrate", str(rec.video), "--target", str(rec.target), "--model",
                         "pinhole-radtan", "--out", str(out), "--report", str(tmp_path / "rep"),
                         "--no-progress"], capsys)
    assert code == 0, se
    assert "reprojection error" in so and "model pinhole-radtan" in so
    cam = read_camchain(out)
    true = rec.camera
    assert np.all(np.abs(np.array(cam.intrinsics[:2]) / true.intrinsics[:2] - 1) < 5e-3)
    assert np.all(np.abs(np.array(cam.intrinsics[2:]) - true.intrinsics[2:]) < 2.0)
    # the camchain is read back identically (same floats as the report's)
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert list(cam.intrinsics) == rep["camera"]["intrinsics"]
    assert list(cam.distortion) == rep["camera"]["distortion"]
    assert list(cam.resolution) == [640, 360]
    txt = (tmp_path / "calib" / "cam-results-cam.txt").read_text()
    m = re.search(r"^    reprojection error: \[(-?\d+\.\d{6}), (-?\d+\.\d{6})\] \+- "
                  r"\[(\d+\.\d{6}), (\d+\.\d{6})\]$", txt, re.M)
    assert m, txt
    assert np.allclose([float(v) for v in m.groups()],
                       rep["reprojection_error_px"]["mean"] + rep["reprojection_error_px"]["std"],
                       atol=1e-6)
    assert txt.startswith("Calibration results \n====================\nCamera-system parameters:\n"
                          "cam0 (/cam0/image_raw):\n    type: <class 'aslam_cv.libaslam_cv_python."
                          "DistortedPinholeCameraGeometry'>\n")
    assert "  Type: aprilgrid\n  Tags: \n    Rows: 6\n    Cols: 6\n    Size: 0.083 [m]\n" in txt
    for name in ("reprojection_errors.png", "error_over_image.png", "polar_error.png",
                 "azimuthal_error.png", "coverage.png", "uncertainty.png"):
        img = cv2.imread(str(tmp_path / "rep" / name))
        assert img is not None and img.shape[0] > 200, name
    assert rep["views_used"] >= 5 and rep["recording"]["n_frames_examined"] == 36
    # issue 17: the uncertainty section follows Kalibr's last line (the target's spacing)
    kalibr_end = txt.index("    Spacing ")
    ours = txt.index("Projection uncertainty (mocap_gt extension")
    assert ours > kalibr_end and "verdict:" in txt[ours:]
    pu = rep["projection_uncertainty"]
    sig = np.array(pu["sigma_px"], dtype=float)
    assert sig.shape == (len(pu["v"]), len(pu["u"])) and np.nanmax(sig) > 0
    assert pu["p95_px"] == pytest.approx(np.nanpercentile(sig, 95), rel=1e-3)
    assert pu["verdict"] in so and isinstance(pu["good_enough"], bool)
    # the true model lies within 3 predicted sigma over most of the image
    uu, vv = np.meshgrid(pu["u"], pu["v"])
    uv = np.stack([uu.ravel(), vv.ravel()], 1)
    rays, ok = true.unproject(uv)
    q, _ = cam.project(np.where(ok[:, None], rays, [0.0, 0.0, 1.0]))
    d = np.linalg.norm(q - uv, axis=1)
    assert np.mean(d[ok] <= 3 * sig.ravel()[ok]) >= 0.9


@pytest.mark.e2e
def test_calibrate_kalibr_image_folder(rec, tmp_path, capsys):
    from mocap_gt.io.video import VideoReader

    cam0 = tmp_path / "kalibr" / "cam0"
    cam0.mkdir(parents=True)
    with VideoReader(rec.video) as r:
        for f in r.frames(gray=True):
            cv2.imwrite(str(cam0 / f"{1403709395000000000 + int(f.time_s * 1e9)}.png"), f.image)
    out = tmp_path / "k.yaml"
    code, so, se = _run(["calibrate", str(tmp_path / "kalibr"), "--target", str(rec.target),
                         "--out", str(out), "--model", "pinhole-equi", "--no-progress"], capsys)
    assert code == 0, se
    cam = read_camchain(out)
    assert cam.model == "pinhole-equi"
    # an equidistant fit of the radtan lens: same focal scale near the centre
    assert abs(cam.intrinsics[0] / rec.camera.intrinsics[0] - 1) < 0.03


@pytest.mark.e2e
def test_target_detect_json(rec, tmp_path, capsys):
    gt = json.loads(rec.gt.read_text())
    code, so, se = _run(["target", "detect", str(rec.video), "--target", str(rec.target), "--json",
                         "--max-frames", "12"], capsys)
    assert code == 0, se
    doc = json.loads(so)
    assert doc["frames_examined"] == 12 and doc["pixel_convention"].startswith("opencv")
    fr = max(doc["frames"], key=lambda f: len(f.get("tags", [])))
    assert len(fr["tags"]) >= 7
    T = np.array(gt["frames"][fr["frame"]]["T_cam_target"]).reshape(4, 4)
    for tag in fr["tags"]:
        P = np.array(tag["target_points"])
        uv, _ = rec.camera.project(P @ T[:3, :3].T + T[:3, 3])
        err = np.linalg.norm(np.array(tag["corners_px"]) - uv, axis=1)
        assert np.all(err[np.array(tag["observed"])] < 1.0), (tag["id"], err)


# ---------------------------------------------------------------------------- bad inputs
def _noise_video(path: Path, n: int):
    from mocap_gt.io.video import VideoWriter

    rng = np.random.default_rng(0)
    with VideoWriter(path, 10, (320, 180)) as w:
        for _ in range(n):
            w.write((rng.random((180, 320, 3)) * 255).astype(np.uint8))


@pytest.mark.e2e
def test_no_target(rec, tmp_path, capsys):
    v = tmp_path / "noise.mp4"
    _noise_video(v, 8)
    code, so, se = _run(["calibrate", str(v), "--target", str(rec.target), "--out",
                         str(tmp_path / "c.yaml"), "--no-progress"], capsys)
    assert code == 3
    assert "0 of 8 frames had the target (expected aprilgrid tag36h11, 2-bit border" in se
    assert len(se.strip().splitlines()) == 1
    assert not (tmp_path / "c.yaml").exists()


@pytest.mark.e2e
def test_too_few_views(rec, tmp_path, capsys):
    code, so, se = _run(["calibrate", str(rec.video), "--target", str(rec.target), "--out",
                         str(tmp_path / "c.yaml"), "--max-frames", "3", "--no-progress"], capsys)
    assert code == 3
    assert re.search(r"too few usable views: [0-3] of 3 frames show at least 7 tags .*at least 5 "
                     r"needed", se), se


@pytest.mark.e2e
def test_truncated_video_uses_frames_before_damage(rec, tmp_path, capsys):
    from mocap_gt.io.video import VideoReader, VideoWriter

    mkv = tmp_path / "rec.mkv"
    with VideoReader(rec.video) as r, VideoWriter(mkv, 3.0, (640, 360)) as w:
        for f in r.frames(gray=False):
            w.write(f.image)
    data = mkv.read_bytes()
    cut = tmp_path / "cut.mkv"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    out = tmp_path / "c.yaml"
    code, so, se = _run(["calibrate", str(cut), "--target", str(rec.target), "--out", str(out),
                         "--no-progress"], capsys)
    assert code == 2
    assert "truncated" in se and "calibrated from the" in se
    assert out.exists()  # results from the frames before the damage are written
    n = int(re.search(r"calibrated from the (\d+) frames", se).group(1))
    assert 10 <= n < 36


@pytest.mark.e2e
def test_unreadable_video(rec, tmp_path, capsys):
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"this is not a video" * 100)
    code, so, se = _run(["calibrate", str(bad), "--target", str(rec.target), "--out",
                         str(tmp_path / "c.yaml")], capsys)
    assert code == 2 and "bad.mp4" in se and "video" in se


@pytest.mark.e2e
def test_wrong_target_yaml(rec, tmp_path, capsys):
    t = tmp_path / "t.yaml"
    t.write_text("target_type: aprilgrid\ntagCols: 6\ntagRows: 6\ntagSize: 1\ntagSpacing: 0.3\n")
    code, so, se = _run(["calibrate", str(rec.video), "--target", str(t), "--out",
                         str(tmp_path / "c.yaml")], capsys)
    assert code == 2 and "key 'tagSize'" in se
    t.write_text("target_type: aprilgrid\ntagCols: 6\ntagRows: 6\ntagSize: 0.08\n")
    code, so, se = _run(["target", "detect", str(rec.video), "--target", str(t)], capsys)
    assert code == 2 and "key 'tagSpacing'" in se and "missing" in se


@pytest.mark.e2e
def test_missing_aprilgrid_package_names_the_install_step(tmp_path, capsys, monkeypatch):
    """pyproject.toml cannot declare `aprilgrid` (installed with --no-deps): without it, both
    commands stop on an aprilgrid target with one line naming the command that installs it."""
    monkeypatch.setitem(sys.modules, "aprilgrid", None)          # as if not installed
    img = tmp_path / "frame.png"
    cv2.imwrite(str(img), np.full((120, 160), 128, np.uint8))
    target = Path(__file__).resolve().parents[1] / "calib" / "targets" / "aprilgrid_6x6_83mm.yaml"
    for argv in (["target", "detect", str(img), "--target", str(target)],
                 ["calibrate", str(tmp_path), "--target", str(target), "--out", str(tmp_path / "c.yaml")]):
        code, so, se = _run(argv, capsys)
        lines = se.strip().splitlines()
        assert code == 1 and len(lines) == 1, se
        assert "pip install --no-deps 'aprilgrid>=0.5'" in lines[0] and "Traceback" not in se
    assert not (tmp_path / "c.yaml").exists()


@pytest.mark.e2e
def test_missing_recording(rec, tmp_path, capsys):
    code, so, se = _run(["calibrate", str(tmp_path / "nope.mp4"), "--target", str(rec.target),
                         "--out", str(tmp_path / "c.yaml")], capsys)
    assert code == 2 and "not found" in se


@pytest.mark.parametrize("opt,val,msg", [("--working-distance", "0", "--working-distance"),
                                         ("--time-budget", "-1", "--time-budget"),
                                         ("--max-blur", "-2", "--max-blur")])
def test_bad_trust_options_are_one_line_errors(rec, tmp_path, capsys, opt, val, msg):
    code, so, se = _run(["calibrate", str(rec.video), "--target", str(rec.target),
                         "--out", str(tmp_path / "c.yaml"), opt, val, "--no-progress"], capsys)
    assert code == 2 and msg in se and "Traceback" not in se
    assert not (tmp_path / "c.yaml").exists()


@pytest.mark.e2e  # a rendered recording through a whole stage
def test_keyframe_fast_path_matches_full_decode(rec, tmp_path):
    """Videos with enough key frames are scanned by decoding key frames only; the frames and
    detections are those of a full decode at the same indices."""
    import av

    from mocap_gt.calib.scan import scan_recording
    from mocap_gt.io.kalibr import read_target
    from mocap_gt.io.video import VideoReader

    v = tmp_path / "k2.mp4"
    with VideoReader(rec.video) as r, av.open(str(v), "w") as c:
        s = c.add_stream("libx264", rate=3)
        s.width, s.height, s.pix_fmt = 640, 360, "yuv420p"
        s.options = {"crf": "18", "x264-params": "keyint=2:min-keyint=2:bframes=1:scenecut=0"}
        for f in r.frames(gray=False):
            for p in s.encode(av.VideoFrame.from_ndarray(f.image, format="bgr24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    tgt = read_target(rec.target)
    fast = scan_recording(v, tgt, progress=False, min_keyframes=10)
    assert fast.kind == "video (key frames)"
    assert [o.frame for o in fast.observations] == list(range(0, 36, 2))
    full = {o.frame: o for o in scan_recording(v, tgt, every=1, progress=False).observations}
    for o in fast.observations:
        assert np.array_equal(o.point_ids, full[o.frame].point_ids)
        assert np.allclose(o.image_points, full[o.frame].image_points)
        assert abs(o.time_s - full[o.frame].time_s) < 1e-9
    # the demuxing fallback (containers that cannot seek) gives the same frames
    from mocap_gt.calib.scan import _keyframes
    from mocap_gt.io.video import VideoReader as VR

    imgs = {f.index: f.image for f in VR(v).frames(gray=True)}
    got = list(_keyframes(v, 2, 3.0, []))
    assert [i for i, _, _ in got] == list(range(0, 36, 4))
    assert all(np.array_equal(img, imgs[i]) for i, _, img in got)


@pytest.mark.e2e
def test_calibrate_radtan8_writes_the_extension_model(rec, tmp_path, capsys):
    """--model pinhole-radtan8 (OpenCV's rational model, not read by Kalibr) on a radtan lens:
    the camchain says distortion_model radtan8 with 8 coefficients and reads back; the focal
    lengths and principal point match the true radtan lens (radtan8 contains radtan)."""
    import yaml

    out = tmp_path / "r8.yaml"
    code, so, se = _run(["calibrate", str(rec.video), "--target", str(rec.target), "--model",
                         "pinhole-radtan8", "--max-frames", "12", "--out", str(out),
                         "--no-progress"], capsys)
    assert code == 0, se
    assert "model pinhole-radtan8" in so
    d = yaml.safe_load(out.read_text())["cam0"]
    assert d["distortion_model"] == "radtan8" and len(d["distortion_coeffs"]) == 8
    cam = read_camchain(out)
    assert cam.model == "pinhole-radtan8"
    true = np.array(rec.camera.fu_fv_pu_pv)
    est = np.array(cam.fu_fv_pu_pv)
    assert np.all(np.abs(est[:2] / true[:2] - 1) < 5e-3), est
    assert np.all(np.abs(est[2:] - true[2:]) < 2.0), est
    assert "mocap_gt_extension_not_kalibr" in (tmp_path / "r8-results-cam.txt").read_text()


@pytest.mark.e2e
def test_min_views_outlier_option(rec, tmp_path, capsys):
    """--min-views-outlier: Kalibr's outlier rule runs only with more views than N (default 20:
    applied to this recording's views); with a larger N it is skipped and the summary says so;
    a negative value is a one-line input error."""
    # --max-blur 4: the swept (never still) recording keeps more than 20 views, so the rule runs
    base = ["calibrate", str(rec.video), "--target", str(rec.target), "--no-progress",
            "--max-blur", "4"]
    code, so, se = _run(base + ["--out", str(tmp_path / "a.yaml"), "--report", str(tmp_path / "rep")],
                        capsys)
    assert code == 0, se
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    n = rep["views_used"]
    assert n > 20 and rep["outlier_rule"] == "applied"
    assert re.search(r"rms \d+\.\d+ px, \d+ outlier corners removed", so), so
    code, so, se = _run(base + ["--out", str(tmp_path / "b.yaml"), "--min-views-outlier", str(n)],
                        capsys)
    assert code == 0, se
    assert f"outlier rejection off ({n} views <= {n}, Kalibr's --min-views-outlier)" in so
    code, so, se = _run(base + ["--out", str(tmp_path / "c.yaml"), "--min-views-outlier", "-1"], capsys)
    assert code == 2 and "--min-views-outlier must be >= 0" in se and "Traceback" not in se
    assert not (tmp_path / "c.yaml").exists()
