"""Choosing the views of a calibration: spread (where each view puts the board in the image),
motion blur and sharpness of each view, information gain on the intrinsics.
"""
from __future__ import annotations

import cv2
import numpy as np

from .target_detect import is_aprilgrid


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
        if mind[k] < min_distance:
            break  # the rest are near-duplicates of chosen views
        chosen.append(k)
        mind = np.minimum(mind, np.linalg.norm(D - D[k], axis=1))
    return sorted(idx[k] for k in chosen)
