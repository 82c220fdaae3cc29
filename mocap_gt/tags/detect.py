"""tag36h11 detection with pupil-apriltags, with region-of-interest tracking for 4K video.

Corners come out in OpenCV's pixel convention (pupil's corners minus 0.5 px: AprilTag puts pixel
centres at +0.5) and in undistorted normalised coordinates (``camera.normalize``: pupil-apriltags
knows no lens distortion). Ids that are not in the rig and detections with more corrected bits
than ``max_hamming`` are dropped.

Speed. A 4K frame is expensive to search for quads (measured, busy machine: ~0.45-0.9 s at
quad_decimate 2, 2.5-4 s at 1). After a detection the detector predicts where the cube will be in
the next frame (last corners shifted by their velocity in px/frame), crops a region of interest
around it (margin ``roi_margin`` x the cube's pixel extent, at least ``roi_min_margin_px``) and
detects there (measured 6-15 ms). Given the tracker's predicted pose (``detect(gray,
T_cam_cube_pred)``), the region also covers every rig tag that faces the camera there
(``rig_region``): tags that come into view anywhere on the rig -- a cube face turning round, the
far side of a board entering the image -- are searched before they are ever seen. A budgeted
discovery search (the whole frame decimated by ``discover_decimate``, every ``discover_every``-th
frame searched only in a region, skipped when the region covers most of the frame) finds tags
outside the prediction (docs/decisions/search_region.md). The scale follows the largest tag of the
last frame: big tags may be searched decimated (``decimate_px`` px of tag edge per decimation step,
capped by ``max_decimate``: 1 by default, no decimation -- decimated regions gave worse corners
under motion blur, docs/decisions/accuracy-handheld.md), small ones (< ``upsample_below_px``) on a
2x upsampled crop: far away the white quiet zone of a 13 cm tag on a 15 cm cube is 1-2 px wide and
the quad segmentation merges neighbouring tags; upsampled they were found (measured on 4K synth
frames: 35-45 px tags next to another face missed at full resolution, found 2x upsampled, corner
error 0.1-0.3 px). Quads are found on the decimated image; ``refine_edges`` fits the edges on the
full-resolution image, so corner accuracy does not depend on the decimation. When the ROI yields no
rig tag the full frame is searched (decimated by ``full_decimate``); the last region stays in use
for ``keep_lost`` frames. Searches ignore image tiles whose grey-level range is below 0.3 x the
tracked tags' measured contrast (``roi_contrast_frac``): noise forms no quad candidates (pupil 3x
cheaper on the regions, a 4K full frame 300 -> 20-100 ms, the same detections). With
``align_track`` (off by default), tags of the last frame that pupil misses (a smear it cannot
segment) are aligned at their predicted place (with ``pupil_every`` > 1 pupil is skipped where all
are).

One ``TagDetector`` owns one pupil ``Detector``: never share a TagDetector across threads.
"""
from __future__ import annotations

from dataclasses import astuple, dataclass, replace

import cv2
import numpy as np

from .curvature import correct_edge_curvature
from .family import tag36h11_bits
from .pupil import longest_edge as _longest_edge
from .pupil import pupil_detector, quad_thresh_params, subpix_corners, tag_contrast  # noqa: F401 (re-exported)
from .align_track import AlignConfig, track_tags
from .refine import refine_tag_ecc, rig_ecc_config as _ecc_config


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


_FRACS = tuple(np.arange(9) / 8.0)   # candidate exposure / frame-interval ratios of the fit
_FRAC_FITS = 10                       # tags fitted before the ratio is fixed at their median
_FRAC_FIT_PPB = 8                     # [template px / bit] finest template of the exposure fits
_FRAC_MIN_PX = 8.0                    # [px/frame] slower tags do not tell the exposure
_FRAC_USE = 3                         # fits after which their running median smears every tag's template


@dataclass(frozen=True)
class DetectStats:
    """How the last ``detect`` call searched (for logs and the speed measurement)."""

    mode: str                 # "roi" | "roi+dec" (the ROI again, decimated 2x) | "full" | "roi+full";
                              # "+discover" appended: a discovery search of the whole frame too
    roi: tuple[int, int, int, int] | None   # (x0, y0, x1, y1) [px] of the ROI searched
    decimate: float           # effective quad decimation (0.5 = the ROI was upsampled 2x)


@dataclass(frozen=True)
class DetectorConfig:
    """Settings of :class:`TagDetector` (the measurements behind the defaults:
    ``docs/decisions/detector.md``). Sizes are tag edge lengths in source-image pixels."""

    max_hamming: int = 0                 # reject detections with more corrected bits (pupil corrects up to 2)
    roi: bool = True                     # track the cube with a region of interest (False: always the full frame)
    full_decimate: float = 2.0           # pupil quad_decimate of full-frame searches
    upsample_below_px: float = 60.0      # largest tag of the last frame below this [px]: region upsampled 2x
    decimate_px: float = 80.0            # else the region is decimated by floor(largest tag edge / this) [px]
    max_decimate: float = 1.0            # cap of the region decimation (1: none; accuracy-handheld.md)
    roi_margin: float = 0.2              # region margin as a fraction of the predicted cube extent [px/px]
    roi_min_margin_px: int = 32          # minimum region margin [px]
    keep_lost: int = 10                  # frames the last region is still searched (growing) after a miss
    quad_sigma: float = 0.0              # Gaussian blur of pupil's segmentation [px] (0 = none)
    refine_edges: bool = True            # pupil's edge refinement on the full-resolution image
    subpix: bool = False                 # also cv2.cornerSubPix the corners (biased on L-corners: off)
    decode_sharpening: float = 0.25      # pupil's decode sharpening (written to the C struct: its int() cast)
    nthreads: int = 1                    # pupil's worker threads
    refine: str = "ecc"                  # "ecc": align the tag bitmap (refine.refine_tag_ecc) | "none"
    refine_below_px: float = 1e4         # tags shorter than this [px] are ECC-aligned (1e4: every tag)
    refine_raw_below_px: float = 0.0     # ECC on the raw image below this [px], in a local undistorted view above
    curvature: bool = True               # correct non-ECC corners for the lens's edge curvature (curvature.py)
    full_every: int = 3                  # while a lost region is kept: full-frame search every n-th missed frame
    roi_contrast_frac: float = 0.3       # region tiles below this x the dimmest tag's contrast are skipped (0 = off)
    contrast_reset_every: int = 30       # every n-th region search at pupil's default threshold (10 -> 30: same poses, -3 ms/frame)
    full_default_every: int = 3          # once the region is given up: every n-th full search at the default
    first_min_diff: int = 20             # first full-frame probe's threshold [grey levels] before any tag is seen
    rig_region: bool = True              # with a predicted pose: the region covers every rig tag facing the camera
    facing_cos: float = 0.05             # a tag faces the camera when cos(normal, line of sight) exceeds this
    discover_every: int = 30             # frames between discovery searches of the whole frame (0 = never)
    discover_decimate: float = 4.0       # quad decimation of a discovery search
    discover_max_region: float = 0.5     # no discovery when the region covers this share of the frame
    motion_blur: bool = True             # ECC template smeared by the tag's image motion during the exposure (accuracy-handheld.md)
    exposure_frac: float | None = None   # exposure time x frame rate when known (metadata); None = fitted to the blur of tracked tags
    inner_edges: bool = False            # ECC of tags with a quiet zone < 1 bit on their inner edges only (accuracy-blur.md)
    inner_edges_below_px: float = 60.0   # ... and of such tags shorter than this [px] (far tags: the surround reaches their edges; accuracy-handheld.md)
    motion_accel: bool = True            # tag motion extrapolated to the frame (backward difference + half its change)
    ecc_max_px_per_bit: int = 16         # finest ECC template [template px per bit] (a big tag's template is coarser than the image)
    appearance_every: int = 5            # a tag's ECC blur / quiet-zone level refitted every n-th frame (reused between)
    ecc_max_iter: int = 4                # ECC iterations (4 and 6: the same poses, accuracy-handheld.md)
    readout_frac: float = 0.0            # rolling-shutter read-out x frame rate (process sets it from the read-out); 0 = global shutter
    align_track: bool = False            # tags seen last frame aligned at their predicted place when pupil misses them (align_track.py; off: costs 2-4 m accuracy, accuracy-handheld.md)
    pupil_every: int = 1                 # with align_track: pupil searches every n-th frame (1: every frame, alignment rescues missed tags)

    def __post_init__(self):
        if self.refine not in ("none", "ecc"):
            raise ValueError(f"refine must be 'none' or 'ecc', got {self.refine!r}")


class TagDetector:
    """Stateful tag detector for one video (one per thread).

    camera: ``camera.Camera`` of the frames (resolution must match the images).
    rig: ``rig.Rig``; only its tag ids are reported.
    config: :class:`DetectorConfig`; keyword overrides replace its fields
    (``TagDetector(cam, rig, roi=False)``). How the region of interest, thresholds and
    refinement work: the module doc; why the defaults: ``docs/decisions/detector.md``.
    """

    def __init__(self, camera, rig, config: DetectorConfig | None = None, **overrides):
        c = replace(config or DetectorConfig(), **overrides)
        self.config = c
        (max_hamming, roi, full_decimate, upsample_below_px, decimate_px, max_decimate, roi_margin,
         roi_min_margin_px, keep_lost, quad_sigma, refine_edges, subpix, decode_sharpening, nthreads,
         refine, refine_below_px, refine_raw_below_px, curvature, full_every, roi_contrast_frac,
         contrast_reset_every, full_default_every, first_min_diff, rig_region, facing_cos,
         discover_every, discover_decimate, discover_max_region, motion_blur, exposure_frac,
         inner_edges, inner_below, motion_accel, ecc_max_px_per_bit, appearance_every,
         ecc_max_iter, readout_frac, align_track, pupil_every) = astuple(c)
        family = getattr(rig, "tag_family", "tag36h11") or "tag36h11"
        self.camera = camera
        self.ids = frozenset(int(t.id) for t in rig.tags)
        self.max_hamming = int(max_hamming)
        self.roi = bool(roi)
        self.full_decimate = float(full_decimate)
        self.upsample_below_px = float(upsample_below_px)
        self.decimate_px = float(decimate_px)
        self.max_decimate = float(max_decimate)
        self.roi_margin = float(roi_margin)
        self.roi_min_margin_px = int(roi_min_margin_px)
        self.keep_lost = int(keep_lost)
        self.subpix = bool(subpix)
        self.curvature = bool(curvature)
        self.full_every = max(1, int(full_every))
        # the refinement knows the tag36h11 bitmaps only (other families keep pupil's corners)
        self.refine = refine if family == "tag36h11" else "none"
        self._ecc_config = {int(t.id): _ecc_config(rig, t, bool(inner_edges), int(ecc_max_px_per_bit), int(ecc_max_iter))
                            for t in rig.tags}
        self._ecc_config_far = {int(t.id): _ecc_config(rig, t, True, int(ecc_max_px_per_bit), int(ecc_max_iter))
                                for t in rig.tags}
        self.inner_below_px = float(inner_below)
        self.refine_below_px = float(refine_below_px)
        self.refine_raw_below_px = float(refine_raw_below_px)
        self.motion_blur = bool(motion_blur)
        self.motion_accel = bool(motion_accel)
        # frame intervals per image row of the read-out (0: global shutter)
        self._row_frames = float(readout_frac) / max(camera.height - 1, 1)
        self.appearance_every = max(1, int(appearance_every))
        self._appearance: dict[int, tuple[float, float, int]] = {}   # id -> (blur_px, level, frames since the fit)
        self._prev_v: dict[int, np.ndarray] = {}   # id -> per-frame motion of its centre before the last frame
        # exposure / frame interval: given, or the median of per-tag fits (see _tag_motion)
        self._fracs: list[float] = []
        self.exposure_frac = None if exposure_frac is None else float(np.clip(exposure_frac, 0.0, 1.0))
        self._det = pupil_detector(families=family, nthreads=int(nthreads),
                                   quad_decimate=self.full_decimate, quad_sigma=float(quad_sigma),
                                   refine_edges=int(bool(refine_edges)))
        # pupil's constructor applies int() to decode_sharpening: write the struct field
        self._det.tag_detector_ptr.contents.decode_sharpening = float(decode_sharpening)
        self._qtp = quad_thresh_params(self._det) if family == "tag36h11" else None
        self.roi_contrast_frac = float(roi_contrast_frac) if self._qtp is not None else 0.0
        self.contrast_reset_every = max(1, int(contrast_reset_every))
        self._contrast: float | None = None   # dimmest tag of the last frame with tags [grey levels]
        self.full_default_every = max(1, int(full_default_every))
        self.first_min_diff = int(first_min_diff) if self.roi_contrast_frac > 0 else 5
        self.rig_region = bool(rig_region)
        self.facing_cos = float(facing_cos)
        self.discover_every = int(discover_every)
        self.discover_decimate = float(discover_decimate)
        self.discover_max_region = float(discover_max_region)
        self._since_full = 0                  # frames since the whole frame was last searched
        self._tag_corners = {int(t.id): np.asarray(t.corners_cube(), float) for t in rig.tags}
        self._tag_axes = {int(t.id): (np.asarray(t.T_cube_tag[:3, 3], float),
                                      np.asarray(t.T_cube_tag[:3, 2], float)) for t in rig.tags}
        self._n_roi = 0                       # region searches so far
        self._n_full = 0                      # full-frame searches so far
        self._last: dict[int, np.ndarray] | None = None   # id -> corners_px (4, 2) last seen
        self._velocity = np.zeros(2)                        # px / call, of the tags' centroid
        self._missed = 0                                    # calls since the last detection
        self._seen = False                                  # any rig tag detected yet (else: _first_probe)
        self.stats: DetectStats | None = None
        self.align_track = bool(align_track) and self.refine == "ecc"
        self.pupil_every = max(1, int(pupil_every))
        self._since_pupil = 0                 # frames since pupil last searched (align_track)
        self._align_cfg = AlignConfig()

    def reset(self):
        """Forget the tracked region (next call searches the full frame)."""
        self._last = None
        self._prev_v = {}
        self._corner_v = {}
        self._velocity = np.zeros(2)
        self._missed = 0

    # ---------------------------------------------------------------------------------------
    def _run(self, img: np.ndarray, scale: float, x0: int = 0, y0: int = 0, min_diff: int = 5) -> list:
        """Detect in img; scale < 1 decimates the quad search (pupil quad_decimate = 1/scale),
        scale 2 upsamples the image first; min_diff: apriltag's min_white_black_diff [grey
        levels]. Returns [(id, corners_px (4, 2), hamming, margin)] in OpenCV pixel centres of
        the full frame."""
        if self._qtp is not None:
            self._qtp.min_white_black_diff = int(min_diff)
        img = np.ascontiguousarray(img)
        if scale > 1.0:
            # upsampling helps the quad segmentation of small tags whose white quiet zone is
            # only 1-2 px wide (a 13 cm tag on a 15 cm cube); a mild unsharp mask restores the
            # contrast the lens blur took from those thin gaps
            blur = cv2.GaussianBlur(img, (0, 0), 1.5)
            img = cv2.addWeighted(img, 2.0, blur, -1.0, 0)
            img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
            self._det.tag_detector_ptr.contents.quad_decimate = 1.0
        else:
            self._det.tag_detector_ptr.contents.quad_decimate = float(1.0 / scale)
        out = []
        for d in self._det.detect(img):
            if d.tag_id not in self.ids or d.hamming > self.max_hamming:
                continue
            c = np.asarray(d.corners, float)
            # pupil centres are at +0.5; cv2.resize maps OpenCV centres x' -> (x' + 0.5)/s - 0.5
            c = (c / scale - 0.5) if scale > 1.0 else (c - 0.5)
            out.append((int(d.tag_id), c + np.array([x0, y0], float), int(d.hamming),
                        float(d.decision_margin)))
        return out

    def _rig_box(self, shape, T_cam_cube: np.ndarray):
        """(lo (2,), hi (2,), longest edge [px]) of the rig tags facing the camera at the pose
        T_cam_cube (4, 4) [m] with a corner in the image (box not clipped), or None."""
        T = np.asarray(T_cam_cube, float)
        ids = list(self._tag_axes)
        c = np.array([self._tag_axes[i][0] for i in ids]) @ T[:3, :3].T + T[:3, 3]
        n = np.array([self._tag_axes[i][1] for i in ids]) @ T[:3, :3].T
        with np.errstate(invalid="ignore", divide="ignore"):
            facing = -(n * c).sum(1) / np.linalg.norm(c, axis=1) > self.facing_cos
        if not facing.any():
            return None
        P = np.vstack([self._tag_corners[i] for i, f in zip(ids, facing) if f]) @ T[:3, :3].T + T[:3, 3]
        uv, ok = self.camera.project(P)
        uv, ok = uv.reshape(-1, 4, 2), ok.reshape(-1, 4).all(1)
        inside = self.camera.in_image(uv.reshape(-1, 2)).reshape(-1, 4).any(1)
        uv = uv[ok & inside]
        if not len(uv):
            return None
        pts = uv.reshape(-1, 2)
        return pts.min(0), pts.max(0), max(_longest_edge(q) for q in uv)

    def predicted_roi(self, shape, T_cam_cube_pred: np.ndarray | None = None, around: dict | None = None
                      ) -> tuple[tuple[int, int, int, int], float] | None:
        """((x0, y0, x1, y1) [px], scale) predicted for the next frame, or None (lost).
        scale: 2 = upsampled, 1 = full resolution, 1/n = quads searched decimated by n.
        T_cam_cube_pred (4, 4) [m]: the tracker's predicted pose; the region then also covers
        every rig tag facing the camera there (``rig_region``) -- tags entering the view
        anywhere on the rig -- with the same margins. around: {id: corners_px (4, 2)} to build
        the region on instead of the tags last seen (the first frame's probe)."""
        h, w = shape
        last = self._last if around is None else around
        boxes, longest = [], 0.0
        speed = float(np.abs(self._velocity).max()) if last else 0.0
        if last:
            pts = np.vstack(list(last.values())) + self._velocity
            boxes.append((pts.min(0), pts.max(0)))
            longest = max(_longest_edge(c) for c in last.values())
        if T_cam_cube_pred is not None and self.rig_region:
            rb = self._rig_box(shape, T_cam_cube_pred)
            if rb is not None:
                boxes.append(rb[:2])
                longest = longest or rb[2]
        if not boxes:
            return None
        lo = np.min([b[0] for b in boxes], axis=0)
        hi = np.max([b[1] for b in boxes], axis=0)
        extent = float(max(hi - lo))
        # margin: a share of the extent (at least roi_min_margin_px), growing while the tags are
        # missed, plus one frame's motion (the prediction's uncertainty grows with the speed)
        m = max(self.roi_margin * extent, self.roi_min_margin_px) * (1.0 + 0.5 * self._missed) + speed
        x0, y0 = int(max(0, np.floor(lo[0] - m))), int(max(0, np.floor(lo[1] - m)))
        x1, y1 = int(min(w, np.ceil(hi[0] + m))), int(min(h, np.ceil(hi[1] + m)))
        if x1 - x0 < 16 or y1 - y0 < 16:
            return None
        if longest < self.upsample_below_px:
            return (x0, y0, x1, y1), 2.0
        dec = float(np.clip(np.floor(longest / self.decimate_px), 1.0, self.max_decimate))
        return (x0, y0, x1, y1), 1.0 / dec

    def detect(self, gray: np.ndarray, T_cam_cube_pred: np.ndarray | None = None) -> list[TagDetection]:
        """Tags in one frame. gray (H, W) uint8 at the camera's resolution; T_cam_cube_pred
        (4, 4) [m]: the pose the tracker predicts for this frame (``PoseTracker.predict``), or
        None (the region then follows the last frame's tags only).

        With ``align_track``, unless a ``pupil_every``-th frame or a discovery search is due, the
        tags of the last frame are first aligned at their predicted place
        (``align_track.track_tags``); when every tag predicted visible was aligned (and
        resolved), pupil is skipped (mode "align"). Otherwise pupil searches as before; a tag it
        finds near its aligned corners keeps those (no second ECC), a tag of the last frame it
        misses is aligned and added ("+align"). pupil_every 1: pupil on every frame, the
        alignment only rescues the tags it misses."""
        gray = np.asarray(gray)
        if gray.ndim != 2 or gray.dtype != np.uint8:
            raise ValueError(f"detect needs a (H, W) uint8 grey image, got {gray.shape} {gray.dtype}")
        aligned, complete = {}, False
        due = (self._since_pupil + 1 >= self.pupil_every
               or (self.discover_every > 0 and self._since_full + 1 >= self.discover_every))
        if self.align_track and not due:
            aligned, complete = track_tags(self, gray, T_cam_cube_pred, self._align_cfg)
        if aligned and complete:
            self._since_pupil += 1
            self._since_full += 1
            dets = [TagDetection(i, a[0], a[1], 0, 0.0) for i, a in sorted(aligned.items())]
            return self._finish(gray, dets, "align", None, 1.0)
        self._since_pupil = 0
        pred = self.predicted_roi(gray.shape, T_cam_cube_pred) if self.roi else None
        raw, mode, scale = self._search(gray, pred)
        if mode.startswith("roi") and mode != "roi+full":
            self._since_full += 1
            extra = self._discover(gray, pred[0], {r[0] for r in raw})
            if extra is not None:
                raw = raw + extra
                mode += "+discover"
        else:
            self._since_full = 0
        roi = pred[0] if pred is not None else None
        # one detection per id (the larger decision margin wins)
        best: dict[int, tuple] = {}
        for r in raw:
            if r[0] not in best or r[3] > best[r[0]][3]:
                best[r[0]] = r
        raw = [best[k] for k in sorted(best)]
        if self.subpix and raw:
            raw = [(i, subpix_corners(gray, c), h, m) for i, c, h, m in raw]
        if self.align_track and self._last:
            # tracked tags pupil missed (a smear it cannot segment): aligned at their prediction
            missed = set(self._last) - {r[0] for r in raw} - set(aligned)
            if missed:
                aligned = {**aligned, **track_tags(self, gray, T_cam_cube_pred, self._align_cfg, missed)[0]}
        dets = self._corners(gray, raw, aligned)
        if aligned and len({d.tag_id for d in dets}) > len(raw):
            mode += "+align"
        return self._finish(gray, dets, mode, roi, scale)

    def _corners(self, gray: np.ndarray, raw: list, aligned: dict) -> list[TagDetection]:
        """Detections from pupil's raw ones (ECC-refined, else curvature-corrected) and the
        aligned tags {id: (corners_px, corners_norm, smear [px], resolved)}: a resolved aligned
        tag whose pupil corners lie within 1.5 px + half its smear of its aligned ones keeps the
        aligned corners (a resync otherwise: pupil's), one pupil missed is added."""
        refined = []
        for tid, c, ham, margin in raw:
            xy = None
            a = aligned.get(tid)
            if a is not None and a[3] and np.linalg.norm(c - a[0], axis=1).max() <= 1.5 + 0.5 * a[2]:
                refined.append([tid, a[0], a[1], ham, margin])
                continue
            edge = _longest_edge(c)
            if self.refine == "ecc" and edge < self.refine_below_px:
                c, xy = self._refine_ecc(gray, tid, c, edge)[:2]
            refined.append([tid, c, xy, ham, margin])
        # the others: pupil's straight-edge corners corrected for the lens's edge curvature
        # (all tags of the frame in one call; see mocap_gt.tags.curvature)
        todo = [r for r in refined if r[2] is None]
        if todo:
            if self.curvature:
                cs, xys = correct_edge_curvature(self.camera, np.array([r[1] for r in todo]))
            else:
                cs = np.array([r[1] for r in todo])
                xys = self.camera.normalize(cs.reshape(-1, 2))[0].reshape(-1, 4, 2)
            for r, c, xy in zip(todo, cs, xys):
                r[1], r[2] = c, xy
        found = {r[0] for r in refined}
        refined += [[i, a[0], a[1], 0, 0.0] for i, a in aligned.items() if i not in found]
        return [TagDetection(tid, c, xy, ham, margin) for tid, c, xy, ham, margin in sorted(refined, key=lambda r: r[0])
                if np.all(np.isfinite(xy))]

    def _finish(self, gray: np.ndarray, dets: list, mode: str, roi, scale: float) -> list[TagDetection]:
        """Contrast and tracking state updated from the frame's detections; stats written."""
        if self.roi_contrast_frac > 0 and dets:
            cs = [tag_contrast(gray, d.corners_px, d.tag_id) for d in dets]
            cs = [c for c in cs if np.isfinite(c)]
            self._contrast = min(cs) if cs else None
        self._track(dets)
        self.stats = DetectStats(mode, roi, 1.0 / scale)
        return dets

    def _search(self, gray: np.ndarray, pred) -> tuple[list, str, float]:
        """The search cascade of one frame: the predicted region (``pred`` from
        ``predicted_roi``, None = lost) at the contrast threshold, again at pupil's default, again
        decimated 2x, then the full frame. Returns (raw detections of ``_run``, mode, scale)."""
        raw = []
        mode, scale = "full", 1.0 / self.full_decimate
        if pred is not None:
            (x0, y0, x1, y1), scale = pred
            crop = gray[y0:y1, x0:x1]
            thr = self._roi_threshold()
            raw = self._run(crop, scale, x0, y0, min_diff=thr)
            mode = "roi"
            if not raw and thr > 5:
                raw = self._run(crop, scale, x0, y0)   # pupil's default threshold
            if not raw and scale > 0.5:
                # the same region decimated 2x before the full frame (~300 ms at 4K): a
                # motion-blurred small tag that the upsampled search misses is often found
                # there (measured on a 4K recording: 40 px tags moving 40 px/frame)
                scale = 0.5
                raw = self._run(crop, scale, x0, y0)
                mode = "roi+dec"
        if not raw and (pred is None or self._missed % self.full_every == 0):
            # a full-frame search costs ~300 ms at 4K (30x a region): while the region is still
            # kept (a few frames after the tags were last seen), only every full_every-th
            # missed frame searches the whole frame
            if pred is not None:
                mode = "roi+full"
            scale = 1.0 / self.full_decimate
            self._n_full += 1
            # once the region is given up, every full_default_every-th search at the default
            keep = pred is not None or self._n_full % self.full_default_every
            thr = self._contrast_threshold() if keep else 5
            if not self._seen:
                raw = self._first_probe(gray)   # no tag seen yet (the first frame)
            if not raw and self._contrast is None and self.first_min_diff > 5:
                # no contrast known: a search at a moderate threshold first, the default only
                # when it finds nothing (4K: ~25 ms against ~300 ms)
                raw = self._run(gray, scale, min_diff=self.first_min_diff)
            if not raw:
                raw = self._run(gray, scale, min_diff=thr)
        return raw, mode, scale

    def _first_probe(self, gray: np.ndarray) -> list:
        """Before any tag was seen: the whole frame decimated by ``discover_decimate`` at
        ``first_min_diff`` (5 with the contrast threshold off) locates the tags, then their
        region is searched as a tracked one (the scale of ``predicted_roi``), so the first
        frame's corners come from the same search as the next frames'. [] when either finds no
        rig tag (the caller then searches the whole frame at ``full_decimate``). First 4K
        frame, thread CPU: handheld preset 139 ms against 378 for that search, tripod-clean 70
        against 190 (docs/decisions/accuracy-handheld.md, "Throughput")."""
        probe = self._run(gray, 1.0 / self.discover_decimate, min_diff=self.first_min_diff)
        if not probe:
            return []
        pred = self.predicted_roi(gray.shape, around={r[0]: r[1] for r in probe})
        if pred is None:
            return []
        (x0, y0, x1, y1), scale = pred
        return self._run(gray[y0:y1, x0:x1], scale, x0, y0, min_diff=self.first_min_diff)

    def _discover(self, gray: np.ndarray, roi, found: set) -> list | None:
        """The budgeted discovery search: every ``discover_every``-th frame searched only in a
        region, the whole frame decimated by ``discover_decimate`` at the contrast threshold
        (tags that came into view outside the region: the prediction was wrong, or none). Returns
        the raw detections of ids not in ``found``, or None when no search was due."""
        if self.discover_every <= 0 or self._since_full < self.discover_every:
            return None
        x0, y0, x1, y1 = roi
        h, w = gray.shape
        if (x1 - x0) * (y1 - y0) >= self.discover_max_region * h * w:
            return None   # the region is most of the frame already
        self._since_full = 0
        raw = self._run(gray, 1.0 / self.discover_decimate, min_diff=self._contrast_threshold())
        return [r for r in raw if r[0] not in found]

    def _contrast_threshold(self) -> int:
        """min_white_black_diff [grey levels] from the last tags' contrast (5 = pupil's default:
        no contrast known, or the threshold turned off)."""
        if self.roi_contrast_frac <= 0 or self._contrast is None:
            return 5
        return int(max(5, np.floor(self.roi_contrast_frac * self._contrast)))

    def _roi_threshold(self) -> int:
        """min_white_black_diff [grey levels] of the next region search (5 = pupil's default)."""
        self._n_roi += 1
        if self._missed or self._n_roi % self.contrast_reset_every == 0:
            return 5
        return self._contrast_threshold()

    def _track(self, dets: list[TagDetection]):
        if not dets:
            # keep searching around the last place for a few frames (blur, a tag edge-on)
            self._missed += 1
            if self._missed > self.keep_lost:
                self.reset()
            return
        self._seen = True
        new = {d.tag_id: d.corners_px for d in dets}
        common = [i for i in new if i in self._last] if self._last else []
        if common:
            # also after a miss or a full-frame search: the displacement since the tags were
            # last seen, per frame (with zero velocity after every reacquisition the region
            # lagged behind a fast tag, missed it again and forced a full search every frame)
            self._velocity = np.mean([new[i].mean(0) - self._last[i].mean(0) for i in common], 0) / (
                self._missed + 1)
        # else: other tags than before (the cube turned a new face to the camera): their
        # centroid jumps, so the last velocity is kept (set to zero, the region stayed put while
        # the cube moved on: measured on a 4K recording, 7 frames of a 30 px/frame cube lost
        # after a face change)
        self._prev_v = {i: (new[i].mean(0) - self._last[i].mean(0)) / (self._missed + 1) for i in common}
        # per-corner motion [px / frame] (align_track extrapolates the shape with it; else unused)
        self._corner_v = ({i: (new[i] - self._last[i]) / (self._missed + 1) for i in common}
                          if self.align_track else {})
        self._last = new
        self._missed = 0

    def _refine_ecc(self, gray: np.ndarray, tag_id: int, c: np.ndarray, edge: float, max_move: float | None = None):
        """(corners_px (4, 2), corners_norm (4, 2), EccResult, smear (2,) [px] or None: the
        template's motion) aligned by ECC, or (c, None, None, None) if rejected; edge: longest
        side of c [px]; max_move: the corners' move limit [px] instead of EccConfig's."""
        motion, fracs = self._tag_motion(tag_id, c)

        prev = self._appearance.get(tag_id)
        reuse = prev[:2] if prev is not None and prev[2] < self.appearance_every - 1 else None

        def ecc(m, f):
            cfg = (self._ecc_config_far if edge < self.inner_below_px else self._ecc_config)[tag_id]
            if f is not None:   # the exposure fit on a coarser template (9 candidates: 2.5x cheaper)
                cfg = replace(cfg, max_px_per_bit=min(cfg.max_px_per_bit, _FRAC_FIT_PPB))
            if max_move is not None:
                cfg = replace(cfg, max_move_px=float(max_move))
            return refine_tag_ecc(gray, c, tag36h11_bits(tag_id), camera=self.camera,
                                  undistort=edge >= self.refine_raw_below_px,
                                  config=cfg, motion_px=m, exposure_fractions=f,
                                  appearance=None if f is not None else reuse, rolling=rolling)

        # rolling shutter: the corners' motion per frame since last seen (< 0.02 px from their noise)
        rolling = (((c - self._last[tag_id]) / (self._missed + 1), self._row_frames)
                   if self._row_frames > 0 and self._last and tag_id in self._last else None)

        r = ecc(motion, fracs)
        smear = motion if fracs is None or r is None else motion * r.exposure_frac
        if fracs is not None and len(self._fracs) < _FRAC_FITS:
            if r is not None:
                self._fracs.append(r.exposure_frac)
            est = self.fitted_exposure_frac()
            if est is not None:
                # one tag's fit is noisy (measured on the handheld preset: 0 to 0.5 around the
                # true 0.25) or refused (fast tags): the corners from the fits so far
                r2 = ecc(motion * est, None)
                if r2 is not None:
                    r, smear = r2, motion * est
        if r is None:
            self._appearance.pop(tag_id, None)
            return c, None, None, None
        self._appearance[tag_id] = ((r.blur_px, r.margin_level, 0) if reuse is None or fracs is not None
                                    else (prev[0], prev[1], prev[2] + 1))
        return r.corners_px, r.corners_norm, r, smear

    def fitted_exposure_frac(self) -> float | None:
        """The exposure / frame interval fitted so far: the median of the tag fits (None: fewer
        than _FRAC_USE). One tag's fit is noisy; their residuals pooled (summed relative to
        each tag's minimum) came out biased low (0.15 against the true 0.25 on the handheld
        preset, the median 0.25: tags whose motion estimate is off prefer less smear)."""
        if len(self._fracs) < _FRAC_USE:
            return None
        return float(np.median(self._fracs))

    def _tag_motion(self, tag_id: int, c: np.ndarray):
        """(motion (2,) [px], exposure fractions or None) for refine_tag_ecc: the tag centre's
        image motion since it was last seen, per frame, times the exposure / frame interval --
        given (``exposure_frac``), else the median of the first _FRAC_FITS fits on tags moving
        >= _FRAC_MIN_PX px/frame (while fewer: such a tag fits it, motion = one frame's).
        (None, None) for a tag not seen in the previous search or with motion_blur off."""
        if not self.motion_blur or not self._last or tag_id not in self._last:
            return None, None
        v = (c.mean(0) - self._last[tag_id].mean(0)) / (self._missed + 1)
        v_prev = self._prev_v.get(tag_id) if not self._missed else None
        if self.motion_accel and v_prev is not None:
            v = v + 0.5 * (v - v_prev)   # the backward difference is the motion half a frame ago
        frac = self.exposure_frac
        if frac is None and len(self._fracs) >= _FRAC_FITS:
            frac = self.fitted_exposure_frac()
        if frac is not None:
            return v * frac, None
        if np.hypot(*v) < _FRAC_MIN_PX:
            # too little motion to tell the exposure: smeared by the fits so far, else still
            est = self.fitted_exposure_frac()
            return (None, None) if est is None else (v * est, None)
        return v, _FRACS
