"""Silhouette rasteriser against independent renderings (ray casting, point-in-triangle tests)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from mocap_gt.io.bop import mask_info
from mocap_gt.core.geometry import make_T
from mocap_gt.robot.mask import MaskRenderer
from mocap_gt.robot.model import ArticulatedModel, ObjectModel, load_object_model, toybot_urdf

REAL = Path(__file__).resolve().parents[2] / "shared" / "realdata"
K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
SIZE = (640, 480)
C_BODY = ("base", "top_shell", "bottom_shell", "face_front", "face_rear", "battery", "hatch")


def raycast_mask(model, K, size, T_cam_obj, x0=0, y0=0):
    """Independent reference: trimesh rays through every pixel centre (image pixel (x0+i, y0+j))."""
    W, H = size
    mesh = trimesh.Trimesh(model.vertices, model.faces, process=False)
    T_obj_cam = np.linalg.inv(T_cam_obj)
    xs, ys = np.meshgrid(np.arange(W) + x0, np.arange(H) + y0)
    d = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones(xs.shape)], -1).reshape(-1, 3)
    d = d @ T_obj_cam[:3, :3].T
    o = np.broadcast_to(T_obj_cam[:3, 3], d.shape)
    return mesh.ray.intersects_any(np.ascontiguousarray(o), d).reshape(H, W)


def iou(a, b):
    return float((a & b).sum() / max(1, (a | b).sum()))


def poses(n, seed, dist=(1.5, 3.0)):
    rng = np.random.default_rng(seed)
    for k in range(n):
        R = Rotation.random(random_state=seed * 100 + k).as_matrix()
        yield make_T(R, [rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(*dist)])


def test_toybot_iou_vs_raycasting_and_points_method(capsys):
    art = ArticulatedModel(toybot_urdf(), "base", "all")
    model = art.model({"LF_HFE": 0.6, "RH_HAA": -0.4, "LH_HFE": -0.8})
    r = MaskRenderer(model, K, SIZE)
    rp = MaskRenderer(model, K, SIZE, method="points")
    ious, ious_p = [], []
    for T in poses(4, 1):
        ref = raycast_mask(model, K, SIZE, T)
        m = r.render_visible(T)
        assert m.shape == (480, 640) and m.dtype == bool and ref.sum() > 2000
        ious.append(iou(m, ref))
        ious_p.append(iou(rp.render_visible(T), ref))
    print(f"toybot IoU raster {min(ious):.4f}, points {min(ious_p):.4f}..{max(ious_p):.4f}")
    assert min(ious) >= 0.995
    assert max(ious_p) < min(ious) and min(ious_p) > 0.6   # the point method is coarser


def test_anymal_c_body_iou_vs_raycasting():
    urdf = REAL / "anymal_c_simple_description" / "urdf" / "anymal.urdf"
    if not urdf.exists():
        pytest.skip(f"../shared/realdata not found: {urdf}")
    model = load_object_model(urdf, "base", C_BODY)
    r = MaskRenderer(model, K, SIZE)
    for T in poses(2, 2):
        ref = raycast_mask(model, K, SIZE, T)
        assert ref.sum() > 2000
        assert iou(r.render_visible(T), ref) >= 0.995


def test_near_plane_clipping_not_dropping():
    """Triangles crossing z_near are clipped: the box extends from behind the camera into view."""
    model = load_object_model(toybot_urdf(), "base", ("base",))
    T = make_T(Rotation.from_euler("y", 70, degrees=True).as_matrix(), [0.05, 0.08, 0.25])
    z = (model.vertices @ T[:3, :3].T + T[:3, 3])[:, 2]
    assert z.min() < 0 < z.max()
    r = MaskRenderer(model, K, SIZE, z_near=1e-4)
    ref = raycast_mask(model, K, SIZE, T)
    m = r.render_visible(T)
    assert 5000 < ref.sum() < 0.95 * ref.size
    assert iou(m, ref) >= 0.98
    # the test can tell: dropping the crossing triangles loses most of the silhouette
    front = z > 1e-4
    keep = front[model.faces].all(1)
    dropped = ObjectModel(model.vertices, model.faces[keep], "dropped", ("base",))
    assert iou(MaskRenderer(dropped, K, SIZE, z_near=1e-4).render_visible(T), ref) < 0.9
    # entirely behind the camera: empty
    full, off = r.render(make_T(np.eye(3), [0, 0, -2.0]))
    assert not full.any() and mask_info(full, SIZE, off)["px_count_all"] == 0


def _point_in_triangles(tri_uv, W, H):
    """Independent reference for a 2D triangle soup: per pixel centre, barycentric inside test."""
    xs, ys = np.meshgrid(np.arange(W), np.arange(H))
    p = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    inside = np.zeros(len(p), bool)
    for a, b, c in tri_uv:
        d = (b[1] - c[1]) * (a[0] - c[0]) + (c[0] - b[0]) * (a[1] - c[1])
        l1 = ((b[1] - c[1]) * (p[:, 0] - c[0]) + (c[0] - b[0]) * (p[:, 1] - c[1])) / d
        l2 = ((c[1] - a[1]) * (p[:, 0] - c[0]) + (a[0] - c[0]) * (p[:, 1] - c[1])) / d
        inside |= (l1 >= 0) & (l2 >= 0) & (1 - l1 - l2 >= 0)
    return inside.reshape(H, W)


def test_overlapping_triangle_soup_has_no_holes():
    """Random overlapping triangles, both orientations, duplicates: the union, no even-odd holes."""
    rng = np.random.default_rng(7)
    W, H, n = 160, 120, 60
    Kf = np.array([[100.0, 0, 80.0], [0, 100.0, 60.0], [0, 0, 1]])
    uv = rng.uniform([10, 10], [150, 110], size=(n, 3, 2))
    uv[n // 2:] = uv[n // 2:, ::-1]                        # flip orientation of half
    uv = np.concatenate([uv, uv[:5]])                       # exact duplicates
    z = rng.uniform(1.0, 2.0, size=(len(uv), 3))            # each vertex at its own depth
    xyz = np.concatenate([(uv - Kf[:2, 2]) / 100.0 * z[..., None], z[..., None]], -1)
    model = ObjectModel(xyz.reshape(-1, 3), np.arange(len(uv) * 3).reshape(-1, 3), "soup", ("soup",))
    m = MaskRenderer(model, Kf, (W, H)).render_visible(np.eye(4))
    ref = _point_in_triangles(uv, W, H)
    assert ref.sum() > 3000
    assert (m != ref).sum() <= 3          # only ties exactly on an edge may differ
    assert iou(m, ref) >= 0.999


def test_truncated_full_mask_and_scene_gt_info():
    model = load_object_model(toybot_urdf(), "base")
    T = make_T(Rotation.from_euler("x", -20, degrees=True).as_matrix(), [-0.55, 0.1, 1.6])
    r = MaskRenderer(model, K, SIZE)
    full, (ox, oy) = r.render(T)
    assert ox > 0 and oy == 0 and full.shape[0] == 480
    # the canvas against rays through the same (partly off-image) pixel centres
    ref = raycast_mask(model, K, (full.shape[1], full.shape[0]), T, x0=-ox, y0=-oy)
    assert iou(full, ref) >= 0.995
    vis = r.render_visible(T)
    np.testing.assert_array_equal(vis, full[oy:oy + 480, ox:ox + 640])
    info = mask_info(full, SIZE, (ox, oy))
    assert info["bbox_obj"][0] < 0 <= info["bbox_visib"][0]
    assert info["px_count_all"] == int(full.sum()) > info["px_count_visib"] == int(vis.sum()) > 0
    assert 0 < info["visib_fract"] < 1
    ys, xs = np.nonzero(ref)
    assert info["bbox_obj"] == [int(xs.min() - ox), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def test_vertices_override_follows_joint_configuration():
    art = ArticulatedModel(toybot_urdf(), "base", "all")
    r = MaskRenderer(art.model(), K, SIZE)
    T = make_T(Rotation.from_euler("x", 90, degrees=True).as_matrix(), [0, 0.05, 1.5])   # side view
    cfg = {"LF_HFE": 1.2, "RH_HFE": -1.0}
    moved = r.render_visible(T, vertices=art.vertices(cfg))
    np.testing.assert_array_equal(moved, MaskRenderer(art.model(cfg), K, SIZE).render_visible(T))
    assert (moved != r.render_visible(T)).sum() > 500
    assert iou(moved, raycast_mask(art.model(cfg), K, SIZE, T)) >= 0.995
    with pytest.raises(Exception, match="vertices shape"):
        r.render(T, vertices=art.vertices()[:10])


@pytest.mark.e2e
def test_cli_model_mask_png(tmp_path, capsys):
    import cv2

    from mocap_gt.cli import main
    out = tmp_path / "m.png"
    assert main(["model", "mask", "--urdf", "builtin:toybot", "--links", "all", "--joint", "LF_HFE=0.8",
                 "--size", "320x240", "--focal", "250", "--xyz", "0.1", "0", "2", "--out", str(out),
                 "--compare"]) == 0
    text = capsys.readouterr().out
    assert "px_count_all" in text and "IoU raster vs points" in text
    png = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert set(np.unique(png)) == {0, 255}
    model = ArticulatedModel(toybot_urdf(), "base", "all").model({"LF_HFE": 0.8})
    Kc = np.array([[250.0, 0, 159.5], [0, 250.0, 119.5], [0, 0, 1]])
    T = make_T(Rotation.from_euler("xyz", [90, 0, 0], degrees=True).as_matrix(), [0.1, 0, 2])
    assert iou(png > 0, raycast_mask(model, Kc, (320, 240), T)) >= 0.995
    assert main(["model", "mask", "--urdf", "builtin:toybot", "--joint", "LF_HFE", "--out", str(out)]) == 2


def test_points_method_follows_vertices_override():
    art = ArticulatedModel(toybot_urdf(), "base", "all")
    T = make_T(Rotation.from_euler("x", 90, degrees=True).as_matrix(), [0, 0.05, 1.5])
    cfg = {"LF_HFE": 1.2}
    rp = MaskRenderer(art.model(), K, SIZE, method="points", seed=3)
    moved = rp.render_visible(T, vertices=art.vertices(cfg))
    ref = MaskRenderer(art.model(cfg), K, SIZE).render_visible(T)
    assert iou(moved, ref) > iou(rp.render_visible(T), ref) and iou(moved, ref) > 0.8
