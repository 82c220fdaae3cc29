"""Named envelope presets, clean twins and the truth's timing in gt.json (synth rig)."""
import numpy as np
import pytest

from mocap_gt.cli import main
from mocap_gt.core.geometry import invert
from mocap_gt.io.bop import load_json
from mocap_gt.marker.rig import load_rig
from mocap_gt.synth.envelope import read_luma, speed_report
from mocap_gt.synth.frames import gopro_camera
from mocap_gt.synth.presets import ENVELOPE, PRESETS, recording_kwargs
from mocap_gt.synth.rig import default_rig_path, rig_motion

FPS = 30.0


def _speeds(name, seed, frames=300):
    p = PRESETS[name]
    rig = load_rig(default_rig_path())
    cam = gopro_camera("pinhole-radtan", (3840, 2160))
    cp, op = rig_motion(p.motion, rig, cam, frames / FPS, (1.0, 6.0), seed, p.speed, 0.0, FPS)
    ts = np.arange(frames) / FPS
    C = np.array([cp(t) for t in ts])
    O = np.array([invert(cp(t)) @ op(t) @ rig.T_object_cube for t in ts])
    return speed_report(C, FPS), speed_report(O, FPS), np.linalg.norm(O[:, :3, 3], axis=1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_preset_speeds_are_within_their_envelope(seed):
    brisk, _, d_b = _speeds("handheld-brisk", seed)
    normal, _, d_n = _speeds("handheld", seed)
    # brisk: camera >= 0.9 m/s and >= 85 deg/s at the 95th percentile (issue 14)
    assert brisk["m_per_s"]["p95"] >= 0.9 and brisk["deg_per_s"]["p95"] >= 85.0
    # normal speed: the same path slower; a real hand's jerks of >= 30 mm between two frames
    assert normal["m_per_s"]["median"] < 0.75 * brisk["m_per_s"]["median"]
    assert normal["deg_per_s"]["median"] < 0.75 * brisk["deg_per_s"]["median"]
    assert 0.25 <= normal["m_per_s"]["median"] <= 0.6
    assert normal["max_step_mm"] >= 30.0 and brisk["max_step_mm"] >= 30.0
    for d in (d_b, d_n):   # the cube is filmed from about 1 m to beyond 4.5 m
        assert d.min() < 1.7 and d.max() > 4.5
    cam, cube, d = _speeds("tripod", seed)
    assert cam["m_per_s"]["max"] == 0.0 and cam["deg_per_s"]["max"] == 0.0
    assert 0.5 <= cube["m_per_s"]["median"] <= 1.0 and 25 <= cube["deg_per_s"]["median"] <= 60
    assert d.min() < 1.3 and d.max() > 5.5


def test_every_preset_builds_and_help_lists_them(capsys):
    for name in PRESETS:
        recording_kwargs(PRESETS[name])
    with pytest.raises(SystemExit):
        main(["synth", "rig", "--help"])
    out = capsys.readouterr().out
    for name in ENVELOPE:
        assert name in out
    assert "[ms]" in out and "1/60 s" in out


@pytest.fixture(scope="module")
def twin(tmp_path_factory):
    out = tmp_path_factory.mktemp("twin") / "rs"
    assert main(["synth", "rig", "--preset", "handheld-rs", "--out", str(out), "--resolution", "320x180",
                 "--frames", "3", "--seed", "2", "--exposure", "1/250", "--twin"]) == 0
    return out, out.with_name("rs_clean")


@pytest.mark.e2e
def test_clean_twin_has_the_same_trajectory_and_is_sharp(twin):
    out, clean = twin
    g, c = load_json(out / "gt.json", keys_to_int=False), load_json(clean / "gt.json", keys_to_int=False)
    assert g["clean_twin"] == "rs_clean" and c["twin_of"] == "rs" and g["preset"] == "handheld-rs"
    assert g["settings"]["exposure"] == "1/250"        # the explicit flag won over the preset
    for a, b in zip(g["frames"], c["frames"]):
        assert a["T_cam_object"] == b["T_cam_object"] and a["time_s"] == b["time_s"]
        assert a["exposure_s"] == pytest.approx(1 / 250) and b["exposure_s"] == 0.0
        assert a["readout_s"] == pytest.approx(0.02) and b["readout_s"] == 0.0
    assert g["speeds"] == c["speeds"]
    # visibility is judged on the whole rolling-shutter frame, not on one band of rows
    assert sum(len(f["visible_tags"]) for f in c["frames"]) > 0
    for a, b in zip(g["frames"], c["frames"]):
        assert abs(len(a["visible_tags"]) - len(b["visible_tags"])) <= 1
    va, _ = read_luma(out / "video.mp4")
    vb, _ = read_luma(clean / "video.mp4")
    assert len(va) == len(vb) == 3 and np.abs(va[1] - vb[1]).mean() > 0.5


@pytest.mark.e2e
def test_gt_states_the_time_of_each_pose(twin):
    out, _ = twin
    g = load_json(out / "gt.json", keys_to_int=False)
    rig = load_rig(out / "rig.yaml")
    cam = gopro_camera("pinhole-radtan", (320, 180))
    from mocap_gt.robot.model import load_rig_model

    ground = max(0.0, -float(load_rig_model(rig).vertices[:, 2].min()))   # as render_rig_recording
    cp, op = rig_motion("handheld", rig, cam, 3 / FPS, (1.0, 6.0), 2, PRESETS["handheld-rs"].speed,
                        ground, FPS)
    assert "time_s" in g["time_reference"] and g["readout_s"] == pytest.approx(0.02)
    for f in g["frames"]:
        assert f["time_mid_s"] == pytest.approx(f["time_s"] + 0.01)
        T = np.asarray(f["T_cam_object_mid"]).reshape(4, 4)
        T0 = np.asarray(f["T_cam_object"]).reshape(4, 4)
        assert np.allclose(T0, invert(cp(f["time_s"])) @ op(f["time_s"]), atol=1e-9)
        assert np.allclose(T, invert(cp(f["time_mid_s"])) @ op(f["time_mid_s"]), atol=1e-9)
        assert np.allclose(np.asarray(f["T_cam_cube_mid"]).reshape(4, 4), T @ rig.T_object_cube, atol=1e-9)
        assert np.linalg.norm(T[:3, 3] - T0[:3, 3]) > 1e-3   # the robot moved during the read-out


def test_bad_preset_and_settings_are_one_line_errors(tmp_path, capsys):
    assert main(["synth", "rig", "--preset", "nope", "--out", str(tmp_path / "a")]) != 0
    assert "unknown preset 'nope'" in capsys.readouterr().err
    assert main(["synth", "rig", "--preset", "tripod", "--codec", "h264", "--bit-depth", "10",
                 "--out", str(tmp_path / "b"), "--frames", "1", "--resolution", "64x36"]) != 0
    assert "10-bit output needs --codec hevc" in capsys.readouterr().err
    assert main(["synth", "rig", "--exposure", "1/20", "--out", str(tmp_path / "c"), "--frames", "1",
                 "--resolution", "64x36"]) != 0
    assert "longer than the frame period" in capsys.readouterr().err
