"""Collection loop against the simulator: plan -> move -> capture -> record -> label, the driver
plug-in, skipped targets, and later commands (split, export) on the arm dataset."""
import sys

import numpy as np
import pytest

from mocap_gt.arm.driver import ArmDriver, CameraTrigger, collect
from mocap_gt.arm.handeye import HandEyeResult, write_handeye_yaml
from mocap_gt.arm.plan import make_plan
from mocap_gt.arm.robot import load_robot, read_pose_log
from mocap_gt.synth.arm_sim import SimArm, SimCamera
from mocap_gt.io.bop import load_json, read_scene
from mocap_gt.cli import main
from mocap_gt.core.errors import ProcessingError
from mocap_gt.core.geometry import pose_error


def test_collect_loop_records_what_the_arm_reports(tmp_path):
    from mocap_gt.synth.arm import default_world, jig_items
    robot = load_robot()
    camera, T_cam_base, _, _ = default_world()
    plan = make_plan(robot.home_pulses, ((0, 20000, 20000), (0, 0, 1), (0, 50000, 50000)))
    arm = SimArm(robot, unreachable=[plan[1]])
    patches, meshes = jig_items()
    res = collect(arm, SimCamera(arm, camera, T_cam_base, patches, meshes), plan, tmp_path, progress=False)
    assert res.n_captured == 3 and res.skipped == (1,)
    log = read_pose_log(res.pose_log)
    assert log.im_ids == (0, 2, 3) and log.images == ("000000.png", "000002.png", "000003.png")
    assert np.array_equal(log.pulses, plan[[0, 2, 3]])
    assert np.allclose(log.T_base_ee, robot.forward(plan[[0, 2, 3]]), atol=2e-6)
    import cv2
    img = cv2.imread(str(tmp_path / "images" / "000000.png"))
    assert img.shape == (480, 640, 3) and img.std() > 5  # the jig is in view
    with pytest.raises(ProcessingError, match="did not arrive"):
        collect(SimArm(robot, unreachable=plan), SimCamera(arm, camera, T_cam_base), plan, tmp_path / "b",
                progress=False, max_skipped=1)
    # interrupted after two captures: the rows recorded so far are kept in poses.csv.partial
    arm2 = SimArm(robot, unreachable=[plan[2]])
    with pytest.raises(ProcessingError):
        collect(arm2, SimCamera(arm2, camera, T_cam_base, patches, meshes), plan, tmp_path / "c",
                progress=False, max_skipped=0)
    assert not (tmp_path / "c" / "poses.csv").exists()
    part = read_pose_log(tmp_path / "c" / "poses.csv.partial")
    assert part.im_ids == (0, 1) and (tmp_path / "c" / "images" / "000001.png").exists()


@pytest.mark.e2e
def test_cli_plan_collect_label_and_later_commands(tmp_path, capsys):
    from mocap_gt.synth.arm import default_world
    assert main(["arm", "plan", "--out", str(tmp_path / "plan.csv"), "--axis4", "-20000", "20000", "20000",
                 "--axis5", "0", "0", "1", "--axis6", "0", "50000", "50000"]) == 0
    assert capsys.readouterr().out.startswith("6 targets")
    out = tmp_path / "run"
    assert main(["arm", "collect", "--plan", str(tmp_path / "plan.csv"), "--sim", "--out", str(out)]) == 0
    assert "6 of 6 targets captured" in capsys.readouterr().out
    # the true hand-eye of the simulator (the hand-eye estimate is tested in test_arm_handeye/label)
    _, T_cam_base, _, T_ee_target = default_world()
    z = np.zeros(1)
    write_handeye_yaml(tmp_path / "he.yaml", HandEyeResult(T_cam_base, T_ee_target, (True,), z, z, None, "truth"))
    ds = tmp_path / "ds"
    assert main(["arm", "label", "--poses", str(out / "poses.csv"), "--images", str(out / "images"),
                 "--camchain", str(out / "camchain.yaml"), "--handeye", str(tmp_path / "he.yaml"),
                 "--mesh", str(out / "jig.stl"), "--first-pose", str(out / "first_pose.yaml"),
                 "--dataset", str(ds), "--image-format", "jpg"]) == 0
    gt = load_json(out / "gt.json", keys_to_int=False)
    sc = read_scene(ds / "train/000000")
    assert sorted(sc.poses) == list(range(6))
    for i, T in sc.poses.items():
        et, er = pose_error(T, np.asarray(gt["session"][str(i)]).reshape(4, 4))
        # only the controller log's rounding (0.001 mm, 0.0001 deg) separates them
        assert et < 2e-5 and er < np.radians(1e-3)
        assert sc.rgb_path(i).suffix == ".jpg"
    # a lost image: that frame is left out and listed, the others are labelled
    (out / "images" / "000003.png").unlink()
    assert main(["arm", "label", "--poses", str(out / "poses.csv"), "--images", str(out / "images"),
                 "--camchain", str(out / "camchain.yaml"), "--handeye", str(tmp_path / "he.yaml"),
                 "--mesh", str(out / "jig.stl"), "--first-pose", str(out / "first_pose.yaml"),
                 "--dataset", str(ds), "--scene-id", "1"]) == 0
    sc1 = read_scene(ds / "train/000001")
    assert sorted(sc1.poses) == [0, 1, 2, 4, 5] and sc1.source["missing_images"] == [3]
    assert "1 images missing" in capsys.readouterr().out
    assert main(["split", str(ds)]) == 0
    assert (ds / "train_targets.json").exists() and (ds / "val_targets.json").exists()
    assert main(["export", str(ds), "--format", "linemod", "--out", str(tmp_path / "lm")]) == 0
    assert (tmp_path / "lm" / "models").is_dir()


class _FakeDriver(ArmDriver):
    def __init__(self):
        self.moves = []
        self.closed = False

    def move_to(self, pulses):
        self.moves.append(tuple(int(v) for v in pulses))

    def wait_until_arrived(self, timeout_s):
        return True

    def read_pulses(self):
        return np.asarray(self.moves[-1])

    def close(self):
        self.closed = True

    def read_pose(self):
        T = np.eye(4)
        T[0, 3] = 0.001 * len(self.moves)
        return T


class _FakeCamera(CameraTrigger):
    def trigger(self):
        return np.zeros((4, 6), np.uint8)


LAST = {}


def make_fake(options):
    LAST["driver"] = _FakeDriver()
    LAST["options"] = options
    return LAST["driver"], _FakeCamera()


@pytest.mark.e2e
def test_cli_collect_with_a_plugged_in_driver(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "fake_arm_driver", sys.modules[__name__])
    assert main(["arm", "plan", "--out", str(tmp_path / "plan.csv"), "--axis4", "0", "1", "1",
                 "--axis5", "0", "0", "1", "--axis6", "0", "0", "1"]) == 0
    assert main(["arm", "collect", "--plan", str(tmp_path / "plan.csv"), "--driver", "fake_arm_driver:make_fake",
                 "--driver-options", "host=10.0.0.2", "--out", str(tmp_path / "c")]) == 0
    assert LAST["options"] == "host=10.0.0.2" and LAST["driver"].closed
    assert LAST["driver"].moves == [(0, 0, 0, 0, 0, 0), (0, 0, 0, 1, 0, 0)]
    log = read_pose_log(tmp_path / "c" / "poses.csv")
    assert np.allclose(log.T_base_ee[:, 0, 3], [0.001, 0.002])
    capsys.readouterr()
    assert main(["arm", "collect", "--plan", str(tmp_path / "plan.csv"), "--driver", "no_such_mod:x",
                 "--out", str(tmp_path / "d")]) == 2
    assert "cannot load driver factory" in capsys.readouterr().err


@pytest.mark.e2e
def test_cli_collect_refuses_bad_options_and_a_collected_folder(tmp_path, capsys):
    plan = tmp_path / "plan.csv"
    plan.write_text("step,a1,a2,a3,a4,a5,a6\n0,0,0,0,0,0,0\n")
    out = tmp_path / "run"
    for opt in ("--timeout=-1", "--settle=-1", "--noise=-1"):
        assert main(["arm", "collect", "--plan", str(plan), "--sim", "--out", str(out), opt]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and opt.split("=")[0] in err[0]
    assert not out.exists()
    assert main(["arm", "collect", "--plan", str(plan), "--sim", "--out", str(out)]) == 0
    capsys.readouterr()
    log = (out / "poses.csv").read_bytes()
    assert main(["arm", "collect", "--plan", str(plan), "--sim", "--out", str(out)]) == 2
    assert "collected here already" in capsys.readouterr().err
    assert (out / "poses.csv").read_bytes() == log
