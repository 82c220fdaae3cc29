"""Helpers shared by several test modules (import as ``from helpers import ...``; pytest puts
this folder on sys.path). Test modules never import each other.

- cube poses and noisy tag detections made by projection (fusion, smoothing, rig calibration);
- supersampled tag images (detection, rig calibration);
- small BOP scenes of a tag cube on a shaft (blur, split, laser checks).
"""
from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from mocap_gt.core import geometry as geo
from mocap_gt.core.camera import pinhole_camera
from mocap_gt.core.geometry import make_T, transform_points
from mocap_gt.io import bop
from mocap_gt.marker.rig import Rig, cube_tags, load_rig
from mocap_gt.tags.detect import TagDetection, pupil_detector
from mocap_gt.tags.family import tag36h11_bits


# ---------------------------------------------------------------------------- cube poses, detections
CAM_4K = pinhole_camera(1800.0, 1798.0, 1925.3, 1071.8, (3840, 2160))
T_OBJECT_CUBE = geo.make_T(Rotation.from_euler("z", 30, degrees=True).as_matrix(), [0.1, 0.0, 0.35])


def make_rig(tags=None):
    tags = tags or cube_tags(0.15, {"+x": 0, "-x": 1, "+y": 2, "-y": 3, "+z": 4, "-z": 5}, 0.13)
    return Rig(None, "tag36h11", tuple(tags), T_OBJECT_CUBE, cube_edge=0.15)


def detections(rig, T_cam_cube, sigma_px, rng, min_cos=0.15, only=None, cam=CAM_4K):
    """Detections of the tags facing the camera: projected corners + Gaussian noise [px]."""
    out = []
    for t in rig.tags:
        if only is not None and t.id not in only:
            continue
        T_cam_tag = T_cam_cube @ t.T_cube_tag
        ray = T_cam_tag[:3, 3] / np.linalg.norm(T_cam_tag[:3, 3])
        if T_cam_tag[:3, 2] @ ray > -min_cos:
            continue
        uv, _ = cam.project(geo.transform_points(T_cam_cube, t.corners_cube()))
        uv = uv + rng.normal(0.0, sigma_px, uv.shape)
        xy, _ = cam.normalize(uv)
        out.append(TagDetection(t.id, uv, xy, 0, 60.0))
    return out


def trajectory(n, dist, seed=0, rate=(0.3, 0.5, -0.2)):
    """Poses T_cam_cube of a cube turning at constant rate [rad/s] at ~dist [m], 30 fps."""
    R0 = Rotation.random(random_state=seed)
    out = []
    for k in range(n):
        t = k / 30.0
        R = Rotation.from_rotvec(np.array(rate) * t) * R0
        out.append((t, geo.make_T(R.as_matrix(), [0.3 * np.sin(t), 0.1, dist])))
    return out


def errors(ests, truth):
    """(translation [m], rotation [deg]) errors of the labelled estimates against truth [(t, T_cam_cube)]."""
    e = [geo.pose_error(x.T_cam_cube, T) for x, (_, T) in zip(ests, truth) if x.T_cam_cube is not None]
    e = np.array(e).reshape(-1, 2)
    return e[:, 0], np.degrees(e[:, 1])


# ---------------------------------------------------------------------------- tag images
SS = 4  # supersampling of the test renderer


def draw_tag(img_hi: np.ndarray, tag_id: int, corners_px: np.ndarray, flip_bit=None):
    """Draw tag ``tag_id`` into the SS-times supersampled image so that its outer black corners
    land on corners_px (4, 2) [px, OpenCV centres of the final image], pupil order BL, BR, TR, TL."""
    bits = tag36h11_bits(tag_id).copy()
    if flip_bit is not None:
        bits[flip_bit] = ~bits[flip_bit]
    cell = 40
    tex = np.kron(bits.astype(np.uint8) * 230 + 15, np.ones((cell, cell), np.uint8))
    n = bits.shape[0] * cell
    # texture coordinates (OpenCV centres) of the outer black corners: BL, BR, TR, TL
    src = np.array([[-0.5, n - 0.5], [n - 0.5, n - 0.5], [n - 0.5, -0.5], [-0.5, -0.5]], np.float32)
    dst = (np.asarray(corners_px, float) * SS + (SS - 1) / 2.0).astype(np.float32)
    H = cv2.getPerspectiveTransform(src, dst)
    h, w = img_hi.shape
    warped = cv2.warpPerspective(tex, H, (w, h), flags=cv2.INTER_LINEAR, borderValue=0)
    mask = cv2.warpPerspective(np.full_like(tex, 255), H, (w, h), flags=cv2.INTER_NEAREST)
    img_hi[mask > 0] = warped[mask > 0]


def render_tags(size, tags, background=200, blur=0.0, noise=0.0, seed=0):
    """Grey image (h, w) uint8 with tags [(id, corners_px (4, 2)[, flipped bit]), ...]. A white
    quiet zone (1.15 x the tag) is drawn around each tag first (tags are printed on white)."""
    w, h = size
    hi = np.full((h * SS, w * SS), background, np.uint8)
    for item in tags:
        c = np.asarray(item[1], float)
        centre = c.mean(0)
        white = centre + (c - centre) * 1.15
        cv2.fillConvexPoly(hi, np.round((white * SS + (SS - 1) / 2.0) * 16).astype(np.int32), 245,
                           lineType=cv2.LINE_AA, shift=4)
    for item in tags:
        draw_tag(hi, item[0], np.asarray(item[1], float), *(item[2:] or ()))
    img = cv2.resize(hi, (w, h), interpolation=cv2.INTER_AREA).astype(float)
    if blur:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    if noise:
        img += np.random.default_rng(seed).normal(0, noise, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------- blur scenes
SCENE_W, SCENE_H = 640, 360
SCENE_K = np.array([[520.0, 0, 319.5], [0, 520.0, 179.5], [0, 0, 1]])

RIG_YAML = """\
tag_family: tag36h11
cube:
  edge: 0.15
  tag_size: 0.12
  faces: {+x: 0, -x: 1, +y: 2, -y: 3, +z: 4}
mount: {xyz: [0.0, 0.0, 0.3], quat_wxyz: [1.0, 0.0, 0.0, 0.0]}
shaft: {shape: cylinder, frame: object, xyz: [0.0, 0.0, 0.11], quat_wxyz: [1.0, 0.0, 0.0, 0.0], radius: 0.012, length: 0.22}
"""


def write_rig(path):
    path.write_text(RIG_YAML)
    return load_rig(path)


def _tag_texture(tag_id, px=160):
    # cv2.aruco's APRILTAG_36h11 image is the official tag turned by 180 degrees: turn it back
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    return cv2.rotate(cv2.aruco.generateImageMarker(d, tag_id, px), cv2.ROTATE_180)


def render_scene(rig, T_cam_object, rng):
    """BGR frame: textured noisy background, white cube faces, tags, grey shaft."""
    img = np.clip(rng.normal(120, 30, (SCENE_H, SCENE_W, 3)), 0, 255).astype(np.uint8)
    img = cv2.GaussianBlur(img, (0, 0), 2)
    T_cam_cube = T_cam_object @ rig.T_object_cube
    sh = rig.shaft
    a = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    for z in np.linspace(-sh.length / 2, sh.length / 2, 12):
        ring = np.c_[sh.radius * np.cos(a), sh.radius * np.sin(a), np.full_like(a, z)]
        p = transform_points(T_cam_object @ sh.T_frame_shaft, ring)
        uv = p[:, :2] / p[:, 2:] * 520.0 + [319.5, 179.5]
        cv2.fillConvexPoly(img, cv2.convexHull(np.round(uv).astype(np.int32)), (90, 90, 90))
    cam_in_cube = transform_points(np.linalg.inv(T_cam_cube), np.zeros((1, 3)))[0]
    for t in rig.tags:
        n, c = t.T_cube_tag[:3, 2], t.T_cube_tag[:3, 3]
        if n @ (cam_in_cube - c) <= 0:
            continue
        e = rig.cube_edge / 2
        face = np.array([[-e, -e, 0], [e, -e, 0], [e, e, 0], [-e, e, 0]]) @ t.T_cube_tag[:3, :3].T + c
        for pts, tex in ((face, None), (t.corners_cube(), _tag_texture(t.id))):
            p = transform_points(T_cam_cube, pts)
            uv = (p[:, :2] / p[:, 2:] * 520.0 + [319.5, 179.5]).astype(np.float32)
            if tex is None:
                cv2.fillConvexPoly(img, np.round(uv).astype(np.int32), (255, 255, 255))
                continue
            s = tex.shape[0] - 1
            # texture pixel (0, 0) is the tag's top-left corner = corner TL (index 3)
            src = np.float32([[0, s], [s, s], [s, 0], [0, 0]])
            Hm = cv2.getPerspectiveTransform(src, uv)
            warped = cv2.warpPerspective(tex, Hm, (SCENE_W, SCENE_H), flags=cv2.INTER_LINEAR, borderValue=0)
            m = cv2.warpPerspective(np.full_like(tex, 255), Hm, (SCENE_W, SCENE_H), flags=cv2.INTER_NEAREST) > 0
            img[m] = warped[m, None]
    return img


def poses():
    """Five T_cam_object (4, 4) [m] of the blur scenes (the last one far outside the image)."""
    out = {}
    for i, (rv, t) in enumerate([((2.2, 0.3, 0.2), (0.0, 0.25, 1.1)), ((2.0, -0.5, 0.6), (-0.15, 0.2, 0.9)),
                                 ((1.6, 0.6, -0.4), (0.2, 0.3, 1.3)), ((2.4, 0.0, 0.0), (0.0, 0.25, 1.0)),
                                 ((2.2, 0.3, 0.2), (4.0, 0.25, 1.1))]):
        out[i] = make_T(Rotation.from_rotvec(rv).as_matrix(), t)
    return out


def make_scene(root, rig, ext="png", unlabelled=(3,), n=5):
    """Scene DATASET/test/000001 with frames 0..n-1; `unlabelled` frames have no label; frame 4 has
    the marker far outside the image."""
    rng = np.random.default_rng(7)
    w = bop.SceneWriter(root / "test" / "000001", SCENE_K, image_ext=ext)
    ps = poses()
    for i in range(n):
        img = render_scene(rig, ps[i % len(ps)], rng)
        w.add(i, img, None if i in unlabelled else ps[i % len(ps)], {"tags": [0, 4]})
    w.finish({"path": "x.mp4"})
    return root / "test" / "000001", ps


def detect(img):
    det = pupil_detector(families="tag36h11")
    return det.detect(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))


def make_two_object_scene(root, rig, n=4):
    """Scene DATASET/test/000001 like make_scene, labelling obj_id 1 and a second object (obj_id
    2) in every frame, frame 0 only the second (its entry first)."""
    rng = np.random.default_rng(7)
    w = bop.SceneWriter(root / "test" / "000001", SCENE_K)
    ps = poses()
    for i in range(n):
        w.write_image(i, render_scene(rig, ps[i], rng))
        second = bop.ObjectLabel(2, make_T(np.eye(3), [0.3, 0.0, 1.5 + 0.1 * i]))
        w.add_objects(i, [second] if i == 0 else [bop.ObjectLabel(1, ps[i]), second], {"tags": [0, 4]})
    w.finish({"path": "x.mp4"})
    return root / "test" / "000001"
