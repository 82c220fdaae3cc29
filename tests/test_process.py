"""mocap_gt.marker.process / `mocap-gt process`: end-to-end runs of the real CLI on small synthetic videos."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from mocap_gt.core import geometry as geo
from mocap_gt.io.bop import load_json, read_scene
from mocap_gt.core.camera import output_camera
from mocap_gt.cli import main
from mocap_gt.io.kalibr import read_camchain, write_camchain
from mocap_gt.core.rectify import FrameRectifier
from mocap_gt.marker.inputs import input_hash, list_videos
from mocap_gt.marker.options import ProcessOptions
from mocap_gt.io.video import VideoReader, sha256_file


def _args(rec: Path, inp, out: Path, *extra):
    return ["process", str(inp), "--camera", str(rec / "camchain.yaml"), "--rig", str(rec / "rig.yaml"),
            "--out", str(out), "--no-progress", *extra]


def _gt(rec: Path) -> dict:
    return {int(f["index"]): f for f in json.loads((rec / "gt.json").read_text())["frames"]}


def _scene_files(scene: Path) -> dict[str, bytes]:
    """Every file of a scene (relative path -> bytes)."""
    return {str(p.relative_to(scene)): p.read_bytes() for p in sorted(scene.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def processed(synth_rig_small, tmp_path_factory):
    """One default run of the CLI on the small recording: (dataset, exit code, stdout)."""
    out = tmp_path_factory.mktemp("proc") / "ds"
    rc = main(_args(synth_rig_small, synth_rig_small / "video.mp4", out))
    return out, rc


@pytest.mark.e2e
def test_end_to_end_labels_match_truth(processed, synth_rig_small):
    out, rc = processed
    assert rc == 0
    scene = read_scene(out / "train" / "000001")
    gt = _gt(synth_rig_small)
    n = len(gt)
    assert scene.im_ids == sorted(gt)[:len(scene.im_ids)] and len(scene.im_ids) == n
    # labels: most frames labelled, and the labelled poses agree with the synthetic truth
    assert len(scene.poses) >= 0.5 * n
    errs = [geo.pose_error(T, np.asarray(gt[i]["T_cam_object"], float).reshape(4, 4)) for i, T in scene.poses.items()]
    dists = [np.linalg.norm(np.asarray(gt[i]["T_cam_object"], float).reshape(4, 4)[:3, 3]) for i in scene.poses]
    t_rel = np.array([e[0] for e in errs]) / np.array(dists)
    r_deg = np.degrees([e[1] for e in errs])
    assert np.median(t_rel) < 0.01, f"median translation error {np.median(t_rel):.4f} of the distance"
    assert np.median(r_deg) < 1.0 and r_deg.max() < 5.0
    # cam_K is the output pinhole camera of the (possibly scaled) calibration, images at 640x480
    cam = read_camchain(synth_rig_small / "camchain.yaml")
    with VideoReader(synth_rig_small / "video.mp4") as r:
        vw, vh = r.info.width, r.info.height
    K = output_camera(cam.scaled((vw, vh)), (640, 480)).K
    for i in scene.im_ids:
        np.testing.assert_allclose(scene.K[i], K, atol=1e-9)
    img = cv2.imread(str(scene.rgb_path(scene.im_ids[0])))
    assert img.shape == (480, 640, 3)
    assert len(list((scene.scene_dir / "rgb").glob("*.png"))) == n
    # quality and source records
    q = scene.quality[scene.im_ids[0]]
    assert {"tags", "reproj_rms_px", "ambiguous", "smoothed", "gate"} <= set(q)
    for i in scene.im_ids:
        assert scene.quality[i]["labelled"] == (i in scene.poses)
        if i in scene.poses:
            assert scene.quality[i]["gate"] in ("ok",) and len(scene.quality[i]["tags"]) >= 1
    src = scene.source
    assert src["sha256"] == sha256_file(synth_rig_small / "video.mp4")
    assert src["size"] == (synth_rig_small / "video.mp4").stat().st_size
    assert src["resolution"] == [vw, vh]
    assert len(src["timestamps"]) == n
    np.testing.assert_allclose([src["timestamps"][str(i)] for i in sorted(gt)],
                               [gt[i]["time_s"] for i in sorted(gt)], atol=1e-6)
    assert src["options"]["fusion"] == "joint"
    man = load_json(out / "manifest.json", keys_to_int=False)
    assert "train/000001" in man["scenes"]


@pytest.mark.e2e
def test_written_frames_are_the_rectified_frames_in_order(processed, synth_rig_small):
    """Every rgb/<im_id>.png (written by several writer threads) is losslessly the rectified
    source frame with that index (catches frames swapped between files or lossy encoding)."""
    out, rc = processed
    assert rc == 0
    scene = read_scene(out / "train" / "000001")
    cam = read_camchain(synth_rig_small / "camchain.yaml")
    with VideoReader(synth_rig_small / "video.mp4") as r:
        cam = cam.scaled((r.info.width, r.info.height))
        rect = FrameRectifier(cam, output_camera(cam, (640, 480)))
        frames = {i: rect(fr) for i, _, fr in r.raw_frames()}
    assert sorted(frames) == scene.im_ids
    for i in scene.im_ids:
        img = cv2.imread(str(scene.rgb_path(i)))
        assert np.array_equal(img, frames[i]), f"rgb/{i:06d}.png is not source frame {i}"
    # neighbouring frames differ (the comparison above could not pass with a shifted order)
    assert any(not np.array_equal(frames[i], frames[i + 1]) for i in scene.im_ids[:-1])


def _bgr_exact(fr) -> np.ndarray:
    """Full-resolution BGR of a yuv420p frame with OpenCV's BT.601 conversion (exact to 0.1 grey
    level; FFmpeg's default bgr24 conversion is ~1.5 levels darker)."""
    W, H = fr.width, fr.height
    pl = [np.frombuffer(p, np.uint8).reshape(-1, p.line_size) for p in fr.planes]
    i420 = np.concatenate([pl[0][:H, :W], pl[1][:H // 2, :W // 2].reshape(-1, W),
                           pl[2][:H // 2, :W // 2].reshape(-1, W)])
    return cv2.cvtColor(i420, cv2.COLOR_YUV2BGR_I420)


@pytest.mark.e2e
@pytest.mark.parametrize("size", [(320, 240), (96, 72)])
def test_output_frame_is_the_rectified_frame(synth_rig_small, size):
    """The YUV-plane rectification equals Rectifier.rectify of the full BGR frame (96x72: the
    halved-luma path, compared with the rectified 2x2-mean image)."""
    cam = read_camchain(synth_rig_small / "camchain.yaml")
    with av.open(str(synth_rig_small / "video.mp4")) as c:
        fr = next(iter(c.decode(video=0)))
        cam = cam.scaled((fr.width, fr.height))
        rect = FrameRectifier(cam, output_camera(cam, size))
        fast = rect(fr)
        assert np.array_equal(rect(fr, rgb=True), fast[..., ::-1])   # the PNG writers' RGB path
        full = _bgr_exact(fr)
    assert rect.halve == (size == (96, 72))
    if rect.halve:
        half = cam.scaled((fr.width // 2, fr.height // 2))
        from mocap_gt.core.camera import Rectifier

        ref = Rectifier(half, output_camera(cam, size)).rectify(
            cv2.resize(full, (fr.width // 2, fr.height // 2), interpolation=cv2.INTER_LINEAR))
    else:
        ref = rect.rect.rectify(full)
    g1 = cv2.cvtColor(fast, cv2.COLOR_BGR2GRAY).astype(int)
    g2 = cv2.cvtColor(ref, cv2.COLOR_BGR2GRAY).astype(int)
    assert fast.shape == ref.shape == (size[1], size[0], 3)
    assert abs((g1 - g2).mean()) < 0.3 and np.abs(g1 - g2).mean() < 1.0
    assert np.abs(fast.astype(int) - ref).mean() < 3.0   # colour: the output's chroma is 4:2:0
    assert ref.std() > 5  # the frame is not blank


@pytest.mark.e2e
def test_rerun_skips_and_option_change_reprocesses(processed, synth_rig_small, capsys):
    out, _ = processed
    scene = out / "train" / "000001"
    before = _scene_files(scene)
    mtime = (scene / "scene_gt.json").stat().st_mtime_ns
    assert main(_args(synth_rig_small, synth_rig_small / "video.mp4", out)) == 0
    assert "skipped (finished earlier)" in capsys.readouterr().out
    assert (scene / "scene_gt.json").stat().st_mtime_ns == mtime and _scene_files(scene) == before
    # another stride changes the input hash: the scene is redone with every 2nd frame
    out2 = out.parent / "ds_copy"
    shutil.copytree(out, out2)
    assert main(_args(synth_rig_small, synth_rig_small / "video.mp4", out2, "--stride", "2",
                      "--image-format", "jpg")) == 0
    s2 = read_scene(out2 / "train" / "000001")
    assert s2.im_ids == list(range(0, 20, 2))
    assert len(list((s2.scene_dir / "rgb").glob("*.jpg"))) == 10
    assert not list((s2.scene_dir / "rgb").glob("*.png"))   # the old scene was replaced whole


@pytest.mark.e2e
def test_input_hash_depends_on_options(synth_rig_small):
    sha = sha256_file(synth_rig_small / "video.mp4")
    c, r = synth_rig_small / "camchain.yaml", synth_rig_small / "rig.yaml"
    h = input_hash(sha, c, r, ProcessOptions())
    assert h == input_hash(sha, c, r, ProcessOptions())
    assert h != input_hash(sha, c, r, ProcessOptions(fusion="average"))
    assert h != input_hash("0" * 64, c, r, ProcessOptions())


def _folder_of_copies(rec: Path, folder: Path, n: int) -> Path:
    folder.mkdir(parents=True)
    for k in range(n):
        shutil.copy(rec / "video.mp4", folder / f"clip{k}.mp4")
    return folder


@pytest.mark.e2e
def test_killed_run_resumes_identical(synth_rig_small, tmp_path):
    vids = _folder_of_copies(synth_rig_small, tmp_path / "vids", 2)
    ref = tmp_path / "ref"
    # reference: a clean run, two worker processes
    assert main(_args(synth_rig_small, vids, ref, "--jobs", "2")) == 0
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "mocap_gt.cli"] + _args(synth_rig_small, vids, out)
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    # kill it in the middle of the second scene (its temporary folder has frames)
    t0 = time.time()
    killed = False
    while time.time() - t0 < 60 and p.poll() is None:
        tmps = list((out / "train").glob(".tmp-000002-*/rgb/*.png")) if (out / "train").exists() else []
        if tmps:
            p.send_signal(signal.SIGKILL)
            killed = True
            break
        time.sleep(0.005)
    p.wait()
    assert killed, "the run finished before it could be killed"
    man = load_json(out / "manifest.json", keys_to_int=False) if (out / "manifest.json").exists() else {"scenes": {}}
    assert "train/000002" not in man["scenes"]
    assert not (out / "train" / "000002").exists()
    assert "train/000001" in man["scenes"]          # finished before the kill: kept
    mtime1 = (out / "train" / "000001" / "scene_gt.json").stat().st_mtime_ns
    # rerun: completes, leftovers gone, every scene identical to the clean run
    assert main(_args(synth_rig_small, vids, out)) == 0
    assert (out / "train" / "000001" / "scene_gt.json").stat().st_mtime_ns == mtime1  # not redone
    assert not list((out / "train").glob(".tmp-*"))
    for k in (1, 2):
        a, b = _scene_files(ref / "train" / f"{k:06d}"), _scene_files(out / "train" / f"{k:06d}")
        assert a.keys() == b.keys()
        for name in a:  # scene_source.json too: it records inputs only, no run time
            assert a[name] == b[name], name
    man = load_json(out / "manifest.json", keys_to_int=False)
    assert sorted(man["scenes"]) == ["train/000001", "train/000002"]


def _remux_faststart(src: Path, dst: Path):
    """Copy the H.264 stream into an MP4 with its index first (so a truncated file still opens)."""
    with av.open(str(src)) as i, av.open(str(dst), "w", options={"movflags": "faststart"}) as o:
        s_in = i.streams.video[0]
        s_out = o.add_stream_from_template(s_in)
        for pkt in i.demux(s_in):
            if pkt.dts is None:
                continue
            pkt.stream = s_out
            o.mux(pkt)


@pytest.mark.e2e
def test_truncated_and_corrupt_videos(synth_rig_small, tmp_path, capsys):
    vids = tmp_path / "vids"
    vids.mkdir()
    shutil.copy(synth_rig_small / "video.mp4", vids / "a_good.mp4")
    _remux_faststart(synth_rig_small / "video.mp4", tmp_path / "fs.mp4")
    data = (tmp_path / "fs.mp4").read_bytes()
    (vids / "b_truncated.mp4").write_bytes(data[: int(len(data) * 0.6)])
    (vids / "c_garbage.mp4").write_bytes(b"\x00not a video" * 100)
    shutil.copy(synth_rig_small / "video.mp4", vids / "d_good.mp4")
    out = tmp_path / "ds"
    rc = main(_args(synth_rig_small, vids, out))
    cap = capsys.readouterr()
    assert rc == 4  # ProcessingError: some videos failed
    assert cap.err.strip().splitlines()[-1].startswith("mocap-gt process: error:")
    assert "Traceback" not in cap.err
    good = [read_scene(out / "train" / s) for s in ("000001", "000004")]
    assert all(len(g.im_ids) == 20 for g in good)
    assert _scene_files(good[0].scene_dir)["scene_gt.json"] == _scene_files(good[1].scene_dir)["scene_gt.json"]
    trunc = read_scene(out / "train" / "000002")
    assert 0 < len(trunc.im_ids) < 20 and trunc.source["damage"]
    assert len(trunc.poses) > 0   # frames before the damage are labelled
    # the labels before the damage equal the intact video's: those from the frame's own fit
    # (frames labelled from the track, quality "smoothed", depend on the frames after them)
    own = [i for i in trunc.poses if i in good[0].poses
           and not trunc.quality[i]["smoothed"] and not good[0].quality[i]["smoothed"]]
    assert own  # some frames before the damage are labelled from their own fit
    for i in own:
        np.testing.assert_allclose(trunc.poses[i], good[0].poses[i], atol=1e-6)
    assert not (out / "train" / "000003").exists()
    assert "damaged" in cap.out.lower() or "damage" in cap.err.lower()
    assert "FAILED" in cap.out   # the garbage file is in the summary table


@pytest.mark.e2e
def test_camera_scaled_and_other_aspect_rejected(synth_rig_small, tmp_path, capsys):
    cam = read_camchain(synth_rig_small / "camchain.yaml")
    with VideoReader(synth_rig_small / "video.mp4") as r:
        w, h = r.info.width, r.info.height
    cam = cam.scaled((w, h))
    rec = tmp_path / "rec"
    rec.mkdir()
    shutil.copy(synth_rig_small / "rig.yaml", rec / "rig.yaml")
    # the rig may reference files next to it (URDF): keep its folder's other files reachable
    for p in synth_rig_small.iterdir():
        if p.name not in ("camchain.yaml", "rig.yaml", "video.mp4", "gt.json") and not (rec / p.name).exists():
            os.symlink(p, rec / p.name)
    write_camchain(rec / "camchain.yaml", cam.scaled((2 * w, 2 * h)))
    out = tmp_path / "ds"
    assert main(_args(rec, synth_rig_small / "video.mp4", out, "--no-masks")) == 0
    ref = tmp_path / "ref"
    write_camchain(rec / "camchain.yaml", cam)
    assert main(_args(rec, synth_rig_small / "video.mp4", ref, "--no-masks")) == 0
    a, b = read_scene(out / "train" / "000001"), read_scene(ref / "train" / "000001")
    assert a.poses.keys() == b.poses.keys() and len(a.poses) > 0
    for i in a.poses:
        dt, dr = geo.pose_error(a.poses[i], b.poses[i])
        assert dt < 1e-6 and dr < 1e-6
    # another aspect ratio: one-line input error before any work (nothing written)
    from mocap_gt.core.camera import Camera

    write_camchain(rec / "camchain.yaml", Camera(cam.model, cam.intrinsics, cam.distortion, (w, w * 3 // 4)))
    capsys.readouterr()
    out3 = tmp_path / "ds3"
    assert main(_args(rec, synth_rig_small / "video.mp4", out3)) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "aspect ratio" in err
    assert not out3.exists()


@pytest.mark.e2e
def test_bad_inputs_give_one_line_errors(synth_rig_small, tmp_path, capsys):
    rec = synth_rig_small
    out = tmp_path / "ds"
    cases = [
        ["process", str(tmp_path / "missing.mp4"), "--camera", str(rec / "camchain.yaml"), "--rig",
         str(rec / "rig.yaml"), "--out", str(out)],
        ["process", str(rec / "video.mp4"), "--camera", str(tmp_path / "nocam.yaml"), "--rig",
         str(rec / "rig.yaml"), "--out", str(out)],
    ]
    bad_rig = tmp_path / "rig_bad.yaml"
    bad_rig.write_text((rec / "rig.yaml").read_text() + "\nfrobnicate: 3\n")
    cases.append(["process", str(rec / "video.mp4"), "--camera", str(rec / "camchain.yaml"), "--rig",
                  str(bad_rig), "--out", str(out)])
    empty = tmp_path / "empty"
    empty.mkdir()
    cases.append(["process", str(empty), "--camera", str(rec / "camchain.yaml"), "--rig",
                  str(rec / "rig.yaml"), "--out", str(out)])
    expect = ["missing.mp4", "nocam.yaml", "frobnicate", "no videos"]
    for argv, word in zip(cases, expect):
        capsys.readouterr()
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1, err
        assert err.startswith("mocap-gt process: error:") and word in err, err
    assert not out.exists()


def test_list_videos_sorted(tmp_path):
    for name in ("b.mp4", "a.MOV", "c.txt", "d.mkv"):
        (tmp_path / name).write_bytes(b"")
    assert [p.name for p in list_videos(tmp_path)] == ["a.MOV", "b.mp4", "d.mkv"]


@pytest.mark.e2e
def test_fusion_average_and_rts_smoothing(synth_rig_small, tmp_path):
    out = tmp_path / "ds"
    assert main(_args(synth_rig_small, synth_rig_small / "video.mp4", out, "--fusion", "average",
                      "--smooth", "rts", "--split", "val", "--no-masks", "--size", "320x240")) == 0
    s = read_scene(out / "val" / "000001")
    assert len(s.poses) > 0
    assert any(s.quality[i]["smoothed"] for i in s.poses)
    assert s.source["options"]["fusion"] == "average" and s.source["options"]["smooth"] == "rts"
    assert cv2.imread(str(s.rgb_path(s.im_ids[0]))).shape == (240, 320, 3)
    gt = _gt(synth_rig_small)
    r_deg = [np.degrees(geo.pose_error(T, np.asarray(gt[i]["T_cam_object"], float).reshape(4, 4))[1])
             for i, T in s.poses.items()]
    assert np.median(r_deg) < 2.0


# ----------------------------------------------------------------------------- mask options

def _masks(scene_dir: Path) -> dict[int, np.ndarray]:
    return {int(p.name.split("_")[0]): cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) > 0
            for p in sorted((scene_dir / "mask").glob("*.png"))}


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


@pytest.mark.e2e
def test_points_masks_agree_with_raster_masks(processed, synth_rig_small, tmp_path):
    out, _ = processed
    raster = _masks(out / "train" / "000001")
    out2 = tmp_path / "ds"
    assert main(_args(synth_rig_small, synth_rig_small / "video.mp4", out2, "--mask-method", "points")) == 0
    scene = out2 / "train" / "000001"
    points = _masks(scene)
    assert sorted(points) == sorted(raster) and len(points) >= 10
    ious = [_iou(points[i], raster[i]) for i in raster if raster[i].any()]
    assert len(ious) >= 10
    print(f"points vs raster mask IoU: mean {np.mean(ious):.3f}, min {np.min(ious):.3f}")
    assert min(ious) >= 0.7, ious
    # a different method: not the same masks (the points are dots dilated by 2 px)
    assert np.mean(ious) < 0.999
    # labels unchanged, the option recorded
    assert (scene / "scene_gt.json").read_bytes() == (out / "train" / "000001" / "scene_gt.json").read_bytes()
    assert load_json(scene / "scene_source.json", keys_to_int=False)["options"]["mask_method"] == "points"


def _write_js(path: Path, rows, joints=("LF_HFE",), key="frame") -> Path:
    lines = [",".join((key,) + tuple(joints))] + [",".join(str(v) for v in r) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.e2e
def test_joint_states_whole_robot_masks(processed, synth_rig_small, tmp_path, capsys):
    from mocap_gt.robot.mask import MaskRenderer
    from mocap_gt.robot.model import rig_articulated_model
    from mocap_gt.marker.rig import load_rig

    out, _ = processed
    base_scene = out / "train" / "000001"
    # frames 0-9 legs at zero, frames 10-19 the four thighs swung by 0.8 rad (HFE joints)
    hfe = ("LF_HFE", "RF_HFE", "LH_HFE", "RH_HFE")
    csv = _write_js(tmp_path / "js.csv", [(i,) + (0.0 if i < 10 else 0.8,) * 4 for i in range(20)], joints=hfe)
    out2 = tmp_path / "ds"
    assert main(_args(synth_rig_small, synth_rig_small / "video.mp4", out2, "--joint-states", str(csv))) == 0
    scene_dir = out2 / "train" / "000001"
    # the pose labels are the base's: identical to the run without joint states
    assert (scene_dir / "scene_gt.json").read_bytes() == (base_scene / "scene_gt.json").read_bytes()
    src = load_json(scene_dir / "scene_source.json", keys_to_int=False)
    assert src["joint_states"]["sha256"] == sha256_file(csv) and src["joint_states"]["indexed_by"] == "frame"
    assert src["options"]["joint_states"] == str(csv)
    # every mask is the articulated model rendered directly at that frame's configuration
    scene = read_scene(scene_dir)
    art = rig_articulated_model(load_rig(synth_rig_small / "rig.yaml"), links="all")
    K = next(iter(scene.K.values()))
    ren = MaskRenderer(art.model(), K, (640, 480))
    masks, base = _masks(scene_dir), _masks(base_scene)
    assert sorted(masks) == sorted(scene.poses)
    moved = added = 0
    for i, T in scene.poses.items():
        cfg = dict.fromkeys(hfe, 0.0 if i < 10 else 0.8)
        np.testing.assert_array_equal(masks[i], ren.render_visible(T, vertices=art.vertices(cfg)))
        assert (masks[i] | base[i]).sum() == masks[i].sum()   # the base's mask plus the legs
        added += int(masks[i].sum() > base[i].sum())
        if i >= 10:
            moved += int(np.any(masks[i] != ren.render_visible(T, vertices=art.vertices({}))))
    print(f"whole-robot masks larger than the base's in {added} frames, leg moved visibly in {moved}")
    assert added >= 3 and moved >= 3, (added, moved)
    # another CSV at the same path changes the input hash: the scene is redone
    before = (scene_dir / "mask" / "000015_000000.png").read_bytes()
    _write_js(csv, [(i,) + (0.0,) * 4 for i in range(20)], joints=hfe)
    capsys.readouterr()
    assert main(_args(synth_rig_small, synth_rig_small / "video.mp4", out2, "--joint-states", str(csv))) == 0
    assert "skipped" not in capsys.readouterr().out
    assert (scene_dir / "mask" / "000015_000000.png").read_bytes() != before


@pytest.mark.e2e
def test_bad_joint_states_give_one_line_errors(synth_rig_small, tmp_path, capsys):
    video = synth_rig_small / "video.mp4"
    cases = [
        (tmp_path / "missing.csv", "missing.csv"),
        (_write_js(tmp_path / "unknown.csv", [(i, 0.0) for i in range(20)], joints=("LF_KFE_typo",)),
         "LF_KFE_typo"),
        (_write_js(tmp_path / "short.csv", [(i, 0.0) for i in range(12)]), "frame 12"),
        (_write_js(tmp_path / "nokey.csv", [(i, 0.0) for i in range(20)], key="index"), "frame"),
    ]
    out = tmp_path / "ds"
    for csv, word in cases:
        capsys.readouterr()
        assert main(_args(synth_rig_small, video, out, "--joint-states", str(csv))) == 2, csv
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1, err
        assert err.startswith("mocap-gt process: error:") and csv.name in err and word in err, err
    # several videos with one recording's joints: refused
    folder = _folder_of_copies(synth_rig_small, tmp_path / "two", 2)
    capsys.readouterr()
    assert main(_args(synth_rig_small, folder, out, "--joint-states", str(tmp_path / "short.csv"))) == 2
    assert "one video" in capsys.readouterr().err
    assert not out.exists()   # nothing written before the checks
    # time-indexed: checked per decoded frame (timestamps are known only then): the video fails
    # at the first frame beyond the CSV, no scene is written
    csv = _write_js(tmp_path / "t.csv", [(0.0, 0.0), (0.2, 0.5)], key="time_s")
    capsys.readouterr()
    assert main(_args(synth_rig_small, video, out, "--joint-states", str(csv))) == 4
    err = capsys.readouterr().err
    assert "t.csv: frame 10: time 0.333 s outside the joint states" in err, err
    assert not (out / "train" / "000001").exists()


@pytest.mark.e2e
def test_joint_states_by_time_are_interpolated(synth_rig_small, tmp_path):
    from mocap_gt.robot.mask import MaskRenderer
    from mocap_gt.robot.model import rig_articulated_model
    from mocap_gt.marker.rig import load_rig

    with VideoReader(synth_rig_small / "video.mp4") as r:
        t_end = (r.info.n_frames - 1) / r.info.fps
    hfe = ("LF_HFE", "RF_HFE", "LH_HFE", "RH_HFE")
    # two rows: the thighs swing linearly from 0 to 1.2 rad over the video
    csv = _write_js(tmp_path / "js_t.csv", [(0.0,) + (0.0,) * 4, (t_end,) + (1.2,) * 4], joints=hfe,
                    key="time_s")
    out = tmp_path / "ds"
    assert main(_args(synth_rig_small, synth_rig_small / "video.mp4", out, "--joint-states", str(csv))) == 0
    scene = read_scene(out / "train" / "000001")
    assert scene.source["joint_states"]["indexed_by"] == "time_s"
    ts = {int(k): v for k, v in scene.source["timestamps"].items()}
    art = rig_articulated_model(load_rig(synth_rig_small / "rig.yaml"), links="all")
    ren = MaskRenderer(art.model(), next(iter(scene.K.values())), (640, 480))
    masks = _masks(scene.scene_dir)
    assert len(scene.poses) >= 10
    differs = 0
    for i, T in scene.poses.items():
        q = 1.2 * ts[i] / t_end
        np.testing.assert_array_equal(masks[i], ren.render_visible(T, vertices=art.vertices(dict.fromkeys(hfe, q))))
        differs += int(np.any(masks[i] != ren.render_visible(T, vertices=art.vertices({}))))
    assert differs >= 3, differs
    # the input hash follows the CSV's content
    sha, c, r = sha256_file(synth_rig_small / "video.mp4"), synth_rig_small / "camchain.yaml", synth_rig_small / "rig.yaml"
    h1 = input_hash(sha, c, r, ProcessOptions(joint_states=str(csv)))
    assert h1 != input_hash(sha, c, r, ProcessOptions())
    csv.write_text(csv.read_text().replace("1.2", "1.1"))
    assert h1 != input_hash(sha, c, r, ProcessOptions(joint_states=str(csv)))


# ----------------------------------------------------------------------------- mask info

class _CanvasRenderer:
    """A renderer stub returning a fixed (canvas, offset) like MaskRenderer.render."""

    def __init__(self, canvas, offset):
        self.out = (canvas, offset)

    def render(self, T, vertices=None):
        return self.out


@pytest.mark.parametrize("case", ["inside", "truncated", "empty", "uint8"])
def test_render_mask_info_equals_full_canvas_mask_info(case):
    """_render_mask hands mask_info only the silhouette's block of the canvas: the numbers must
    be those of the whole canvas (truncated parts included in bbox_obj / px_count_all)."""
    from mocap_gt.io.bop import mask_info
    from mocap_gt.marker.masks import _render_mask

    rng = np.random.default_rng(3)
    size = (64, 48)
    canvas = np.zeros((48 + 30, 64 + 40), bool)
    off = (25, 10)                       # canvas pixel (25, 10) is image pixel (0, 0)
    if case == "inside":
        canvas[20:40, 40:70] = rng.random((20, 30)) > 0.3
    elif case in ("truncated", "uint8"):
        canvas[2:30, 5:50] = rng.random((28, 45)) > 0.3   # sticks out left and above the image
    if case == "uint8":
        canvas = canvas.astype(np.uint8) * 255
    m, info = _render_mask(_CanvasRenderer(canvas, off), np.eye(4), size)
    full = np.asarray(canvas) > 0
    assert m.dtype == bool and m.shape == (48, 64)
    np.testing.assert_array_equal(m, full[10:58, 25:89])
    assert info == mask_info(full, size, off)
    if case == "truncated":
        assert info["bbox_obj"][0] < 0 and info["px_count_all"] > info["px_count_visib"] > 0


@pytest.mark.e2e
def test_scene_gt_info_equals_masks_rendered_directly(processed, synth_rig_small):
    from mocap_gt.io.bop import mask_info
    from mocap_gt.robot.mask import MaskRenderer
    from mocap_gt.robot.model import load_rig_model
    from mocap_gt.marker.rig import load_rig

    out, _ = processed
    scene_dir = out / "train" / "000001"
    scene = read_scene(scene_dir)
    info = load_json(scene_dir / "scene_gt_info.json")
    K = next(iter(scene.K.values()))
    ren = MaskRenderer(load_rig_model(load_rig(synth_rig_small / "rig.yaml")), K, (640, 480))
    assert scene.poses
    for i, T in scene.poses.items():
        full, off = ren.render(T)
        assert info[i] == [mask_info(np.asarray(full) > 0, (640, 480), tuple(off))]


@pytest.mark.e2e
def test_several_rigs_some_without_object_model_refused(synth_rig_small, tmp_path, capsys):
    """With masks, every rig needs its object model: the visible masks come from the mutual
    occlusion, and scene_gt_info needs an entry per object (a mix used to drop the frame's
    scene_gt_info and keep the other masks unoccluded). Refused before the dataset exists."""
    from dataclasses import replace

    from mocap_gt.marker.rig import load_rig, save_rig
    from mocap_gt.synth.multi import renumbered_rig

    rig2 = tmp_path / "rig2.yaml"
    save_rig(replace(renumbered_rig(load_rig(synth_rig_small / "rig.yaml"), 20), object=None), rig2)
    out = tmp_path / "ds"
    assert main(_args(synth_rig_small, synth_rig_small / "video.mp4", out, "--rig", str(rig2))) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "rig2.yaml" in err and "--no-masks" in err
    assert not out.exists()


@pytest.mark.e2e
def test_stage_settings_reach_the_whole_track_passes(synth_rig_small, tmp_path):
    """Uncertain single-face frames are labelled from the smoothed track even without --smooth
    rts; --smoother settings must apply to that pass too (they were ignored there: the pass ran
    with the default SmootherConfig)."""
    rec = synth_rig_small
    counts = {}
    for name, extra in (("default", []), ("strict", ["--smoother", "max_rot_std=0.0001"])):
        out = tmp_path / name
        assert main(_args(rec, rec / "video.mp4", out, "--size", "320x180", *extra)) == 0
        q = load_json(out / "train" / "000001" / "scene_quality.json")
        counts[name] = (sum(v["labelled"] for v in q.values()),
                        sum(v["labelled"] and v["smoothed"] for v in q.values()))
    assert counts["default"][1] > 0                 # the recording has frames labelled from the track
    assert counts["strict"][1] == 0                 # none passes a 0.006 deg smoothed-rotation limit
    assert counts["strict"][0] == counts["default"][0] - counts["default"][1]
