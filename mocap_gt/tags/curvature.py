"""Correct tag corners for the straight-edge fit of a detector that knows no lens distortion.

pupil-apriltags finds a tag's corners by fitting a straight line to each of its four outer edges
in the (distorted) image and intersecting neighbouring lines. Through a lens with radial
distortion the edges are curved, so the fitted lines meet off the true corners: measured on the
synthetic GoPro-like 4K lens (``studies/corner_offset_study.py``), a 300 px tag 300-900 px from
the principal point has its corners 0.35-0.9 px off, a 600 px tag up to 7 px, pointing away from
the image centre; a 100 px tag 0.04-0.11 px. The error is geometric, so it can be undone
exactly: find the corners whose straight-edge fit gives what the detector reported.

Written here because no library models it: pupil-apriltags has no camera model, and OpenCV's
undistortPoints maps points, not line fits.

Model of the fit (apriltag's ``refine_edges``): each edge a -> b is sampled at
alpha = (1 + s) / (n + 1), s < n = max(16, |b - a| / 8), the samples' total-least-squares line is
taken, and corner i is the intersection of the lines of edges i-1 and i. Here the samples lie on
the true (straight in undistorted normalised coordinates) edge, projected through the lens.
"""
from __future__ import annotations

import numpy as np


def _samples_per_edge(corners_px: np.ndarray) -> np.ndarray:
    """(T, 4) int: apriltag's sample count max(16, edge length / 8) of edges e -> e + 1."""
    length = np.linalg.norm(np.roll(corners_px, -1, axis=1) - corners_px, axis=2)
    return np.maximum(16, (length / 8).astype(int))


def _fit_from_norm(camera, xy: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Straight-edge fit (T, 4, 2) [px] of tags with undistorted normalised corners xy (T, 4, 2),
    n (T, 4) samples per edge (see the module doc)."""
    T = len(xy)
    a, b = xy, np.roll(xy, -1, axis=1)                       # edge e: corner e -> e + 1
    nmax = int(n.max())
    s = np.arange(nmax)
    w = (s[None, None, :] < n[..., None]).astype(float)      # (T, 4, nmax) 1 = a sample
    alpha = np.where(w > 0, (1.0 + s[None, None, :]) / (n[..., None] + 1.0), 0.5)
    p = alpha[..., None] * a[:, :, None, :] + (1 - alpha[..., None]) * b[:, :, None, :]
    uv, _ = camera.project(np.concatenate([p.reshape(-1, 2), np.ones((p.size // 2, 1))], axis=1))
    uv = uv.reshape(T, 4, nmax, 2)
    # total-least-squares line of each edge: centroid and the covariance's major axis
    m = (w[..., None] * uv).sum(2) / w.sum(-1)[..., None]    # (T, 4, 2)
    d = uv - m[:, :, None, :]
    cxx = (w * d[..., 0] ** 2).sum(-1)
    cyy = (w * d[..., 1] ** 2).sum(-1)
    cxy = (w * d[..., 0] * d[..., 1]).sum(-1)
    th = 0.5 * np.arctan2(2 * cxy, cxx - cyy)
    nrm = np.stack([-np.sin(th), np.cos(th)], axis=-1)        # unit normal (T, 4, 2)
    off = (nrm * m).sum(-1)                                   # line: nrm . x = off
    # corner i = the lines of edges i-1 and i
    A = np.stack([np.roll(nrm, 1, axis=1), nrm], axis=-2)    # (T, 4, 2, 2)
    rhs = np.stack([np.roll(off, 1, axis=1), off], axis=-1)[..., None]
    return np.linalg.solve(A, rhs)[..., 0]


def straight_fit_corners(camera, corners_px: np.ndarray) -> np.ndarray:
    """What a straight-edge quad fit reports for tags whose TRUE corners are ``corners_px``.

    camera: mocap_gt.core.camera.Camera of the image; corners_px (T, 4, 2) [px, OpenCV pixel centres,
    distorted image], each tag's corners in order around the quad (any start, either direction).
    Returns (T, 4, 2) [px]: the intersections of the lines fitted to the projected curved edges.
    """
    c = np.asarray(corners_px, float).reshape(-1, 4, 2)
    if len(c) == 0:
        return c.copy()
    xy, _ = camera.normalize(c.reshape(-1, 2))
    return _fit_from_norm(camera, xy.reshape(-1, 4, 2), _samples_per_edge(c))


def correct_edge_curvature(camera, corners_px: np.ndarray, iters: int = 2,
                           eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """The corners whose straight-edge fit equals the detected ``corners_px`` (T, 4, 2) [px,
    OpenCV centres, distorted image].

    Returns (corners_px (T, 4, 2) [px], corners_norm (T, 4, 2) undistorted normalised
    coordinates, NaN where the detection is outside the model's domain). Solved in normalised
    coordinates: x <- x + J^-1 (detected - F(x)), J the projection's Jacobian at the detected
    corners (finite differences), F the straight-edge fit of the tag with corners x; F is the
    projection plus a small smooth term, so two steps leave < 1e-3 px on the 4K test lens.
    One ``normalize`` and iters + 2 ``project`` calls for all tags of a frame together.
    A camera without distortion (pinhole, or radtan with zero coefficients) returns the
    detections themselves.
    """
    det = np.asarray(corners_px, float).reshape(-1, 4, 2)
    T = len(det)
    xy0, _ = camera.normalize(det.reshape(-1, 2))
    if T == 0 or (camera.model.startswith("pinhole") and camera.model != "pinhole-equi"
                  and not any(camera.distortion)):
        return det.copy(), xy0.reshape(-1, 4, 2)
    # J (4T, 2, 2) of uv(x, y) at the detected corners, by forward differences
    q = np.repeat(np.concatenate([xy0, np.ones((4 * T, 1))], axis=1)[:, None, :], 3, axis=1)
    q[:, 1, 0] += eps
    q[:, 2, 1] += eps
    uv, _ = camera.project(q.reshape(-1, 3))
    uv = uv.reshape(-1, 3, 2)
    J = np.stack([uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]], axis=-1) / eps   # columns d/dx, d/dy
    Jinv = np.linalg.inv(J)
    n = _samples_per_edge(det)
    x = xy0.reshape(T, 4, 2).copy()
    for _ in range(int(iters)):
        r = (det - _fit_from_norm(camera, x, n)).reshape(-1, 2, 1)
        x = x + (Jinv @ r).reshape(T, 4, 2)
    uv, _ = camera.project(np.concatenate([x.reshape(-1, 2), np.ones((4 * T, 1))], axis=1))
    return uv.reshape(T, 4, 2), x
