"""mocap_gt.tools.preview / `mocap-gt preview`: labels drawn over a processed scene's frames."""
from __future__ import annotations

import pytest
import av
import cv2
import numpy as np

from mocap_gt.core import geometry as geo
from mocap_gt.io.bop import read_scene
from helpers import make_two_object_scene, write_rig
from mocap_gt.cli import main
from mocap_gt.tools.preview import _EDGES, box_corners, draw_frame


def test_box_corners_and_edges():
    c = box_corners(np.array([0.0, 0.0, 0.0]), np.array([1.0, 2.0, 3.0]))
    assert c.shape == (8, 3) and len(_EDGES) == 12
    # every edge joins two corners that differ along exactly one axis
    for a, b in _EDGES:
        assert np.count_nonzero(c[a] != c[b]) == 1


def test_draw_frame_projects_axes_and_marks_unlabelled():
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    img = np.full((480, 640, 3), 128, np.uint8)
    T = geo.make_T(np.eye(3), np.array([0.0, 0.0, 1.0]))
    box = np.array([[-0.1, -0.1, -0.1], [0.1, 0.1, 0.1]])
    out = draw_frame(img, K, T, box, None, "x")
    # x axis (red) from the image centre to the right: L = 0.1 m at 1 m -> 50 px
    px = out[240, 345]
    assert px[2] > 200 and px[0] < 80 and px[1] < 80
    # y axis (green) downwards
    px = out[270, 320]
    assert px[1] > 150 and px[2] < 80
    # front face of the box (z = 0.9 m): edge at u = 319.5 + 500 * 0.1 / 0.9
    u = int(round(319.5 + 500 * 0.1 / 0.9))
    col = out[200:280, u]
    assert np.any((col[:, 1] > 200) & (col[:, 2] > 200) & (col[:, 0] < 80))   # yellow
    assert np.all(out[5, 320] == 128)   # no border on a labelled frame
    un = draw_frame(img, K, None, box, None, "x", gate="no-tags")
    assert np.all(un[1, 320] == (0, 0, 255)) and np.all(un[478, 5] == (0, 0, 255))
    assert np.array_equal(un[240, 345], img[240, 345])   # nothing drawn in the middle


@pytest.mark.e2e
def test_preview_cli(synth_rig_small, tmp_path, capsys):
    rec = synth_rig_small
    ds = tmp_path / "ds"
    assert main(["process", str(rec / "video.mp4"), "--camera", str(rec / "camchain.yaml"), "--rig",
                 str(rec / "rig.yaml"), "--out", str(ds), "--no-progress", "--size", "320x240"]) == 0
    scene_dir = ds / "train" / "000001"
    scene = read_scene(scene_dir)
    out = tmp_path / "preview.mp4"
    capsys.readouterr()
    assert main(["preview", str(scene_dir), "--out", str(out)]) == 0
    msg = capsys.readouterr().out
    assert f"{len(scene.im_ids)} frames, {len(scene.poses)} labelled" in msg
    with av.open(str(out)) as c:
        frames = [f.to_ndarray(format="bgr24") for f in c.decode(video=0)]
    assert len(frames) == len(scene.im_ids)
    assert frames[0].shape == (240, 320, 3)
    # labelled frames differ from their rgb image where the labels are drawn (beyond H.264 noise)
    i = sorted(scene.poses)[len(scene.poses) // 2]
    k = scene.im_ids.index(i)
    rgb = cv2.imread(str(scene.rgb_path(i)))
    diff = np.abs(frames[k].astype(int) - rgb).max(axis=2)
    assert (diff > 80).sum() > 50
    # the object origin projects where the red/green/blue axes start
    T = scene.poses[i]
    uv = scene.K[i] @ T[:3, 3]
    u, v = int(round(uv[0] / uv[2])), int(round(uv[1] / uv[2]))
    if 3 <= u < 317 and 3 <= v < 237:
        assert diff[v - 3:v + 4, u - 3:u + 4].max() > 80


@pytest.mark.e2e
def test_preview_bad_scene(tmp_path, capsys):
    assert main(["preview", str(tmp_path / "nope"), "--out", str(tmp_path / "p.mp4")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "scene folder not found" in err


def test_preview_draws_every_object(tmp_path, capsys):
    """Two objects: each labelled one gets its axes (frame 0 labels only obj 2: no red border,
    obj 2 drawn); the caption names an unlabelled one. Was: obj 1 only, frame 0 as unlabelled."""
    rig = write_rig(tmp_path / "rig.yaml")
    sd = make_two_object_scene(tmp_path / "ds", rig)
    scene = read_scene(sd)
    out = tmp_path / "p.mp4"
    assert main(["preview", str(sd), "--out", str(out)]) == 0
    assert "4 frames, 4 labelled" in capsys.readouterr().out
    with av.open(str(out)) as c:
        frames = [f.to_ndarray(format="bgr24") for f in c.decode(video=0)]
    for i in scene.im_ids:
        rgb = cv2.imread(str(scene.rgb_path(i)))
        diff = np.abs(frames[i].astype(int) - rgb).max(axis=2)
        assert diff[:, -3:].mean() < 40, i          # no red "unlabelled" border
        for o, T in scene.objects[i]:
            uv = scene.K[i] @ T[:3, 3]
            u, v = int(round(uv[0] / uv[2])), int(round(uv[1] / uv[2]))
            assert diff[v - 3:v + 4, u - 3:u + 4].max() > 80, (i, o)
