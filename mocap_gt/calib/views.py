"""Choosing the views of a calibration: spread (where each view puts the board in the image),
motion blur and sharpness of each view, information gain on the intrinsics.
"""
from __future__ import annotations

import cv2
import numpy as np

from .target_detect import is_aprilgrid
from .uncertainty import image_grid, projection_jacobian


def _homography(obs) -> np.ndarray | None:
    if obs.n_points < 4:
        return None
    H, _ = cv2.findHomography(obs.object_points[:, :2], obs.image_points, 0)
    return H


def view_descriptor(obs, board_outline: np.ndarray) -> np.ndarray | None:
    """(8,) image-normalised pixel positions of the board's 4 outer corners under the view's
    homography; None when no homography can be fitted."""
    H = _homography(obs)
    if H is None or not np.all(np.isfinite(H)):
        return None
    w, h = obs.image_size
    p = cv2.perspectiveTransform(board_outline.reshape(-1, 1, 2).astype(np.float64), H).reshape(4, 2)
    if not np.all(np.isfinite(p)):
        return None
    return (p / np.array([w, h], float)).ravel()


def board_outline(target) -> np.ndarray:
    """(4, 2) [m] outer corners of the target's points in the target plane."""
    if is_aprilgrid(target):
        pts = np.concatenate([np.asarray(v) for v in target.object_points().values()])
    else:
        pts = np.asarray(target.object_points()).reshape(-1, 3)
    x0, y0 = pts[:, :2].min(0)
    x1, y1 = pts[:, :2].max(0)
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


def select_views(observations: list, target, max_views: int, min_distance: float) -> list[int]:
    """Indices of at most ``max_views`` well-spread observations (greedy farthest point on
    :func:`view_descriptor`, weighted by the square root of the corner count)."""
    outline = board_outline(target)
    desc, idx = [], []
    for i, o in enumerate(observations):
        d = view_descriptor(o, outline)
        if d is not None:
            desc.append(d)
            idx.append(i)
    if not idx:
        return []
    D = np.array(desc)
    npts = np.array([observations[i].n_points for i in idx], float)
    weight = np.sqrt(npts / npts.max())
    chosen = [int(np.argmax(npts))]
    mind = np.linalg.norm(D - D[chosen[0]], axis=1)
    while len(chosen) < max_views:
        score = mind * weight
        score[chosen] = -1
        k = int(np.argmax(score))
        if score[k] < 0 or mind[k] < min_distance:
            break  # all chosen, or the rest are near-duplicates of chosen views
        chosen.append(k)
        mind = np.minimum(mind, np.linalg.norm(D - D[k], axis=1))
    return sorted(idx[k] for k in chosen)


# ---------------------------------------------------------------------------- blur
def _side_width(gray: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(transition width [px], contrast [grey levels]) of the step edge along the tag side
    a -> b (2,) [px]: mean of 7 intensity profiles across the middle of the side (clear of the
    grid's corner squares), the distance between its 10 % and 90 % crossings (interpolated)."""
    d = b - a
    L = float(np.linalg.norm(d))
    if L < 8:
        return float("nan"), 0.0
    n = np.array([-d[1], d[0]]) / L
    R = float(np.clip(0.12 * L, 3.0, 25.0))    # inside the 2-bit black border and the white gap
    off = np.arange(-R, R + 1e-9, 0.5)
    s = np.linspace(0.3, 0.7, 7)
    pts = a + s[:, None, None] * d + off[None, :, None] * n      # (7, M, 2)
    m = pts.astype(np.float32)
    prof = cv2.remap(gray, m[..., 0], m[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).astype(np.float64).mean(0)
    k = max(2, len(off) // 6)
    lo, hi = prof[:k].mean(), prof[-k:].mean()
    c = abs(hi - lo)
    if c < 15:
        return float("nan"), c
    p = (prof - lo) / (hi - lo)
    return 0.5 * (_crossing(p, 0.9) - _crossing(p, 0.1)), c


def _crossing(p: np.ndarray, level: float) -> float:
    """Sample position (fractional) where the rising profile p first reaches ``level``,
    searching outwards from its middle crossing of 0.5 (noise at the ends is ignored)."""
    mid = int(np.argmin(np.abs(p - 0.5)))
    if level > 0.5:
        k = mid + int(np.argmax(p[mid:] >= level)) if np.any(p[mid:] >= level) else len(p) - 1
        j = max(k - 1, 0)
    else:
        below = np.flatnonzero(p[:mid + 1] <= level)
        k = int(below[-1]) + 1 if len(below) else 0
        j = max(k - 1, 0)
    if k == j or p[k] == p[j]:
        return float(k)
    return j + (level - p[j]) / (p[k] - p[j])


def edge_width(gray: np.ndarray, obs, max_tags: int = 8) -> tuple[float, float]:
    """(width [px], contrast [grey levels]) of a view's tag edges: the 10-90 % transition
    width of the outer sides of up to ``max_tags`` tags (spread over the view's tags), the
    median over tags for each of the two side directions of a tag, the larger of the two (a
    motion smears the edges across it most). A sharp edge behind a lens of Gaussian PSF sigma
    is 2.56 sigma wide; a motion of L px during the exposure adds ~0.8 L across its direction.
    NaN for views without tags (checkerboards: no tag corners are kept)."""
    tags = sorted(obs.tag_corners_px)
    if not tags:
        return float("nan"), 0.0
    pick = [tags[i] for i in np.unique(np.linspace(0, len(tags) - 1, min(max_tags, len(tags))).round().astype(int))]
    wa, wb, cs = [], [], []
    for t in pick:
        c = np.asarray(obs.tag_corners_px[t], float)
        for j, bucket in ((0, wa), (1, wb), (2, wa), (3, wb)):
            w, con = _side_width(gray, c[j], c[(j + 1) % 4])
            if np.isfinite(w):
                bucket.append(w)
                cs.append(con)
    if not wa and not wb:
        return float("nan"), 0.0
    med = [float(np.median(b)) for b in (wa, wb) if b]
    return max(med), float(np.median(cs))


def motion_blur_px(observations: list, exposure_s: float, max_dt: float = 0.25) -> np.ndarray:
    """(N,) target motion during the exposure [px] of each observation: the 90th percentile of
    its corners' image speed against the neighbouring examined frames (the mean of the
    previous and next when both are within ``max_dt`` [s]) times ``exposure_s``. NaN without a
    neighbour sharing corners."""
    n = len(observations)
    order = np.argsort([o.time_s for o in observations])
    out = np.full(n, np.nan)

    def speed(a, b):
        dt = abs(b.time_s - a.time_s)
        if dt <= 0 or dt > max_dt or a.n_points == 0 or b.n_points == 0:
            return np.nan
        common, ia, ib = np.intersect1d(a.point_ids, b.point_ids, return_indices=True)
        if len(common) < 4:
            return np.nan
        v = np.linalg.norm(a.image_points[ia] - b.image_points[ib], axis=1) / dt
        return float(np.percentile(v, 90))

    for r, i in enumerate(order):
        s = [speed(observations[i], observations[order[r + k]]) for k in (-1, 1)
             if 0 <= r + k < n]
        s = [x for x in s if np.isfinite(x)]
        if s:
            out[i] = float(np.mean(s)) * exposure_s
    return out


# ---------------------------------------------------------------------------- information gain
def projection_weight(cam, nx: int = 24) -> np.ndarray:
    """(ni, ni) mean over a grid of image pixels of A^T A, A = d uv / d intrinsics (2, ni) of the
    pixel's ray: trace(M C) is the mean projection variance [px^2] over the image of an
    intrinsics covariance C."""
    u, v = image_grid(cam.resolution, nx)
    uu, vv = np.meshgrid(u, v)
    rays, ok = cam.unproject(np.stack([uu.ravel(), vv.ravel()], 1))
    A, _ = projection_jacobian(cam, rays[ok])
    return np.einsum("nji,njk->ik", A, A) / max(int(ok.sum()), 1)


def greedy_select(info: np.ndarray, max_views: int, *, weight=None, descriptors=None,
                  min_distance: float = 0.0, criterion: str = "projection",
                  M: np.ndarray | None = None, fill: bool = False) -> list[int]:
    """Indices of at most ``max_views`` views picked one at a time by what each adds to the
    intrinsics' estimate. info: (K, ni, ni) per-view information (:func:`view_information`);
    weight: (K,) factor on each (e.g. 1 / relative corner variance of a blurred view);
    criterion "projection": the view that most lowers the mean projection variance over the
    image, trace(M (sum info)^-1) (M from :func:`projection_weight`); "d-optimal": the view
    that most raises log det(sum info). A weak prior (1e-6 of the mean information's diagonal)
    keeps the first steps defined. Views within ``min_distance`` of a picked one in
    ``descriptors`` (K, d) are near-duplicates and not picked while distinct views remain; with
    ``fill`` the selection then goes on among the near-duplicates (by the same criterion) until
    ``max_views`` are picked (a short recording with few distinct holds: the frames of one hold
    still carry their own noise, though not independent of each other's; calib_trust.md)."""
    K, ni, _ = info.shape
    I = info * (1.0 if weight is None else np.asarray(weight, float)[:, None, None])
    prior = np.diag(1e-6 * np.maximum(np.abs(np.einsum("kii->i", I)) / max(K, 1), 1e-12))
    acc = prior.copy()
    alive = np.ones(K, bool)
    chosen = []
    scale = 1.0 / np.sqrt(np.diag(prior))           # condition the inverses
    S = scale[:, None] * scale[None, :]
    Ms = None if M is None else M * S              # trace(M T^-1) = trace(DMD (DTD)^-1)
    unpicked = np.ones(K, bool)
    while len(chosen) < max_views and (alive.any() or (fill and unpicked.any())):
        cand = np.flatnonzero(alive if alive.any() else unpicked)
        T = (acc[None] + I[cand]) * S
        if criterion == "d-optimal":
            score = np.linalg.slogdet(T)[1]
        else:
            try:
                Tinv = np.linalg.inv(T)
            except np.linalg.LinAlgError:
                Tinv = np.linalg.pinv(T)
            score = -np.einsum("ij,kji->k", Ms, Tinv)
        k = int(cand[int(np.argmax(score))])
        chosen.append(k)
        acc = acc + I[k]
        alive[k] = unpicked[k] = False
        if descriptors is not None and min_distance > 0:
            alive &= np.linalg.norm(descriptors - descriptors[k], axis=1) >= min_distance
    return sorted(chosen)


def view_blur(observations: list, exposure_s: float | None = None) -> dict[str, np.ndarray]:
    """Blur figures of each observation [px]: "edge" = the edge width beyond the sharpest
    views' (10th percentile of ``edge_width_px``), sqrt(w^2 - w_ref^2) / 0.8 (the length of a
    motion that widens a lens-limited edge that much); "motion" = :func:`motion_blur_px` when the
    exposure [s] is known (else NaN); "blur" = the larger of the two (NaN when neither)."""
    w = np.array([getattr(o, "edge_width_px", np.nan) for o in observations], float)
    ref = np.nanpercentile(w, 10) if np.isfinite(w).any() else np.nan
    edge = np.sqrt(np.maximum(w ** 2 - ref ** 2, 0.0)) / 0.8
    motion = (motion_blur_px(observations, exposure_s) if exposure_s
              else np.full(len(observations), np.nan))
    with np.errstate(invalid="ignore"):
        blur = np.fmax(edge, motion)
    return {"edge": edge, "motion": motion, "blur": blur, "edge_ref_px": ref}
