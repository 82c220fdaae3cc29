"""`mocap-gt synth rig`: files, ground truth, visibility, tag placement errors, bad input."""
import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocap_gt.cli import main
from mocap_gt.core.geometry import invert, transform_points
from mocap_gt.io.bop import load_json
from mocap_gt.io.kalibr import read_camchain
from mocap_gt.io.video import VideoReader
from mocap_gt.marker.rig import load_rig
from mocap_gt.synth.frames import SensorConfig, gopro_camera
from mocap_gt.synth.rig import default_rig_path, render_rig_recording


def _T(v):
    return np.asarray(v, float).reshape(4, 4)


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth_rig") / "rec"
    assert main(["synth", "rig", "--out", str(out), "--resolution", "640x360", "--frames", "6",
                 "--placement-error", "3,1", "--seed", "4"]) == 0
    return out


@pytest.mark.e2e
def test_cli_writes_the_documented_files(rec):
    for name in ("video.mp4", "camchain.yaml", "rig.yaml", "gt.json"):
        assert (rec / name).exists()
    assert read_camchain(rec / "camchain.yaml") == gopro_camera("pinhole-radtan", (640, 360))
    r = VideoReader(rec / "video.mp4")
    assert (r.info.width, r.info.height) == (640, 360) and len(list(r.frames())) == 6
    # rig.yaml is the nominal rig (the default one), not the rendered one
    nominal, written = load_rig(default_rig_path()), load_rig(rec / "rig.yaml")
    assert sorted(written.ids) == sorted(nominal.ids)
    for t in nominal.tags:
        assert np.allclose(written.tag(t.id).T_cube_tag, t.T_cube_tag, atol=1e-12)
    assert np.allclose(written.T_object_cube, nominal.T_object_cube)
    assert written.object is not None and written.object.urdf == nominal.object.urdf


@pytest.mark.e2e
def test_ground_truth_poses_and_visible_tags(rec):
    gt = load_json(rec / "gt.json", keys_to_int=False)
    rig = load_rig(rec / "rig.yaml")
    assert gt["camera"] == "camchain.yaml" and gt["resolution"] == [640, 360] and gt["fps"] == 30.0
    assert [f["index"] for f in gt["frames"]] == list(range(6))
    n_visible = 0
    for f in gt["frames"]:
        T_co, T_cc = _T(f["T_cam_object"]), _T(f["T_cam_cube"])
        assert np.allclose(T_cc, T_co @ rig.T_object_cube, atol=1e-12)
        assert 1.0 - 1e-9 <= np.linalg.norm(T_co[:3, 3]) <= 6.0 + 1e-9
        for tid, size in f["visible_tags"].items():
            T_ct = T_cc @ rig.tag(int(tid)).T_cube_tag
            assert T_ct[:3, 2] @ T_ct[:3, 3] < 0              # faces the camera
            assert 0 < size < 640
            n_visible += 1
        assert len(f["visible_tags"]) <= 3                    # at most 3 faces of a cube
    assert n_visible >= 6


@pytest.mark.e2e
def test_placement_errors_have_the_requested_size(rec):
    gt = load_json(rec / "gt.json", keys_to_int=False)
    errs = gt["tag_placement_errors"]
    assert sorted(int(k) for k in errs) == [0, 1, 2, 3, 4]
    for e in errs.values():
        D = invert(_T(e["T_true_nominal"]))                    # T_nominal_true
        assert 1.5e-3 - 1e-9 <= np.linalg.norm(D[:3, 3]) <= 3e-3 + 1e-9
        assert abs(D[2, 3]) < 1e-12                            # shifted within the tag plane
        ang = np.degrees(Rotation.from_matrix(D[:3, :3]).magnitude())
        assert 0.5 - 1e-9 <= ang <= 1.0 + 1e-9


def test_tags_are_rendered_at_their_true_poses(tmp_path):
    """Detected corners match the TRUE (glued-off) tag corners, not the nominal rig's."""
    from mocap_gt.tags.detect import pupil_detector

    out = render_rig_recording(tmp_path / "r", resolution=(960, 540), frames=3, distance=(1.0, 1.2),
                               placement_error=(6.0, 2.0), seed=1, sensor=SensorConfig(exposure_s=0.0),
                               draw_object=False, progress=False)
    gt = load_json(out.gt, keys_to_int=False)
    rig = load_rig(out.rig)
    cam = read_camchain(out.camchain)
    det = pupil_detector(families="tag36h11", quad_decimate=1.0, refine_edges=1)
    d_true, d_nom = [], []
    for f in VideoReader(out.video).frames(gray=True):
        T_cc = _T(gt["frames"][f.index]["T_cam_cube"])
        for d in det.detect(f.image):
            tag = rig.tag(d.tag_id)
            E = _T(gt["tag_placement_errors"][str(d.tag_id)]["T_true_nominal"])
            uv_true, _ = cam.project(transform_points(T_cc @ tag.T_cube_tag @ invert(E), tag.corners_tag()))
            uv_nom, _ = cam.project(transform_points(T_cc, tag.corners_cube()))
            d_true.append(np.linalg.norm(d.corners - 0.5 - uv_true, axis=1))
            d_nom.append(np.linalg.norm(d.corners - 0.5 - uv_nom, axis=1))
    assert len(d_true) >= 3
    assert np.median(np.concatenate(d_true)) < 0.4
    assert np.median(np.concatenate(d_nom)) > 1.5


@pytest.mark.e2e
@pytest.mark.parametrize("args", [["--rig", "no_such_rig.yaml"], ["--distance", "5,1"],
                                  ["--placement-error", "1,20"], ["--fps", "0"]])
def test_bad_input_is_a_one_line_error(tmp_path, capsys, args):
    rc = main(["synth", "rig", "--out", str(tmp_path / "x"), "--resolution", "320x180",
               "--frames", "1", *args])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error" in err[0]
    assert not (tmp_path / "x" / "video.mp4").exists()


@pytest.mark.e2e
def test_bad_files_and_out_paths_are_one_line_errors(tmp_path, capsys):
    """A PNG given as the rig YAML, an --out that is a file, a --crf libx264 refuses."""
    png = tmp_path / "img.png"
    cv2.imwrite(str(png), np.zeros((8, 8), np.uint8))
    cases = [(["--out", str(tmp_path / "x"), "--rig", str(png)], "not a text (YAML) file"),
             (["--out", str(png)], "img.png"),
             (["--out", str(tmp_path / "x"), "--crf", "-5"], "--crf"),
             (["--out", str(tmp_path / "x"), "--crf", "99"], "--crf")]
    for args, msg in cases:
        rc = main(["synth", "rig", "--resolution", "320x180", "--frames", "1", *args])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2, args
        assert len(err) == 1 and msg in err[0] and "Traceback" not in err[0], (args, err)
    assert png.read_bytes()[:4] == b"\x89PNG" and not (tmp_path / "x" / "video.mp4").exists()


def test_flat_board_rig_is_rendered_from_in_front_with_hand_jerks(tmp_path):
    """A rig whose tags share one plane is drawn as a sheet and filmed from in front; the jerks
    move the camera by their speed per frame and the hand stays there."""
    from mocap_gt.core.camera import pinhole_camera
    from mocap_gt.marker.rig import Rig, board_tags, save_rig
    from mocap_gt.synth.rig import with_jerks
    from mocap_gt.tags.detect import TagDetector

    rig = Rig(None, "tag36h11", board_tags(3, 4, 0.0955, 0.12), np.eye(4))
    save_rig(rig, tmp_path / "board.yaml")
    cam = pinhole_camera(600.0, 600.0, 319.5, 239.5, (640, 480))
    r = render_rig_recording(tmp_path / "rec", rig=tmp_path / "board.yaml", camera=cam, frames=4,
                             distance=(0.9, 1.0), seed=2, progress=False)
    gt = load_json(r.gt)
    det = TagDetector(cam, load_rig(r.rig), roi=False)
    with VideoReader(r.video) as vr:
        for fr, g in zip(vr.frames(gray=True), gt["frames"]):
            T = np.array(g["T_cam_cube"]).reshape(4, 4)
            assert T[2, 2] < -0.5          # the board faces the camera
            found = {d.tag_id for d in det.detect(fr.image)}
            assert len(g["visible_tags"]) >= 6 and found >= {int(k) for k in g["visible_tags"]}
    still = lambda t: np.eye(4)
    jerked = with_jerks(still, [(1.0, 0.04, 3)], seed=0, fps=30.0)
    steps = [np.linalg.norm(jerked(1.0 + (k + 1) / 30)[:3, 3] - jerked(1.0 + k / 30)[:3, 3]) for k in range(5)]
    np.testing.assert_allclose(steps[:3], 0.04, rtol=1e-9)
    assert steps[3] == steps[4] == 0.0
