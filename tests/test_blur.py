"""Marker blurring: no tag survives, pixels outside the region are untouched, unlabelled frames reported."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from helpers import SCENE_H as H, SCENE_K as K, SCENE_W as W, detect, make_scene, make_two_object_scene, poses, render_scene, write_rig
from mocap_gt.tools import blur
from mocap_gt.io import bop
from mocap_gt.cli import main
from mocap_gt.core.geometry import make_T, transform_points

def test_region_covers_cube_and_shaft(tmp_path):
    rig = write_rig(tmp_path / "rig.yaml")
    T = poses()[0]
    region = blur.marker_region(rig, T, K, (W, H), margin_px=0)
    corners = np.vstack([t.corners_cube() for t in rig.tags])
    p = transform_points(T @ rig.T_object_cube, corners)
    uv = np.round(p[:, :2] / p[:, 2:] * 520.0 + [319.5, 179.5]).astype(int)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    assert inside.all() and region[uv[:, 1], uv[:, 0]].all()
    sh = transform_points(T @ rig.shaft.T_frame_shaft, [[0, 0, -0.1], [0, 0, 0.1]])
    suv = np.round(sh[:, :2] / sh[:, 2:] * 520.0 + [319.5, 179.5]).astype(int)
    assert region[suv[:, 1], suv[:, 0]].all()
    grown = blur.marker_region(rig, T, K, (W, H), margin_px=8)
    assert grown.sum() > region.sum() and grown[region].all()
    # far from the marker stays out of the region
    assert not region[0, 0] and region.mean() < 0.5


def test_region_camera_inside_cube_bounding(tmp_path):
    """Parts behind the camera are clipped, not mirrored: a cube straddling the image plane still
    yields a region, one fully behind the camera none."""
    rig = write_rig(tmp_path / "rig.yaml")
    T = make_T(np.eye(3), [0, 0, -0.3 + 0.05])      # cube centre at z = 0.05 m
    assert blur.marker_region(rig, T, K, (W, H), 0).mean() > 0.5
    T_behind = make_T(np.eye(3), [0, 0, -0.3 - 1.0])
    behind = blur.marker_region(rig, T_behind, K, (W, H), 0, parts=blur.marker_parts(rig)[:1])
    assert not behind.any()


@pytest.mark.e2e
@pytest.mark.parametrize("method", ["gaussian", "inpaint"])
def test_cli_blur_scene(tmp_path, capsys, method):
    rig = write_rig(tmp_path / "rig.yaml")
    sd, ps = make_scene(tmp_path / "ds", rig)
    src_imgs = {i: cv2.imread(str(sd / "rgb" / f"{i:06d}.png")) for i in range(5)}
    assert all(len(detect(src_imgs[i])) >= 2 for i in (0, 1, 2, 3)), "test frames must show decodable tags"
    out = tmp_path / "blurred"
    rc = main(["blur", str(sd), "--rig", str(tmp_path / "rig.yaml"), "--out", str(out), "--method", method])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "3 blurred" in printed and "1 unlabelled" in printed
    osd = out / "test" / "000001"
    rep = json.loads((out / "blur_report.json").read_text())
    assert rep["n_unlabelled"] == 1 and rep["scenes"][0]["unlabelled"] == [3]
    assert rep["scenes"][0]["out_of_view"] == [4]
    assert not (osd / "rgb" / "000003.png").exists()            # dropped, listed
    assert sorted(bop.read_scene(osd).K) == [0, 1, 2, 4]
    for i in (0, 1, 2):
        b = cv2.imread(str(osd / "rgb" / f"{i:06d}.png"))
        assert detect(b) == [], f"frame {i}: tag still decodes after blurring"
        region = blur.marker_region(rig, ps[i], K, (W, H), 8)
        assert np.array_equal(b[~region], src_imgs[i][~region])
        assert (b[region] != src_imgs[i][region]).any()
    assert (osd / "rgb" / "000004.png").read_bytes() == (sd / "rgb" / "000004.png").read_bytes()
    # the input is untouched
    assert all(np.array_equal(cv2.imread(str(sd / "rgb" / f"{i:06d}.png")), src_imgs[i]) for i in range(5))


def test_jpg_input_written_as_lossless_png(tmp_path):
    rig = write_rig(tmp_path / "rig.yaml")
    sd, ps = make_scene(tmp_path / "ds", rig, ext="jpg", unlabelled=(), n=2)
    s = blur.blur_scene(sd, rig, tmp_path / "o", unlabelled="drop")
    assert s.blurred == (0, 1)
    for i in (0, 1):
        src = cv2.imread(str(sd / "rgb" / f"{i:06d}.jpg"))
        b = cv2.imread(str(tmp_path / "o" / "rgb" / f"{i:06d}.png"))
        region = blur.marker_region(rig, ps[i], K, (W, H), 8)
        assert np.array_equal(b[~region], src[~region]) and detect(b) == []


def test_unlabelled_full_and_copy(tmp_path):
    rig = write_rig(tmp_path / "rig.yaml")
    sd, _ = make_scene(tmp_path / "ds", rig, n=4)
    s = blur.blur_scene(sd, rig, tmp_path / "full", unlabelled="full")
    assert s.unlabelled == (3,) and detect(cv2.imread(str(tmp_path / "full" / "rgb" / "000003.png"))) == []
    s = blur.blur_scene(sd, rig, tmp_path / "copy", unlabelled="copy")
    assert s.unlabelled == (3,)
    assert (tmp_path / "copy" / "rgb" / "000003.png").read_bytes() == (sd / "rgb" / "000003.png").read_bytes()


@pytest.mark.e2e
def test_in_place(tmp_path):
    rig = write_rig(tmp_path / "rig.yaml")
    sd, _ = make_scene(tmp_path / "ds", rig, n=2, unlabelled=())
    assert main(["blur", str(tmp_path / "ds"), "--rig", str(tmp_path / "rig.yaml"), "--in-place"]) == 0
    assert detect(cv2.imread(str(sd / "rgb" / "000000.png"))) == []
    assert (tmp_path / "ds" / "blur_report.json").exists()


@pytest.mark.e2e
def test_cli_bad_inputs(tmp_path, capsys):
    rig = write_rig(tmp_path / "rig.yaml")
    sd, _ = make_scene(tmp_path / "ds", rig, n=2)
    rp = str(tmp_path / "rig.yaml")
    assert main(["blur", str(sd), "--rig", rp]) == 2                        # neither --out nor --in-place
    assert "--out" in capsys.readouterr().err
    assert main(["blur", str(tmp_path / "nope"), "--rig", rp, "--out", str(tmp_path / "o")]) == 2
    assert "not a dataset" in capsys.readouterr().err
    (tmp_path / "bad.yaml").write_text("tags: 3\n")
    assert main(["blur", str(sd), "--rig", str(tmp_path / "bad.yaml"), "--out", str(tmp_path / "o")]) == 2
    assert "tags" in capsys.readouterr().err
    assert main(["blur", str(sd), "--rig", rp, "--out", str(tmp_path / "o"), "--margin", "-1"]) == 2
    assert "margin" in capsys.readouterr().err and not (tmp_path / "o" / "test").exists()
    # a missing image is found before anything is written
    (sd / "rgb" / "000001.png").unlink()
    assert main(["blur", str(sd), "--rig", rp, "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err
    assert "image missing" in err and err.count("\n") == 1
    assert not (tmp_path / "o2" / "test" / "000001").exists()
    # existing output is not overwritten
    (tmp_path / "o3" / "test" / "000001").mkdir(parents=True)
    (sd / "rgb" / "000001.png").write_bytes((sd / "rgb" / "000000.png").read_bytes())
    assert main(["blur", str(sd), "--rig", rp, "--out", str(tmp_path / "o3")]) == 2
    assert "exists" in capsys.readouterr().err


def test_region_with_distortion(tmp_path):
    from mocap_gt.core.camera import Camera

    rig = write_rig(tmp_path / "rig.yaml")
    cam = Camera("pinhole-radtan", (520.0, 520.0, 319.5, 179.5), (-0.25, 0.06, 0.001, -0.001), (W, H))
    T = poses()[1]
    region = blur.marker_region(rig, T, cam.K, (W, H), 0, camera=cam)
    corners = np.vstack([t.corners_cube() for t in rig.tags])
    uv, ok = cam.project(transform_points(T @ rig.T_object_cube, corners))
    assert ok.all()
    uv = np.round(uv).astype(int)
    assert region[uv[:, 1], uv[:, 0]].all()


@pytest.mark.e2e
def test_cli_blur_video(tmp_path, capsys):
    from mocap_gt.core.camera import pinhole_camera
    from mocap_gt.io.kalibr import write_camchain
    from mocap_gt.io.video import VideoReader, VideoWriter

    rig = write_rig(tmp_path / "rig.yaml")
    ps = poses()
    rng = np.random.default_rng(3)
    frames = [render_scene(rig, ps[i], rng) for i in range(4)]
    with VideoWriter(tmp_path / "rec.mp4", 30.0, (W, H)) as w:
        for f in frames:
            w.write(f)
    write_camchain(tmp_path / "camchain.yaml", pinhole_camera(520.0, 520.0, 319.5, 179.5, (W, H)))
    gt = {"camera": "camchain.yaml", "fps": 30.0, "frames": [
        {"index": i, "time_s": i / 30, "T_cam_object": None if i == 2 else ps[i].reshape(-1).tolist()} for i in range(4)]}
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    with VideoReader(tmp_path / "rec.mp4") as r:
        src = [f.image for f in r.frames(gray=False)]
    assert all(len(detect(s)) >= 2 for s in src)
    rc = main(["blur", str(tmp_path / "rec.mp4"), "--rig", str(tmp_path / "rig.yaml"), "--labels",
               str(tmp_path / "gt.json"), "--out", str(tmp_path / "o")])
    assert rc == 0 and "3 blurred" in capsys.readouterr().out
    with VideoReader(tmp_path / "o" / "rec_blurred.mp4") as r:
        out = [f.image for f in r.frames(gray=False)]
    assert len(out) == 4 and all(detect(o) == [] for o in out)
    region = blur.marker_region(rig, ps[0], K, (W, H), 8)
    far = ~cv2.dilate(region.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    assert np.abs(out[0][far].astype(int) - src[0][far].astype(int)).mean() < 3.0   # H.264 re-encoded
    rep = json.loads((tmp_path / "o" / "blur_report.json").read_text())
    assert rep["unlabelled"] == [2] and rep["unlabelled_policy"] == "full"
    # refused: drop for a video, and a missing --labels
    assert main(["blur", str(tmp_path / "rec.mp4"), "--rig", str(tmp_path / "rig.yaml"), "--labels",
                 str(tmp_path / "gt.json"), "--out", str(tmp_path / "o2"), "--unlabelled", "drop"]) == 2
    assert "timing" in capsys.readouterr().err and not (tmp_path / "o2" / "rec_blurred.mp4").exists()
    assert main(["blur", str(tmp_path / "rec.mp4"), "--rig", str(tmp_path / "rig.yaml"), "--out", str(tmp_path / "o3")]) == 2
    assert "--labels" in capsys.readouterr().err


@pytest.mark.e2e
def test_verify_catches_wrong_label(tmp_path, capsys):
    rig = write_rig(tmp_path / "rig.yaml")
    sd, ps = make_scene(tmp_path / "ds", rig, unlabelled=(), n=2)
    rp = str(tmp_path / "rig.yaml")
    assert main(["blur", str(sd), "--rig", rp, "--out", str(tmp_path / "ok"), "--verify"]) == 0
    # frame 1's label moved 0.4 m sideways: the region misses the cube, the tags still decode
    gt = bop.load_json(sd / "scene_gt.json")
    gt[1][0]["cam_t_m2c"][0] += 400.0
    bop.save_json(sd / "scene_gt.json", gt)
    capsys.readouterr()
    assert main(["blur", str(sd), "--rig", rp, "--out", str(tmp_path / "bad"), "--verify"]) == 4
    assert "still show a decodable rig tag" in capsys.readouterr().err
    rep = json.loads((tmp_path / "bad" / "blur_report.json").read_text())
    assert [d["im_id"] for d in rep["scenes"][0]["still_detected"]] == [1]


@pytest.mark.e2e
def test_cli_malformed_scene_gt_and_output_mode(tmp_path, capsys):
    import stat
    rig = write_rig(tmp_path / "rig.yaml")
    sd, _ = make_scene(tmp_path / "ds", rig, n=2)
    rp = str(tmp_path / "rig.yaml")
    assert main(["blur", str(sd), "--rig", rp, "--out", str(tmp_path / "o")]) == 0
    out_scene = tmp_path / "o" / "test" / "000001"
    assert stat.S_IMODE(out_scene.stat().st_mode) == 0o755
    assert stat.S_IMODE((out_scene / "scene_gt.json").stat().st_mode) == 0o644
    gt = json.loads((sd / "scene_gt.json").read_text())
    gt["0"][0].pop("cam_t_m2c")
    (sd / "scene_gt.json").write_text(json.dumps(gt))
    assert main(["blur", str(sd), "--rig", rp, "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "scene_gt.json" in err[0] and "0.cam_t_m2c" in err[0]
    assert not (tmp_path / "o2" / "test" / "000001").exists()


@pytest.mark.e2e
def test_two_object_scene_blurs_every_marker(tmp_path, capsys):
    """A scene of two objects (rig k = obj_id k+1): both markers blurred; frame 0 (obj 1
    unlabelled: its marker may be in view) follows the unlabelled policy; one --rig is refused
    (was: obj 1's marker only, obj 2's left readable)."""
    from dataclasses import replace as dc_replace

    from mocap_gt.marker.rig import save_rig

    rig = write_rig(tmp_path / "rig.yaml")
    rig2 = dc_replace(rig, tags=tuple(dc_replace(t, id=t.id + 20) for t in rig.tags))
    save_rig(rig2, tmp_path / "rig2.yaml")
    sd = make_two_object_scene(tmp_path / "ds", rig)
    for k in range(2):   # a mask per entry, to check they are all copied
        (sd / "mask").mkdir(exist_ok=True)
        cv2.imwrite(str(sd / "mask" / f"000002_{k:06d}.png"), np.full((H, W), 255, np.uint8))
    rp = [str(tmp_path / "rig.yaml"), str(tmp_path / "rig2.yaml")]
    assert main(["blur", str(sd), "--rig", rp[0], "--out", str(tmp_path / "o1")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "2 objects but 1 rig" in err
    out = tmp_path / "o" / "test" / "000001"
    assert main(["blur", str(sd), "--rig", rp[0], "--rig", rp[1], "--out", str(tmp_path / "o")]) == 0
    sc = bop.read_scene(sd)
    assert sorted(p.name for p in (out / "rgb").iterdir()) == ["000001.png", "000002.png", "000003.png"]
    assert sorted(p.name for p in (out / "mask").iterdir()) == ["000002_000000.png", "000002_000001.png"]
    for i in (1, 2, 3):
        a, b = cv2.imread(str(sd / "rgb" / f"{i:06d}.png")), cv2.imread(str(out / "rgb" / f"{i:06d}.png"))
        changed = np.abs(a.astype(int) - b).max(axis=2) > 0
        for o, T in sc.objects[i]:
            region = blur.marker_region(rig if o == 1 else rig2, T, K, (W, H), 8)
            assert region.any() and changed[region].mean() > 0.5, (i, o)
            assert not changed[~(blur.marker_region(rig, sc.poses[i], K, (W, H), 8) | blur.marker_region(
                rig2, dict(sc.objects[i])[2], K, (W, H), 8))].any()
