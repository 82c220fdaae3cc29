"""Simulated arm and camera behind the driver interface (for tests, `synth arm` and `arm collect --sim`).

:class:`SimArm` moves instantly to a pulse target and reports its pose by the forward kinematics of
the robot YAML's DH table. :class:`SimCamera` is a fixed pinhole camera (T_cam_base) that renders
what is attached to the end-effector: triangle meshes (flat-shaded, z-buffered) and planar
patterns (checkerboard, tags) whose texture is evaluated exactly at each sample's ray-plane
intersection. Rendering is supersampled ``ss`` x ``ss`` and box-filtered down (cv2.INTER_AREA).

Hand-written on purpose: no off-screen OpenGL is available here, and the labels of the simulated
world must be exact to measure the labeller, so a tiny rasteriser with known pixel conventions
(OpenCV pixel centres) is used instead of an approximate library render.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from .driver import ArmDriver, CameraTrigger
from .robot import Robot


class SimArm(ArmDriver):
    """Ideal arm: ``move_to`` reaches the target at once; pose = DH forward kinematics."""

    def __init__(self, robot: Robot, *, unreachable=None):
        self.robot = robot
        self._pulses = np.asarray(robot.home_pulses, np.int64)
        self._target = self._pulses
        self._unreachable = set() if unreachable is None else {tuple(map(int, u)) for u in unreachable}

    def move_to(self, pulses) -> None:
        self._target = np.asarray(pulses, np.int64).reshape(6)

    def wait_until_arrived(self, timeout_s: float) -> bool:
        if tuple(int(v) for v in self._target) in self._unreachable:
            return False  # simulates a target the controller refuses (limit, collision zone)
        self._pulses = self._target.copy()
        return True

    def read_pulses(self) -> np.ndarray:
        return self._pulses.copy()

    def read_pose(self) -> np.ndarray:
        return self.robot.forward(self._pulses)


@dataclass(frozen=True)
class MeshItem:
    """A mesh fixed on the end-effector: vertices (N, 3) [m] in its own frame, faces (M, 3) int,
    T_ee_item (4, 4) [m], colour (B, G, R) 0..255."""

    vertices: np.ndarray
    faces: np.ndarray
    T_ee_item: np.ndarray
    color: tuple = (90, 140, 200)


@dataclass(frozen=True)
class PlaneItem:
    """A planar pattern fixed on the end-effector. In its frame the pattern lies in z = 0 over
    x in [x0, x0 + width], y in [y0, y0 + height] [m]; ``texture(x, y) -> gray (K,) 0..255``
    takes plane coordinates [m]. The front side faces +z; it is drawn from both sides."""

    T_ee_item: np.ndarray
    x0: float
    y0: float
    width: float
    height: float
    texture: object


def checkerboard_texture(square: float, cols: int, rows: int, border: float):
    """Texture of a checkerboard with ``cols`` x ``rows`` squares of ``square`` [m] starting at the
    plane origin (its inner corners at (i*square, j*square), i = 1..cols-1), white border around."""
    def tex(x, y):
        i = np.floor(x / square)
        j = np.floor(y / square)
        inside = (i >= 0) & (i < cols) & (j >= 0) & (j < rows)
        black = ((i + j) % 2 == 0) & inside
        return np.where(black, 20.0, 235.0)
    return tex, (-border, -border, cols * square + 2 * border, rows * square + 2 * border)


def bitmap_texture(bitmap: np.ndarray, x0: float, y0: float, cell: float, background: float = 235.0):
    """Texture of a binary bitmap (R, C) (row 0 at the top = +y end), cell [m], lower-left corner
    at (x0, y0) in the plane. Outside the bitmap: background."""
    bm = np.asarray(bitmap, float)
    R, C = bm.shape
    def tex(x, y):
        c = np.floor((x - x0) / cell).astype(int)
        r = R - 1 - np.floor((y - y0) / cell).astype(int)
        inside = (c >= 0) & (c < C) & (r >= 0) & (r < R)
        out = np.full(np.shape(x), background)
        out[inside] = np.where(bm[r[inside], c[inside]] > 0, 235.0, 20.0)
        return out
    return tex


@dataclass
class SimScene:
    """Everything attached to the end-effector, plus a background grey level."""

    meshes: list = field(default_factory=list)
    planes: list = field(default_factory=list)
    background: float = 60.0


def render(K: np.ndarray, size: tuple[int, int], T_cam_ee: np.ndarray, scene: SimScene, *,
           ss: int = 3, light_cam=(0.3, -0.5, -1.0)) -> np.ndarray:
    """Render the scene seen by a pinhole camera K (3, 3) [px], size (w, h), end-effector at
    T_cam_ee (4, 4) [m]. Returns a BGR image (h, w, 3) uint8."""
    w, h = size
    W, H = w * ss, h * ss
    Ks = np.array(K, float).copy()
    Ks[0, 0] *= ss; Ks[1, 1] *= ss; Ks[0, 1] *= ss
    Ks[0, 2] = ss * K[0, 2] + (ss - 1) / 2.0  # pixel centres: u_ss = ss * u + (ss - 1) / 2
    Ks[1, 2] = ss * K[1, 2] + (ss - 1) / 2.0
    Kinv = np.linalg.inv(Ks)
    zbuf = np.full((H, W), np.inf)
    img = np.full((H, W, 3), scene.background, float)
    light = np.asarray(light_cam, float) / np.linalg.norm(light_cam)  # surface -> light, camera frame
    for m in scene.meshes:
        T = T_cam_ee @ m.T_ee_item
        V = m.vertices @ T[:3, :3].T + T[:3, 3]
        _raster_mesh(V, np.asarray(m.faces), Ks, zbuf, img, np.asarray(m.color, float), light)
    for p in scene.planes:
        _raster_plane(T_cam_ee @ p.T_ee_item, p, Ks, Kinv, zbuf, img)
    img = np.clip(img, 0, 255).astype(np.float32)
    return np.rint(cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)).clip(0, 255).astype(np.uint8)


def _raster_mesh(V, F, Ks, zbuf, img, color, light):
    H, W = zbuf.shape
    uvw = V @ Ks.T
    for f in F:
        P = V[f]
        if np.any(P[:, 2] <= 1e-3):
            continue  # near plane: the simulated scenes keep objects in front of the camera
        uv = uvw[f, :2] / uvw[f, 2:3]
        x0, y0 = np.floor(uv.min(0)).astype(int)
        x1, y1 = np.ceil(uv.max(0)).astype(int)
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W - 1), min(y1, H - 1)
        if x1 < x0 or y1 < y0:
            continue
        n = np.cross(P[1] - P[0], P[2] - P[0])
        nn = np.linalg.norm(n)
        if nn == 0:
            continue
        n = n / nn
        if n @ P[0] > 0:
            n = -n  # the side facing the camera
        shade = color * (0.35 + 0.65 * max(0.0, float(n @ light)))
        xs, ys = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1))
        a, b, c = uv
        d = (b[1] - c[1]) * (a[0] - c[0]) + (c[0] - b[0]) * (a[1] - c[1])
        if abs(d) < 1e-12:
            continue
        l0 = ((b[1] - c[1]) * (xs - c[0]) + (c[0] - b[0]) * (ys - c[1])) / d
        l1 = ((c[1] - a[1]) * (xs - c[0]) + (a[0] - c[0]) * (ys - c[1])) / d
        l2 = 1 - l0 - l1
        inside = (l0 >= 0) & (l1 >= 0) & (l2 >= 0)
        if not inside.any():
            continue
        # perspective-correct depth: 1/z is affine in screen space
        z = 1.0 / (l0 / P[0, 2] + l1 / P[1, 2] + l2 / P[2, 2])
        zb = zbuf[y0:y1 + 1, x0:x1 + 1]
        win = inside & (z < zb)
        zb[win] = z[win]
        img[y0:y1 + 1, x0:x1 + 1][win] = shade


def _raster_plane(T_cam_item, p: PlaneItem, Ks, Kinv, zbuf, img):
    H, W = zbuf.shape
    corners = np.array([[p.x0, p.y0, 0], [p.x0 + p.width, p.y0, 0],
                        [p.x0 + p.width, p.y0 + p.height, 0], [p.x0, p.y0 + p.height, 0]])
    C = corners @ T_cam_item[:3, :3].T + T_cam_item[:3, 3]
    if np.any(C[:, 2] <= 1e-3):
        return
    uv = (C @ Ks.T)[:, :2] / C[:, 2:3]
    x0, y0 = np.floor(uv.min(0)).astype(int)
    x1, y1 = np.ceil(uv.max(0)).astype(int)
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W - 1), min(y1, H - 1)
    if x1 < x0 or y1 < y0:
        return
    xs, ys = np.meshgrid(np.arange(x0, x1 + 1, dtype=float), np.arange(y0, y1 + 1, dtype=float))
    rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ Kinv.T
    n = T_cam_item[:3, 2]
    o = T_cam_item[:3, 3]
    den = rays @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (o @ n) / den
    pts = rays * s[..., None]
    loc = (pts - o) @ T_cam_item[:3, :3]
    inside = (s > 0) & (loc[..., 0] >= p.x0) & (loc[..., 0] <= p.x0 + p.width) & \
             (loc[..., 1] >= p.y0) & (loc[..., 1] <= p.y0 + p.height)
    z = pts[..., 2]
    zb = zbuf[y0:y1 + 1, x0:x1 + 1]
    # a plane lying on a mesh face must win the depth test: 0.1 mm bias towards the camera
    win = inside & (z - 1e-4 < zb)
    if not win.any():
        return
    g = p.texture(loc[..., 0][win], loc[..., 1][win])
    zb[win] = np.minimum(zb[win], z[win])
    img[y0:y1 + 1, x0:x1 + 1][win] = np.asarray(g, float)[:, None]


class SimCamera(CameraTrigger):
    """Fixed pinhole camera K (3, 3), size (w, h), at T_cam_base, filming ``scene`` on ``arm``.
    ``noise``: std of added Gaussian image noise [grey levels] (fixed seed)."""

    def __init__(self, arm: SimArm, K: np.ndarray, size: tuple[int, int], T_cam_base: np.ndarray,
                 scene: SimScene, *, ss: int = 3, noise: float = 0.0, seed: int = 0):
        self.arm, self.K, self.size, self.T_cam_base, self.scene = arm, np.asarray(K, float), size, T_cam_base, scene
        self.ss, self.noise = ss, noise
        self._rng = np.random.default_rng(seed)

    def trigger(self) -> np.ndarray:
        T_cam_ee = self.T_cam_base @ self.arm.read_pose()
        img = render(self.K, self.size, T_cam_ee, self.scene, ss=self.ss)
        if self.noise > 0:
            img = np.clip(img + self._rng.normal(0, self.noise, img.shape), 0, 255).astype(np.uint8)
        return img
