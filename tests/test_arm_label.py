"""Arm labeller: pose chain, first-pose files, and the end-to-end run on `synth arm` output
(hand-eye from images -> labels -> BOP scene), with exact, perturbed and tag-derived first poses."""
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from mocap_gt.arm.label import label_poses, object_in_ee, read_first_pose, write_first_pose
from mocap_gt.robot.model import load_mesh_model
from mocap_gt.io.bop import load_json, read_scene
from mocap_gt.cli import main
from mocap_gt.core.errors import ConfigError, InputError
from mocap_gt.core.geometry import invert, make_T, pose_error


def _rand_T(rng, s=0.3):
    return make_T(Rotation.random(random_state=rng.integers(1 << 30)).as_matrix(), rng.normal(0, s, 3))


def test_pose_chain_reproduces_truth_and_first_pose_error_is_constant_in_object_frame():
    rng = np.random.default_rng(0)
    X, Y = _rand_T(rng), _rand_T(rng, 0.05)
    B = np.stack([_rand_T(rng) for _ in range(6)])
    truth = X @ B @ Y
    assert np.allclose(object_in_ee(X, B[0], truth[0]), Y)
    assert np.allclose(label_poses(X, B, Y), truth)
    # a wrong first pose T0' = T0 @ D gives T_i' = T_i @ D for every frame
    D = make_T(Rotation.from_euler("y", 1, degrees=True).as_matrix(), [0.002, 0, 0])
    lab = label_poses(X, B, object_in_ee(X, B[0], truth[0] @ D))
    for a, b in zip(lab, truth):
        assert np.allclose(invert(b) @ a, D)


def test_first_pose_files(tmp_path):
    T = make_T(Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix(), [0.1, -0.2, 0.7])
    write_first_pose(tmp_path / "a.yaml", T, im_id=4)
    im_id, T2 = read_first_pose(tmp_path / "a.yaml")
    assert im_id == 4 and np.allclose(T2, T)
    (tmp_path / "b.yaml").write_text(yaml.safe_dump({"cam_R_m2c": T[:3, :3].ravel().tolist(),
                                                     "cam_t_m2c": (T[:3, 3] * 1000).tolist()}))
    im_id, T3 = read_first_pose(tmp_path / "b.yaml")
    assert im_id is None and np.allclose(T3, T)
    bad = T.copy()
    bad[:3, :3] *= -1  # det -1: a reflection
    (tmp_path / "c.yaml").write_text(yaml.safe_dump({"T_cam_obj": bad.ravel().tolist()}))
    with pytest.raises(ConfigError, match="rigid"):
        read_first_pose(tmp_path / "c.yaml")
    (tmp_path / "d.yaml").write_text("T_cam_obj: [1, 2, 3]\n")
    with pytest.raises(ConfigError, match="T_cam_obj"):
        read_first_pose(tmp_path / "d.yaml")
    with pytest.raises(InputError, match="not found"):
        read_first_pose(tmp_path / "none.yaml")
    (tmp_path / "e.stl").write_text("not a mesh")
    with pytest.raises(InputError):
        load_mesh_model(tmp_path / "e.stl")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A small `synth arm` recording (10 hand-eye poses, 1 + 8 session frames) and its hand-eye."""
    from mocap_gt.synth.arm import render_arm_recording
    d = tmp_path_factory.mktemp("armworld")
    render_arm_recording(d, ranges=((-40000, 40000, 80000), (-40000, 60000, 100000), (0, 100000, 100000)),
                         n_handeye=10, progress=False)
    assert main(["arm", "handeye", "--poses", str(d / "handeye/poses.csv"), "--images", str(d / "handeye/images"),
                 "--camchain", str(d / "camchain.yaml"), "--target", str(d / "target.yaml"),
                 "--out", str(d / "he.yaml")]) == 0
    return d


def _label(d, ds, *first):
    return main(["arm", "label", "--poses", str(d / "session/poses.csv"), "--images", str(d / "session/images"),
                 "--camchain", str(d / "camchain.yaml"), "--handeye", str(d / "he.yaml"), "--mesh", str(d / "jig.stl"),
                 "--dataset", str(ds), *first])


def _errors(d, scene_dir):
    gt = load_json(d / "gt.json", keys_to_int=False)
    sc = read_scene(scene_dir)
    return sc, {i: pose_error(T, np.asarray(gt["session"][str(i)]).reshape(4, 4)) for i, T in sc.poses.items()}


@pytest.mark.e2e
def test_labels_within_acceptance_with_exact_first_pose(world, tmp_path):
    assert _label(world, tmp_path / "ds", "--first-pose", str(world / "first_pose.yaml")) == 0
    sc, err = _errors(world, tmp_path / "ds/train/000000")
    assert sorted(err) == list(range(9))
    assert max(e[0] for e in err.values()) < 1e-3
    assert max(e[1] for e in err.values()) < np.radians(0.1)
    # the same dataset layout as the marker labeller: masks, boxes, models, source
    for i in sc.im_ids:
        assert sc.rgb_path(i).exists() and sc.mask_path(i).exists() and sc.mask_path(i, visib=True).exists()
        inf = sc.info[i]
        assert inf["px_count_visib"] > 500 and inf["visib_fract"] > 0.99
    assert (tmp_path / "ds/models/obj_000001.ply").exists()
    info = load_json(tmp_path / "ds/models/models_info.json", keys_to_int=False)
    assert 140 < info["1"]["diameter"] < 200  # the jig [mm]
    assert sc.source["kind"] == "arm" and sc.source["first_pose"] == "given"
    # the radtan camera was rectified into a pinhole output camera
    K_out = np.asarray(sc.source["output_camera"]["K"]).reshape(3, 3)
    assert np.allclose(sc.K[0], K_out)
    # a re-run replaces the scene completely (no stale frames)
    assert _label(world, tmp_path / "ds", "--first-pose", str(world / "first_pose.yaml")) == 0
    assert not list((tmp_path / "ds/train").glob(".*"))


@pytest.mark.e2e
def test_first_pose_error_propagates_unchanged(world, tmp_path):
    _, T0 = read_first_pose(world / "first_pose.yaml")
    Tp = T0.copy()
    Tp[:3, 3] += [0.002, 0, 0]
    Tp[:3, :3] = Rotation.from_euler("z", 1, degrees=True).as_matrix() @ T0[:3, :3]
    write_first_pose(tmp_path / "fp.yaml", Tp, im_id=0)
    assert _label(world, tmp_path / "ds", "--first-pose", str(tmp_path / "fp.yaml")) == 0
    _, err = _errors(world, tmp_path / "ds/train/000000")
    t = np.array([e[0] for e in err.values()])
    r = np.degrees([e[1] for e in err.values()])
    # every frame inherits the 2 mm / 1 deg (plus the small hand-eye error)
    assert np.all(np.abs(t - 0.002) < 1e-4) and np.all(np.abs(r - 1.0) < 0.02)


@pytest.mark.e2e
def test_first_pose_from_tags(world, tmp_path):
    assert _label(world, tmp_path / "ds", "--first-from-tags", str(world / "jig_tags.yaml")) == 0
    sc, err = _errors(world, tmp_path / "ds/train/000000")
    assert sc.source["first_pose"] == "tags" and sc.source["first_quality"]["candidates"] == 2
    assert max(e[0] for e in err.values()) < 1e-3
    # one 40 mm tag seen in only 2 of these 9 frames: its rotation is known to a few tenths of a
    # degree (about 0.3 deg here; 0.04 deg on the full `synth arm` recording, 4 frames with the tag)
    assert max(e[1] for e in err.values()) < np.radians(0.5)


@pytest.mark.e2e
def test_label_errors(world, tmp_path, capsys):
    assert _label(world, tmp_path / "ds", "--first-pose", str(world / "first_pose.yaml"), "--first-im-id", "99") == 2
    assert "not in the pose log" in capsys.readouterr().err
    assert main(["arm", "label", "--poses", str(world / "session/poses.csv"), "--images", str(world / "session/images"),
                 "--camchain", str(world / "camchain.yaml"), "--handeye", str(world / "nope.yaml"),
                 "--mesh", str(world / "jig.stl"), "--dataset", str(tmp_path / "x"),
                 "--first-pose", str(world / "first_pose.yaml")]) == 2
    assert "hand-eye YAML not found" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.e2e
def test_label_bad_split_scene_and_binary_yaml(world, tmp_path, capsys):
    fp = ["--first-pose", str(world / "first_pose.yaml")]
    assert _label(world, tmp_path / "ds", *fp, "--scene-id=-1") == 2
    assert "--scene-id" in capsys.readouterr().err
    assert _label(world, tmp_path / "ds", *fp, "--split", "../escape") == 2
    assert "--split" in capsys.readouterr().err
    assert not (tmp_path / "ds").exists() and not (tmp_path / "escape").exists()
    png = tmp_path / "first.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(40))
    assert _label(world, tmp_path / "ds", "--first-pose", str(png)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "first.png" in err[0] and "not a text (YAML)" in err[0]
