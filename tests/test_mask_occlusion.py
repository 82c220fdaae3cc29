"""Masks of several objects under mutual occlusion, against an independent ray caster.

The truth is trimesh's ray caster (first hit along each pixel-centre ray), an implementation
independent of ``robot.mask`` (winding-number silhouettes + ``depth_at`` pair search).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from mocap_gt.core.camera import pinhole_camera
from mocap_gt.core.geometry import look_at, invert, make_T
from mocap_gt.marker.rig import load_rig
from mocap_gt.robot.mask import MaskRenderer, visible_masks
from mocap_gt.robot.model import load_rig_model

REPO = Path(__file__).resolve().parents[1]
CAM = pinhole_camera(520.0, 520.0, 319.5, 239.5, (640, 480))


class _Model:
    def __init__(self, vertices, faces):
        self.vertices, self.faces = np.asarray(vertices, float), np.asarray(faces, np.int64)


def _truth_depth(model, T, box):
    """(H, W) depth [m] (camera z) of the model's first hit along each pixel-centre ray inside
    box (x0, y0, x1, y1) [px], inf = no hit: trimesh's ray caster, independent of robot.mask."""
    W, H = CAM.resolution
    depth = np.full((H, W), np.inf)
    x0, y0, x1, y1 = box
    ys, xs = np.mgrid[y0:y1, x0:x1]
    uv = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    rays, _ = CAM.unproject(uv)
    V = (T[:3, :3] @ model.vertices.T).T + T[:3, 3]
    mesh = trimesh.Trimesh(V, model.faces, process=False)
    hit, ray_idx, _ = mesh.ray.intersects_location(np.zeros_like(rays), rays, multiple_hits=False)
    depth[ys.ravel()[ray_idx], xs.ravel()[ray_idx]] = hit[:, 2]
    return depth


def _iou(a, b):
    return np.count_nonzero(a & b) / max(1, np.count_nonzero(a | b))


def _robot():
    m = load_rig_model(load_rig(REPO / "rigs" / "toybot_cube.yaml"))
    return _Model(m.vertices, m.faces)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_visible_masks_match_the_synthetic_z_buffer(seed):
    rng = np.random.default_rng(seed)
    robot = _robot()
    box = trimesh.creation.box((0.5, 0.3, 0.25))
    other = _Model(box.vertices, box.faces)
    # camera 1.6-2.2 m from the robot; the box between them, off-centre: partial occlusion
    T_cam_world = invert(look_at([1.8 + 0.3 * rng.random(), 0.6 * rng.standard_normal(), 0.9],
                                 [0.0, 0.0, 0.2]))
    T_robot = T_cam_world
    centre = T_cam_world @ np.array([0.0, 0.0, 0.2, 1.0])
    shift = np.array([0.12 * rng.standard_normal(), 0.05 * rng.standard_normal(), -0.6 - 0.2 * rng.random()])
    T_box = make_T(np.eye(3), centre[:3] + shift) @ make_T(
        trimesh.transformations.rotation_matrix(rng.uniform(0, np.pi), [0, 1, 0])[:3, :3], [0, 0, 0])
    K, size = CAM.K, CAM.resolution
    renderers = [MaskRenderer(robot, K, size), MaskRenderer(other, K, size)]
    poses = [T_robot, T_box]
    sil = [r.render_visible(T) for r, T in zip(renderers, poses)]
    vis = visible_masks(sil, [lambda p, r=r, T=T: r.depth_at(T, p) for r, T in zip(renderers, poses)])
    ys, xs = np.nonzero(sil[0] | sil[1])
    box = (max(0, xs.min() - 3), max(0, ys.min() - 3), xs.max() + 4, ys.max() + 4)
    d = [_truth_depth(m, T, box) for m, T in zip((robot, other), poses)]
    truth = [np.isfinite(d[0]) & (d[0] <= d[1]), np.isfinite(d[1]) & (d[1] < d[0])]
    hidden = 1.0 - np.count_nonzero(truth[0]) / np.count_nonzero(np.isfinite(d[0]))
    assert hidden > 0.05, f"set-up: the box hides only {hidden:.1%} of the robot"
    for k in range(2):
        assert _iou(vis[k], truth[k]) >= 0.98, (k, _iou(vis[k], truth[k]))
    # the visible parts never overlap, and each lies inside its silhouette
    assert not np.any(vis[0] & vis[1])
    assert not np.any(vis[0] & ~sil[0]) and not np.any(vis[1] & ~sil[1])


def test_depth_at_is_the_nearest_surface():
    box = trimesh.creation.box((0.2, 0.2, 0.2))
    r = MaskRenderer(_Model(box.vertices, box.faces), CAM.K, CAM.resolution)
    T = make_T(np.eye(3), [0.0, 0.0, 1.5])
    z = r.depth_at(T, np.array([[320, 240], [330, 250], [10, 10]]))
    np.testing.assert_allclose(z[:2], 1.4, atol=1e-12)   # the front face at z = 1.5 - 0.1
    assert np.isinf(z[2])


def test_one_mask_is_returned_unchanged():
    m = np.zeros((4, 5), bool)
    m[1:3, 1:4] = True
    (out,) = visible_masks([m], [lambda p: np.zeros(len(p))])
    assert np.array_equal(out, m)
