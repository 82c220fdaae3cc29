"""Exact renderer of planar textured targets (tags, aprilgrids, checkerboards) through any camera.

Why hand-written: no installed library renders through Kalibr's camera models (radtan, equi,
double sphere, EUCM) exactly. OpenCV/trimesh rasterise straight-edged triangles in a pinhole
image; a warped pinhole render would put the tag edges where a homography puts them, not where
the lens does. Here every pixel is traced instead:

* a pixel's value is the mean of ``samples`` rays through points of the pixel's square
  (pixel centres at integer coordinates, OpenCV convention). The undistorted normalised
  coordinates (the ray (x, y, 1)) of all pixel centres are computed once per camera with
  ``Camera.normalize`` (exact inverse of the lens model) and cached (float32); those of
  sub-pixel points are a quadratic interpolation of the 3 x 3 cached neighbours (third-order
  error; < 2e-3 px including the float32 rounding, tested against the exact inverse);
* each ray is intersected with the plane of each target (a "patch": exact plane homography
  of the normalised coordinates) and the texture is looked up analytically at the hit point
  (tag bits, grid squares), so edges are exactly where the lens model puts them;
* pixels whose centre ray and all 8 neighbours see the same colour of the same patch keep
  the centre value; only pixels at an edge (and all pixels of patches whose features are
  smaller than 3 px) are super-sampled (adaptive super-sampling). The sub-pixel points are a
  Fibonacci lattice (an edge of any direction is resolved in 1/samples px steps) shifted per
  pixel by a hash of its position (so the coverage estimate is unbiased and quantisation
  errors average out along an edge). Tested: the covered area of a square seen through a
  distorted lens equals the area inside its exactly projected outline to 3e-4.

Around the targets: an object mesh (triangles, flat Lambert shading, z-buffered: one
``cv2.fillConvexPoly`` per triangle, each pixel's depth the exact intersection of its ray
with the triangle's plane; back faces of closed meshes culled) is the layer the patches are
depth-tested against, and a textured background panorama at infinity (``frames.Panorama``)
is the layer behind everything. Mesh triangles are straight in the image between exactly
projected vertices and not anti-aliased: meshes are context (masks, blur), not metrology
targets (they are subdivided so that the bow of a distorted edge stays around a pixel).

Textures: ``synth/textures.py``; the background panorama and frame synthesis (blur, noise,
exposure, rolling shutter): ``synth/frames.py``.

Image values are float32 in [0, 1] inside, uint8 BGR at the output.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np
import trimesh
import trimesh.remesh

from ..core.camera import Camera
from ..core.geometry import transform_points
from .textures import BLACK, WHITE, BitsTexture, Texture

# ----------------------------------------------------------------------------- scene items


@dataclass(frozen=True, eq=False)
class Patch:
    """A textured plane patch. Its frame: origin and axes of the texture's (x, y), z = normal
    (the visible side). ``depth_bias`` [m] lets a decal (a tag glued on a face) win against
    the patch it lies on; ``shaded``: Lambert shading by the light direction."""

    texture: Texture
    name: str = ""
    depth_bias: float = 0.0
    shaded: bool = True


@dataclass(frozen=True, eq=False)
class Mesh:
    """Triangles (vertices (N, 3) [m] in the mesh frame, faces (M, 3) int), reflectance.
    ``closed``: watertight with outward (counter-clockwise) faces, so back faces are culled."""

    vertices: np.ndarray
    faces: np.ndarray
    albedo: float = 0.55
    closed: bool = False

    @staticmethod
    def from_arrays(vertices, faces, albedo: float = 0.55, max_edge: float | None = 0.04) -> "Mesh":
        """Subdivide (trimesh) until no edge is longer than ``max_edge`` [m], so that straight
        triangle edges stay close to their curved images under lens distortion."""
        v = np.asarray(vertices, float).reshape(-1, 3)
        f = np.asarray(faces, np.int64).reshape(-1, 3)
        if max_edge:
            v, f = trimesh.remesh.subdivide_to_size(v, f, max_edge=max_edge, max_iter=12)
        tm = trimesh.Trimesh(v, f, process=False)
        closed = bool(tm.is_watertight and tm.is_winding_consistent and tm.volume > 0)
        return Mesh(np.asarray(v, float), np.asarray(f, np.int64), float(albedo), closed)


@dataclass(frozen=True)
class PatchStat:
    front_facing: bool
    pixels_total: int      # pixel centres on the patch (ignoring occlusion)
    pixels_drawn: int      # pixel centres where the patch is the visible surface


@dataclass
class RenderResult:
    image: np.ndarray      # (y1 - y0, x1 - x0) float32 crop of the frame
    region: tuple[int, int, int, int]   # x0, y0, x1, y1 [px], exclusive end
    stats: dict = field(default_factory=dict)   # patch name -> PatchStat
    alpha: np.ndarray | None = None     # (y1 - y0, x1 - x0) float32 coverage of patches + meshes


def fibonacci_offsets(n: int) -> np.ndarray:
    """(n, 2) sub-pixel offsets in (-0.5, 0.5)^2 of a rank-1 Fibonacci lattice (n = 8, 13, 21,
    34, ...; other n use the nearest Fibonacci generator)."""
    fib = [1, 1]
    while fib[-1] < n:
        fib.append(fib[-1] + fib[-2])
    g = fib[-2] if fib[-1] == n else max(1, int(round(n / 1.618033988749895)))
    k = np.arange(n)
    a = (k + 0.5) / n
    b = np.mod(k * g / n + 0.5 / n, 1.0)
    return np.stack([a - 0.5, b - 0.5], axis=1)


@lru_cache(maxsize=2)
def _norm_cache(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted normalised coordinates (H, W, 2) float32 of every pixel centre (the ray
    (x, y, 1), ``Camera.normalize``: exact inverse of the lens model) and validity (H, W).
    Pixels whose ray does not point forward (z <= 0) are invalid and show the background."""
    w, h = camera.resolution
    xy = np.zeros((h, w, 2), np.float32)
    valid = np.empty((h, w), bool)
    us = np.arange(w, dtype=float)
    step = max(1, 400_000 // w)
    for r0 in range(0, h, step):
        r1 = min(h, r0 + step)
        vv, uu = np.meshgrid(np.arange(r0, r1, dtype=float), us, indexing="ij")
        n, ok = camera.normalize(np.stack([uu.ravel(), vv.ravel()], 1))
        n[~ok] = 0.0
        xy[r0:r1] = n.reshape(r1 - r0, w, 2)
        valid[r0:r1] = ok.reshape(r1 - r0, w)
    xy.setflags(write=False)
    valid.setflags(write=False)
    return xy, valid


def _plane_homography(T: np.ndarray) -> np.ndarray:
    """(3, 3) H mapping a ray (x, y, 1) (normalised camera coordinates) to the homogeneous
    hit point (px, py, 1) * w in the patch frame of T = T_cam_patch, with w = n . ray.

    The ray t (x, y, 1) meets the plane n . p = n . o at t = (n . o) / (n . ray) (in front of
    the camera iff t > 0); px = ex . (t ray - o) = ((n.o) ex . ray - (ex.o) n . ray) / (n . ray).
    """
    ex, ey, n, o = T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3]
    no = float(n @ o)
    return np.stack([no * ex - float(ex @ o) * n, no * ey - float(ey @ o) * n, n])


class Renderer:
    """Renders patches and meshes over a base image for one camera (rays cached once).

    camera: the true camera; samples: sub-pixel rays per super-sampled pixel.
    """

    def __init__(self, camera: Camera, samples: int = 21):
        self.camera = camera
        self.samples = int(samples)
        self.offsets = fibonacci_offsets(self.samples)
        self.xy, self.valid = _norm_cache(camera)
        self.width, self.height = camera.resolution

    # ------------------------------------------------------------------ geometry helpers
    def patch_outline_px(self, patch: Patch, T_cam_patch: np.ndarray, n: int = 24):
        """Projected boundary of the patch extent: (uv (4n, 2) [px], all_valid)."""
        x0, x1, y0, y1 = patch.texture.extent
        t = np.linspace(0.0, 1.0, n, endpoint=False)
        pts = np.concatenate([
            np.stack([x0 + (x1 - x0) * t, np.full(n, y0)], 1),
            np.stack([np.full(n, x1), y0 + (y1 - y0) * t], 1),
            np.stack([x1 - (x1 - x0) * t, np.full(n, y1)], 1),
            np.stack([np.full(n, x0), y1 - (y1 - y0) * t], 1)])
        p = pts @ T_cam_patch[:3, :2].T + T_cam_patch[:3, 3]
        uv, ok = self.camera.project(p)
        return uv, bool(np.all(ok))

    def _bbox(self, uv: np.ndarray, all_valid: bool, margin: int = 3):
        if not all_valid:
            return (0, 0, self.width, self.height)
        x0 = int(np.floor(uv[:, 0].min())) - margin
        y0 = int(np.floor(uv[:, 1].min())) - margin
        x1 = int(np.ceil(uv[:, 0].max())) + margin + 1
        y1 = int(np.ceil(uv[:, 1].max())) + margin + 1
        x0, y0 = max(0, x0), max(0, y0)
        x1, y1 = min(self.width, x1), min(self.height, y1)
        if x1 <= x0 or y1 <= y0:
            return None
        return (x0, y0, x1, y1)

    def footprint(self, patches, meshes=()):
        """Pixel bbox (x0, y0, x1, y1) of everything drawn, or None. patches: [(Patch, T_cam_patch)],
        meshes: [(Mesh, T_cam_mesh)]."""
        boxes = []
        for patch, T in patches:
            if -float(T[:3, 2] @ T[:3, 3]) <= 0:
                continue  # back side towards the camera
            uv, ok = self.patch_outline_px(patch, T)
            b = self._bbox(uv, ok)
            if b:
                boxes.append(b)
        for mesh, T in meshes:
            uv, ok = self.camera.project(transform_points(T, mesh.vertices))
            if np.any(ok):
                b = self._bbox(uv[ok], True)
                if b:
                    boxes.append(b)
        if not boxes:
            return None
        b = np.array(boxes)
        return (int(b[:, 0].min()), int(b[:, 1].min()), int(b[:, 2].max()), int(b[:, 3].max()))

    # ------------------------------------------------------------------ mesh layer
    def _draw_mesh(self, mesh: Mesh, T: np.ndarray, region, img, depth, light_cam):
        x0, y0, x1, y1 = region
        v = transform_points(T, mesh.vertices)
        uv, ok = self.camera.project(v)
        f = mesh.faces
        good = ok[f].all(1) & (v[f][:, :, 2] > 1e-3).all(1)
        if not np.any(good):
            return
        f = f[good]
        tri = v[f]                                   # (M, 3, 3) camera frame
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        nn = np.linalg.norm(n, axis=1)
        keep = nn > 1e-12
        f, tri, n = f[keep], tri[keep], n[keep] / nn[keep, None]
        d = np.einsum("ij,ij->i", n, tri[:, 0])      # plane n . p = d
        if mesh.closed:                              # back faces of a closed mesh are hidden
            front = d < 0
            f, tri, n, d = f[front], tri[front], n[front], d[front]
        shade = 0.35 + 0.65 * np.abs(n @ light_cam)  # two-sided Lambert
        pts = np.round((uv[f] - [x0, y0]) * 16.0).astype(np.int32)  # 4 fractional bits
        w, h = x1 - x0, y1 - y0
        lo = np.maximum(pts.min(1) >> 4, 0)
        hi = np.minimum((pts.max(1) >> 4) + 2, [w, h])
        xy = self.xy[y0:y1, x0:x1]
        # z-buffer: each triangle is filled on its own (cv2.fillConvexPoly into a mask of its
        # bounding box; one fillPoly over many triangles would use the even-odd rule), then
        # the exact depth of the triangle's plane along each pixel's ray is depth-tested
        val = mesh.albedo * shade
        err = np.seterr(divide="ignore", invalid="ignore")
        try:
            self._fill_triangles(f, pts, lo, hi, d, n, val, xy, img, depth)
        finally:
            np.seterr(**err)

    @staticmethod
    def _fill_triangles(f, pts, lo, hi, d, n, val, xy, img, depth):
        """z-buffered fill of each triangle k (its 4-bit fixed-point pixel vertices pts[k],
        box lo[k]..hi[k] in the region, plane n[k] . p = d[k], value val[k])."""
        for k in np.nonzero((hi[:, 0] > lo[:, 0]) & (hi[:, 1] > lo[:, 1]))[0]:
            (bx, by), (ex, ey) = lo[k], hi[k]
            mask = np.zeros((ey - by, ex - bx), np.uint8)
            cv2.fillConvexPoly(mask, pts[k] - np.array([bx * 16, by * 16], np.int32), 1,
                               lineType=cv2.LINE_8, shift=4)
            # dense over the triangle's box (cheaper than gathering the mask's pixels)
            q = xy[by:ey, bx:ex]
            z = d[k] / (n[k, 0] * q[..., 0] + n[k, 1] * q[..., 1] + n[k, 2])   # ray (x, y, 1)
            dz = depth[by:ey, bx:ex]
            closer = (mask != 0) & (z > 0) & (z < dz)
            dz[closer] = z[closer]
            img[by:ey, bx:ex][closer] = val[k]

    # ------------------------------------------------------------------ patches
    def _patch_centres(self, patch: Patch, T: np.ndarray, bx0, by0, bx1, by1):
        """Pixel-centre pass of one patch in a bbox: (on (h, w) bool, cls int8, value float32,
        z float32 [m]). Bitmap textures go through OpenCV (perspectiveTransform of the cached
        normalised coordinates by the exact plane homography, then a nearest-cell remap);
        others through numpy. Pixel-centre values only matter away from edges (edge pixels
        are super-sampled), so the cell rounding here never decides an edge position."""
        xy = self.xy[by0:by1, bx0:bx1]
        H = _plane_homography(T)
        no = float(T[:3, 2] @ T[:3, 3])
        w = cv2.transform(xy, H[2:3, :2], ).reshape(xy.shape[:2]) + np.float32(H[2, 2])
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.float32(no) / w
        front = (z > 0) & self.valid[by0:by1, bx0:bx1]
        tex = patch.texture
        if isinstance(tex, BitsTexture):
            cx, cy = tex.cell
            A = np.array([[1.0 / cx, 0.0, -tex.left / cx - 0.5],
                          [0.0, -1.0 / cy, tex.top / cy - 0.5], [0.0, 0.0, 1.0]])
            cells = cv2.perspectiveTransform(xy, A @ H)
            lab = cv2.remap(tex.bits_u8, cells, None, cv2.INTER_NEAREST,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=255)
            on = front & (lab != 255)
            cls = np.where(on, lab, 0).astype(np.int8)
            val = np.where(cls > 0, np.float32(WHITE), np.float32(BLACK))
        else:
            p = cv2.perspectiveTransform(xy, H)
            px, py = p[..., 0], p[..., 1]
            ex0, ex1, ey0, ey1 = tex.extent
            on = front & (px >= ex0) & (px < ex1) & (py >= ey0) & (py < ey1)
            val, cls = tex.lookup(np.where(on, px, 0.0), np.where(on, py, 0.0))
        return on, cls, val, z

    @staticmethod
    def _hit(T, x, y):
        """Hits of the rays (x, y, 1) (arrays of any equal shape) on the patch plane: (px, py,
        z [m]); z <= 0 or NaN where the ray misses (plane behind the camera)."""
        H = _plane_homography(T).astype(np.float32)
        a = H[0, 0] * x + H[0, 1] * y + H[0, 2]
        b = H[1, 0] * x + H[1, 1] * y + H[1, 2]
        w = H[2, 0] * x + H[2, 1] * y + H[2, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            iw = np.float32(1.0) / w
            z = np.float32(T[:3, 2] @ T[:3, 3]) * iw
        return a * iw, b * iw, z

    def render(self, base: np.ndarray | None, patches, meshes=(), light_cam=(0.0, 0.0, 1.0),
               region=None, offsets=None) -> RenderResult | None:
        """Render ``patches`` [(Patch, T_cam_patch (4, 4))] and ``meshes`` [(Mesh, T_cam_mesh)]
        over ``base`` (H, W) float32 (the background; None = black, i.e. a premultiplied
        foreground to composite with ``alpha``) inside ``region`` (default: footprint).

        light_cam: (3,) direction the light travels, camera frame. offsets: (S, 2) sub-pixel
        sample points in (-0.5, 0.5)^2 (default: this renderer's lattice). Returns None if
        nothing is in view, else the crop and per-patch statistics at pixel centres.
        """
        if region is None:
            region = self.footprint(patches, meshes)
            if region is None:
                return None
        x0, y0, x1, y1 = region
        h, w = y1 - y0, x1 - x0
        light = np.asarray(light_cam, float)
        light = light / np.linalg.norm(light)
        if base is None:  # premultiplied foreground: zero behind the patches and meshes
            under = np.zeros((h, w), np.float32)
        else:
            under = base[y0:y1, x0:x1].astype(np.float32, copy=True)
        depth = np.full((h, w), np.inf, np.float32)
        for mesh, T in meshes:
            self._draw_mesh(mesh, np.asarray(T, float), region, under, depth, light)
        fg = np.isfinite(depth)

        out = under.copy()
        best = np.full((h, w), np.inf, np.float32)   # biased depth of the winning patch
        label = np.full((h, w), -1, np.int32)        # patch index * 2 + colour class
        stats = {}
        active = []                                  # (index, patch, T, shade, bbox in region)
        full_ss = np.zeros((h, w), bool)             # pixels to super-sample regardless of edges
        for i, (patch, T) in enumerate(patches):
            T = np.asarray(T, float)
            if not -float(T[:3, 2] @ T[:3, 3]) > 0:
                stats[patch.name] = PatchStat(False, 0, 0)
                continue
            uv, ok = self.patch_outline_px(patch, T)
            b = self._bbox(uv, ok)
            bx0, by0 = (max(b[0], x0), max(b[1], y0)) if b else (0, 0)
            bx1, by1 = (min(b[2], x1), min(b[3], y1)) if b else (0, 0)
            if bx1 <= bx0 or by1 <= by0:
                stats[patch.name] = PatchStat(True, 0, 0)
                continue
            shade = (0.55 + 0.45 * max(0.0, -float(T[:3, 2] @ light))) if patch.shaded else 1.0
            rb = (bx0 - x0, by0 - y0, bx1 - x0, by1 - y0)
            on, cls, val, z = self._patch_centres(patch, T, bx0, by0, bx1, by1)
            sl = (slice(rb[1], rb[3]), slice(rb[0], rb[2]))
            zb = np.where(on, z - np.float32(patch.depth_bias), np.float32(np.inf))
            win = on & (z < depth[sl]) & (zb < best[sl])
            out[sl][win] = val[win] * np.float32(shade)
            best[sl][win] = zb[win]
            label[sl][win] = 2 * i + cls[win]
            n_on = int(np.count_nonzero(on))
            active.append((i, patch, T, shade, rb, n_on))
            if n_on:  # features smaller than 3 px: super-sample the whole patch
                zmin = float(z[on].min())
                if patch.texture.feature * self.camera.fu_fv_pu_pv[0] / zmin < 3.0:
                    full_ss[sl] |= on
        for i, patch, T, shade, rb, n_on in active:
            drawn = int(np.count_nonzero((label >> 1) == i))
            stats[patch.name] = PatchStat(True, n_on, drawn)

        # ---- adaptive super-sampling of pixels near a colour/patch/occlusion edge
        edge = full_ss
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if dx == 0 and dy == 0:
                    continue
                a = label[max(0, dy):h + min(0, dy), max(0, dx):w + min(0, dx)]
                b = label[max(0, -dy):h + min(0, -dy), max(0, -dx):w + min(0, -dx)]
                edge[max(0, dy):h + min(0, dy), max(0, dx):w + min(0, dx)] |= a != b
        # the 3x3 stencil of the sub-pixel interpolation needs neighbours inside the image
        if x0 == 0:
            edge[:, 0] = False
        if y0 == 0:
            edge[0, :] = False
        if x1 == self.width:
            edge[:, -1] = False
        if y1 == self.height:
            edge[-1, :] = False
        ys, xs = np.nonzero(edge)
        alpha = (fg | (label >= 0)).astype(np.float32)
        if len(ys) and active:
            self._supersample(out, alpha, under, depth, ys, xs, xs + x0, ys + y0, active,
                              self.offsets if offsets is None else np.asarray(offsets, float))
        return RenderResult(out, region, stats, alpha)

    def _subpixel_xy(self, gx, gy, offsets):
        """(2, S, m) float32 normalised coordinates of S sub-pixel points of pixels (gx, gy).

        The points are the lattice ``offsets`` (S, 2) shifted per pixel by a hash of the pixel
        position (modulo 1, a Cranley-Patterson rotation): each pixel's coverage estimate is
        unbiased, so an edge's quantisation errors average out along it instead of shifting
        it by up to 1/(2S) px. Coordinates: quadratic interpolation of the 3 x 3 cached
        pixel-centre values (error third order in the offset; ~1e-4 px with the float32
        cache, far below the sampling step)."""
        h1 = ((gx.astype(np.uint32) * np.uint32(73856093)) ^ (gy.astype(np.uint32) * np.uint32(19349663)))
        h2 = ((gx.astype(np.uint32) * np.uint32(83492791)) ^ (gy.astype(np.uint32) * np.uint32(2971215073)))
        sx = (h1 & np.uint32(0xFFFFFF)).astype(np.float32) / np.float32(2 ** 24)
        sy = (h2 & np.uint32(0xFFFFFF)).astype(np.float32) / np.float32(2 ** 24)
        a = np.mod(offsets[:, 0:1].astype(np.float32) + 0.5 + sx[None, :], 1.0) - 0.5   # (S, m)
        b = np.mod(offsets[:, 1:2].astype(np.float32) + 0.5 + sy[None, :], 1.0) - 0.5
        out = np.empty((2,) + a.shape, np.float32)
        for k in range(2):
            R = self.xy[..., k]
            c = R[gy, gx]
            xp, xm = R[gy, gx + 1], R[gy, gx - 1]
            yp, ym = R[gy + 1, gx], R[gy - 1, gx]
            cu, cv = 0.5 * (xp - xm), 0.5 * (yp - ym)
            cuu, cvv = 0.5 * (xp + xm) - c, 0.5 * (yp + ym) - c
            cuv = 0.25 * ((R[gy + 1, gx + 1] - R[gy - 1, gx + 1]) - (R[gy + 1, gx - 1] - R[gy - 1, gx - 1]))
            out[k] = c + (cu + cuu * a + cuv * b) * a + (cv + cvv * b) * b
        return out

    def _supersample(self, out, alpha, under, depth, ys, xs, gx, gy, active, offsets,
                     chunk=50_000):
        for s in range(0, len(ys), chunk):
            sy, sx = ys[s:s + chunk], xs[s:s + chunk]
            xy = self._subpixel_xy(gx[s:s + chunk], gy[s:s + chunk], offsets)   # (2, S, m)
            S, m = xy.shape[1:]
            val = np.repeat(under[sy, sx][None, :], S, axis=0)
            best = np.full((S, m), np.inf, np.float32)
            dz = depth[sy, sx][None, :]
            hit = np.repeat(np.isfinite(dz), S, axis=0)
            for i, patch, T, shade, rb, n_on in active:
                sel = np.nonzero((sx >= rb[0]) & (sx < rb[2]) & (sy >= rb[1]) & (sy < rb[3]))[0]
                if not len(sel):
                    continue
                part = len(sel) < m
                px, py, pz = self._hit(T, *(xy[:, :, sel] if part else xy))
                ex0, ex1, ey0, ey1 = patch.texture.extent
                zb = pz - np.float32(patch.depth_bias)
                bb = best[:, sel] if part else best
                win = ((pz > 0) & (px >= ex0) & (px < ex1) & (py >= ey0) & (py < ey1)
                       & (pz < (dz[:, sel] if part else dz)) & (zb < bb))
                if not np.any(win):
                    continue
                v, _ = patch.texture.lookup(px[win], py[win])
                bv = val[:, sel] if part else val
                bv[win] = v * np.float32(shade)
                bb[win] = zb[win]
                if part:
                    val[:, sel], best[:, sel] = bv, bb
                    hit[:, sel] |= win
                else:
                    hit |= win
            out[sy, sx] = val.mean(0)
            alpha[sy, sx] = hit.mean(0)
