"""Eye-to-hand calibration: closed form + joint refinement, outliers, YAML/CSV, CLI on rendered images."""
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from mocap_gt.arm.handeye import initial_hand_eye, read_handeye_yaml, read_target_pose_csv, solve_hand_eye, write_handeye_yaml
from mocap_gt.arm.robot import write_pose_log
from mocap_gt.io.bop import load_json
from mocap_gt.cli import main
from mocap_gt.core.errors import CalibrationError, ConfigError, InputError
from mocap_gt.core.geometry import make_T, pose_error

X_TRUE = make_T(Rotation.from_euler("xyz", [100, 5, -80], degrees=True).as_matrix(), [0.1, 0.7, 1.4])
Y_TRUE = make_T(Rotation.from_euler("xyz", [2, 3, 40], degrees=True).as_matrix(), [0.01, 0.02, 0.05])


def _poses(n, seed=0):
    rng = np.random.default_rng(seed)
    B = np.stack([make_T(Rotation.from_rotvec(rng.normal(0, 0.4, 3)).as_matrix(),
                         np.array([0.56, 0, 0.8]) + rng.normal(0, 0.1, 3)) for _ in range(n)])
    return X_TRUE @ B @ Y_TRUE, B


def test_exact_pairs_recover_both_transforms():
    A, B = _poses(8)
    X0, Y0 = initial_hand_eye(A, B)
    assert pose_error(X0, X_TRUE)[0] < 1e-6 and pose_error(Y0, Y_TRUE)[0] < 1e-6
    r = solve_hand_eye(A, B)
    assert pose_error(r.T_cam_base, X_TRUE)[0] < 1e-9 and pose_error(r.T_cam_base, X_TRUE)[1] < 1e-9
    assert pose_error(r.T_ee_target, Y_TRUE)[0] < 1e-9
    assert all(r.inliers) and r.err_t.max() < 1e-9 and r.method == "pose"


def test_noise_and_outlier_rejection():
    A, B = _poses(15, seed=1)
    rng = np.random.default_rng(2)
    An = np.stack([a @ make_T(Rotation.from_rotvec(rng.normal(0, 2e-4, 3)).as_matrix(), rng.normal(0, 2e-4, 3))
                   for a in A])
    An[4] = An[4] @ make_T(np.eye(3), [0.01, 0, 0])                      # 10 mm wrong
    An[9] = An[9] @ make_T(Rotation.from_euler("x", 2, degrees=True).as_matrix(), [0, 0, 0])  # 2 deg wrong
    r = solve_hand_eye(An, B)
    assert [i for i, k in enumerate(r.inliers) if not k] == [4, 9]
    et, er = pose_error(r.T_cam_base, X_TRUE)
    assert et < 5e-4 and er < np.radians(0.05)
    # without rejection the bad poses pull the result away
    r2 = solve_hand_eye(An, B, reject=False)
    assert all(r2.inliers) and pose_error(r2.T_cam_base, X_TRUE)[0] > et
    with pytest.raises(CalibrationError):
        solve_hand_eye(A[:2], B[:2])
    with pytest.raises(InputError):
        solve_hand_eye(A[:5], B[:4])


def test_yaml_and_csv_files(tmp_path):
    A, B = _poses(6)
    r = solve_hand_eye(A, B)
    write_handeye_yaml(tmp_path / "he.yaml", r, im_ids=range(6))
    X, Y = read_handeye_yaml(tmp_path / "he.yaml")
    assert np.allclose(X, r.T_cam_base) and np.allclose(Y, r.T_ee_target)
    d = yaml.safe_load((tmp_path / "he.yaml").read_text())
    assert d["summary"]["inliers"] == 6 and len(d["residuals"]) == 6
    d["T_cam_base"][0] = 5.0
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(d))
    with pytest.raises(ConfigError, match="T_cam_base"):
        read_handeye_yaml(tmp_path / "bad.yaml")
    cols = ",".join(f"t{r}{c}" for r in range(4) for c in range(4))
    (tmp_path / "tp.csv").write_text(f"im_id,{cols}\n" + "".join(
        f"{i}," + ",".join(repr(float(v)) for v in a.reshape(-1)) + "\n" for i, a in enumerate(A)))
    ids, A2 = read_target_pose_csv(tmp_path / "tp.csv")
    assert ids == list(range(6)) and np.allclose(A2, A)


@pytest.mark.e2e
def test_cli_from_target_pose_csv(tmp_path, capsys):
    A, B = _poses(10, seed=4)
    write_pose_log(tmp_path / "poses.csv", B)
    with open(tmp_path / "tp.csv", "w") as f:
        f.write("im_id,x,y,z,qw,qx,qy,qz\n")
        for i, a in enumerate(A):
            x, y, z, w = Rotation.from_matrix(a[:3, :3]).as_quat()
            f.write(",".join([str(i)] + [repr(float(v)) for v in (*a[:3, 3], w, x, y, z)]) + "\n")
    assert main(["arm", "handeye", "--poses", str(tmp_path / "poses.csv"), "--target-poses",
                 str(tmp_path / "tp.csv"), "--out", str(tmp_path / "he.yaml")]) == 0
    out = capsys.readouterr().out
    assert "10 of 10 poses kept" in out
    X, _ = read_handeye_yaml(tmp_path / "he.yaml")
    # limited by the log's rounding (0.001 mm, 0.0001 deg)
    et, er = pose_error(X, X_TRUE)
    assert et < 1e-5 and er < np.radians(1e-3)
    assert main(["arm", "handeye", "--poses", str(tmp_path / "poses.csv"), "--out", str(tmp_path / "x.yaml")]) == 2
    assert "--target-poses" in capsys.readouterr().err


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    from mocap_gt.synth.arm import render_arm_recording
    out = tmp_path_factory.mktemp("armrec")
    render_arm_recording(out, ranges=((0, 0, 1), (0, 0, 1), (0, 0, 1)), n_handeye=10, progress=False)
    return out


@pytest.mark.e2e
def test_cli_from_rendered_images_within_acceptance(recording, tmp_path):
    d = recording
    assert main(["arm", "handeye", "--poses", str(d / "handeye/poses.csv"), "--images", str(d / "handeye/images"),
                 "--camchain", str(d / "camchain.yaml"), "--target", str(d / "target.yaml"),
                 "--out", str(tmp_path / "he.yaml")]) == 0
    gt = load_json(d / "gt.json", keys_to_int=False)
    X, Y = read_handeye_yaml(tmp_path / "he.yaml")
    et, er = pose_error(X, np.asarray(gt["T_cam_base"]).reshape(4, 4))
    assert et < 1e-3 and er < np.radians(0.1)
    et, er = pose_error(Y, np.asarray(gt["T_ee_target"]).reshape(4, 4))
    assert et < 1e-3 and er < np.radians(0.1)
    d2 = yaml.safe_load((tmp_path / "he.yaml").read_text())
    assert d2["method"] == "reprojection" and d2["summary"]["rms_reproj_px"] < 0.3


def test_unflip_checkerboard_makes_views_consistent():
    from mocap_gt.arm.handeye import checkerboard_flip, unflip_checkerboard
    from mocap_gt.io.kalibr import CheckerboardTarget
    tg = CheckerboardTarget(6, 8, 0.02, 0.02)
    F, Fx, Fy = (checkerboard_flip(tg, a) for a in "zxy")
    pts = tg.object_points()
    grid = pts.reshape(6, 8, 3)
    # reversed / row-reversed / column-reversed corner orders are these half turns
    assert np.allclose(pts[::-1], pts @ F[:3, :3].T + F[:3, 3])
    assert np.allclose(grid[::-1].reshape(-1, 3), pts @ Fx[:3, :3].T + Fx[:3, 3])
    assert np.allclose(grid[:, ::-1].reshape(-1, 3), pts @ Fy[:3, :3].T + Fy[:3, 3])
    A, B = _poses(12, seed=5)
    # the camera must see the board's front: re-express the test poses so +z faces the camera
    A = np.stack([a @ Fx if a[:3, 2] @ a[:3, 3] > 0 else a for a in A])
    B = np.linalg.inv(X_TRUE) @ A @ np.linalg.inv(Y_TRUE)
    flips = [np.eye(4), F, Fx, Fy, F, np.eye(4), Fy, Fx, np.eye(4), F, Fx, np.eye(4)]
    Af = np.stack([a @ g for a, g in zip(A, flips)])
    A2, _, changed = unflip_checkerboard(Af, B, tg)
    assert np.array_equal(changed, [not np.allclose(g, np.eye(4)) for g in flips]) and np.allclose(A2, A)
    r = solve_hand_eye(A2, B)
    assert pose_error(r.T_cam_base, X_TRUE)[0] < 1e-9


@pytest.mark.e2e
def test_checkerboard_recording(tmp_path):
    """Checkerboard on the end-effector: T_cam_base as accurate as with the aprilgrid; the board's
    own frame is only defined up to the half turn F (symmetric pattern)."""
    from mocap_gt.arm.handeye import checkerboard_flip
    from mocap_gt.io.kalibr import read_target
    from mocap_gt.synth.arm import render_arm_recording
    render_arm_recording(tmp_path, ranges=((0, 0, 1), (0, 0, 1), (0, 0, 1)), n_handeye=8,
                         target_kind="checkerboard", progress=False)
    assert main(["arm", "handeye", "--poses", str(tmp_path / "handeye/poses.csv"), "--images",
                 str(tmp_path / "handeye/images"), "--camchain", str(tmp_path / "camchain.yaml"),
                 "--target", str(tmp_path / "target.yaml"), "--out", str(tmp_path / "he.yaml")]) == 0
    gt = load_json(tmp_path / "gt.json", keys_to_int=False)
    X, Y = read_handeye_yaml(tmp_path / "he.yaml")
    et, er = pose_error(X, np.asarray(gt["T_cam_base"]).reshape(4, 4))
    assert et < 1e-3 and er < np.radians(0.1)
    Yt = np.asarray(gt["T_ee_target"]).reshape(4, 4)
    F = checkerboard_flip(read_target(tmp_path / "target.yaml"), "z")
    et, er = min((pose_error(Y, Yt), pose_error(Y, Yt @ F)), key=lambda e: e[0])
    assert et < 1e-3 and er < np.radians(0.1)


@pytest.mark.e2e
def test_cli_binary_log_and_folder_out(tmp_path, capsys):
    png = tmp_path / "poses.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(40))
    tp = tmp_path / "tp.csv"
    tp.write_text("im_id,x,y,z,qw,qx,qy,qz\n0,0,0,1,1,0,0,0\n")
    assert main(["arm", "handeye", "--poses", str(png), "--target-poses", str(tp), "--out", str(tmp_path / "he.yaml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "poses.png" in err[0] and "not a text (CSV)" in err[0]
    assert main(["arm", "handeye", "--poses", str(tp), "--target-poses", str(tp), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is a folder" in err[0]
    with pytest.raises(InputError, match="not a text"):
        read_target_pose_csv(png)
