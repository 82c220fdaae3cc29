"""Calibration-target detection: Kalibr aprilgrid (tag36h11, 2-bit border) and checkerboard.

Aprilgrid detection uses the ``aprilgrid`` package (quad finder + tag36h11 decoder for 2-bit
borders): on the real EuRoC frames it finds 36/36 tags where OpenCV's ArucoDetector
(DICT_APRILTAG_36h11, markerBorderBits=2) finds 26-35 (measured, see the calibration report
of issue 3). Around it we follow Kalibr's rules (kalibr.md §3):

* the quad finder runs on a decimated copy of large images (longest side <= ``detect_max_side``,
  default 1000 px as the package's own threshold; on synthetic 4K frames it found more tags
  than 1280 or 1600 px, and is faster);
  the corners are then refined at full resolution with ``cv2.cornerSubPix`` (X-junctions thanks
  to the grid's corner squares). The refinement runs on a lightly smoothed image (Gaussian,
  sigma 1 px) with a window that scales with the tag size in pixels; on the EuRoC frames this
  lowers the PnP RMS with the published intrinsics (e.g. 0.253 -> 0.243 px).
* a tag is dropped when any corner lies within ``border_px`` (4) of the image border;
* a corner is marked unobserved when the refinement moved it by more than sqrt(1.5) pixels of
  the detection image (Kalibr: 1.5 px^2 on its full-resolution detections);
* a view is usable only with at least ``min_tags`` tags (Kalibr's calibrator: max(rows, cols)+1).

Checkerboards use ``cv2.findChessboardCorners`` (adaptive threshold, normalise, filter quads, as
Kalibr) on the decimated image and ``cv2.cornerSubPix`` at full resolution, with a window and a
pre-smoothing sized from the local square size (:func:`_refine_checkerboard`); the whole board
must be seen.

Pixel coordinates everywhere are OpenCV's: integer values are pixel centres. The ``aprilgrid``
package's corners come from contour pixels refined by cv2.cornerSubPix, i.e. already in this
convention (no 0.5 px shift, unlike pupil-apriltags); checked on exact synthetic frames (mean
corner error < 0.03 px, tests/test_calib_detect.py). A pixel (i, j)
of an image decimated by a factor ``r`` (small = r * full) covers full-resolution coordinates
[(i - 0.5) / r, (i + 0.5) / r), so small coordinates map as ``full = (small + 0.5) / r - 0.5``.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..core.errors import InputError, MocapGtError

#: Tag family and border of Kalibr's aprilgrid (the only one Kalibr detects).
APRILGRID_FAMILY = "tag36h11"
APRILGRID_BORDER_BITS = 2
#: The install step for the ``aprilgrid`` package. pyproject.toml cannot declare it: its
#: opencv-python dependency would shadow opencv-contrib-python-headless, so it is installed
#: without dependencies (dev/install.sh does it).
APRILGRID_INSTALL = "python -m pip install --no-deps 'aprilgrid>=0.5'"

_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.001)


def is_aprilgrid(target) -> bool:
    return hasattr(target, "tag_rows")


def target_description(target) -> str:
    """One phrase naming what the detector looks for (used in error messages)."""
    if is_aprilgrid(target):
        return (f"aprilgrid {APRILGRID_FAMILY}, {APRILGRID_BORDER_BITS}-bit border, "
                f"{target.tag_rows}x{target.tag_cols} tags of {target.tag_size} m")
    return f"checkerboard with {target.rows}x{target.cols} inner corners"


@dataclass(frozen=True)
class TargetObservation:
    """The target as seen in one frame.

    point_ids: (N,) int. aprilgrid: ``4 * tag_id + j``, j = Kalibr corner 0..3 (BL, BR, TR, TL
    of the tag in the target frame); checkerboard: index into ``target.object_points()``.
    image_points: (N, 2) float64 [px, OpenCV centres], refined. object_points: (N, 3) [m],
    target frame. Only observed corners are listed (those that passed the refinement check).
    tag_ids: tags kept (aprilgrid; sorted), () for a checkerboard. n_found: tags (aprilgrid) or
    boards (checkerboard, 0/1) the detector found before the border rule. usable: enough tags
    for calibration.
    """

    frame: int
    time_s: float
    image_size: tuple
    point_ids: np.ndarray
    image_points: np.ndarray
    object_points: np.ndarray
    tag_ids: tuple = ()
    n_found: int = 0
    usable: bool = False
    rejected_corners: int = 0
    tag_corners_px: dict = field(default_factory=dict, repr=False)  # tag id -> (4, 2), all four
    edge_width_px: float = float("nan")  # 10-90 % width of the tag edges (views.edge_width)
    contrast: float = float("nan")       # black-white step of the tag edges [grey levels]

    @property
    def n_points(self) -> int:
        return int(len(self.point_ids))

    def to_json(self, target) -> dict:
        """JSON-ready dict: per tag its four refined corners [px], target points [m] and which
        corners passed the refinement check (aprilgrid); or the board corners (checkerboard)."""
        out = {"frame": self.frame, "time_s": round(float(self.time_s), 6),
               "usable": bool(self.usable), "n_points": self.n_points}
        if is_aprilgrid(target):
            obj = target.object_points()
            observed = set(int(i) for i in self.point_ids)
            out["tags"] = [
                {"id": int(t),
                 "corners_px": np.round(self.tag_corners_px[t], 4).tolist(),
                 "target_points": np.asarray(obj[t]).round(9).tolist(),
                 "observed": [4 * t + j in observed for j in range(4)]}
                for t in self.tag_ids]
        else:
            out["corners_px"] = np.round(self.image_points, 4).tolist()
            out["target_points"] = self.object_points.round(9).tolist()
        return out


def _decimation(shape, max_side: int) -> float:
    s = max(shape[:2])
    return 1.0 if s <= max_side else max_side / s


def _resize(gray: np.ndarray, r: float) -> np.ndarray:
    if r == 1.0:
        return gray
    return cv2.resize(gray, None, fx=r, fy=r, interpolation=cv2.INTER_AREA)


def _to_full(pts_small: np.ndarray, r: float) -> np.ndarray:
    return pts_small if r == 1.0 else (pts_small + 0.5) / r - 0.5


def _inside(c: np.ndarray, w: int, h: int, b: float) -> bool:
    """All points c (N, 2) [px] at least ``b`` px inside a w x h image (pixel centres 0..w-1)."""
    return bool(np.all((c[:, 0] >= b) & (c[:, 0] <= w - 1 - b) & (c[:, 1] >= b)
                       & (c[:, 1] <= h - 1 - b)))


def _as_gray_u8(img: np.ndarray) -> np.ndarray:
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.dtype != np.uint8:
        raise InputError(f"images must be 8- or 16-bit, got {img.dtype}")
    return img


class TargetDetector:
    """Detect one calibration target (from ``kalibr.read_target``) in grey images.

    One detector per thread is safest (it holds no per-image state, but the aprilgrid package
    gives no thread-safety promise).
    """

    def __init__(self, target, *, min_tags: int | None = None, border_px: float = 4.0,
                 max_subpix_disp: float = math.sqrt(1.5), detect_max_side: int = 1000):
        self.target = target
        self.border_px = float(border_px)
        self.max_subpix_disp = float(max_subpix_disp)
        self.detect_max_side = int(detect_max_side)
        if is_aprilgrid(target):
            try:
                from aprilgrid import Detector  # optional dependency: see APRILGRID_INSTALL
            except ImportError:
                raise MocapGtError("aprilgrid targets need the 'aprilgrid' package, which is not "
                                   f"installed: run  {APRILGRID_INSTALL}  (no dependencies, so that "
                                   "OpenCV stays the contrib build; dev/install.sh does it)",
                                   file=getattr(target, "path", None)) from None

            self._ag = Detector("t36h11")
            self._obj = {int(k): np.asarray(v, float) for k, v in target.object_points().items()}
            self.min_tags = (max(target.tag_rows, target.tag_cols) + 1) if min_tags is None \
                else int(min_tags)
        else:
            self._ag = None
            self._obj_cb = np.asarray(target.object_points(), float).reshape(-1, 3)
            self.min_tags = 1

    # ------------------------------------------------------------------ public
    def detect(self, image: np.ndarray, frame: int = 0, time_s: float = 0.0) -> TargetObservation:
        """Detect the target in ``image`` (H, W) uint8/uint16 grey (or BGR)."""
        gray = _as_gray_u8(image)
        if self._ag is not None:
            return self._detect_aprilgrid(gray, frame, time_s)
        return self._detect_checkerboard(gray, frame, time_s)

    # ------------------------------------------------------------------ aprilgrid
    def _find_tags(self, gray: np.ndarray) -> tuple[list[tuple[int, np.ndarray]], float]:
        """Tags found by the aprilgrid quad finder + decoder on the decimated image.

        Returns ([(tag_id, corners (4, 2) in full-resolution px, Kalibr corner order)], r)."""
        from aprilgrid.detector import filter_duplicate_detections

        r = _decimation(gray.shape, self.detect_max_side)
        small = _resize(gray, r)
        blur = cv2.GaussianBlur(small, (3, 3), 1)
        quads = self._ag.apriltag_quad_thresh(blur)
        quads = [cv2.cornerSubPix(blur, q.astype(np.float32), (5, 5), (-1, -1), _SUBPIX_CRITERIA)
                 for q in quads]
        dets = filter_duplicate_detections(self._ag.tag_family.decodeQuad(quads, small))
        n_tags = len(self._obj)
        out = []
        for d in dets:
            tid = int(d.tag_id)
            if tid >= n_tags:  # Kalibr: ids beyond the grid are faulty detections
                continue
            # aprilgrid returns the corners in Kalibr's order (BL, BR, TR, TL of the tag);
            # checked against the EuRoC frames with the published intrinsics.
            c = np.asarray(d.corners, np.float64).reshape(4, 2)
            out.append((tid, _to_full(c, r)))
        return out, r

    def _detect_aprilgrid(self, gray, frame, time_s) -> TargetObservation:
        h, w = gray.shape
        found, r = self._find_tags(gray)
        b = self.border_px
        kept = [(t, c) for t, c in found if _inside(c, w, h, b)]
        kept.sort(key=lambda tc: tc[0])
        usable = len(kept) >= self.min_tags
        ids, img_pts, obj_pts, tag_corners = [], [], [], {}
        rejected = 0
        if kept:
            g = min(float(self.target.tag_spacing), 0.2)
            max_disp = self.max_subpix_disp / r
            for t, c in kept:
                side = float(np.mean(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)))
                # clean X-junction radius ~ min(spacing, border 0.2) * side; stay inside it
                half = int(np.clip(0.75 * g * side, 2, 15))
                ref = _refine_smoothed(gray, c, half)
                tag_corners[t] = ref
                ok = np.linalg.norm(ref - c, axis=1) <= max_disp
                rejected += int(np.sum(~ok))
                for j in np.flatnonzero(ok):
                    ids.append(4 * t + j)
                    img_pts.append(ref[j])
                    obj_pts.append(self._obj[t][j])
        return TargetObservation(
            frame=int(frame), time_s=float(time_s), image_size=(w, h),
            point_ids=np.asarray(ids, int), image_points=np.asarray(img_pts, float).reshape(-1, 2),
            object_points=np.asarray(obj_pts, float).reshape(-1, 3),
            tag_ids=tuple(t for t, _ in kept), n_found=len(found), usable=bool(usable),
            rejected_corners=rejected, tag_corners_px=tag_corners)

    # ------------------------------------------------------------------ checkerboard
    def _detect_checkerboard(self, gray, frame, time_s) -> TargetObservation:
        h, w = gray.shape
        tgt = self.target
        pattern = (int(tgt.cols), int(tgt.rows))
        r = _decimation(gray.shape, self.detect_max_side)
        small = _resize(gray, r)
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FILTER_QUADS
        ok, corners = cv2.findChessboardCorners(small, pattern, flags=flags)
        empty = TargetObservation(int(frame), float(time_s), (w, h), np.zeros(0, int),
                                  np.zeros((0, 2)), np.zeros((0, 3)))
        if not ok:
            return empty
        c = corners.reshape(-1, 2).astype(np.float64)
        if r != 1.0:
            c = cv2.cornerSubPix(small, c.astype(np.float32).reshape(-1, 1, 2), (5, 5), (-1, -1),
                                 _SUBPIX_CRITERIA).reshape(-1, 2).astype(np.float64)
            c = _to_full(c, r)
        if not _inside(c, w, h, self.border_px):
            return dataclasses.replace(empty, n_found=1)
        # Kalibr checks no refinement displacement on checkerboards: all corners observed.
        ref = _refine_checkerboard(gray, c, pattern[1], pattern[0])
        idx = np.arange(len(ref))
        return TargetObservation(
            frame=int(frame), time_s=float(time_s), image_size=(w, h), point_ids=idx,
            image_points=ref, object_points=self._obj_cb, n_found=1, usable=True)


def _refine_smoothed(gray: np.ndarray, corners: np.ndarray, half: int) -> np.ndarray:
    """cv2.cornerSubPix of ``corners`` (K, 2) [px] on a Gaussian-smoothed (sigma 1 px) copy of
    the region around them only (cheaper than smoothing a whole 4K frame)."""
    h, w = gray.shape
    pad = half + 8
    x0 = max(int(np.floor(corners[:, 0].min())) - pad, 0)
    y0 = max(int(np.floor(corners[:, 1].min())) - pad, 0)
    x1 = min(int(np.ceil(corners[:, 0].max())) + pad + 1, w)
    y1 = min(int(np.ceil(corners[:, 1].max())) + pad + 1, h)
    patch = cv2.GaussianBlur(gray[y0:y1, x0:x1], (0, 0), 1.0)
    c = (corners - (x0, y0)).astype(np.float32).reshape(-1, 1, 2)
    ref = cv2.cornerSubPix(patch, c, (half, half), (-1, -1), _SUBPIX_CRITERIA)
    return ref.reshape(-1, 2).astype(np.float64) + (x0, y0)


def local_square_px(corners: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """(rows * cols,) local square size [px] at each corner of a checkerboard grid: the mean
    distance to its grid neighbours. corners: (rows * cols, 2) [px], row-major."""
    g = corners.reshape(rows, cols, 2)
    tot = np.zeros((rows, cols))
    cnt = np.zeros((rows, cols))
    dx = np.linalg.norm(np.diff(g, axis=1), axis=2)   # (rows, cols - 1)
    dy = np.linalg.norm(np.diff(g, axis=0), axis=2)   # (rows - 1, cols)
    tot[:, :-1] += dx
    tot[:, 1:] += dx
    cnt[:, :-1] += 1
    cnt[:, 1:] += 1
    tot[:-1] += dy
    tot[1:] += dy
    cnt[:-1] += 1
    cnt[1:] += 1
    return (tot / np.maximum(cnt, 1)).ravel()


#: checkerboard refinement: cornerSubPix half window = this fraction of the local square size
#: (the window, 0.6 squares wide, stays inside the clean X-junction), Gaussian pre-smoothing
#: sigma = half window / 3 (0.1 squares)
CHECKER_HALF_WINDOW = 0.3
CHECKER_HALF_WINDOW_MAX = 40


def _refine_checkerboard(gray: np.ndarray, corners: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """cv2.cornerSubPix of each checkerboard corner (rows * cols, 2) [px] with a window and a
    Gaussian pre-smoothing sized from the local square size in pixels (a fixed window is too
    small for large squares and too big for small ones).

    Why smoothing: on real boards the X-junction is rarely a clean saddle (printer dots, the
    gap lines a phone or monitor draws between squares, defocus, JPEG); on the PhotonVision
    LifeCam set (a board shown on a phone) cornerSubPix on the raw image with the old fixed
    window was 0.40 px (median) from mrgingham's corners, with a per-image bias of 0.2 px;
    smoothed with sigma 0.1 squares and a 0.3-square half window it is 0.20 px (p90 0.45 px),
    as close as cv2.findChessboardCornersSB's (0.20 px, but 0.9 s per 720p frame). Smoothing
    does not move the saddle point of a symmetric X-junction, so sharp synthetic boards keep
    their accuracy (tests/test_calib_detect.py)."""
    h, w = gray.shape
    sq = local_square_px(corners, rows, cols)
    out = np.empty_like(corners, dtype=np.float64)
    for i, (p, s) in enumerate(zip(corners, sq)):
        half = int(np.clip(round(CHECKER_HALF_WINDOW * s), 2, CHECKER_HALF_WINDOW_MAX))
        sigma = half / 3.0
        pad = half + int(np.ceil(3 * sigma)) + 4
        x0, y0 = max(int(p[0]) - pad, 0), max(int(p[1]) - pad, 0)
        x1, y1 = min(int(p[0]) + pad + 1, w), min(int(p[1]) + pad + 1, h)
        patch = gray[y0:y1, x0:x1]
        if sigma >= 0.5:
            patch = cv2.GaussianBlur(patch, (0, 0), sigma)
        q = (p - (x0, y0)).astype(np.float32).reshape(1, 1, 2)
        q = cv2.cornerSubPix(patch, q, (half, half), (-1, -1), _SUBPIX_CRITERIA)
        out[i] = q.reshape(2).astype(np.float64) + (x0, y0)
    return out


def detect_target(image: np.ndarray, target, **kw) -> TargetObservation:
    """Detect ``target`` in one image (convenience wrapper of :class:`TargetDetector`)."""
    return TargetDetector(target, **kw).detect(image)
