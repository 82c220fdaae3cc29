"""Issue 7 acceptance, measured on the default `synth arm` output (20 hand-eye views, 1 + 75
session frames): hand-eye within 1 mm / 0.1 deg, every label within 1 mm / 0.1 deg with the exact
first pose, and the effect of a 2 mm / 1 deg first-pose error by distance from the first pose.
Run with -s to see the figures."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocap_gt.arm.handeye import read_handeye_yaml
from mocap_gt.arm.label import read_first_pose, write_first_pose
from mocap_gt.io.bop import load_json, read_scene
from mocap_gt.cli import main
from mocap_gt.core.geometry import pose_error, rotation_angle

pytestmark = pytest.mark.e2e  # every test here drives the mocap-gt CLI


@pytest.mark.slow
def test_acceptance_on_default_synth_arm(tmp_path):
    from mocap_gt.robot.model import load_mesh_model
    d = tmp_path / "world"
    assert main(["synth", "arm", "--out", str(d)]) == 0
    gt = load_json(d / "gt.json", keys_to_int=False)
    assert main(["arm", "handeye", "--poses", str(d / "handeye/poses.csv"), "--images", str(d / "handeye/images"),
                 "--camchain", str(d / "camchain.yaml"), "--target", str(d / "target.yaml"),
                 "--out", str(tmp_path / "he.yaml")]) == 0
    X, Y = read_handeye_yaml(tmp_path / "he.yaml")
    for name, est in (("T_cam_base", X), ("T_ee_target", Y)):
        et, er = pose_error(est, np.asarray(gt[name]).reshape(4, 4))
        print(f"\nhand-eye {name}: {et * 1000:.3f} mm, {np.degrees(er):.4f} deg")
        assert et < 1e-3 and er < np.radians(0.1)
    V = load_mesh_model(d / "jig.stl").vertices
    T0 = np.asarray(gt["session"]["0"]).reshape(4, 4)

    def label(first, name):
        assert main(["arm", "label", "--poses", str(d / "session/poses.csv"), "--images", str(d / "session/images"),
                     "--camchain", str(d / "camchain.yaml"), "--handeye", str(tmp_path / "he.yaml"),
                     "--mesh", str(d / "jig.stl"), "--first-pose", str(first), "--dataset", str(tmp_path / name)]) == 0
        sc = read_scene(tmp_path / name / "train/000000")
        rows = []
        for i, T in sc.poses.items():
            Tt = np.asarray(gt["session"][str(i)]).reshape(4, 4)
            et, er = pose_error(T, Tt)
            add = np.mean(np.linalg.norm((V @ T[:3, :3].T + T[:3, 3]) - (V @ Tt[:3, :3].T + Tt[:3, 3]), axis=1))
            rows.append((et, er, add, rotation_angle(T0[:3, :3].T @ Tt[:3, :3]), np.linalg.norm(Tt[:3, 3] - T0[:3, 3])))
        assert len(rows) == len(gt["session"])
        return np.array(rows)

    r = label(d / "first_pose.yaml", "exact")
    print(f"exact first pose: {len(r)} labels, max {r[:, 0].max() * 1000:.3f} mm, "
          f"{np.degrees(r[:, 1].max()):.4f} deg, max ADD {r[:, 2].max() * 1000:.3f} mm")
    assert r[:, 0].max() < 1e-3 and r[:, 1].max() < np.radians(0.1)

    _, T_first = read_first_pose(d / "first_pose.yaml")
    Tp = T_first.copy()
    Tp[:3, 3] += 0.002 * np.array([1.0, 1.0, 1.0]) / np.sqrt(3)
    Tp[:3, :3] = Rotation.from_rotvec(np.radians(1.0) * np.array([0.0, 0.6, 0.8])).as_matrix() @ T_first[:3, :3]
    write_first_pose(tmp_path / "fp.yaml", Tp, im_id=0)
    r = label(tmp_path / "fp.yaml", "perturbed")
    print("first pose off by 2 mm / 1 deg (camera frame):")
    for lo, hi in ((0, 30), (30, 60), (60, 90), (90, 181)):
        m = (np.degrees(r[:, 3]) >= lo) & (np.degrees(r[:, 3]) < hi)
        if m.any():
            print(f"  {m.sum():2d} frames turned {lo}-{hi} deg from the first (moved {r[m, 4].min() * 1000:.0f}-"
                  f"{r[m, 4].max() * 1000:.0f} mm): t err {r[m, 0].mean() * 1000:.3f} mm, "
                  f"r err {np.degrees(r[m, 1]).mean():.4f} deg, ADD {r[m, 2].mean() * 1000:.3f} mm")
    # a constant rigid offset in the object frame: same size in every frame, whatever the motion
    assert np.all(np.abs(r[:, 0] - 0.002) < 5e-5) and np.all(np.abs(np.degrees(r[:, 1]) - 1.0) < 0.01)
    assert r[:, 2].max() - r[:, 2].min() < 1e-4
