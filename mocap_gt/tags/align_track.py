"""Tag tracking without a pupil detection: a tag's (motion-smeared) template aligned at the place
predicted for this frame.

pupil-apriltags finds a tag from its quad; a tag smeared over a third of its width has none, and
the quad search is ~40 % of a 4K hand-held frame's detection time. A tag aligned in the previous
frame is tracked here instead (``TagDetector`` with ``DetectorConfig.align_track``):

1. Prediction: its corners projected from the tracker's predicted cube pose when given
   (``T_cam_cube_pred``), else its last corners moved by its last per-frame motion.
2. Coarse search: the image is resampled into the frame of the tag's template (``search_ppb``
   template px per bit, the image low-passed to that scale first: a pyramid level), with a
   border of the search radius (``search_px`` + ``search_per_motion`` x the predicted motion,
   at most ``max_search_bits`` bits), and the template (smeared by the predicted motion during
   the exposure) is matched there by normalised correlation (``cv2.matchTemplate``): the peak,
   refined by a parabola, moves the predicted corners. ECC's basin is a few px; this search
   reaches tens.
3. Fine alignment: the detector's ECC refinement (``refine.refine_tag_ecc``, the same template,
   exposure fit and move limit as for a pupil detection) from the coarse corners.
4. Identity check (a false lock is worse than a miss): at the aligned corners the image in the
   template frame must correlate with this tag's template by at least ``min_rho`` (occlusion,
   background), better by ``min_gap`` than with every other rig tag's and every 90-degree
   rotation's template (another face, another tag), and not worse than with the template
   shifted by one bit in any direction (ECC locked on a neighbouring bit edge).

The detector skips pupil on a frame where every tag it predicts visible was aligned (docs:
``TagDetector.detect``; measurements: docs/decisions/accuracy-handheld.md).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from .family import tag36h11_bits
from .pupil import longest_edge
from .refine import _min_px_per_bit, _motion_in_template, refine_tag_ecc, tag_template

_N = 8   # tag36h11 with its black border: 8 x 8 bits


@dataclass(frozen=True)
class AlignConfig:
    """Settings of the template tracking (module doc)."""

    search_ppb: int = 4              # [template px / bit] of the coarse search and the identity check
    search_px: float = 12.0          # coarse search radius [img px] ...
    search_per_motion: float = 1.0   # ... + this x the predicted image motion since the last sight [px/px]
    max_search_bits: float = 4.0     # ... at most this many bits of the tag
    min_coarse: float = 0.6          # the coarse match must correlate this well (else no ECC is tried)
    max_missed: int = 2              # tags unseen for more frames are not searched (the predictions are off by 100+ px)
    margin_bits: float = 0.5         # white margin of the check's template [bits] (at most the quiet zone)
    min_rho: float = 0.8             # the tag's template must correlate this well at the aligned corners ...
    min_gap: float = 0.1             # ... and this much better than another id's / a rotation's
    min_px_per_bit: float = 3.0      # a predicted tag this resolved (px/bit, most foreshortened) must be tracked
    resolved_px_per_bit: float = 8.0  # aligned tags less resolved than this do not replace pupil (ECC's optimum is flat there)
    move_bits: float = 0.5           # the first ECC may move the coarse corners by 1.5 px + this x a bit's width
    pre_ppb: int = 6                 # [template px / bit] of the first ECC ...
    pre_iter: int = 20               # ... and its iterations
    pre_raw_below_px: float = 0.0    # the first ECC on the raw image for tags shorter than this [px] (else the undistorted view)


def predict_quad(camera, corners_cube: np.ndarray, T_cam_cube: np.ndarray) -> np.ndarray | None:
    """Corners (4, 2) [px, distorted, OpenCV centres] of a tag whose corners in the cube frame
    are corners_cube (4, 3) [m], at the pose T_cam_cube (4, 4) [m]; None behind the camera or
    outside the lens model."""
    T = np.asarray(T_cam_cube, float)
    P = np.asarray(corners_cube, float) @ T[:3, :3].T + T[:3, 3]
    if np.any(P[:, 2] <= 1e-6):
        return None
    uv, ok = camera.project(P)
    return np.asarray(uv, float).reshape(4, 2) if np.all(ok) else None


def _tpl_homography(quad: np.ndarray, ppb: int, margin_bits: float):
    """(H (3, 3) template px -> image px, template size S, black-square corners (4, 2) [tpl px])."""
    m = int(round(margin_bits * ppb))
    lo, hi = m - 0.5, m + _N * ppb - 0.5
    c = np.array([[lo, hi], [hi, hi], [hi, lo], [lo, lo]], float)
    H = cv2.getPerspectiveTransform(c.astype(np.float32), np.asarray(quad, np.float32))
    return H, _N * ppb + 2 * m, c


def _img_px_per_tpl_px(H: np.ndarray) -> float:
    """Image px per template px of H (template -> image): the mean scale of its affine part."""
    return float(np.sqrt(abs(np.linalg.det(H[:2, :2] / H[2, 2]))))


def _into_template(gray: np.ndarray, H: np.ndarray, S: int, R: int) -> np.ndarray | None:
    """The image resampled into the template frame extended by R template px on every side:
    (S + 2R, S + 2R) float32, low-passed first to the template's scale (None: off the image)."""
    box = np.array([[-R - 0.5, -R - 0.5], [S + R - 0.5, -R - 0.5], [S + R - 0.5, S + R - 0.5],
                    [-R - 0.5, S + R - 0.5]], np.float32)
    foot = cv2.perspectiveTransform(box[None], H)[0]
    h, w = gray.shape
    x0, y0 = int(np.floor(foot[:, 0].min())) - 3, int(np.floor(foot[:, 1].min())) - 3
    x1, y1 = int(np.ceil(foot[:, 0].max())) + 4, int(np.ceil(foot[:, 1].max())) + 4
    if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
        return None
    crop = gray[y0:y1, x0:x1].astype(np.float32)
    # image px per template px (the mean scale of H): an anti-aliasing blur above 1.5
    ratio = _img_px_per_tpl_px(H)
    if ratio > 1.5:
        crop = cv2.GaussianBlur(crop, (0, 0), 0.5 * ratio)
    Hx = np.array([[1.0, 0, -x0], [0, 1.0, -y0], [0, 0, 1.0]]) @ H @ np.array(
        [[1.0, 0, -R], [0, 1.0, -R], [0, 0, 1.0]])
    return cv2.warpPerspective(crop, Hx, (S + 2 * R, S + 2 * R),
                               flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)


def _template(bits: np.ndarray, ppb: int, margin_bits: float, H: np.ndarray, S: int, motion, blur_px: float):
    """The check/search template (S, S) float32: bits smeared by the image motion ``motion`` (2,)
    [img px] (None: still) and blurred by blur_px [img px], both taken into template px by H."""
    m_tpl = _motion_in_template(H, S, motion)
    ratio = _img_px_per_tpl_px(H)
    return tag_template(bits, ppb, margin_bits, blur_px / max(ratio, 1e-6) + 0.5, 1.0, motion_px=m_tpl)[0]


def _peak(res: np.ndarray) -> tuple[float, float, float]:
    """(x, y, value) of the maximum of a correlation map, x and y refined by a parabola."""
    _, v, _, (x, y) = cv2.minMaxLoc(res)
    off = []
    for a, lo, hi in ((x, res[y, x - 1] if x > 0 else None, res[y, x + 1] if x + 1 < res.shape[1] else None),
                      (y, res[y - 1, x] if y > 0 else None, res[y + 1, x] if y + 1 < res.shape[0] else None)):
        den = None if lo is None or hi is None else lo - 2 * v + hi
        off.append(a + (0.5 * (lo - hi) / den if den is not None and den < -1e-9 else 0.0))
    return off[0], off[1], float(v)


def coarse_align(gray: np.ndarray, quad: np.ndarray, bits: np.ndarray, motion, radius_px: float,
                 cfg: AlignConfig = AlignConfig(), quiet_bits: float = 1.0, blur_px: float = 0.6):
    """The predicted corners quad (4, 2) [px] moved to the best match of the tag's template
    within radius_px [img px] (translation in the template frame). motion: (2,) [img px]
    smear during the exposure (None: still). Returns (corners (4, 2) [px], correlation) or None
    (off the image)."""
    ppb = int(cfg.search_ppb)
    mb = min(cfg.margin_bits, quiet_bits)
    H, S, c = _tpl_homography(quad, ppb, mb)
    ratio = _img_px_per_tpl_px(H)
    R = int(np.ceil(min(radius_px, cfg.max_search_bits * ppb * ratio) / max(ratio, 1e-6))) + 1
    img = _into_template(gray, H, S, R)
    if img is None:
        return None
    tpl = _template(bits, ppb, mb, H, S, motion, blur_px)
    res = cv2.matchTemplate(img, tpl, cv2.TM_CCOEFF_NORMED)
    x, y, v = _peak(res)
    out = cv2.perspectiveTransform((c + [x - R, y - R])[None].astype(np.float64), H.astype(np.float64))[0]
    return out, v


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    d = float(np.sqrt((a * a).sum() * (b * b).sum()))
    return float((a * b).sum() / d) if d > 1e-9 else 0.0


def identity_check(gray: np.ndarray, quad: np.ndarray, tag_id: int, rig_ids, motion, blur_px: float,
                   cfg: AlignConfig = AlignConfig(), quiet_bits: float = 1.0) -> tuple[bool, dict]:
    """Is the tag at quad (4, 2) [px] tag_id? (accepted, figures): correlation of the image in
    the template frame with the tag's template ("rho", >= min_rho), with the best other rig
    id or 90-degree rotation ("alt", rho - alt >= min_gap), and with the template shifted by one
    bit ("shift", <= rho). motion (2,) [img px] / blur_px [img px]: the smear and blur of the
    templates."""
    ppb = int(cfg.search_ppb)
    mb = min(cfg.margin_bits, quiet_bits)
    H, S, _ = _tpl_homography(quad, ppb, mb)
    img = _into_template(gray, H, S, ppb)
    if img is None:
        return False, {}
    centre = img[ppb:ppb + S, ppb:ppb + S]
    bits = tag36h11_bits(tag_id)
    tpl = _template(bits, ppb, mb, H, S, motion, blur_px)
    res = cv2.matchTemplate(img, tpl, cv2.TM_CCOEFF_NORMED)
    rho = _ncc(centre, tpl)
    shift = max(float(res[ppb + dy, ppb + dx]) for dx, dy in ((-ppb, 0), (ppb, 0), (0, -ppb), (0, ppb)))
    alts = [np.rot90(bits, k) for k in (1, 2, 3)]
    alts += [np.rot90(tag36h11_bits(int(i)), k) for i in rig_ids if int(i) != int(tag_id) for k in range(4)]
    alt = max((_ncc(centre, _template(b, ppb, mb, H, S, motion, blur_px)) for b in alts), default=-1.0)
    ok = rho >= cfg.min_rho and rho - alt >= cfg.min_gap and shift <= rho
    return ok, {"rho": rho, "alt": alt, "shift": shift}


def visible_quads(camera, tag_corners: dict, tag_axes: dict, T_cam_cube: np.ndarray, facing_cos: float,
                  min_px_per_bit: float) -> dict:
    """{id: corners (4, 2) [px]} of the rig tags that face the camera (cos > facing_cos) at the
    pose T_cam_cube (4, 4) [m], lie inside the image and are resolved by at least
    min_px_per_bit px per bit in their most foreshortened direction (pupil would find them)."""
    T = np.asarray(T_cam_cube, float)
    out = {}
    for i, (c, n) in tag_axes.items():
        cc, nc = T[:3, :3] @ c + T[:3, 3], T[:3, :3] @ n
        if -(nc @ cc) / max(np.linalg.norm(cc), 1e-9) <= facing_cos:
            continue
        q = predict_quad(camera, tag_corners[i], T)
        if q is not None and np.all(camera.in_image(q)) and _min_px_per_bit(q, _N) >= min_px_per_bit:
            out[i] = q
    return out


def _align_one(det, gray: np.ndarray, tag_id: int, T_pred, cfg: AlignConfig, near):
    """(corners_px (4, 2), corners_norm (4, 2), smear length [px], resolved) of one tag seen at
    the detector's last sight, aligned in gray at its predicted place, or None (refused).
    resolved: at least ``resolved_px_per_bit`` px per bit in its most foreshortened direction
    (below, ECC from the alignment's start stopped up to 0.65 px off on sharp 4-8 px/bit tags
    where it stays within 0.05 px from pupil's corners: docs/decisions/accuracy-handheld.md)."""
    last = det._last[tag_id]
    k = det._missed + 1                                   # frames since the last sight
    v = det._corner_v.get(tag_id, det._velocity)          # [px / frame] its corners' last motion
    by_vel = last + k * np.asarray(v, float)
    by_pose = None if T_pred is None else predict_quad(det.camera, det._tag_corners[tag_id], T_pred)
    frac = det.exposure_frac if det.exposure_frac is not None else (det.fitted_exposure_frac() or 0.0)
    ecc_cfg = det._ecc_config[tag_id]
    blur = det._appearance.get(tag_id, (ecc_cfg.template_blur_px,))[0]
    co = None
    # searched around both predictions (hand-held: each was ~18 px off on average, and the pose's
    # 100+ px at a re-aim of the camera); the better match wins
    for start in [q for q in (by_vel, by_pose) if q is not None]:
        step = (start.mean(0) - last.mean(0)) / k         # predicted motion [px / frame]
        smear = step * frac if det.motion_blur else None
        radius = cfg.search_px + cfg.search_per_motion * float(np.hypot(*step)) * k
        r = coarse_align(gray, start, tag36h11_bits(tag_id), smear, radius, cfg, ecc_cfg.quiet_bits, blur)
        if r is not None and (co is None or r[1] > co[1]):
            co = r
    if co is None or co[1] < cfg.min_coarse:
        return None
    edge = longest_edge(co[0])
    # the smear of the motion to the found place (the prediction's may be off)
    smear = (co[0].mean(0) - last.mean(0)) / k * frac if det.motion_blur else None
    # a first ECC on a coarse template with more iterations (the coarse search leaves ~1 px and
    # the predicted shape), then the detector's ECC as on a pupil quad (its move limit too)
    pre = refine_tag_ecc(gray, co[0], tag36h11_bits(tag_id), camera=det.camera, undistort=edge >= cfg.pre_raw_below_px,
                         config=replace(ecc_cfg, max_px_per_bit=cfg.pre_ppb, max_iter=cfg.pre_iter,
                                        max_move_px=1.5 + cfg.move_bits * edge / _N, inner_bits=0.0),
                         motion_px=smear, appearance=det._appearance.get(tag_id, (None, None, None))[:2]
                         if tag_id in det._appearance else None)
    if pre is None:
        return None
    c, xy, r, m = det._refine_ecc(gray, tag_id, pre.corners_px, edge)
    if xy is None or not np.all(np.isfinite(xy)):
        return None
    ok, _ = identity_check(gray, c, tag_id, near, m, r.blur_px, cfg, ecc_cfg.quiet_bits)
    if not ok:
        det._appearance.pop(tag_id, None)
        return None
    return c, xy, 0.0 if m is None else float(np.hypot(*m)), _min_px_per_bit(c, _N) >= cfg.resolved_px_per_bit


def track_tags(det, gray: np.ndarray, T_pred, cfg: AlignConfig = AlignConfig(), only=None) -> tuple[dict, bool]:
    """The tags of ``det``'s (``TagDetector``) last sight aligned in gray (H, W) uint8:
    ({id: (corners_px (4, 2), corners_norm (4, 2), smear [px], resolved)}, complete). T_pred
    (4, 4) [m]: the tracker's predicted cube pose or None. complete: every tag predicted visible
    was aligned and resolved -- at T_pred those of ``visible_quads``, without a pose the tags of
    the last sight. only: the ids of the last sight to align (None: all); at T_pred only those
    predicted visible are. The identity check
    compares with the tags seen last or predicted visible (the others cannot be in the image)."""
    if not det._last or det._missed > min(det.keep_lost, cfg.max_missed):
        return {}, False
    ids = [i for i in det._last if only is None or i in only]
    need = set(ids)
    if T_pred is not None:
        vis = visible_quads(det.camera, det._tag_corners, det._tag_axes, T_pred, det.facing_cos,
                            cfg.min_px_per_bit)
        need = set(vis)
        ids = [i for i in ids if i in need]   # turned away or leaving the image: pupil's loss is right
    # the identity check's alternatives: the rig tags that can be in the image (facing the
    # camera at T_pred, or seen last), each in 4 rotations
    near = set(det._last) | set(need)
    out = {}
    for i in ids:
        r = _align_one(det, gray, i, T_pred, cfg, near)
        if r is not None:
            out[i] = r
    return out, bool(out) and need <= set(out) and all(r[3] for r in out.values())
