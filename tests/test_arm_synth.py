"""`synth arm`: the rendered images agree with the ground truth written next to them."""
import cv2
import numpy as np
import pytest

from mocap_gt.arm.robot import load_robot, read_pose_log
from mocap_gt.io.bop import load_json
from mocap_gt.core.camera import Rectifier, output_camera
from mocap_gt.cli import main
from mocap_gt.io.kalibr import read_camchain
from mocap_gt.synth import arm as synth_arm


@pytest.mark.e2e
def test_synth_arm_command_and_ground_truth(tmp_path, capsys):
    from mocap_gt.cli import main
    assert main(["synth", "arm", "--out", str(tmp_path), "--axis4", "0", "40000", "40000", "--axis5", "0", "0", "1",
                 "--axis6", "0", "0", "1", "--handeye-poses", "4", "--noise", "0"]) == 0
    assert "4 hand-eye images, 3 session images" in capsys.readouterr().out
    for f in ("camchain.yaml", "robot.yaml", "jig.stl", "jig_tags.yaml", "target.yaml", "first_pose.yaml",
              "handeye/poses.csv", "session/poses.csv", "session/plan.csv"):
        assert (tmp_path / f).exists(), f
    gt = load_json(tmp_path / "gt.json", keys_to_int=False)
    X = np.asarray(gt["T_cam_base"]).reshape(4, 4)
    Y_obj = np.asarray(gt["T_ee_obj"]).reshape(4, 4)
    robot = load_robot(tmp_path / "robot.yaml")
    log = read_pose_log(tmp_path / "session/poses.csv")
    # session frame 0 is the reference pose (axes 4-6 at 0), then the plan
    assert np.array_equal(log.pulses[0], robot.home_pulses)
    for k, i in enumerate(log.im_ids):
        assert np.allclose(np.asarray(gt["session"][str(i)]).reshape(4, 4), X @ robot.forward(log.pulses[k]) @ Y_obj)
    # the jig is drawn where its ground-truth silhouette is (rectified image vs mask of the mesh)
    from mocap_gt.robot.model import load_mesh_model
    from mocap_gt.robot.mask import MaskRenderer
    cam = read_camchain(tmp_path / "camchain.yaml")
    out = output_camera(cam, cam.resolution, "fit")
    rect = Rectifier(cam, out)
    masks = MaskRenderer(load_mesh_model(tmp_path / "jig.stl"), out.K, out.resolution)
    for i in log.im_ids:
        img = rect.rectify(cv2.imread(str(tmp_path / "session/images" / f"{i:06d}.png"), cv2.IMREAD_GRAYSCALE))
        drawn = np.abs(img.astype(int) - round(0.12 * 255)) > 3
        m = masks.render_visible(np.asarray(gt["session"][str(i)]).reshape(4, 4))
        # within one pixel (the edge blur of anti-aliasing + rectification): < 1 % disagreement
        near = cv2.dilate(m.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        assert (drawn & ~near).sum() < 0.01 * m.sum() and (m & ~drawn).sum() < 0.01 * m.sum(), i
    # the hand-eye ground truth: target poses = T_cam_base @ T_base_ee @ T_ee_target
    Y = np.asarray(gt["T_ee_target"]).reshape(4, 4)
    hlog = read_pose_log(tmp_path / "handeye/poses.csv")
    for k, i in enumerate(hlog.im_ids):
        assert np.allclose(np.asarray(gt["handeye"][str(i)]).reshape(4, 4), X @ robot.forward(hlog.pulses[k]) @ Y)


def test_shipped_jig_mesh_is_the_generated_one():
    import trimesh
    shipped = trimesh.load_mesh(str(synth_arm.jig_mesh_path()))
    made = synth_arm.make_jig_mesh()
    assert np.allclose(shipped.bounds, made.bounds, atol=1e-6)
    assert np.allclose(shipped.bounds, [[-0.06, -0.04, 0.0], [0.06, 0.04, 0.11]], atol=1e-6)
    assert len(shipped.faces) == len(made.faces)


@pytest.mark.e2e
@pytest.mark.parametrize("args, key", [(["--handeye-poses", "0"], "--handeye-poses"),
                                       (["--axis5", "0", "10", "0"], "--axis5"),
                                       (["--axis4", "10", "0", "5"], "--axis4"),
                                       (["--noise", "-1"], "--noise")])
def test_bad_options_name_the_option(tmp_path, capsys, args, key):
    assert main(["synth", "arm", "--out", str(tmp_path / "w"), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and key in err[0]
    assert not (tmp_path / "w").exists()
