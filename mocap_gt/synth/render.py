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
depth-tested against, and a textured background panorama at infinity (:class:`Panorama`) is
the layer behind everything. Mesh triangles are straight in the image between exactly
projected vertices and not anti-aliased: meshes are context (masks, blur), not metrology
targets (they are subdivided so that the bow of a distorted edge stays around a pixel).

Frame synthesis (:class:`FrameSynth`): motion blur (the exact render at the frame time warped
to sub-frames of the exposure by fitted homographies; a directional kernel for the
background), a Gaussian lens blur, signal-dependent noise, 8-bit output (H.264 compression is
done by the writer).

Image values are float32 in [0, 1] inside, uint8 BGR at the output.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import lru_cache

import cv2
import numpy as np
import trimesh
import trimesh.remesh

from ..core.camera import Camera
from ..core.errors import InputError
from ..core.geometry import transform_points
from ..tags.family import kalibr_tag_bits, tag36h11_bits

BLACK = 0.06   # reflectance of printed black
WHITE = 0.90   # reflectance of paper white

# ----------------------------------------------------------------------------- textures


class Texture:
    """A texture on a plane: ``lookup(x, y)`` with x, y [m] in the patch frame (any shape).

    Returns (value float32 reflectance in [0, 1], cls int8 colour class used to find edges).
    ``extent`` = (xmin, xmax, ymin, ymax) [m]: the patch exists only there.
    ``feature`` [m]: smallest feature size (a bit, a square) for the super-sampling decision.
    """

    extent: tuple[float, float, float, float]
    feature: float

    def lookup(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError


@dataclass(frozen=True)
class UniformTexture(Texture):
    """A plain rectangle of reflectance ``value``."""

    extent: tuple[float, float, float, float]
    value: float = 0.85

    @property
    def feature(self) -> float:
        return min(self.extent[1] - self.extent[0], self.extent[3] - self.extent[2])

    def lookup(self, x, y):
        return (np.full(np.shape(x), self.value, np.float32), np.zeros(np.shape(x), np.int8))


@dataclass(frozen=True, eq=False)
class BitsTexture(Texture):
    """A bitmap of rectangular cells: bits (rows, cols) bool, True = white, row 0 at the top
    (+y), column 0 at the left (-x); cells of cell = (width, height) [m]; the top-left corner of
    the bitmap at (left, top) [m] in the patch frame. Exact for any texture whose edges lie on
    the cell lattice (a cell is looked up by the floor of the hit point's cell coordinates)."""

    bits: np.ndarray
    cell: tuple[float, float]
    left: float
    top: float

    def __post_init__(self):
        object.__setattr__(self, "bits_u8", np.ascontiguousarray(self.bits, np.uint8))

    @property
    def extent(self):
        r, c = self.bits.shape
        return (self.left, self.left + c * self.cell[0], self.top - r * self.cell[1], self.top)

    @property
    def feature(self) -> float:
        return min(self.cell)

    def lookup(self, x, y):
        r, c = self.bits.shape
        col = np.clip(np.floor((x - self.left) / self.cell[0]).astype(np.int64), 0, c - 1)
        row = np.clip(np.floor((self.top - y) / self.cell[1]).astype(np.int64), 0, r - 1)
        white = self.bits[row, col]
        return np.where(white, WHITE, BLACK).astype(np.float32), white.astype(np.int8)


def tag_texture(tag_id: int, size: float) -> BitsTexture:
    """A rig tag: tag36h11 ``tag_id`` whose black border's outer edge is ``size`` [m], centred
    at the origin of its frame (x right, y up, as the official image is printed)."""
    s = float(size)
    return BitsTexture(tag36h11_bits(tag_id), (s / 8.0, s / 8.0), -s / 2.0, s / 2.0)


def lattice_texture(texture: Texture, cell_x: float, cell_y: float) -> BitsTexture | None:
    """The same texture as a bitmap on cells of cell_x x cell_y [m] (much faster lookups), or
    None if the texture's extent is not a whole number of cells. The caller guarantees that
    every colour edge of ``texture`` lies on the lattice (checked by the tests per texture)."""
    x0, x1, y0, y1 = texture.extent
    nc, nr = (x1 - x0) / cell_x, (y1 - y0) / cell_y
    if abs(nc - round(nc)) > 1e-6 or abs(nr - round(nr)) > 1e-6:
        return None
    nc, nr = int(round(nc)), int(round(nr))
    xs = x0 + (np.arange(nc) + 0.5) * cell_x
    ys = y1 - (np.arange(nr) + 0.5) * cell_y
    _, cls = texture.lookup(*np.meshgrid(xs, ys))
    bits = cls.astype(bool)
    bits.setflags(write=False)
    return BitsTexture(bits, (float(cell_x), float(cell_y)), float(x0), float(y1))


@dataclass(frozen=True, eq=False)
class AprilGridTexture(Texture):
    """A Kalibr aprilgrid in the target frame (origin = outer corner of tag 0, x right, y up).

    Exact Kalibr geometry (kalibr.md §2): tag i at column i % cols, row i // cols, its
    bottom-left corner at ((i % cols), (i // cols)) * (1 + spacing) * size; 2-bit black border
    (bit = size / 10); black squares of side spacing * size in every gap crossing (also on the
    outer ring); white margin of ``margin`` [m] outside the printed extent.
    """

    rows: int
    cols: int
    size: float
    spacing: float
    margin: float = 0.0

    def __post_init__(self):
        bits = np.stack([kalibr_tag_bits(i) for i in range(self.rows * self.cols)])
        object.__setattr__(self, "_bits", bits)

    @property
    def extent(self):
        g, s, m = self.spacing * self.size, self.size, self.margin
        pitch = (1.0 + self.spacing) * s
        return (-g - m, self.cols * pitch + m, -g - m, self.rows * pitch + m)

    @property
    def feature(self) -> float:
        return min(self.size / 10.0, self.spacing * self.size)

    def lookup(self, x, y):
        s = self.size
        pitch = (1.0 + self.spacing) * s
        kx = np.floor(x / pitch).astype(np.int64)
        ky = np.floor(y / pitch).astype(np.int64)
        fx = x - kx * pitch
        fy = y - ky * pitch
        in_x, in_y = fx < s, fy < s
        tag = in_x & in_y & (kx >= 0) & (kx < self.cols) & (ky >= 0) & (ky < self.rows)
        gap = ~in_x & ~in_y & (kx >= -1) & (kx < self.cols) & (ky >= -1) & (ky < self.rows)
        tid = np.clip(ky, 0, self.rows - 1) * self.cols + np.clip(kx, 0, self.cols - 1)
        col = np.clip(np.floor(fx / (s / 10.0)).astype(np.int64), 0, 9)
        row = np.clip(9 - np.floor(fy / (s / 10.0)).astype(np.int64), 0, 9)
        white = np.where(tag, self._bits[tid, row, col], ~gap)
        return np.where(white, WHITE, BLACK).astype(np.float32), white.astype(np.int8)


@dataclass(frozen=True, eq=False)
class CheckerboardTexture(Texture):
    """A checkerboard of ``rows`` x ``cols`` inner corners in the frame of
    ``mocap_gt.io.kalibr.CheckerboardTarget.object_points``: corner r * cols + c at
    (c * col_spacing, r * row_spacing, 0); the squares around the inner corners complete the
    board ((cols + 1) x (rows + 1) squares); a white margin of ``margin_squares`` squares."""

    rows: int
    cols: int
    row_spacing: float
    col_spacing: float
    margin_squares: int = 1

    @property
    def extent(self):
        m = 1 + self.margin_squares
        return (-m * self.col_spacing, (self.cols - 1 + m) * self.col_spacing,
                -m * self.row_spacing, (self.rows - 1 + m) * self.row_spacing)

    @property
    def feature(self) -> float:
        return min(self.row_spacing, self.col_spacing)

    def lookup(self, x, y):
        i = np.floor(x / self.col_spacing).astype(np.int64)
        j = np.floor(y / self.row_spacing).astype(np.int64)
        board = (i >= -1) & (i < self.cols) & (j >= -1) & (j < self.rows)
        white = ~(board & ((i + j) % 2 == 0))
        return np.where(white, WHITE, BLACK).astype(np.float32), white.astype(np.int8)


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


# ----------------------------------------------------------------------------- background


class Panorama:
    """A seeded textured background at infinity (equirectangular, periodic in longitude).

    World directions (z up) map to longitude/latitude; rendered through the camera's cached
    rays on a coarse grid (every 8 px) and bilinearly interpolated (background is context,
    not a metrology target). Texture: 1/f noise plus random bright/dark bars and blobs.
    """

    def __init__(self, seed: int, width: int = 4096):
        rng = np.random.default_rng(seed)
        w, h = int(width), int(width) // 2
        fy = np.fft.fftfreq(h)[:, None]
        fx = np.fft.rfftfreq(w)[None, :]
        f = np.sqrt(fx * fx + fy * fy)
        f[0, 0] = 1.0
        spec = (rng.normal(size=f.shape) + 1j * rng.normal(size=f.shape)) / f ** 1.6
        spec[0, 0] = 0.0
        tex = np.fft.irfft2(spec, s=(h, w)).astype(np.float32)
        tex = (tex - tex.mean()) / (tex.std() + 1e-12)
        tex = 0.45 + 0.12 * tex
        for _ in range(160):  # structure: bars and blobs of random grey (edges for detectors)
            c = float(rng.uniform(0.1, 0.85))
            x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
            if rng.random() < 0.5:
                bw, bh = int(rng.integers(8, w // 20)), int(rng.integers(8, h // 8))
                for sx in (0, -w):  # draw twice so the wrap-around seam stays continuous
                    cv2.rectangle(tex, (x + sx, y), (x + sx + bw, y + bh), c, -1)
            else:
                r = int(rng.integers(6, h // 20))
                for sx in (0, -w, w):
                    cv2.circle(tex, (x + sx, y), r, c, -1, lineType=cv2.LINE_AA)
        self.texture = np.clip(cv2.GaussianBlur(tex, (0, 0), 1.0), 0.02, 0.98)
        self.width, self.height = w, h

    def maps(self, renderer: Renderer, R_world_cam: np.ndarray, step: int = 8, scale: int = 1,
             rows: tuple[int, int] | None = None):
        """(map_x, map_y) float32 (H / scale, W / scale): panorama coordinates of the pixels of
        the image downscaled by ``scale``; rows (r0, r1): only the downscaled rows
        [r0 // scale * scale, r1) of the image (rolling-shutter bands), r0 a multiple of step."""
        W, H = renderer.width, renderer.height
        gu = np.arange(0, W + step, step).clip(0, W - 1)
        if rows is not None:
            H = min(H, rows[1] - rows[0])
            gv = np.arange(rows[0], rows[0] + H + step, step).clip(0, renderer.height - 1)
        else:
            gv = np.arange(0, H + step, step).clip(0, H - 1)
        xy = renderer.xy[gv][:, gu].astype(float)
        r = np.concatenate([xy, np.ones(xy.shape[:2] + (1,))], axis=2)
        r = (r / np.linalg.norm(r, axis=2, keepdims=True)) @ R_world_cam.T
        lon = np.arctan2(r[..., 1], r[..., 0])
        lat = np.arcsin(np.clip(r[..., 2], -1, 1))
        lc = lon[len(gv) // 2, len(gu) // 2]
        lon = lc + np.angle(np.exp(1j * (lon - lc)))   # unwrap around the view direction
        mx = (np.mod(lc / (2 * np.pi), 1.0) + (lon - lc) / (2 * np.pi)) * self.width
        my = (0.5 - lat / np.pi) * self.height
        size = (len(gu) * step // scale, len(gv) * step // scale)
        h, w = -(-H // scale), -(-W // scale)
        mx = cv2.resize(mx.astype(np.float32), size, interpolation=cv2.INTER_LINEAR)[:h, :w]
        my = cv2.resize(my.astype(np.float32), size, interpolation=cv2.INTER_LINEAR)[:h, :w]
        return mx, my

    def render(self, renderer: Renderer, R_world_cam: np.ndarray, motion_px=(0.0, 0.0),
               rows: tuple[int, int] | None = None) -> np.ndarray:
        """(H, W) float32 background seen by a camera with orientation R_world_cam (3, 3),
        smeared along ``motion_px`` (dx, dy) [px] (motion blur). Rendered at half resolution
        above 1280 px width (the texture is smooth) and upsampled. rows (r0, r1): only those
        image rows ((r1 - r0, W); r0 a multiple of 8), for rolling-shutter bands."""
        W, H = renderer.width, renderer.height
        scale = 2 if W > 1280 else 1
        if rows is not None:
            H = rows[1] - rows[0]
        mx, my = self.maps(renderer, R_world_cam, scale=scale, rows=rows)
        img = cv2.remap(self.texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        k = _line_kernel(motion_px[0] / scale, motion_px[1] / scale)
        if k is not None:
            img = cv2.filter2D(img, -1, k, borderType=cv2.BORDER_REFLECT)
        if scale > 1:
            img = cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale),
                             interpolation=cv2.INTER_LINEAR)[:H, :W]
        return img


# ----------------------------------------------------------------------------- frames


def gopro_camera(model: str = "pinhole-radtan", resolution=(3840, 2160)) -> Camera:
    """A plausible wide GoPro-like lens (about 115 deg diagonal at 16:9) in each Kalibr model.

    Defined at 3840 x 2160 and scaled to ``resolution`` (width, height) [px]; other aspect
    ratios keep the focal length per pixel of width and centre the principal point.
    """
    cx, cy = 1925.3, 1071.8
    if model == "pinhole-radtan":
        cam = Camera(model, (1800.0, 1798.0, cx, cy), (-0.25, 0.07, 2e-4, -3e-4), (3840, 2160))
    elif model == "pinhole-equi":
        cam = Camera(model, (1650.0, 1649.0, cx, cy), (0.03, -0.01, 0.002, -0.0005), (3840, 2160))
    elif model == "ds":
        cam = Camera(model, (-0.2, 0.6, 1440.0, 1439.0, cx, cy), (), (3840, 2160))
    elif model == "eucm":
        cam = Camera(model, (0.55, 1.0, 1800.0, 1798.0, cx, cy), (), (3840, 2160))
    elif model == "pinhole":
        cam = Camera(model, (1800.0, 1798.0, cx, cy), (), (3840, 2160))
    else:
        raise InputError(f"unknown camera model '{model}' (expected pinhole-radtan, pinhole-equi, "
                         "ds, eucm or pinhole)")
    w, h = (int(v) for v in resolution)
    if w <= 0 or h <= 0:
        raise InputError(f"resolution must be positive, got {w}x{h}")
    if abs(w * 2160 - h * 3840) <= 2160:  # 16:9 within one pixel of width (Camera.scaled's bound)
        return cam.scaled((w, h))
    s = w / 3840.0
    intr = list(cam.intrinsics)
    intr[-4:] = [intr[-4] * s, intr[-3] * s, (w - 1) / 2.0 + (cx - 1919.5) * s,
                 (h - 1) / 2.0 + (cy - 1079.5) * s]
    return Camera(model, tuple(intr), cam.distortion, (w, h))


@dataclass(frozen=True)
class SensorConfig:
    """Image degradations. exposure_s [s]: shutter time (motion blur); blur_sigma_px: lens PSF
    (Gaussian sigma [px]); read_noise / shot_noise: noise sigma = sqrt(read^2 + shot^2 * I)
    in grey levels for I in grey levels; max_subframes: cap of the motion-blur sub-frames
    (one per ~1.5 px of image motion during the exposure, a power of two) of blur_mode "warp".
    Rolling shutter: row r is exposed around t_start + r / (H - 1) * readout_s."""

    exposure_s: float = 1.0 / 240.0
    blur_sigma_px: float = 0.6
    read_noise: float = 1.5
    shot_noise: float = 0.25
    max_subframes: int = 16
    readout_s: float = 0.0          # rolling-shutter read-out, row 0 to row H-1 [s]; 0 = global shutter
    blur_mode: str = "warp"         # "warp": one render warped to sub-frames; "exact": re-rendered sub-frames
    exact_step_px: float = 1.0      # "exact" / rolling shutter: image motion between two time samples [px]
    max_renders: int = 64           # "exact" / rolling shutter: cap of exact renders per frame
    warp_group: int = 4             # "exact" / rolling shutter: time samples per exact render (1 = all exact)
    sharpen_amount: float = 0.0     # unsharp mask after the noise (GoPro sharpening): I + a (I - G*I)
    sharpen_sigma_px: float = 1.0   # Gaussian sigma of the unsharp mask [px]

    @property
    def timed(self) -> bool:
        """Rendered by :func:`mocap_gt.synth.shutter.timed_frame` (exact sub-frames, rows
        at their own times) rather than the warped single render."""
        return self.readout_s > 0 or self.blur_mode == "exact"


def _line_kernel(dx: float, dy: float) -> np.ndarray | None:
    """Normalised motion-blur kernel of a straight motion (dx, dy) [px], or None if < 0.75 px."""
    L = float(np.hypot(dx, dy))
    if L < 0.75:
        return None
    n = int(np.ceil(L)) | 1
    n += 2
    k = np.zeros((n * 8, n * 8), np.float32)
    c = n * 4
    cv2.line(k, (int(round((c - dx * 4) * 16)), int(round((c - dy * 4) * 16))),
             (int(round((c + dx * 4) * 16)), int(round((c + dy * 4) * 16))), 1.0, 8,
             lineType=cv2.LINE_AA, shift=4)
    k = cv2.resize(k, (n, n), interpolation=cv2.INTER_AREA)
    return k / k.sum()


class FrameSynth:
    """Synthesises frames of one camera: background + sub-frame renders + degradations.

    scene(t) -> (T_world_cam (4, 4), patches [(Patch, T_cam_patch)], meshes [(Mesh, T_cam_mesh)])
    describes the world at time t [s]. ``light_world``: direction the light travels (world).
    """

    def __init__(self, camera: Camera, seed: int, sensor: SensorConfig = SensorConfig(),
                 samples: int | None = None, light_world=(0.3, 0.2, -1.0)):
        self.camera = camera
        # sub-pixel rays per edge pixel: the per-pixel lattice shift makes each pixel's
        # coverage unbiased, so above 1920 px width (many pixels per edge) 13 suffice
        if samples is None:
            samples = 21 if camera.width <= 1920 else 13
        self.renderer = Renderer(camera, samples)
        self.panorama = Panorama(seed, width=int(min(8192, max(2048, 2 ** np.ceil(
            np.log2(2 * np.pi * camera.fu_fv_pu_pv[0] / 2.0))))))
        self.sensor = sensor
        self.rng = np.random.default_rng(seed + 1)
        lw = np.asarray(light_world, float)
        self.light_world = lw / np.linalg.norm(lw)
        w, h = camera.resolution
        self._noise = self.rng.standard_normal((2 * h, 2 * w), dtype=np.float32)

    def _outline_points(self, patches, meshes):
        """Points fixed on the scene items (item frames) for fitting the sub-frame image motion."""
        pts = []
        for patch, _ in patches:
            x0, x1, y0, y1 = patch.texture.extent
            pts.append(np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0],
                                 [(x0 + x1) / 2, (y0 + y1) / 2, 0]], float))
        for mesh, _ in meshes:
            step = max(1, len(mesh.vertices) // 64)
            pts.append(mesh.vertices[::step])
        return pts

    def _project_items(self, items, pts):
        uv, ok = [], []
        for (_, T), p in zip(items, pts):
            u, v = self.camera.project(transform_points(T, p))
            uv.append(u)
            ok.append(v)
        if not uv:
            return np.zeros((0, 2)), np.zeros(0, bool)
        return np.concatenate(uv), np.concatenate(ok)

    def frame(self, scene, t: float, exposure_s: float | None = None, as_float: bool = False):
        """Render time t: returns (grey uint8 (H, W), stats of the patches at exactly t).

        exposure_s: this frame's shutter time (default: the sensor's); as_float: return the
        grey levels as float32 [0, 255] before the 8-bit rounding (10-bit output). With a
        rolling shutter or blur_mode "exact" the frame is :func:`~mocap_gt.synth.shutter.
        timed_frame` (t = the frame's start: row 0's mid-exposure). Otherwise:

        The scene is rendered exactly (see :class:`Renderer`) at t, the middle of the
        exposure. Motion blur: the exposure is split into n sub-frames (a power of two) so that
        the scene moves at most ~1.5 px between two; each sub-frame is the exact render at t
        warped by a homography fitted to the motion of the scene's projected points (constant
        velocity within the exposure), summed by log2(n) doublings (cheap; blur is a
        degradation, the geometry that matters is the frame at t, exact when exposure_s = 0
        or the motion is < 1.5 px). The background gets a directional kernel.
        """
        sen = self.sensor
        if exposure_s is not None and exposure_s != sen.exposure_s:
            sen = replace(sen, exposure_s=float(exposure_s))
        if sen.timed:
            from .shutter import timed_frame   # lazy: synth.shutter builds on this module

            img, stats = timed_frame(self, sen, scene, t)
            return self._finish(img, sen, as_float), stats
        img, stats = self._warped_frame(sen, scene, t)
        return self._finish(img, sen, as_float), stats

    def _warped_frame(self, sen: SensorConfig, scene, t: float):
        """The frame before noise: (float32 (H, W) in [0, 1], stats) (see :meth:`frame`)."""
        cam = self.camera
        T_wc_mid, patches_mid, meshes_mid = scene(t)
        R_mid = T_wc_mid[:3, :3]
        motion_bg = (0.0, 0.0)
        if sen.exposure_s > 0:  # background blur: image motion of the centre ray
            T0 = scene(t - sen.exposure_s / 2)[0]
            T1 = scene(t + sen.exposure_s / 2)[0]
            ray = np.append(self.renderer.xy[cam.height // 2, cam.width // 2].astype(float), 1.0)
            uv0, _ = cam.project((T0[:3, :3].T @ R_mid @ ray)[None])
            uv1, _ = cam.project((T1[:3, :3].T @ R_mid @ ray)[None])
            motion_bg = tuple(uv1[0] - uv0[0])
        bg = self.panorama.render(self.renderer, R_mid, motion_bg)
        img = bg
        stats = {}
        items = list(patches_mid) + list(meshes_mid)
        pts = self._outline_points(patches_mid, meshes_mid)
        uv_mid, ok_mid = self._project_items(items, pts)
        blur = None  # (n sub-frames, mid -> exposure start, one sub-frame step) homographies
        motion = 0.0
        if sen.exposure_s > 0 and np.count_nonzero(ok_mid) >= 4:
            ends = []
            for tt in (t - sen.exposure_s / 2, t + sen.exposure_s / 2):
                _, pp, mm = scene(tt)
                ends.append(self._project_items(list(pp) + list(mm), pts))
            ok = ok_mid & ends[0][1] & ends[1][1]
            if np.count_nonzero(ok) >= 4:
                motion = float(np.linalg.norm(ends[1][0][ok] - ends[0][0][ok], axis=1).max())
            # sub-frames: a power of two, so that the sum is built by log2(n) doublings
            n_sub = 1
            while motion / n_sub > 1.5 and n_sub < sen.max_subframes:
                n_sub *= 2
            if n_sub > 1:
                # homographies fitted to the projected scene points: mid -> first sub-frame
                # (start + exposure / 2n) and one sub-frame step (first -> second)
                t_first = t - sen.exposure_s / 2 + sen.exposure_s / (2 * n_sub)
                uv = []
                for tt in (t_first, t_first + sen.exposure_s / n_sub):
                    _, pp, mm = scene(tt)
                    uv.append(self._project_items(list(pp) + list(mm), pts))
                sel = ok & uv[0][1] & uv[1][1]
                first = step = None
                if np.count_nonzero(sel) >= 4:
                    first, _ = cv2.findHomography(uv_mid[sel], uv[0][0][sel], 0)
                    step, _ = cv2.findHomography(uv[0][0][sel], uv[1][0][sel], 0)
                if first is not None and step is not None:
                    blur = (n_sub, first, step)
        region = self.renderer.footprint(patches_mid, meshes_mid)
        if region is not None:
            if blur:  # grow the region by the motion so the warped copies fit
                m = int(np.ceil(motion)) + 2
                region = (max(0, region[0] - m), max(0, region[1] - m),
                          min(cam.width, region[2] + m), min(cam.height, region[3] + m))
            res = self.renderer.render(None, patches_mid, meshes_mid,
                                       R_mid.T @ self.light_world, region)
            stats = res.stats
            P, A = res.image, res.alpha
            if blur:
                # sum over sub-frames j = 0..n-1 at times start + (j + 1/2) exposure / n: the
                # exact render at t moved to each sub-frame by homographies (constant velocity
                # within the exposure), accumulated by doubling: B <- B + warp(B, step^(2^k))
                n_sub, first, step = blur
                x0, y0 = region[0], region[1]
                S = np.array([[1.0, 0, x0], [0, 1.0, y0], [0, 0, 1.0]])
                Si = np.array([[1.0, 0, -x0], [0, 1.0, -y0], [0, 0, 1.0]])
                size = (P.shape[1], P.shape[0])
                PA = np.ascontiguousarray(np.stack([P, A], axis=2))
                acc = cv2.warpPerspective(PA, Si @ first @ S, size, flags=cv2.INTER_LINEAR)
                M, k = step, 1
                while k < n_sub:
                    acc = acc + cv2.warpPerspective(acc, Si @ M @ S, size, flags=cv2.INTER_LINEAR)
                    M, k = M @ M, 2 * k
                P, A = acc[..., 0] / n_sub, acc[..., 1] / n_sub
            x0, y0, x1, y1 = region
            img = bg.copy()
            img[y0:y1, x0:x1] = P + (1.0 - A) * bg[y0:y1, x0:x1]
            # lens blur where the sharp renders are (the background is smooth already)
            self.lens_blur(img, region, sen)
        return img, stats

    def lens_blur(self, img: np.ndarray, region, sen: SensorConfig) -> None:
        """Gaussian lens PSF in place, where the sharp renders are (region x0, y0, x1, y1)."""
        if sen.blur_sigma_px <= 0 or region is None:
            return
        x0, y0, x1, y1 = region
        m = int(np.ceil(3 * sen.blur_sigma_px)) + 1
        X0, Y0 = max(0, x0 - m), max(0, y0 - m)
        X1, Y1 = min(self.camera.width, x1 + m), min(self.camera.height, y1 + m)
        img[Y0:Y1, X0:X1] = cv2.GaussianBlur(img[Y0:Y1, X0:X1], (0, 0), sen.blur_sigma_px)

    def _finish(self, img: np.ndarray, sen: SensorConfig, as_float: bool) -> np.ndarray:
        """Noise, sharpening, output levels of a frame img (H, W) float32 [0, 1]."""
        # noise: sigma = sqrt(read^2 + shot^2 I) [grey levels] looked up per rounded level; the
        # unit normal field is a random window of a pre-drawn field twice the frame size
        # (drawing 8 M normals per 4K frame is slow); values stay in [0, 1] until the output
        levels = np.arange(256, dtype=np.float32)
        table = (np.sqrt(sen.read_noise ** 2 + sen.shot_noise ** 2 * levels) / 255.0).astype(np.float32)
        sigma = cv2.LUT(cv2.convertScaleAbs(img, alpha=255.0), table)     # img >= 0
        h, w = img.shape
        oy = int(self.rng.integers(0, self._noise.shape[0] - h + 1))
        ox = int(self.rng.integers(0, self._noise.shape[1] - w + 1))
        noise = cv2.multiply(self._noise[oy:oy + h, ox:ox + w], sigma)
        if sen.sharpen_amount <= 0 and not as_float:
            return cv2.addWeighted(img, 255.0, noise, 255.0, 0.0, dtype=cv2.CV_8U)
        out = cv2.addWeighted(img, 255.0, noise, 255.0, 0.0, dtype=cv2.CV_32F)
        if sen.sharpen_amount > 0:   # unsharp mask after the noise, as the camera's ISP does
            a = float(sen.sharpen_amount)
            out = cv2.addWeighted(out, 1.0 + a, cv2.GaussianBlur(out, (0, 0), sen.sharpen_sigma_px),
                                  -a, 0.0)
        if as_float:
            return np.clip(out, 0.0, 255.0)
        return cv2.convertScaleAbs(np.clip(out, 0.0, 255.0))
