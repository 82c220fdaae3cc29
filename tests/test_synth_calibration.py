"""`mocap-gt synth calibration`: files, ground truth consistent with the video, and plain
OpenCV calibration on a rendered recording recovers the true focal length within 0.1 %."""
import cv2
import numpy as np
import pytest

from mocap_gt.cli import main
from mocap_gt.core.errors import InputError
from mocap_gt.core.geometry import transform_points
from mocap_gt.io.bop import load_json
from mocap_gt.io.kalibr import AprilGridTarget, read_camchain, read_target
from mocap_gt.io.video import VideoReader
from mocap_gt.synth.calibration import render_calibration_recording
from mocap_gt.synth.frames import SensorConfig, gopro_camera


@pytest.fixture(scope="module")
def small_grid(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth_calib") / "rec"
    assert main(["synth", "calibration", "--out", str(out), "--resolution", "960x540",
                 "--frames", "4", "--seed", "5"]) == 0
    return out


@pytest.mark.e2e
def test_cli_writes_video_truth_camchain_and_target(small_grid):
    for name in ("video.mp4", "camchain.yaml", "target.yaml", "gt.json"):
        assert (small_grid / name).exists()
    assert not list(small_grid.glob(".*tmp*"))
    cam = read_camchain(small_grid / "camchain.yaml")
    assert cam == gopro_camera("pinhole-radtan", (960, 540))
    assert read_target(small_grid / "target.yaml") == AprilGridTarget(6, 6, 0.083, 0.3)
    gt = load_json(small_grid / "gt.json", keys_to_int=False)
    assert gt["resolution"] == [960, 540] and gt["fps"] == 30.0 and len(gt["frames"]) == 4
    r = VideoReader(small_grid / "video.mp4")
    assert (r.info.width, r.info.height) == (960, 540)
    assert len(list(r.frames())) == 4 and r.damage is None


@pytest.mark.e2e
def test_ground_truth_matches_the_video(small_grid):
    """Kalibr-grid corners detected in the compressed, blurred, noisy video sit where the
    ground-truth T_cam_target projects them."""
    aprilgrid = pytest.importorskip("aprilgrid")
    cam = read_camchain(small_grid / "camchain.yaml")
    tgt = read_target(small_grid / "target.yaml")
    gt = load_json(small_grid / "gt.json", keys_to_int=False)
    det = aprilgrid.Detector("t36h11")
    n_tags, errs = 0, []
    for f in VideoReader(small_grid / "video.mp4").frames(gray=True):
        T = np.asarray(gt["frames"][f.index]["T_cam_target"]).reshape(4, 4)
        for d in det.detect(f.image):
            truth, ok = cam.project(transform_points(T, tgt.tag_corners(int(d.tag_id))))
            errs.append(np.linalg.norm(np.asarray(d.corners).reshape(4, 2) - truth, axis=1))
            n_tags += 1
    assert n_tags >= 40
    errs = np.concatenate(errs)
    assert np.median(errs) < 0.3 and np.percentile(errs, 95) < 1.0


@pytest.mark.e2e  # a rendered recording through a whole stage
def test_opencv_calibration_recovers_the_true_focal_length(tmp_path):
    rec = render_calibration_recording(tmp_path / "cb", resolution=(960, 540), frames=20, fps=10.0,
                                       seed=3, target="checkerboard", sensor=SensorConfig())
    cam = read_camchain(rec.camchain)
    tgt = read_target(rec.target)
    obj, img = [], []
    for f in VideoReader(rec.video).frames(gray=True):
        ok, c = cv2.findChessboardCorners(f.image, tgt.pattern_size,
                                          cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if ok:
            c = cv2.cornerSubPix(f.image, c, (5, 5), (-1, -1),
                                 (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4))
            obj.append(tgt.object_points().astype(np.float32))
            img.append(c)
    assert len(img) >= 15
    rms, K, D, _, _ = cv2.calibrateCamera(obj, img, cam.resolution, None, None, flags=cv2.CALIB_FIX_K3)
    assert rms < 0.2
    assert abs(K[0, 0] / cam.K[0, 0] - 1) < 1e-3
    assert abs(K[1, 1] / cam.K[1, 1] - 1) < 1e-3
    assert np.allclose(D.ravel()[:2], cam.distortion[:2], atol=0.01)


@pytest.mark.e2e
def test_bad_arguments_are_one_line_errors(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["synth", "calibration", "--out", str(tmp_path), "--resolution", "641x360"])
    assert e.value.code == 2
    with pytest.raises(SystemExit):
        main(["synth", "calibration", "--out", str(tmp_path), "--frames", "0"])
    assert main(["synth", "calibration", "--out", str(tmp_path), "--fps", "-1", "--frames", "1"]) == 2
    assert "error" in capsys.readouterr().err
    assert not (tmp_path / "video.mp4").exists()
    with pytest.raises(InputError):
        render_calibration_recording(tmp_path, frames=1, target="circles")


def test_handheld_style_holds_still_and_moves_between_holds():
    """The hand-held trajectory mixes still holds (sharp frames) with fast moves (blurred at
    1/120 s); the sweep never holds for long. Board-centre image motion per 1/30 s frame."""
    import numpy as np

    from mocap_gt.synth.calibration import calibration_trajectory, default_target, target_texture
    from mocap_gt.synth.frames import gopro_camera

    cam = gopro_camera("pinhole-radtan", (1920, 1080))
    ext = target_texture(default_target()).extent
    centre = np.array([(ext[0] + ext[1]) / 2, (ext[2] + ext[3]) / 2, 0.0, 1.0])
    speed = {}
    for style in ("handheld", "sweep"):
        path = calibration_trajectory(cam, ext, 20.0, seed=4, style=style)
        uv = np.array([cam.project((path(t) @ centre)[None, :3])[0][0] for t in np.arange(0, 20, 1 / 30)])
        speed[style] = np.linalg.norm(np.diff(uv, axis=0), axis=1)
    assert np.mean(speed["handheld"] < 5.0) > 0.3          # holds: only the hand shakes
    assert np.percentile(speed["handheld"], 98) > 15.0     # moves: > 4 px blur at 1/120 s
    assert np.mean(speed["sweep"] < 5.0) < np.mean(speed["handheld"] < 5.0)
