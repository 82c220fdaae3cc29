"""pupil-apriltags helpers: a Detector that frees in the right order, the quad-threshold
parameters pupil's ctypes wrapper does not expose, and a detected tag's contrast.

Used by ``detect.TagDetector`` (and the baselines / tools that run pupil directly); re-exported
from ``detect`` for them.
"""
from __future__ import annotations

import ctypes

import cv2
import numpy as np
import pupil_apriltags

from .family import tag36h11_bits


class _QuadThreshParams(ctypes.Structure):
    """apriltag's ``apriltag_quad_thresh_params`` (``td->qtp``), which pupil-apriltags' ctypes
    wrapper does not expose. It follows the six fields pupil does declare (nthreads,
    quad_decimate, quad_sigma, refine_edges, decode_sharpening, debug: 28 bytes)."""

    _fields_ = [("min_cluster_pixels", ctypes.c_int), ("max_nmaxima", ctypes.c_int),
                ("critical_rad", ctypes.c_float), ("cos_critical_rad", ctypes.c_float),
                ("max_line_fit_mse", ctypes.c_float), ("min_white_black_diff", ctypes.c_int),
                ("deglitch", ctypes.c_int)]


_QTP_OFFSET = 28


def quad_thresh_params(det) -> "_QuadThreshParams | None":
    """The live ``qtp`` struct of a pupil Detector, or None when its memory does not hold
    apriltag 3's defaults (another library version: the thresholds are then left alone)."""
    q = _QuadThreshParams.from_address(ctypes.addressof(det.tag_detector_ptr.contents) + _QTP_OFFSET)
    ok = (q.min_cluster_pixels == 5 and q.max_nmaxima == 10 and abs(q.max_line_fit_mse - 10.0) < 1e-6
          and q.min_white_black_diff == 5 and abs(q.cos_critical_rad - np.cos(np.radians(10))) < 1e-6)
    if not ok:
        return None
    q.detector = det   # keeps the C struct's owner alive as long as this view
    return q


def tag_contrast(gray: np.ndarray, corners_px: np.ndarray, tag_id: int) -> float:
    """White minus black grey level [0-255] of one detected tag36h11: the median of its white
    cells' centres minus that of its black cells' (the tag's bitmap mapped onto the image by
    the corners' homography). gray (H, W) uint8; corners_px (4, 2) [px, OpenCV centres, pupil
    order]. NaN when a cell centre falls outside the image."""
    bits = tag36h11_bits(tag_id)   # InputError for ids outside the family
    n = bits.shape[0]
    H = cv2.getPerspectiveTransform(_BITS_SQUARE * n, np.asarray(corners_px, np.float32))
    p = cv2.perspectiveTransform(_CELL_CENTRES[n][None], H)[0]
    xi, yi = np.rint(p[:, 0]).astype(np.int64), np.rint(p[:, 1]).astype(np.int64)
    h, w = gray.shape
    if xi.min() < 0 or yi.min() < 0 or xi.max() >= w or yi.max() >= h:
        return float("nan")
    v = gray[yi, xi].astype(np.float64)
    b = bits.ravel()
    return float(np.median(v[b]) - np.median(v[~b]))


# the tag square in bit units, pupil corner order (BL, BR, TR, TL of the upright tag; y down)
_BITS_SQUARE = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], np.float32)
_CELL_CENTRES = {8: np.stack(np.meshgrid(np.arange(8) + 0.5, np.arange(8) + 0.5), -1)
                 .reshape(-1, 2).astype(np.float32)}


def pupil_detector(**kwargs):
    """A ``pupil_apriltags.Detector`` whose destructor frees in the right order.

    pupil-apriltags' ``Detector.__del__`` destroys the tag family first and the detector after
    it, but ``apriltag_detector_destroy`` still walks the family's decode tables (use after
    free): after a frame with many quad candidates this segfaults at garbage collection or at
    interpreter exit (measured: a 4K noise frame, exit code 139 every time; with this order 0).
    """
    class _Detector(pupil_apriltags.Detector):
        def __del__(self):
            if getattr(self, "tag_detector_ptr", None) is None:
                return
            self.libc.apriltag_detector_destroy.restype = None
            self.libc.apriltag_detector_destroy(self.tag_detector_ptr)
            self.tag_detector_ptr = None
            for family, tf in self.tag_families.items():
                destroy = getattr(self.libc, f"{family}_destroy")
                destroy.restype = None
                destroy(tf)

    return _Detector(**kwargs)


def subpix_corners(gray: np.ndarray, c: np.ndarray) -> np.ndarray:
    """cv2.cornerSubPix on the full-resolution image; window ~1/8 of the tag edge."""
    edge = float(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1).min())
    win = int(np.clip(edge / 8.0, 2, 10))
    pts = c.astype(np.float32).reshape(-1, 1, 2).copy()
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 40, 0.001)
    cv2.cornerSubPix(gray, pts, (win, win), (-1, -1), crit)
    out = pts.reshape(4, 2).astype(float)
    # cornerSubPix may wander to another corner on a blurred image: keep the pupil corner then
    bad = np.linalg.norm(out - c, axis=1) > max(1.5, 0.1 * edge)
    out[bad] = c[bad]
    return out


def longest_edge(c: np.ndarray) -> float:
    """Longest side [px] of a quad c (4, 2)."""
    return float(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1).max())
