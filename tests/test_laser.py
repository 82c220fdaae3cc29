"""verify-laser: a scene whose labels have a known error, laser readings from the truth with 1 mm noise."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocap_gt.io import bop
from mocap_gt.tools import laser
from helpers import make_two_object_scene, write_rig
from mocap_gt.cli import main
from mocap_gt.core.geometry import make_T, transform_points
from mocap_gt.marker.rig import load_rig

K = np.array([[500.0, 0, 320], [0, 500, 180], [0, 0, 1]])
RIG = """\
cube: {edge: 0.15, tag_size: 0.12, faces: {+x: 0, -x: 1, +y: 2, -y: 3, +z: 4}}
mount: {xyz: [0.02, -0.01, 0.45], quat_wxyz: [0.9659258, 0.0, 0.0, 0.2588190]}
"""
OFFSET = np.array([0.03, -0.05, 0.01])
UNLABELLED = (50, 51)


def make_case(tmp_path, n=60):
    """Scene with true poses 0.8..5.6 m away; labels = truth perturbed by 3-15 mm and ~0.3 deg."""
    (tmp_path / "rig.yaml").write_text(RIG)
    rig = load_rig(tmp_path / "rig.yaml")
    rng = np.random.default_rng(11)
    w = bop.SceneWriter(tmp_path / "ds" / "test" / "000001", K)
    truth, lab = {}, {}
    for i in range(n):
        R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
        d = 0.8 + 4.8 * i / (n - 1)
        T = make_T(R, rng.normal(size=3) * [0.1, 0.1, 0] + [0, 0, d])
        dT = make_T(Rotation.from_rotvec(rng.normal(size=3) * 0.005).as_matrix(),
                    rng.normal(size=3) / np.sqrt(3) * rng.uniform(0.003, 0.015))
        truth[i], lab[i] = T, T @ dT
        w.add(i, None, None if i in UNLABELLED else lab[i], {})
    w.finish({"fps": 30.0, "n_frames": n})
    targets = ["cube_center", "tag:0", "tag:4", "point:0.075,0.02,-0.03"]
    pts = {"cube_center": np.zeros(3), "tag:0": rig.tag(0).T_cube_tag[:3, 3], "tag:4": rig.tag(4).T_cube_tag[:3, 3],
           "point:0.075,0.02,-0.03": np.array([0.075, 0.02, -0.03])}
    rows, true_err = ["frame,distance_m,target,note"], []
    for i in range(n):
        tg = targets[i % 4]
        def dist(T):
            return np.linalg.norm(transform_points(T @ rig.T_object_cube, pts[tg])[0] - OFFSET)
        meas = dist(truth[i]) + rng.normal(0, 0.001)
        rows.append(f"{i},{meas:.6f},{tg},x")
        if i not in UNLABELLED:
            true_err.append((dist(lab[i]) - dist(truth[i])) * 1000)
    (tmp_path / "laser.csv").write_text("\n".join(rows) + "\n")
    return rig, np.array(true_err)


@pytest.mark.e2e
def test_rmse_matches_true_label_error(tmp_path, capsys):
    rig, true_err = make_case(tmp_path)
    out = tmp_path / "rep"
    assert main(["verify-laser", str(tmp_path / "ds" / "test" / "000001"), str(tmp_path / "laser.csv"),
                 "--rig", str(tmp_path / "rig.yaml"), "--laser-offset", ",".join(map(str, OFFSET)),
                 "--out", str(out)]) == 0
    rep = json.loads((out / "report.json").read_text())
    true_rmse = float(np.sqrt(np.mean(true_err ** 2)))
    assert true_rmse > 3.0                                         # the labels really are off
    assert rep["overall"]["n"] == 58
    assert abs(rep["overall"]["rmse_mm"] - true_rmse) < 1.0
    assert abs(rep["overall"]["bias_mm"] - true_err.mean()) < 1.0
    assert rep["overall"]["max_abs_mm"] == pytest.approx(np.abs(true_err).max(), abs=3.5)
    assert [u["frame"] for u in rep["unlabelled"]] == list(UNLABELLED)
    assert sum(b["n"] for b in rep["bands"].values()) == 58 and set(rep["bands"]) >= {"0-2 m", "2-4 m", "4-6 m"}
    assert (out / "laser_error.png").stat().st_size > 1000
    assert "2 measurements on unlabelled frames" in capsys.readouterr().out
    # without the offset the predicted distances are off by about the offset's length along the ray
    no = laser.verify(laser.read_csv(tmp_path / "laser.csv", rig, laser.load_labels(tmp_path / "ds" / "test" / "000001")),
                      laser.load_labels(tmp_path / "ds" / "test" / "000001"), rig)
    assert abs(no["overall"]["rmse_mm"] - true_rmse) > 3.0


def test_time_column(tmp_path):
    rig, _ = make_case(tmp_path, n=8)
    (tmp_path / "t.csv").write_text("time_s,distance_m,target\n0.1001,2.0,cube_center\n")
    lab = laser.load_labels(tmp_path / "ds" / "test" / "000001")
    ms = laser.read_csv(tmp_path / "t.csv", rig, lab)
    assert ms[0].frame == 3 and ms[0].line == 2


@pytest.mark.e2e
@pytest.mark.parametrize("body, msg", [
    ("frame,distance_m,target\n0,1.0,cube_center\n999,2.0,cube_center\n", ":3: frame 999 is outside the video"),
    ("frame,distance_m,target\n0,1.0,tag:77\n", ":2: unknown tag 77"),
    ("frame,distance_m,target\n0,abc,cube_center\n", ":2:"),
    ("frame,distance_m,target\n0,-1,cube_center\n", "must be > 0"),
    ("frame,distance_m,target\n0,1.0,\"point:1,2\"\n", "bad point target"),
    ("frame,distance_m,target\n0,1.0,point:1,2\n", "three numbers"),
    ("frame,distance_m,target\n0,1.0,corner\n", "unknown target"),
    ("frame,distance_m,target\n0,1.0\n", ":2: expected 3 columns"),
    ("frame,dist,target\n0,1.0,cube_center\n", ":1: header"),
    ("time_s,distance_m,target\n99.0,1.0,cube_center\n", "outside the video"),
])
def test_cli_bad_rows(tmp_path, capsys, body, msg):
    make_case(tmp_path, n=8)
    (tmp_path / "bad.csv").write_text(body)
    rc = main(["verify-laser", str(tmp_path / "ds" / "test" / "000001"), str(tmp_path / "bad.csv"),
               "--rig", str(tmp_path / "rig.yaml"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and msg in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()


@pytest.mark.e2e
def test_cli_bad_offset_and_labels(tmp_path, capsys):
    make_case(tmp_path, n=8)
    with pytest.raises(SystemExit):
        main(["verify-laser", str(tmp_path / "ds"), str(tmp_path / "laser.csv"), "--rig", str(tmp_path / "rig.yaml"),
              "--laser-offset", "1,2", "--out", str(tmp_path / "o")])
    assert main(["verify-laser", str(tmp_path / "nothing"), str(tmp_path / "laser.csv"),
                 "--rig", str(tmp_path / "rig.yaml"), "--out", str(tmp_path / "o")]) == 2
    assert "not found" in capsys.readouterr().err


@pytest.mark.e2e
def test_pipeline_labels_against_laser(tmp_path):
    """Labels made by the real pipeline (`mocap-gt process`) on a rendered recording with known
    truth; laser readings = truth + 1 mm noise: the reported RMSE matches the labels' true error."""
    from helpers import SCENE_H as RH, SCENE_W as RW, render_scene as render, write_rig

    from mocap_gt.core.camera import pinhole_camera
    from mocap_gt.io.kalibr import write_camchain
    from mocap_gt.io.video import VideoWriter

    rig = write_rig(tmp_path / "rig.yaml")
    rng = np.random.default_rng(4)
    n = 24
    truth = {}
    with VideoWriter(tmp_path / "vids" / "rec.mp4", 30.0, (RW, RH), crf=12) as w:
        for i in range(n):
            s = i / (n - 1)
            R = Rotation.from_rotvec([2.2 + 0.3 * s, 0.3 - 0.5 * s, 0.2 + 0.3 * s]).as_matrix()
            T = make_T(R, [-0.05 + 0.1 * s, 0.25, 0.8 + 0.6 * s])
            truth[i] = T
            w.write(render(rig, T, rng))
    write_camchain(tmp_path / "camchain.yaml", pinhole_camera(520.0, 520.0, 319.5, 179.5, (RW, RH)))
    assert main(["process", str(tmp_path / "vids"), "--camera", str(tmp_path / "camchain.yaml"), "--rig",
                 str(tmp_path / "rig.yaml"), "--out", str(tmp_path / "ds"), "--size", f"{RW}x{RH}",
                 "--no-progress", "--no-masks"]) == 0
    scene = tmp_path / "ds" / "train" / "000001"
    labels = laser.load_labels(scene)
    lab = {i: T for i, T in labels.poses.items() if T is not None}
    assert len(lab) >= n // 2
    rows, true_err = ["frame,distance_m,target"], []
    for i in range(n):
        tg = ["cube_center", "tag:4", "tag:0"][i % 3]
        p = np.zeros(3) if tg == "cube_center" else rig.tag(int(tg[4:])).T_cube_tag[:3, 3]
        d = lambda T: np.linalg.norm(transform_points(T @ rig.T_object_cube, p)[0])   # noqa: E731
        rows.append(f"{i},{d(truth[i]) + rng.normal(0, 0.001):.6f},{tg}")
        if i in lab:
            true_err.append((d(lab[i]) - d(truth[i])) * 1000)
    (tmp_path / "laser.csv").write_text("\n".join(rows) + "\n")
    assert main(["verify-laser", str(scene), str(tmp_path / "laser.csv"), "--rig", str(tmp_path / "rig.yaml"),
                 "--out", str(tmp_path / "rep")]) == 0
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    true_err = np.array(true_err)
    assert rep["overall"]["n"] == len(lab) and rep["n_unlabelled"] == n - len(lab)
    assert abs(rep["overall"]["rmse_mm"] - np.sqrt(np.mean(true_err ** 2))) < 1.0


@pytest.mark.e2e
def test_synth_rig_recording(tmp_path):
    """Acceptance: `mocap-gt synth rig` recording -> `mocap-gt process` labels; a laser CSV made from
    gt.json with 1 mm noise gives an RMSE within 1 mm of the labels' true error."""
    rec, ds = tmp_path / "rec", tmp_path / "ds"
    assert main(["synth", "rig", "--out", str(rec), "--resolution", "960x540", "--frames", "14",
                 "--distance", "1,2.2", "--exposure", "0", "--seed", "2"]) == 0
    assert main(["process", str(rec / "video.mp4"), "--camera", str(rec / "camchain.yaml"), "--rig",
                 str(rec / "rig.yaml"), "--out", str(ds), "--size", "960x540", "--no-progress", "--no-masks"]) == 0
    rig = load_rig(rec / "rig.yaml")
    gt = json.loads((rec / "gt.json").read_text())
    scene = ds / "train" / "000001"
    labels = laser.load_labels(scene)
    rng = np.random.default_rng(0)
    offset = np.array([0.02, -0.04, 0.0])
    rows, true_err = ["frame,distance_m,target"], []
    for k, f in enumerate(gt["frames"]):
        i, T = f["index"], np.reshape(f["T_cam_object"], (4, 4))
        tg = ["cube_center", "tag:4", "point:0.05,0.05,0.075"][k % 3]
        p = laser._target_point(tg, rig, Path("x"), 0)
        d = lambda T: np.linalg.norm(transform_points(T @ rig.T_object_cube, p)[0] - offset)   # noqa: E731
        rows.append(f'{i},{d(T) + rng.normal(0, 0.001):.6f},"{tg}"')
        if labels.poses.get(i) is not None:
            true_err.append((d(labels.poses[i]) - d(T)) * 1000)
    assert len(true_err) >= 3
    (tmp_path / "laser.csv").write_text("\n".join(rows) + "\n")
    assert main(["verify-laser", str(scene), str(tmp_path / "laser.csv"), "--rig", str(rec / "rig.yaml"),
                 "--laser-offset", "0.02,-0.04,0", "--out", str(tmp_path / "rep")]) == 0
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    true_err = np.array(true_err)
    assert rep["overall"]["n"] == len(true_err)
    assert abs(rep["overall"]["rmse_mm"] - np.sqrt(np.mean(true_err ** 2))) < 1.0


@pytest.mark.e2e
def test_cli_binary_csv(tmp_path, capsys):
    make_case(tmp_path, n=8)
    png = tmp_path / "laser.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(40))
    assert main(["verify-laser", str(tmp_path / "ds" / "test" / "000001"), str(png), "--rig", str(tmp_path / "rig.yaml"),
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "laser.png" in err[0] and "not a text (CSV)" in err[0]
    assert not (tmp_path / "o").exists()


def test_cli_two_object_scene_needs_obj_id(tmp_path, capsys):
    """A scene of two objects: --obj-id names the measured one (was: obj 1's labels, silently);
    a rig other than the one recorded for that object is refused."""
    rig = write_rig(tmp_path / "rig.yaml")
    sd = make_two_object_scene(tmp_path / "ds", rig)
    (tmp_path / "l.csv").write_text("frame,distance_m,target\n0,1.5,point:0,0,0\n1,1.6,point:0,0,0\n")
    base = ["verify-laser", str(sd), str(tmp_path / "l.csv"), "--rig", str(tmp_path / "rig.yaml"), "--out"]
    assert main(base + [str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "objects 1, 2" in err and "--obj-id" in err
    assert main(base + [str(tmp_path / "o2"), "--obj-id", "2"]) == 0
    rep = json.loads((tmp_path / "o2" / "report.json").read_text())
    assert rep["overall"]["n"] == 2   # obj 2 labelled in frames 0 and 1 (obj 1 not in frame 0)
    src = json.loads((sd / "scene_source.json").read_text())
    src["objects"] = [{"obj_id": 2, "rig_file": "other.yaml", "rig_file_sha256": "0" * 64}]
    (sd / "scene_source.json").write_text(json.dumps(src))
    assert main(base + [str(tmp_path / "o3"), "--obj-id", "2"]) == 2
    assert "another rig" in capsys.readouterr().err
