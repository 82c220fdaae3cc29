"""io/gopro.py: GoPro metadata of the two shared real clips (HERO5 on a Karma drone; MAX in HERO
mode with HyperSmooth + horizon levelling), the footage checks, the calibration sidecar, and
`mocap-gt process` / `calibrate` refusing or recording them."""
from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mocap_gt.cli import main
from mocap_gt.core.camera import Camera
from mocap_gt.core.errors import ConfigError, InputError
from mocap_gt.io import gopro
from mocap_gt.io.gopro import (CalibrationRecording, check_footage, has_gpmf_track,
                               read_calibration_sidecar, read_gopro_metadata, sidecar_path_for,
                               write_calibration_sidecar)
from mocap_gt.io.kalibr import write_camchain
from mocap_gt.io.video import VideoWriter

REPO = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "gopro_gpmf-parser"
HERO5 = DATA / "karma.mp4"          # 854x480, 362 frames, GoPro HERO5 Black fw HD5.02
MAX = DATA / "max-heromode.mp4"     # 848x480, 315 frames, GoPro MAX fw H19.03 in HERO mode


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"../shared/realdata not found: {path}")
    return path


@pytest.fixture(scope="module")
def max_meta():
    return read_gopro_metadata(_need(MAX))


@pytest.fixture(scope="module")
def hero5_meta():
    return read_gopro_metadata(_need(HERO5))


def test_max_settings_and_per_frame_streams(max_meta):
    m = max_meta
    assert m.camera == "GoPro Max" and m.firmware == "H19.03.01.30.00"
    assert m.readout_s == pytest.approx(0.0206, abs=5e-5)      # SROT 20.6 ms
    assert m.lens_mode == "W" and m.lens_mode_name == "Wide" and m.projection == "GPRO"
    assert m.fov_diag_deg == pytest.approx(137.39, abs=0.01)
    assert m.eis_enabled is True and m.eis_applied == "HS HLevel" and m.stabilised is True
    # one sample per frame (316 for 315 frames: the camera's rounding), SCAL applied
    assert len(m.shutter_s) == len(m.iso) == len(m.iori_wxyz) == len(m.cori_wxyz) == 316
    assert 0.0005 < m.shutter_s.min() and m.shutter_s.max() < 0.0011 and m.shutter_s[0] == pytest.approx(
        0.0010078, rel=1e-4)
    assert set(np.unique(m.iso)) <= {100.0, 101.0}
    np.testing.assert_allclose(np.linalg.norm(m.iori_wxyz, axis=1), 1.0, atol=1e-3)
    rot = m.image_rotation_deg
    assert 15.0 < rot.max() < 25.0 and np.median(rot) < 5.0   # HyperSmooth turns the image
    assert m.imu["GYRO"].rate_hz == pytest.approx(197.45, abs=0.5)
    assert abs(m.imu["GYRO"].start_s) < 0.05 and "SHUT" in m.imu_time_reference
    assert m.settings["EXPT"] == "AUTO" and m.settings["PTSH"] == "HIGH"


def test_hero5_per_frame_shutter_without_header_settings(hero5_meta):
    m = hero5_meta
    assert m.firmware == "HD5.02.02.00.00" and m.camera is None
    # HERO5 writes no header settings: read-out, lens mode, stabilisation unknown
    assert m.readout_s is None and m.lens_mode is None and m.stabilised is None
    assert len(m.shutter_s) == 361
    np.testing.assert_allclose(m.shutter_s, 0.00487029, rtol=1e-5)   # 4.87 ms every frame
    assert len(m.iso) == 0 and m.sensor_gain[0] == pytest.approx(1.4144, abs=1e-3)  # ISOG
    assert m.imu["GYRO"].rate_hz == pytest.approx(385.1, abs=1.0)
    assert m.imu["GYRO"].start_s == pytest.approx(-0.136, abs=0.005)
    assert "no GPMF time stamps" in m.imu_time_reference


def test_to_json_lists_the_requested_frames(max_meta):
    d = max_meta.to_json([0, 5, 400])
    pf = d["per_frame"]
    assert pf["frame"] == [0, 5, 400]
    assert pf["shutter_s"][:2] == [float(max_meta.shutter_s[0]), float(max_meta.shutter_s[5])]
    assert pf["shutter_s"][2] is None and pf["iori_wxyz"][2] is None   # no sample for frame 400
    assert len(pf["iori_wxyz"][0]) == 4 and pf["sensor_gain"] is None
    json.dumps(d)   # JSON-serialisable as it is


def test_non_gopro_video_has_no_metadata(tmp_path):
    p = tmp_path / "plain.mp4"
    with VideoWriter(p, 10.0, (64, 48)) as w:
        w.write(np.zeros((48, 64, 3), np.uint8))
    assert not has_gpmf_track(p) and read_gopro_metadata(p) is None
    assert not has_gpmf_track(tmp_path / "missing.mp4")


def test_missing_parser_is_one_clear_error(monkeypatch):
    _need(MAX)
    monkeypatch.setattr(gopro, "_g", None)
    with pytest.raises(InputError, match="pip install py-gpmf-parser") as e:
        read_gopro_metadata(MAX)
    assert e.value.file == str(MAX)


def test_stabilised_footage_refused_unless_allowed(max_meta):
    with pytest.raises(InputError, match="stabilised footage .*HS HLevel.*19.4 deg.*HyperSmooth.*"
                                         "--allow-stabilised") as e:
        check_footage(max_meta, MAX)
    assert e.value.file == str(MAX)
    w = check_footage(max_meta, MAX, allow_stabilised=True)
    assert any("--allow-stabilised" in x for x in w)


@pytest.mark.parametrize("mode, name", [("S", "SuperView"), ("H", "HyperView")])
def test_stretched_lens_modes_refused_even_when_allowed(max_meta, mode, name):
    m = replace(max_meta, lens_mode=mode)
    with pytest.raises(InputError, match=f"{name} lens mode .*non-radially"):
        check_footage(m, MAX, allow_stabilised=True)


def test_stabilisation_seen_from_the_image_rotation_alone(max_meta):
    """Without the EIS flags, an image turning against the sensor is still stabilised footage;
    a still image orientation with EIS off is not."""
    m = replace(max_meta, eis_enabled=None, eis_applied=None)
    assert m.stabilised is True
    still = replace(max_meta, eis_enabled=False, eis_applied="N/A",
                    iori_wxyz=np.tile([1.0, 0.0, 0.0, 0.0], (316, 1)))
    assert still.stabilised is False
    assert check_footage(still, MAX) == []


def test_calibration_sidecar_checks(max_meta, tmp_path):
    still = replace(max_meta, eis_enabled=False, eis_applied="N/A",
                    iori_wxyz=np.tile([1.0, 0.0, 0.0, 0.0], (316, 1)))
    cal = CalibrationRecording("cal-gopro.yaml", (1920, 1080), "W", 137.0, 0.0206)
    assert check_footage(still, MAX, calibration=cal) == []
    with pytest.raises(InputError, match=r"lens mode Linear differs from the calibration recording's \(Wide"):
        check_footage(replace(still, lens_mode="L"), MAX, calibration=cal)
    with pytest.raises(InputError, match="field of view 137.4 deg differs .* 120.0 deg .*sensor crop"):
        check_footage(still, MAX, calibration=replace(cal, fov_diag_deg=120.0))
    w = check_footage(still, MAX, camchain=tmp_path / "cam.yaml")
    assert w and "cam-gopro.yaml" in w[0]


def test_sidecar_round_trip(max_meta, tmp_path):
    assert sidecar_path_for("calib/x-camchain.yaml") == Path("calib/x-gopro.yaml")
    cc = tmp_path / "cam.yaml"
    assert read_calibration_sidecar(cc) is None
    p = write_calibration_sidecar(cc, max_meta, (848, 480))
    assert p == tmp_path / "cam-gopro.yaml"
    c = read_calibration_sidecar(cc)
    assert c.resolution == (848, 480) and c.lens_mode == "W"
    assert c.readout_s == pytest.approx(max_meta.readout_s) and c.fov_diag_deg == pytest.approx(137.388, abs=1e-3)
    p.write_text("lens_mode: W\n")
    with pytest.raises(ConfigError, match="missing key") as e:
        read_calibration_sidecar(cc)
    assert e.value.key == "resolution"
    p.write_text("resolution: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        read_calibration_sidecar(cc)


def _camchain(path: Path, size: tuple[int, int], fov_diag_deg: float) -> Path:
    """An approximate GoPro calibration (equidistant, no distortion) at the clip's resolution."""
    w, h = size
    f = math.hypot(w, h) / 2 / math.radians(fov_diag_deg / 2)
    return write_camchain(path, Camera("pinhole-equi", (f, f, (w - 1) / 2, (h - 1) / 2),
                                       (0.0, 0.0, 0.0, 0.0), (w, h)))


def _process(video: Path, cc: Path, out: Path, *extra) -> int:
    return main(["process", str(video), "--camera", str(cc), "--rig", str(REPO / "rigs" / "anymal_c_cube.yaml"),
                 "--out", str(out), "--no-progress", "--no-masks", "--stride", "5", *extra])


@pytest.mark.e2e
def test_process_max_refused_then_recorded_with_allow_stabilised(tmp_path, capsys):
    _need(MAX)
    cc = _camchain(tmp_path / "max.yaml", (848, 480), 137.4)
    assert _process(MAX, cc, tmp_path / "ds") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "stabilised footage" in err[0] and "max-heromode.mp4" in err[0]
    assert not (tmp_path / "ds").exists()       # refused before any work
    assert _process(MAX, cc, tmp_path / "ds", "--allow-stabilised") == 0   # no tags: 0 labelled
    src = json.loads((tmp_path / "ds" / "train" / "000001" / "scene_source.json").read_text())
    g = src["gopro"]
    assert g["readout_s"] == pytest.approx(0.0206, abs=5e-5) and g["stabilised"] is True
    assert g["per_frame"]["frame"] == list(range(0, 315, 5)) == sorted(int(k) for k in src["timestamps"])
    assert all(5e-4 < s < 1.1e-3 for s in g["per_frame"]["shutter_s"])
    assert max(g["per_frame"]["image_rotation_deg"]) > 10.0


@pytest.mark.e2e
def test_process_hero5_records_its_shutter(tmp_path):
    _need(HERO5)
    cc = _camchain(tmp_path / "hero5.yaml", (854, 480), 150.0)
    assert _process(HERO5, cc, tmp_path / "ds") == 0
    src = json.loads((tmp_path / "ds" / "train" / "000001" / "scene_source.json").read_text())
    g = src["gopro"]
    assert g["readout_s"] is None and g["firmware"].startswith("HD5")
    pf = g["per_frame"]
    assert pf["frame"] == list(range(0, 362, 5))
    assert all(s == pytest.approx(0.00487, abs=1e-5) for s in pf["shutter_s"])


@pytest.mark.e2e
def test_process_checks_lens_mode_against_the_calibration_sidecar(tmp_path, capsys):
    _need(MAX)
    cc = _camchain(tmp_path / "max.yaml", (848, 480), 137.4)
    sidecar_path_for(cc).write_text("resolution: [1920, 1080]\nlens_mode: L\nfov_diag_deg: 120.0\n")
    assert _process(MAX, cc, tmp_path / "ds", "--allow-stabilised") == 2
    err = capsys.readouterr().err
    assert "lens mode Wide differs from the calibration recording's (Linear" in err


@pytest.mark.e2e
def test_calibrate_refuses_a_stabilised_recording(tmp_path, capsys):
    _need(MAX)
    out = tmp_path / "cam.yaml"
    rc = main(["calibrate", str(MAX), "--target", str(REPO / "calib" / "targets" / "aprilgrid_6x6_83mm.yaml"),
               "--out", str(out), "--no-progress"])
    assert rc == 2 and "stabilised footage" in capsys.readouterr().err
    assert not out.exists()


def test_calibrate_writes_the_sidecar_and_removes_a_stale_one(max_meta, tmp_path):
    from mocap_gt.cli.commands import calibrate as cmd

    out, txt = tmp_path / "cam.yaml", tmp_path / "cam-results-cam.txt"
    txt.write_text("Calibration results\n")
    p = cmd._write_gopro_sidecar(out, txt, max_meta, (848, 480))
    assert p == tmp_path / "cam-gopro.yaml" and read_calibration_sidecar(out).lens_mode == "W"
    lines = txt.read_text()
    assert lines.startswith("Calibration results\n") and "sensor read-out time: 20.60 ms" in lines
    assert "lens mode: Wide (VFOV W), diagonal field of view 137.39 deg" in lines
    # a later calibration to the same --out from a non-GoPro recording: the sidecar would lie
    assert cmd._write_gopro_sidecar(out, txt, None, (848, 480)) is None
    assert not p.exists()


def test_readout_time_from_the_video_else_the_calibration(max_meta, tmp_path):
    assert gopro.readout_time(MAX) == (pytest.approx(0.0206, abs=5e-5), "video (GPMF SROT)")
    cc = tmp_path / "cam.yaml"
    assert gopro.readout_time(_need(HERO5), cc) == (None, "unknown")
    write_calibration_sidecar(cc, max_meta, (848, 480))
    t, src = gopro.readout_time(HERO5, cc)
    assert t == pytest.approx(0.0206, abs=5e-5) and "cam-gopro.yaml" in src
