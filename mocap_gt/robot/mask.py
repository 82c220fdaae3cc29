"""Object silhouettes: exact coverage rasterisation of the projected mesh (pinhole camera).

``MaskRenderer(model, K, size).render(T_cam_obj)`` gives the full silhouette on a canvas that
also holds the parts beyond the image (for BOP ``bbox_obj``/``px_count_all``) and its offset;
``render_visible`` gives the (H, W) image mask. A pixel is in the mask when its centre (OpenCV
convention: pixel (x, y) centre at (x, y)) lies inside at least one projected triangle.

Method (written here because neither OpenCV nor trimesh rasterises a triangle soup's union fast
enough: cv2.fillPoly over many triangles uses the even-odd rule and leaves holes, one
cv2.fillConvexPoly call per triangle costs ~50 ms for ANYmal's 40k triangles): every triangle,
re-oriented to positive image area, adds +1 to the winding number of the pixels it covers, so
the winding number is the number of covering triangles and ``!= 0`` is exactly the union. The
winding number is accumulated with signed scanline crossings of the triangle edges followed by a
cumulative sum along each row. Edges shared by two triangles folded the same way cancel exactly,
so only silhouette/fold/boundary edges are rasterised (a few percent of all edges). Triangles
crossing the near plane ``z = z_near`` are clipped (into a triangle or a quad), not dropped.

``method="points"`` reproduces the original point-projection masks (sampled surface points,
projected, dilated) for comparison.
"""
from __future__ import annotations

import cv2
import numpy as np
import trimesh

from ..core.errors import InputError
from ..core.geometry import transform_points


class MaskRenderer:
    """Silhouettes of one ObjectModel in one pinhole camera.

    model: ObjectModel (vertices [m, object frame], faces); K: (3, 3) [px]; size: (width, height)
    [px]; z_near: near plane [m]; margin: canvas limit beyond the image, in image sizes (1.0 =
    the full mask covers up to one image width/height on each side, i.e. a 3x canvas as the BOP
    toolkit uses); method: "raster" (exact) or "points"; n_points / point_radius_px: points method.
    """

    def __init__(self, model, K: np.ndarray, size: tuple[int, int], *, z_near: float = 0.01,
                 margin: float = 1.0, method: str = "raster", n_points: int = 20000,
                 point_radius_px: int = 2, seed: int = 0):
        if method not in ("raster", "points"):
            raise InputError(f"unknown mask method '{method}' (raster, points)")
        self.K = np.asarray(K, float).reshape(3, 3)
        self.size = (int(size[0]), int(size[1]))
        self.z_near = float(z_near)
        self.margin = float(margin)
        self.method = method
        self.faces = np.asarray(model.faces, np.int64)
        self.vertices = np.asarray(model.vertices, float)
        self.n_vertices = len(self.vertices)
        if method == "points":
            # samples kept as (face, barycentric) so they follow a vertices override
            _, self._pt_face, self._pt_bary = trimesh.sample.sample_surface(
                trimesh.Trimesh(self.vertices, self.faces, process=False), int(n_points), seed=seed,
                return_barycentric=True)
            # the model's own sample points, once (a vertices override recomputes them per call)
            self._pts = self._sample_points(self.vertices)
            r = int(point_radius_px)
            self._kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)) if r > 0 else None
            return
        f = self.faces
        # half-edges (3 per face) -> undirected edge id and direction relative to (lo, hi)
        he = np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1).reshape(-1, 2)
        lo, hi = he.min(1), he.max(1)
        key = lo * np.int64(self.n_vertices) + hi
        uniq, inv = np.unique(key, return_inverse=True)
        inv = inv.reshape(-1)
        self._edge_v = np.stack([uniq // self.n_vertices, uniq % self.n_vertices], axis=1)
        self._he_dir = np.where(he[:, 0] == lo, 1.0, -1.0).reshape(-1, 3)
        self._n_edges = len(uniq)
        # Per edge its first two half-edges and the rest (non-manifold edges), so the net
        # weight per edge is two gathers per frame instead of a bincount over all half-edges.
        order = np.argsort(inv, kind="stable")
        count = np.bincount(inv, minlength=self._n_edges)
        start = np.cumsum(count) - count
        pad = 3 * len(f)
        he1 = order[start]
        he2 = np.where(count >= 2, order[np.minimum(start + 1, len(order) - 1)], pad)
        dir_flat = np.append(self._he_dir.reshape(-1), 0.0)
        # net weight of edge e = dir1[e] * sign[face1[e]] + dir2[e] * sign[face2[e]] (+ extras);
        # face index len(f) is a zero pad for edges with one face
        self._face1, self._dir1 = he1 // 3, dir_flat[he1]
        self._face2, self._dir2 = np.where(he2 < pad, he2 // 3, len(f)), dir_flat[he2]
        rank = np.arange(len(order)) - np.repeat(start, count)
        extra = order[rank >= 2]
        self._he_extra_edge = inv[extra]
        self._he_extra_face, self._he_extra_dir = extra // 3, self._he_dir.reshape(-1)[extra]
        self._f = [np.ascontiguousarray(f[:, i]) for i in range(3)]
        self._Vt = np.ascontiguousarray(self.vertices.T)

    # ------------------------------------------------------------------ public
    def render(self, T_cam_obj: np.ndarray, vertices: np.ndarray | None = None):
        """Full silhouette: (mask_full (H', W') bool, offset (ox, oy)); canvas pixel (ox, oy) is
        image pixel (0, 0). T_cam_obj: (4, 4) [m]. vertices: optional (N, 3) [m, object frame]
        replacing the model's (same faces; e.g. another joint configuration). The canvas spans
        the image plus the projection, limited to ``margin`` image sizes around the image."""
        V = self.vertices if vertices is None else np.asarray(vertices, float)
        if self.method == "points":
            return self._render_points(T_cam_obj, V)
        return self._render_raster(T_cam_obj, V)

    def render_visible(self, T_cam_obj: np.ndarray, vertices: np.ndarray | None = None) -> np.ndarray:
        """(H, W) bool silhouette inside the image."""
        full, (ox, oy) = self.render(T_cam_obj, vertices)
        W, H = self.size
        return full[oy:oy + H, ox:ox + W]

    def depth_at(self, T_cam_obj: np.ndarray, pixels: np.ndarray, vertices: np.ndarray | None = None
                 ) -> np.ndarray:
        """Depth z [m] (camera frame) of the object's nearest surface along the rays of image
        pixels (M, 2) [px, OpenCV centres, integer]; inf where the object does not cover the
        pixel centre. Exact per pixel: each covering triangle's plane is intersected with the
        pixel's ray. Triangles crossing the near plane are left out. Cost ~ the triangles' pixel
        area inside the pixels' bounding box (vectorised over triangle-pixel pairs)."""
        px = np.asarray(pixels, np.int64).reshape(-1, 2)
        out = np.full(len(px), np.inf)
        if not len(px):
            return out
        V = self.vertices if vertices is None else np.asarray(vertices, float)
        P = transform_points(np.asarray(T_cam_obj, float), V)
        tri = P[self.faces]                                   # (F, 3, 3) [m, camera]
        tri = tri[(tri[:, :, 2] > self.z_near).all(axis=1)]
        if not len(tri):
            return out
        fx, fy, cx, cy, s = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2], self.K[0, 1]
        u = (fx * tri[..., 0] + s * tri[..., 1]) / tri[..., 2] + cx
        v = fy * tri[..., 1] / tri[..., 2] + cy
        x0, y0 = px.min(axis=0)
        x1, y1 = px.max(axis=0) + 1
        index = np.full((y1 - y0, x1 - x0), -1, np.int64)       # query pixel -> its row in px
        index[px[:, 1] - y0, px[:, 0] - x0] = np.arange(len(px))
        bx0 = np.clip(np.ceil(u.min(1)), x0, x1).astype(np.int64)
        bx1 = np.clip(np.floor(u.max(1)) + 1, x0, x1).astype(np.int64)
        by0 = np.clip(np.ceil(v.min(1)), y0, y1).astype(np.int64)
        by1 = np.clip(np.floor(v.max(1)) + 1, y0, y1).astype(np.int64)
        w, h = bx1 - bx0, by1 - by0
        keep = (w > 0) & (h > 0)
        tri, u, v, bx0, by0, w, h = tri[keep], u[keep], v[keep], bx0[keep], by0[keep], w[keep], h[keep]
        n = w * h
        f = np.repeat(np.arange(len(n)), n)                   # triangle of each pair
        k = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
        qx, qy = bx0[f] + k % w[f], by0[f] + k // w[f]
        q = index[qy - y0, qx - x0]
        sel = q >= 0
        f, qx, qy, q = f[sel], qx[sel], qy[sel], q[sel]
        # inside: the three edge functions of the projected triangle share a sign (or are 0)
        e = [(u[f, (i + 1) % 3] - u[f, i]) * (qy - v[f, i]) - (v[f, (i + 1) % 3] - v[f, i]) * (qx - u[f, i])
             for i in range(3)]
        inside = ((e[0] >= 0) & (e[1] >= 0) & (e[2] >= 0)) | ((e[0] <= 0) & (e[1] <= 0) & (e[2] <= 0))
        f, qx, qy, q = f[inside], qx[inside], qy[inside], q[inside]
        A = tri[f, 0]
        nrm = np.cross(tri[f, 1] - A, tri[f, 2] - A)
        yn = (qy - cy) / fy
        xn = (qx - cx - s * yn) / fx
        den = nrm[:, 0] * xn + nrm[:, 1] * yn + nrm[:, 2]
        ok = np.abs(den) > 1e-15
        z = np.where(ok, np.einsum("ij,ij->i", nrm, A) / np.where(ok, den, 1.0), np.inf)
        np.minimum.at(out, q, np.where(z > 0, z, np.inf))
        return out

    # ------------------------------------------------------------------ raster
    def _canvas(self, x_min, x_max, y_min, y_max):
        """Canvas origin in image pixels (x0, y0) and size (Wc, Hc) covering image + projection."""
        W, H = self.size
        mx, my = int(np.ceil(self.margin * W)), int(np.ceil(self.margin * H))
        x0 = int(max(-mx, min(0, np.floor(x_min))))
        y0 = int(max(-my, min(0, np.floor(y_min))))
        x1 = int(min(W + mx, max(W, np.ceil(x_max) + 1)))
        y1 = int(min(H + my, max(H, np.ceil(y_max) + 1)))
        return x0, y0, x1 - x0, y1 - y0

    def _render_raster(self, T, V):
        T = np.asarray(T, float)
        if V.shape != (self.n_vertices, 3):
            raise InputError(f"vertices shape {V.shape} != model ({self.n_vertices}, 3)")
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        s = self.K[0, 1]
        # camera coordinates row by row: for (N, 3) @ (3, 3) numpy's matmul is ~5x slower
        Vt = self._Vt if V is self.vertices else V.T
        R, t = T[:3, :3], T[:3, 3]
        x = R[0, 0] * Vt[0] + R[0, 1] * Vt[1] + R[0, 2] * Vt[2] + t[0]
        y = R[1, 0] * Vt[0] + R[1, 1] * Vt[1] + R[1, 2] * Vt[2] + t[1]
        z = R[2, 0] * Vt[0] + R[2, 1] * Vt[1] + R[2, 2] * Vt[2] + t[2]
        front = z > self.z_near
        zs = np.where(front, z, 1.0)
        u = (fx * x + s * y) / zs + cx
        v = fy * y / zs + cy
        f0, f1, f2 = self._f
        all_front = bool(front.all())
        if all_front:
            ok, cross = None, None
        else:
            fin0, fin1, fin2 = front[f0], front[f1], front[f2]
            ok = fin0 & fin1 & fin2
            cross = (fin0 | fin1 | fin2) & ~ok
        # signed doubled area of every projected face (only meaningful where ok)
        ua, va = u[f0], v[f0]
        area = (u[f1] - ua) * (v[f2] - va) - (u[f2] - ua) * (v[f1] - va)
        sign = np.empty(len(area) + 1)
        np.sign(area, out=sign[:-1])
        sign[-1] = 0.0
        if ok is not None:
            sign[:-1][~ok] = 0.0
        net = self._dir1 * sign[self._face1]
        net += self._dir2 * sign[self._face2]
        if len(self._he_extra_edge):
            w_ex = self._he_extra_dir * sign[self._he_extra_face]
            net += np.bincount(self._he_extra_edge, weights=w_ex, minlength=self._n_edges)
        sel = np.flatnonzero(net)
        ev = self._edge_v[sel]
        ex0, ey0 = u[ev[:, 0]], v[ev[:, 0]]
        ex1, ey1 = u[ev[:, 1]], v[ev[:, 1]]
        ew = net[sel]
        if cross is not None and cross.any():
            P = np.stack([x, y, z], axis=1)
            cx0, cy0, cx1, cy1, cw = self._clipped_edges(P[self.faces[cross]])
            ex0, ey0 = np.concatenate([ex0, cx0]), np.concatenate([ey0, cy0])
            ex1, ey1 = np.concatenate([ex1, cx1]), np.concatenate([ey1, cy1])
            ew = np.concatenate([ew, cw])
        if len(ew) == 0:
            W, H = self.size
            return np.zeros((H, W), bool), (0, 0)
        xs = np.concatenate([ex0, ex1])
        ys = np.concatenate([ey0, ey1])
        x0, y0, Wc, Hc = self._canvas(xs.min(), xs.max(), ys.min(), ys.max())
        mask = _fill_edges(ex0 - x0, ey0 - y0, ex1 - x0, ey1 - y0, ew, Wc, Hc)
        return mask, (-x0, -y0)

    def _clipped_edges(self, tri: np.ndarray):
        """Edges of triangles (K, 3, 3) [m, camera] clipped to z > z_near, projected, with
        weight +-1 so each clipped polygon counts +1 inside (Sutherland-Hodgman, one plane)."""
        zn = self.z_near
        inside = tri[:, :, 2] > zn
        k = inside.sum(1)
        polys = []
        # one vertex in front: roll it to position 0 -> polygon (A, AB, CA)
        t1 = tri[k == 1]
        if len(t1):
            r = np.argmax(inside[k == 1], axis=1)
            t1 = _roll(t1, r)
            A, B, C = t1[:, 0], t1[:, 1], t1[:, 2]
            polys.append(np.stack([A, _cut(A, B, zn), _cut(C, A, zn)], axis=1))
        # two vertices in front: roll the one behind to position 2 -> polygon (A, B, BC, CA)
        t2 = tri[k == 2]
        if len(t2):
            r = (np.argmin(inside[k == 2], axis=1) + 1) % 3
            t2 = _roll(t2, r)
            A, B, C = t2[:, 0], t2[:, 1], t2[:, 2]
            polys.append(np.stack([A, B, _cut(B, C, zn), _cut(C, A, zn)], axis=1))
        out = [[], [], [], [], []]
        for poly in polys:
            uv = poly[..., :2] / poly[..., 2:3]
            uv = uv @ self.K[:2, :2].T + self.K[:2, 2]
            nxt = np.roll(uv, -1, axis=1)
            # shoelace: orientation of each (convex) clipped polygon
            area = (uv[..., 0] * nxt[..., 1] - nxt[..., 0] * uv[..., 1]).sum(1)
            w = np.repeat(np.sign(area), poly.shape[1])
            out[0].append(uv[..., 0].reshape(-1))
            out[1].append(uv[..., 1].reshape(-1))
            out[2].append(nxt[..., 0].reshape(-1))
            out[3].append(nxt[..., 1].reshape(-1))
            out[4].append(w)
        return tuple(np.concatenate(a) for a in out)

    # ------------------------------------------------------------------ points
    def _sample_points(self, V: np.ndarray) -> np.ndarray:
        """(n_points, 3) surface samples of the mesh with vertices V (N, 3) [m, object frame]."""
        return np.einsum("nk,nkd->nd", self._pt_bary, V[self.faces[self._pt_face]])

    def _render_points(self, T, V):
        # The original method: project sampled surface points and dilate the dots.
        T = np.asarray(T, float)
        if V.shape != (self.n_vertices, 3):
            raise InputError(f"vertices shape {V.shape} != model ({self.n_vertices}, 3)")
        pts = self._pts if V is self.vertices else self._sample_points(V)
        P = transform_points(T, pts)
        P = P[P[:, 2] > self.z_near]
        W, H = self.size
        if len(P) == 0:
            return np.zeros((H, W), bool), (0, 0)
        uv = P[:, :2] / P[:, 2:3] @ self.K[:2, :2].T + self.K[:2, 2]
        px = np.rint(uv).astype(np.int64)
        r = 0 if self._kernel is None else self._kernel.shape[0] // 2
        x0, y0, Wc, Hc = self._canvas(px[:, 0].min() - r, px[:, 0].max() + r, px[:, 1].min() - r,
                                      px[:, 1].max() + r)
        cx, cy = px[:, 0] - x0, px[:, 1] - y0
        keep = (cx >= 0) & (cx < Wc) & (cy >= 0) & (cy < Hc)
        img = np.zeros((Hc, Wc), np.uint8)
        img[cy[keep], cx[keep]] = 1
        if self._kernel is not None:
            img = cv2.dilate(img, self._kernel)
        return img.astype(bool), (-x0, -y0)


def _roll(tri: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Cyclically shift the 3 vertices of each triangle so vertex r[i] comes first (keeps orientation)."""
    idx = (np.arange(3)[None, :] + r[:, None]) % 3
    return np.take_along_axis(tri, idx[:, :, None], axis=1)


def _cut(P: np.ndarray, Q: np.ndarray, zn: float) -> np.ndarray:
    """Point of segments P->Q (K, 3) on the plane z = zn."""
    t = (zn - P[:, 2]) / (Q[:, 2] - P[:, 2])
    return P + t[:, None] * (Q - P)


def _fill_edges(x0, y0, x1, y1, w, Wc: int, Hc: int) -> np.ndarray:
    """(Hc, Wc) bool: pixels (centres at integer coordinates) with non-zero winding number of the
    weighted directed edges (x0, y0) -> (x1, y1) [canvas px]."""
    up = y1 > y0
    ya, yb = np.where(up, y0, y1), np.where(up, y1, y0)
    xa, xb = np.where(up, x0, x1), np.where(up, x1, x0)
    d = np.where(up, w, -w)
    # scanlines j with ya <= j < yb (half-open: a vertex shared by two edges counts once)
    j0 = np.clip(np.ceil(ya), 0, Hc).astype(np.int64)
    j1 = np.clip(np.ceil(yb), 0, Hc).astype(np.int64)
    n = j1 - j0
    keep = n > 0
    if not keep.any():
        return np.zeros((Hc, Wc), bool)
    j0, n, xa, xb, ya, yb, d = j0[keep], n[keep], xa[keep], xb[keep], ya[keep], yb[keep], d[keep]
    total = int(n.sum())
    e = np.repeat(np.arange(len(n)), n)
    start = np.cumsum(n) - n
    j = j0[e] + (np.arange(total) - start[e])
    slope = (xb - xa) / (yb - ya)
    x = xa[e] + (j - ya[e]) * slope[e]
    # crossing at x counts for pixels i > x, i.e. from column floor(x) + 1 on
    col = np.clip(np.floor(x) + 1, 0, Wc).astype(np.int64)
    # accumulate only inside the box of the crossings (the winding is 0 outside it)
    r0, r1 = int(j.min()), int(j.max()) + 1
    c0, c1 = int(col.min()), min(int(col.max()), Wc)
    out = np.zeros((Hc, Wc), bool)
    if c1 <= c0:
        return out
    wb = c1 - c0 + 1
    acc = np.bincount((j - r0) * wb + (col - c0), weights=d[e], minlength=(r1 - r0) * wb)
    # winding = running sum along each row. cv2.integral (2D prefix sum, float64: exact for these
    # integers) is several times faster than np.cumsum(axis=1); row j's running sum is the
    # difference of integral rows j+1 and j, so "winding != 0" is "those rows differ".
    I = cv2.integral(acc.reshape(r1 - r0, wb), sdepth=cv2.CV_64F)
    out[r0:r1, c0:c1] = I[1:, 1:wb] != I[:-1, 1:wb]
    return out


def visible_masks(masks: list[np.ndarray], depth_fns: list) -> list[np.ndarray]:
    """Visible parts of several objects' silhouettes in one image (mutual occlusion).

    masks: per object its (H, W) bool silhouette in the image; depth_fns: per object a function
    pixels (M, 2) [px] -> depth (M,) [m] of its nearest surface (e.g. ``MaskRenderer.depth_at``
    bound to the object's pose). Where silhouettes overlap, a pixel is visible for the object
    with the smallest depth (the lower index on a tie). Returns (H, W) bool per object.
    """
    if len(masks) < 2:
        return [np.asarray(m, bool) for m in masks]
    stack = np.stack([np.asarray(m, bool) for m in masks])
    overlap = stack.sum(axis=0) > 1
    out = [m.copy() for m in stack]
    if not overlap.any():
        return out
    ys, xs = np.nonzero(overlap)
    pix = np.stack([xs, ys], axis=1)
    depth = np.full((len(masks), len(pix)), np.inf)
    for k, (m, fn) in enumerate(zip(stack, depth_fns)):
        inside = m[ys, xs]
        if inside.any():
            d = np.asarray(fn(pix[inside]), float)
            # a silhouette pixel the depth pass misses (an edge or near-plane triangle) is far,
            # not absent: it stays visible only where no other object covers it
            depth[k, inside] = np.where(np.isfinite(d), d, 1e9)
    nearest = np.argmin(depth, axis=0)
    for k in range(len(masks)):
        out[k][ys, xs] = stack[k, ys, xs] & (nearest == k)
    return out

