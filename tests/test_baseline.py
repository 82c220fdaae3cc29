"""mocap_gt.tools.baseline: the strong baseline (OpenCV undistortion, pupil at decimate 1, joint SQPnP + LM)."""
from __future__ import annotations

import json

import numpy as np

from mocap_gt.core import geometry as geo
from mocap_gt.core.camera import Camera
from mocap_gt.io.kalibr import read_camchain
from mocap_gt.marker.rig import load_rig
from mocap_gt.tools.baseline import StrongBaseline, strong_baseline_poses, undistort_maps


def _pinhole_sources(camera, u, v):
    """Source pixels of pinhole pixels (u, v) through the camera's own projection."""
    fu, fv, pu, pv = camera.fu_fv_pu_pv
    uv, ok = camera.project(np.stack([(u - pu) / fu, (v - pv) / fv, np.ones_like(u)], -1).reshape(-1, 3))
    assert ok.all()
    return uv


def test_undistort_maps_follow_the_camera_model(synth_rig_small):
    cam = read_camchain(synth_rig_small / "camchain.yaml")
    mx, my = undistort_maps(cam)
    assert mx.shape == (cam.height, cam.width)
    u, v = np.meshgrid(np.arange(0, cam.width, 37), np.arange(0, cam.height, 29))
    uv = _pinhole_sources(cam, u.astype(float), v.astype(float))
    assert np.abs(uv[:, 0] - mx[v.ravel(), u.ravel()]).max() < 1e-3
    assert np.abs(uv[:, 1] - my[v.ravel(), u.ravel()]).max() < 1e-3


def test_undistort_maps_equidistant_model():
    cam = Camera("pinhole-equi", (600.0, 600.0, 320.0, 240.0), (0.05, -0.01, 0.002, 0.0), (640, 480))
    mx, my = undistort_maps(cam)
    u, v = np.meshgrid(np.arange(0, 640, 53), np.arange(0, 480, 41))
    uv = _pinhole_sources(cam, u.astype(float), v.astype(float))
    assert np.abs(uv[:, 0] - mx[v.ravel(), u.ravel()]).max() < 1e-2
    assert np.abs(uv[:, 1] - my[v.ravel(), u.ravel()]).max() < 1e-2


def test_baseline_poses_match_truth(synth_rig_small):
    cam = read_camchain(synth_rig_small / "camchain.yaml")
    rig = load_rig(synth_rig_small / "rig.yaml")
    poses = strong_baseline_poses(synth_rig_small / "video.mp4", cam, rig)
    gt = {int(f["index"]): np.asarray(f["T_cam_object"], float).reshape(4, 4)
          for f in json.loads((synth_rig_small / "gt.json").read_text())["frames"]}
    assert len(poses) >= 0.7 * len(gt)
    err = np.array([geo.pose_error(T, gt[i]) for i, T in poses.items()])
    # 640x360, 0.7-1.3 m: tags of 20-60 px, a few mm
    assert np.median(err[:, 0]) < 5e-3 and np.degrees(np.median(err[:, 1])) < 1.0


def test_baseline_no_tags_gives_none(synth_rig_small):
    cam = read_camchain(synth_rig_small / "camchain.yaml")
    base = StrongBaseline(cam, load_rig(synth_rig_small / "rig.yaml"))
    assert base.pose(np.full((cam.height, cam.width), 128, np.uint8)) is None
