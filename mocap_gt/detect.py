"""tag36h11 detection with pupil-apriltags, with region-of-interest tracking for 4K video.

Corners come out in OpenCV's pixel convention (pupil's corners minus 0.5 px: AprilTag puts pixel
centres at +0.5) and in undistorted normalised coordinates (``camera.normalize``: pupil-apriltags
knows no lens distortion). Ids that are not in the rig and detections with more corrected bits
than ``max_hamming`` are dropped.

Speed. A 4K frame is expensive to search for quads. After a detection the detector predicts
where the cube will be in the next frame (last corners shifted by their velocity in px/frame),
crops a region of interest around it (margin ``roi_margin`` x the cube's pixel extent, at least
``roi_min_margin_px``) and detects there, with ``quad_decimate`` chosen so the smallest tag of
the last frame stays about ``target_decimated_px`` px long after decimation (quads are found on
the decimated image; ``refine_edges`` fits the edges on the full-resolution image, so corner
accuracy does not depend on the decimation). When the ROI yields no rig tag the full frame is
searched (decimated by ``full_decimate``).

One ``TagDetector`` owns one pupil ``Detector``: never share a TagDetector across threads.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TagDetection:
    """One tag. corners_px (4, 2) distorted image [px], OpenCV pixel centres, pupil order
    (tag's bottom-left, bottom-right, top-right, top-left); corners_norm (4, 2) undistorted
    normalised coordinates; hamming: corrected bits; decision_margin: pupil's margin."""

    tag_id: int
    corners_px: np.ndarray
    corners_norm: np.ndarray
    hamming: int
    decision_margin: float


@dataclass(frozen=True)
class DetectStats:
    """How the last ``detect`` call searched (for logs and the speed measurement)."""

    mode: str                 # "roi" | "full" | "roi+full"
    roi: tuple[int, int, int, int] | None   # (x0, y0, x1, y1) [px] of the ROI searched
    decimate: float


def pupil_detector(**kwargs):
    """A ``pupil_apriltags.Detector`` whose destructor frees in the right order.

    pupil-apriltags' ``Detector.__del__`` destroys the tag family first and the detector after
    it, but ``apriltag_detector_destroy`` still walks the family's decode tables (use after
    free): after a frame with many quad candidates this segfaults at garbage collection or at
    interpreter exit (measured: a 4K noise frame, exit code 139 every time; with this order 0).
    """
    import pupil_apriltags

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


class TagDetector:
    """Stateful tag detector for one video (one per thread).

    camera: ``camera.Camera`` of the frames (resolution must match the images).
    rig: ``rig.Rig``; only its tag ids are reported.
    max_hamming: reject detections with more corrected bits (pupil corrects up to 2).
    roi: track the cube with a region of interest (False = always the full frame).
    full_decimate: quad_decimate of full-frame searches.
    target_decimated_px: tag edge [px] to keep after decimation in the ROI (>= ~25-30 px).
    max_decimate: cap of the ROI decimation.
    roi_margin: ROI margin as a fraction of the predicted cube extent [px/px].
    roi_min_margin_px: minimum ROI margin [px].
    quad_sigma: Gaussian blur of the segmentation [px] (0 = none).
    refine_edges: pupil's edge refinement on the full-resolution image.
    subpix: additionally refine the corners with cv2.cornerSubPix on the full-resolution image.
        Off by default: measured on rendered tags (960x540, blur 0.5-1.5 px, noise 2), pupil's
        refine_edges gave 0.085 px median / 0.28 px 90 % corner error, cornerSubPix 1.8 / 3.5 px
        (a tag corner is an L-corner, where cornerSubPix is biased).
    decode_sharpening: set in the C struct directly (pupil's constructor truncates it with int()).
    nthreads: pupil's worker threads.
    """

    def __init__(self, camera, rig, *, max_hamming: int = 0, roi: bool = True,
                 full_decimate: float = 2.0, target_decimated_px: float = 30.0,
                 max_decimate: float = 6.0, roi_margin: float = 0.6, roi_min_margin_px: int = 48,
                 quad_sigma: float = 0.0, refine_edges: bool = True, subpix: bool = False,
                 decode_sharpening: float = 0.25, nthreads: int = 1):
        family = getattr(rig, "tag_family", "tag36h11") or "tag36h11"
        self.camera = camera
        self.ids = frozenset(int(t.id) for t in rig.tags)
        self.max_hamming = int(max_hamming)
        self.roi = bool(roi)
        self.full_decimate = float(full_decimate)
        self.target_decimated_px = float(target_decimated_px)
        self.max_decimate = float(max_decimate)
        self.roi_margin = float(roi_margin)
        self.roi_min_margin_px = int(roi_min_margin_px)
        self.subpix = bool(subpix)
        self._det = pupil_detector(families=family, nthreads=int(nthreads),
                                             quad_decimate=self.full_decimate,
                                             quad_sigma=float(quad_sigma),
                                             refine_edges=int(bool(refine_edges)))
        # pupil's constructor applies int() to decode_sharpening: write the struct field
        self._det.tag_detector_ptr.contents.decode_sharpening = float(decode_sharpening)
        self._last: dict[int, np.ndarray] | None = None   # id -> corners_px (4, 2) of last frame
        self._velocity = np.zeros(2)                        # px / call, of the tags' centroid
        self.stats: DetectStats | None = None

    def reset(self):
        """Forget the tracked region (next call searches the full frame)."""
        self._last = None
        self._velocity = np.zeros(2)

    # ---------------------------------------------------------------------------------------
    def _run(self, img: np.ndarray, decimate: float, x0: int = 0, y0: int = 0) -> list:
        self._det.tag_detector_ptr.contents.quad_decimate = float(decimate)
        img = np.ascontiguousarray(img)
        out = []
        for d in self._det.detect(img):
            if d.tag_id not in self.ids or d.hamming > self.max_hamming:
                continue
            c = np.asarray(d.corners, float) + np.array([x0 - 0.5, y0 - 0.5])
            out.append((int(d.tag_id), c, int(d.hamming), float(d.decision_margin)))
        return out

    def predicted_roi(self, shape) -> tuple[tuple[int, int, int, int], float] | None:
        """((x0, y0, x1, y1) [px], decimation) predicted for the next frame, or None (lost)."""
        if not self._last:
            return None
        h, w = shape
        pts = np.vstack(list(self._last.values())) + self._velocity
        lo, hi = pts.min(0), pts.max(0)
        extent = float(max(hi - lo))
        m = max(self.roi_margin * extent, self.roi_min_margin_px) + float(np.abs(self._velocity).max())
        x0, y0 = int(max(0, np.floor(lo[0] - m))), int(max(0, np.floor(lo[1] - m)))
        x1, y1 = int(min(w, np.ceil(hi[0] + m))), int(min(h, np.ceil(hi[1] + m)))
        if x1 - x0 < 16 or y1 - y0 < 16:
            return None
        edges = [np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1).min() for c in self._last.values()]
        dec = float(np.clip(np.floor(min(edges) / self.target_decimated_px), 1.0, self.max_decimate))
        return (x0, y0, x1, y1), dec

    def detect(self, gray: np.ndarray) -> list[TagDetection]:
        """Tags in one frame. gray (H, W) uint8 at the camera's resolution."""
        gray = np.asarray(gray)
        if gray.ndim != 2 or gray.dtype != np.uint8:
            raise ValueError(f"detect needs a (H, W) uint8 grey image, got {gray.shape} {gray.dtype}")
        raw = []
        pred = self.predicted_roi(gray.shape) if self.roi else None
        mode = "full"
        roi = None
        dec = self.full_decimate
        if pred is not None:
            (x0, y0, x1, y1), dec = pred
            roi = (x0, y0, x1, y1)
            raw = self._run(gray[y0:y1, x0:x1], dec, x0, y0)
            mode = "roi"
        if not raw:
            if pred is not None:
                mode = "roi+full"
            dec = self.full_decimate
            raw = self._run(gray, dec)
        # one detection per id (the larger decision margin wins)
        best: dict[int, tuple] = {}
        for r in raw:
            if r[0] not in best or r[3] > best[r[0]][3]:
                best[r[0]] = r
        raw = [best[k] for k in sorted(best)]
        if self.subpix and raw:
            raw = [(i, self._subpix(gray, c), h, m) for i, c, h, m in raw]
        dets = []
        for tid, c, ham, margin in raw:
            xy, valid = self.camera.normalize(c)
            if not np.all(valid):
                continue
            dets.append(TagDetection(tid, c, xy, ham, margin))
        self._track(dets)
        self.stats = DetectStats(mode, roi, dec)
        return dets

    def _track(self, dets: list[TagDetection]):
        if not dets:
            self._last = None
            self._velocity = np.zeros(2)
            return
        new = {d.tag_id: d.corners_px for d in dets}
        if self._last:
            common = [i for i in new if i in self._last]
            if common:
                self._velocity = np.mean([new[i].mean(0) - self._last[i].mean(0) for i in common], 0)
        self._last = new

    @staticmethod
    def _subpix(gray: np.ndarray, c: np.ndarray) -> np.ndarray:
        """cv2.cornerSubPix on the full-resolution image; window ~1/8 of the tag edge."""
        import cv2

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
