"""Photometric refinement of tag corners: align the tag's known bitmap to the image (ECC).

pupil-apriltags fits the four corners from the tag's four OUTER edges only. On a small tag
(30-110 px edge) a fraction of a pixel of noise, blur and H.264 on those four lines moves the
corners by 0.2-0.4 px, which is the rotation error of a one-tag pose far from the camera. The
tag's interior is known exactly (tag36h11 bits), so every bit edge inside the tag can help:
here the tag's bitmap (black border, data bits, a white margin around it) is aligned to the
image with OpenCV's enhanced-correlation maximisation (``cv2.findTransformECC``,
MOTION_HOMOGRAPHY), started from the homography of the detected corners. The refined corners
are the aligned homography applied to the template's black-square corners.

ECC is invariant to the image's gain and offset (zero-mean normalised correlation), so the
printed black/white levels and the lighting need not be known.

The template's appearance is fitted to the image first: the blur (a Gaussian, sigma chosen
among candidates by linear least squares) and the brightness of the white quiet zone (a cube
face is rarely the paper's white). A template sharper or blurrier than the image, or a margin
brighter than the image's, biases the fitted tag's size (measured: ~0.05 px per corner, i.e.
~1 per mille of the distance of a 50 px tag). The template holds only as much of the quiet
zone as the rig says is printed (``quiet_bits``), minus a guard band that the blur of whatever
lies beyond must not reach.

A tag that moves during the exposure is smeared along its image motion; ``motion_px`` smears
the template by the same straight motion (given, or a frame's motion with the exposure's share of
it fitted among candidates). A quiet zone narrower than the blur mixes what lies beyond it (the
cube's edge: the next face, the background) into the black border's outer edge; ``inner_bits``
aligns on the inner edges only. Both are measured in docs/decisions/accuracy-blur.md (opt-in in
the detector: wins under blur with a known exposure, losses on sharp tags).

Lens distortion: a homography maps a plane exactly only into an undistorted (pinhole) image.
With ``camera`` given, a small patch around the tag is first resampled into a local
undistorted view (an affine image of the normalised plane with the raw image's local pixel
density; ``cv2.remap`` with a map built from ``Camera.project``); ECC runs in that view and
the corners come out in undistorted normalised coordinates. Measured on 4K GoPro-like
synthetic video (clean4k, template at the image's resolution, max_px_per_bit=64): tags of
> 300 px, near the image edge, had pupil corners 0.66 px median off (straight lines fitted to
curved edges), ECC in the raw image 0.86 px, ECC in the view 0.02 px; 110-300 px tags 0.17 /
0.18 / 0.03 px. (Such tags cost 35-90 ms each, so the detector refines only small ones; see
``detect.TagDetector``.) Without ``camera`` ECC runs on the raw image.

Refused (None; the caller keeps the detector's corners): ECC not converging, low
correlation (occlusion), a fitted blur above ``max_blur_px`` (motion blur, which the
isotropic blur model does not describe), a tag too foreshortened (``min_px_per_bit``), a
patch leaving the image, a corner moving more than ``max_move_px`` (+ ``move_per_smear`` x the smear).

Pixels: OpenCV convention (integer coordinates are pixel centres), as everywhere in mocap_gt.
Corner order: pupil-apriltags (tag's bottom-left, bottom-right, top-right, top-left).

No library does this as a whole (OpenCV/pupil refine corners from gradients near the corner
or the outer edges only); the pieces are OpenCV's (template warping, ECC, remap).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

_MAP_STEP = 4   # [view px] spacing of the exactly projected lens-map samples
# blur candidates [template px]: uniform steps (for the parabola), fixed values (for the cache)
_SIGMAS_TPL = 0.35 * np.arange(1, 10)


@dataclass(frozen=True)
class EccConfig:
    """Settings of :func:`refine_tag_ecc`.

    quiet_bits: width of the white quiet zone printed around the black border [bits] (the
        official tag36h11 images: 1; a 13 cm tag on a 15 cm cube: 1 cm = 0.615 bit).
    margin_bits: the template includes at most this much of the quiet zone [bits] ...
    guard_px: ... and stops this far inside the quiet zone's outer edge [image px] (blur of
        whatever lies beyond the quiet zone must not reach the template).
    px_per_bit: template resolution [template px / bit]; None = about the image's (rounded up,
        at least 3, at most ``max_px_per_bit``: ECC's cost grows with the template's area;
        measured on clean4k 60-110 px tags: 5 px/bit 0.066 px median corner error, the image's
        8-14 px/bit 0.058).
    template_blur_px: Gaussian sigma applied to the template, in IMAGE pixels (the lens blur of
        the image; the template is sharp otherwise).
    gauss_filt_size: ECC's own Gaussian pre-filter of both images [px], odd (1 = none).
    max_iter, eps: ECC termination (iterations, correlation increment).
    min_rho: reject the result when the final correlation coefficient is lower (occlusion,
        wrong template).
    max_move_px: reject when a corner moved more than this [image px] from the detection ...
    move_per_smear: ... plus this x the tag's motion during the exposure [px/px] (the
        detector's quad on a smeared tag is off along the motion by up to half the smear:
        measured on the handheld preset, tags smeared 10-14 px aligned at rho 0.97-0.98 moved
        2-4 px and were refused, their pupil corners put the label 8-31 mm off).
    adapt: "none" | "pre" | "post" | "twice": estimate the image's blur and the margin's
        brightness (linear least squares over blur candidates) at the initial corners ("pre"),
        after a first alignment of ``first_iter`` iterations ("post"), or both ("twice": fit,
        align, fit again at the aligned corners, align), and align with a template that has them
        (a mismatch of either biases the tag's size).
    max_blur_px: reject when the fitted blur sigma is larger [image px]: that is motion blur,
        which the isotropic blur model does not fit (measured on clean4k: tags fitted at
        sigma > 2 px came out 1.1 px median off, pupil's corners 0.5 px; below 2 px ECC was
        better than pupil in every blur class).
    min_px_per_bit: reject tags with fewer image px per bit in their most foreshortened
        direction (seen at a grazing angle the quiet zone is ~1 px wide, and the image's blur
        is anisotropic in the tag's frame where the template's is not: the fit stretches the
        tag; measured 0.3-0.8 px errors at 2-2.5 px/bit where pupil had 0.1-0.4 px). 2.5 vs 3
        measured on three 4K recordings: 3-4 m median rotation 0.06-0.17 vs 0.06-0.24 deg.
    inner_bits: > 0: the alignment (not the appearance fit) uses only the template inside
        [inner_bits, n - inner_bits] bits of the black square: the black border's outer edge,
        the quiet zone and what lies beyond it, which a blur mixes when the quiet zone is
        narrow, are left out, and the corners are the homography of the inner edges (the
        border's inner edge and the data bits) extrapolated. Measured (studies/edge_bias.py,
        docs/decisions/accuracy-blur.md): a 0.615-bit quiet zone next to a surround brighter or
        darker than the paper moves the full template's corners by up to +-0.25 px at 4 px of
        blur; on the inner edges the bias is within +-0.02 px. On sharp small tags the inner
        edges alone are the noisier fit (640x360 tags of 20-60 px: median corner error 0.123 px
        full, 0.18 px inner).
    """

    quiet_bits: float = 1.0
    margin_bits: float = 0.5
    guard_px: float = 2.0
    px_per_bit: int | None = None
    max_px_per_bit: int = 6
    template_blur_px: float = 0.6
    gauss_filt_size: int = 1
    max_iter: int = 6
    eps: float = 1e-5
    min_rho: float = 0.8
    max_move_px: float = 1.5
    move_per_smear: float = 0.5
    adapt: str = "pre"
    max_blur_px: float = 2.0
    min_px_per_bit: float = 2.5
    first_iter: int = 10
    inner_bits: float = 0.0


@dataclass(frozen=True)
class EccResult:
    """corners_px (4, 2) [px] distorted image, OpenCV centres, pupil order; corners_norm (4, 2)
    undistorted normalised coordinates (only with a camera, else None); rho: ECC correlation
    coefficient in [-1, 1]; moved_px: largest corner displacement from the input corners [px];
    blur_px: blur sigma of the final template [image px]; margin_level: its margin brightness
    (black 0, white 1); exposure_frac: the share of the given frame-interval motion that the
    template was smeared by (fitted, or 1 when the motion was the exposure's; 0 = no motion)."""

    corners_px: np.ndarray
    corners_norm: np.ndarray | None
    rho: float
    moved_px: float
    blur_px: float
    margin_level: float
    exposure_frac: float = 0.0


@lru_cache(maxsize=256)
def _template_parts(bits_key: bytes, n: int, ppb: int, margin_px: int):
    """(tag (S, S) float32: black 0 / white 1 inside the tag, 0 in the margin; margin (S, S)
    float32: 1 in the margin, 0 inside the tag)."""
    bits = np.frombuffer(bits_key, dtype=bool).reshape(n, n)
    cells = np.where(bits, 1.0, 0.0).astype(np.float32)
    # each bit is a block of ppb x ppb template pixels: the bit edges fall on pixel boundaries,
    # so nearest-neighbour upscaling is the exact area sampling of the printed pattern
    tag = cv2.resize(cells, (n * ppb, n * ppb), interpolation=cv2.INTER_NEAREST)
    tag = cv2.copyMakeBorder(tag, margin_px, margin_px, margin_px, margin_px,
                             cv2.BORDER_CONSTANT, value=0.0)
    margin = np.ones_like(tag)
    margin[margin_px:margin_px + n * ppb, margin_px:margin_px + n * ppb] = 0.0
    tag.setflags(write=False)
    margin.setflags(write=False)
    return tag, margin


def _blur(img: np.ndarray, sigma: float) -> np.ndarray:
    if sigma <= 0:
        return img
    return cv2.GaussianBlur(img, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)


def motion_kernel(motion: tuple[float, float]) -> np.ndarray | None:
    """Normalised kernel (k, k) float32, k odd, of a straight uniform motion ``motion`` (dx, dy)
    [px] centred on the middle of the exposure (a segment from -motion/2 to +motion/2 splatted
    bilinearly at 8 samples per px); None below 0.5 px."""
    m = np.asarray(motion, float)
    L = float(np.hypot(*m))
    if L < 0.5:
        return None
    r = int(np.ceil(np.abs(m).max() / 2.0)) + 1
    k = 2 * r + 1
    ker = np.zeros((k, k), np.float64)
    s = (np.arange(int(np.ceil(8 * L)) + 1) / np.ceil(8 * L) - 0.5)[:, None] * m[None] + r
    x0, y0 = np.floor(s[:, 0]).astype(int), np.floor(s[:, 1]).astype(int)
    fx, fy = s[:, 0] - x0, s[:, 1] - y0
    for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        np.add.at(ker, (y0 + dy, x0 + dx), w)
    return (ker / ker.sum()).astype(np.float32)


def _smear(img: np.ndarray, motion_key: tuple[float, float] | None) -> np.ndarray:
    """img filtered by the motion kernel of motion_key [template px] (unchanged for None)."""
    ker = None if motion_key is None else motion_kernel(motion_key)
    if ker is None:
        return img
    return cv2.filter2D(img, -1, ker, borderType=cv2.BORDER_REPLICATE)


def tag_template(bits: np.ndarray, px_per_bit: int, margin_bits: float, blur_px: float = 0.0,
                 margin_level: float = 1.0, motion_px=None) -> tuple[np.ndarray, np.ndarray]:
    """The tag's image as a template.

    bits: (n, n) bool, True = white, row 0 at the top of the upright tag (``synth.tags``);
    px_per_bit: template pixels per bit; margin_bits: width of the margin around the black
    border [bits]; blur_px: Gaussian sigma [template px]; margin_level: brightness of the
    margin (black = 0, the tag's white = 1); motion_px: (dx, dy) [template px] straight motion
    during the exposure (None: none), applied before the Gaussian. Returns (template float32 (S, S),
    S = n ppb + 2 round(margin_bits ppb), corners (4, 2) [template px, OpenCV centres] of the
    black square's outer edge in pupil order (BL, BR, TR, TL of the upright tag)).
    """
    bits = np.ascontiguousarray(bits, dtype=bool)
    n = bits.shape[0]
    ppb = int(px_per_bit)
    tag, margin = _template_parts(bits.tobytes(), n, ppb, int(round(margin_bits * ppb)))
    mk = None if motion_px is None else tuple(float(v) for v in motion_px)
    tpl = _blur(_smear(tag + np.float32(margin_level) * margin, mk), float(blur_px))
    return tpl, _template_geometry(n, ppb, margin_bits)[1]


def _template_geometry(n: int, ppb: int, margin_bits: float):
    """(template size S [px], black-square corners (4, 2) [template px, OpenCV centres, pupil
    order BL, BR, TR, TL of the upright tag])."""
    m = int(round(margin_bits * ppb))
    lo, hi = m - 0.5, m + n * ppb - 0.5       # pixel (0, 0) covers [-0.5, 0.5)
    return n * ppb + 2 * m, np.array([[lo, hi], [hi, hi], [hi, lo], [lo, lo]], float)


@lru_cache(maxsize=256)
def _candidates(bits_key: bytes, n: int, ppb: int, margin_px: int, motion_key=None):
    """The template parts (smeared by the motion ``motion_key`` (dx, dy) [template px, rounded
    by the caller], None = none) blurred by every candidate sigma of _SIGMAS_TPL, stacked, with the
    parts of the normal equations that do not depend on the image (cached: a video shows the
    same tags at similar sizes frame after frame). Returns (T (K, S^2), M (K, S^2),
    AtA (K, 3, 3)) for the model y ~ a + b T_k + c M_k."""
    tag, margin = _template_parts(bits_key, n, ppb, margin_px)
    tag, margin = _smear(tag, motion_key), _smear(margin, motion_key)
    # float32 images, float64 sums (half the memory traffic of float64 stacks; measured 7.8 ->
    # ms per call at 16 px/bit, a cache miss of every frame's motion)
    T = np.stack([_blur(tag, float(s)).ravel() for s in _SIGMAS_TPL])
    M = np.stack([_blur(margin, float(s)).ravel() for s in _SIGMAS_TPL])
    N = float(T.shape[1])
    f8 = np.float64
    st, sm = T.sum(1, dtype=f8), M.sum(1, dtype=f8)
    tt, tm, mm = (T * T).sum(1, dtype=f8), (T * M).sum(1, dtype=f8), (M * M).sum(1, dtype=f8)
    AtA = np.stack([np.stack([np.full_like(st, N), st, sm], 1), np.stack([st, tt, tm], 1),
                    np.stack([sm, tm, mm], 1)], 1)
    for a in (T, M, AtA):
        a.setflags(write=False)
    return T, M, AtA


def _fit_appearance(warped: np.ndarray, cands):
    """Blur sigma [template px] and margin level that best explain the image warped into the
    template frame: warped ~ a + b blur(tag) + c blur(margin), linear least squares (3 x 3
    normal equations) for every candidate sigma of _SIGMAS_TPL, the sigma of least residual
    refined by a parabola (uniform spacing). cands: _candidates(...). Returns (sigma, level,
    residual sum of squares of the best candidate)."""
    T, M, AtA = cands
    y = warped.ravel().astype(np.float32)
    f8 = np.float64
    # element-wise products summed in float64, not BLAS gemv: OpenBLAS's threads on these small
    # products spin against the decoder's (measured: 18 ms per call under load, 1.5 ms in one thread)
    Aty = np.stack([np.full(len(T), y.sum(dtype=f8)), (T * y).sum(1, dtype=f8), (M * y).sum(1, dtype=f8)], 1)
    try:
        coef = np.linalg.solve(AtA, Aty[..., None])[..., 0]
    except np.linalg.LinAlgError:
        return float(_SIGMAS_TPL[0]), 1.0, float("inf")
    res = float((y * y).sum(dtype=f8)) - np.sum(coef * Aty, 1)
    k = int(np.argmin(res))
    sigma = float(_SIGMAS_TPL[k])
    if 0 < k < len(_SIGMAS_TPL) - 1:
        r0, r1, r2 = res[k - 1], res[k], res[k + 1]
        den = r0 - 2 * r1 + r2
        if den > 0:
            sigma += 0.5 * (r0 - r2) / den * float(_SIGMAS_TPL[1] - _SIGMAS_TPL[0])
    level = coef[k, 2] / coef[k, 1] if abs(coef[k, 1]) > 1e-9 else 1.0
    return sigma, float(np.clip(level, 0.0, 1.5)), float(res[k])


def _min_px_per_bit(quad: np.ndarray, n: int) -> float:
    """Image px per bit in the tag's most foreshortened direction: the smaller singular value of
    the least-squares affine map bits -> image px of the four corners quad (4, 2) [px] of an
    n x n bit square (closed form for a square: the columns are the mean edge vectors; 2 x 2
    singular values from trace/det)."""
    bl, br, tr, tl = quad
    ax, ay = (br - bl + tr - tl) / (2.0 * n), (bl - tl + br - tr) / (2.0 * n)
    fro2 = float(ax @ ax + ay @ ay)
    det = abs(float(ax[0] * ay[1] - ax[1] * ay[0]))
    return float(np.sqrt(max(0.5 * (fro2 - np.sqrt(max(fro2 ** 2 - 4.0 * det ** 2, 0.0))), 0.0)))


def _motion_in_template(H0: np.ndarray, S: int, motion) -> np.ndarray | None:
    """The image motion (2,) [img px] in template px (None: no motion): the inverse of the
    Jacobian of H0 (template -> image, 3 x 3) at the centre of the S x S template."""
    if motion is None or not np.all(np.isfinite(motion)) or np.hypot(*motion) <= 0:
        return None
    q = H0 @ np.array([S / 2.0 - 0.5, S / 2.0 - 0.5, 1.0])
    Jh = (H0[:2, :2] * q[2] - np.outer(q[:2], H0[2, :2])) / q[2] ** 2   # d(img)/d(tpl)
    return np.linalg.solve(Jh, np.asarray(motion, float))


def _ecc(img: np.ndarray, quad: np.ndarray, bits: np.ndarray, cfg: EccConfig, motion=None,
         fractions=None, appearance=None):
    """ECC of the template on img (H, W) uint8 or float32 from the corner estimate quad (4, 2)
    [img px]. motion: (2,) [img px] straight image motion of the tag during the exposure
    (None: a still tag) -- or, with ``fractions`` (candidate exposure / frame interval
    ratios), its motion over one frame interval, the ratio being fitted with the blur.
    appearance: (blur sigma [img px], margin level) of an earlier fit of this tag: used
    instead of fitting them (not with ``fractions``).
    Returns (refined quad (4, 2), rho, blur sigma [img px], margin level, exposure fraction
    used (1.0 without fractions, 0.0 without motion)) or None."""
    edge = float(np.mean(np.linalg.norm(quad - np.roll(quad, 1, axis=0), axis=1)))
    n = bits.shape[0]
    ppb = cfg.px_per_bit or int(np.clip(np.ceil(edge / n), 3, cfg.max_px_per_bit))
    scale = ppb * n / max(edge, 1e-6)           # template px per image px
    px_bit = _min_px_per_bit(quad, n)
    if px_bit < cfg.min_px_per_bit:
        return None                              # too foreshortened / too small: keep the detection
    margin_bits = min(cfg.margin_bits, (cfg.quiet_bits * px_bit - cfg.guard_px) / px_bit)
    margin_bits = max(margin_bits, 1.0 / ppb)   # at least one template pixel of white
    sigma, level, frac = cfg.template_blur_px, 1.0, 0.0
    if cfg.adapt == "pre":                      # the template is made after the fit below
        S, c_tpl = _template_geometry(n, ppb, margin_bits)
    else:
        tpl, c_tpl = tag_template(bits, ppb, margin_bits, sigma * scale)
        S = tpl.shape[0]
    H0 = cv2.getPerspectiveTransform(c_tpl.astype(np.float32), quad.astype(np.float32))
    # the image motion in template px: the inverse of H0's Jacobian at the template centre
    m_tpl = _motion_in_template(H0, S, motion)
    # crop the image region that the template covers (+ a border for the warp's motion)
    box = np.array([[-0.5, -0.5], [S - 0.5, -0.5], [S - 0.5, S - 0.5], [-0.5, S - 0.5]],
                   np.float32)
    foot = cv2.perspectiveTransform(box[None], H0)[0]
    pad = 4 + cfg.gauss_filt_size          # [px] room for the warp to move
    if motion is not None and np.all(np.isfinite(motion)):
        pad += int(np.ceil(0.5 * np.hypot(*motion)))   # and for the smear
    x0 = int(np.floor(foot[:, 0].min() - pad))
    y0 = int(np.floor(foot[:, 1].min() - pad))
    x1 = int(np.ceil(foot[:, 0].max() + pad)) + 1
    y1 = int(np.ceil(foot[:, 1].max() + pad)) + 1
    h, w = img.shape
    if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
        return None                              # tag at the image border: keep the detection
    crop = np.ascontiguousarray(img[y0:y1, x0:x1], dtype=np.float32)
    T = np.array([[1.0, 0, -x0], [0, 1.0, -y0], [0, 0, 1.0]])
    warp = (T @ H0).astype(np.float32)
    warp /= warp[2, 2]
    # a template with the blur and margin brightness of this image (a mismatch of either
    # biases the fitted tag size, measured ~0.05 px per corner): fitted at the initial corners
    # ("pre") or after a first alignment ("post", slower)
    steps = {"none": ("ecc",), "pre": ("fit", "ecc"), "post": ("ecc1", "fit", "ecc"),
             "twice": ("fit", "ecc1", "fit", "ecc")}[cfg.adapt]
    for step in steps:
        if step == "fit" and appearance is not None and not fractions:
            sigma, level = float(appearance[0]), float(appearance[1])
            mk = _motion_key(m_tpl, 1.0)
            frac = 1.0 if m_tpl is not None else 0.0
            tpl, _ = tag_template(bits, ppb, margin_bits, sigma * scale, level, motion_px=mk)
            continue
        if step == "fit":
            warped = cv2.warpPerspective(crop, warp, (S, S),
                                         flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
            key = (np.ascontiguousarray(bits, bool).tobytes(), n, ppb,
                   int(round(margin_bits * ppb)))
            best = None
            for f in (fractions if (fractions and m_tpl is not None) else (1.0,)):
                mk = _motion_key(m_tpl, f)
                sig_tpl, lev, res = _fit_appearance(warped, _candidates(*key, mk))
                if best is None or res < best[2]:
                    best = (sig_tpl, lev, res, f, mk)
            sig_tpl, level, _, frac, mk = best
            frac = frac if m_tpl is not None else 0.0
            sigma = sig_tpl / scale
            if sigma > cfg.max_blur_px:
                return None                      # blur the model does not explain: keep the detection
            tpl, _ = tag_template(bits, ppb, margin_bits, sigma * scale, level, motion_px=mk)
            continue
        iters = cfg.first_iter if step == "ecc1" else cfg.max_iter
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, int(iters), float(cfg.eps))
        # inner_bits: align on the inner part of the template only (a sub-image starting at
        # template pixel k: the warp of the sub-image is warp @ shift(k))
        k = int(round(cfg.inner_bits * ppb)) + int(round(margin_bits * ppb)) if cfg.inner_bits > 0 else 0
        sh = np.array([[1.0, 0, k], [0, 1.0, k], [0, 0, 1.0]], np.float32)
        try:
            rho, wk = cv2.findTransformECC(np.ascontiguousarray(tpl[k:S - k, k:S - k]), crop,
                                           (warp @ sh).astype(np.float32), cv2.MOTION_HOMOGRAPHY, crit,
                                           None, int(cfg.gauss_filt_size))
            warp = (wk @ np.linalg.inv(sh)).astype(np.float32)
        except cv2.error:
            return None                          # did not converge (e.g. flat or occluded crop)
        if not np.all(np.isfinite(warp)) or rho < cfg.min_rho:
            return None
    Ti = np.array([[1.0, 0, x0], [0, 1.0, y0], [0, 0, 1.0]])
    out = cv2.perspectiveTransform(c_tpl[None].astype(np.float64),
                                   Ti @ warp.astype(np.float64))[0]
    return out, float(rho), float(sigma), float(level), float(frac)


def _motion_key(m_tpl, frac: float):
    """The template-px motion m_tpl x frac rounded to 1/4 px (a cache key), None below 0.5 px."""
    if m_tpl is None:
        return None
    m = np.round(np.asarray(m_tpl, float) * float(frac) * 4.0) / 4.0
    return None if np.hypot(*m) < 0.5 else (float(m[0]), float(m[1]))


def _local_lens(camera, c: np.ndarray):
    """(normalised coordinates (4, 2) of the corners c (4, 2) [px], J (2, 2) [px]: the lens's
    Jacobian d(uv)/d(xy) over the tag), or (None, None) outside the model's domain. J is the
    least-squares affine fit of the pixels on the normalised coordinates (the lens's secant over
    the tag: as good as the tangent here, and no projection call)."""
    xy, ok = camera.normalize(c)
    if not np.all(ok):
        return None, None
    X = np.column_stack([xy - xy.mean(0), np.ones(4)])
    sol, *_ = np.linalg.lstsq(X, c, rcond=None)
    J = sol[:2].T
    if not np.all(np.isfinite(J)) or abs(np.linalg.det(J)) < 1e-9:
        return None, None
    return xy, J


def rolling_displacement(uv: np.ndarray, c: np.ndarray, corner_motion: np.ndarray,
                         row_frames: float) -> np.ndarray:
    """(N, 2) [px] displacement of raw-image points uv (N, 2) [px], as the scene was when the
    centre row of the tag c (4, 2) [px] was read, to where a rolling shutter shows them (row y
    read at y x row_frames frame intervals). The tag's image velocity [px per frame] is the
    affine field through its corners' motion ``corner_motion`` (4, 2) (a turning or approaching
    tag moves its corners differently: the part one homography of the tag cannot follow).
    Solved for the row the point is read on: dy = v_y k (y - y_c) / (1 - v_y k)."""
    return _rolling_shift(c, corner_motion, row_frames)(uv)


def _rolling_shift(c: np.ndarray, corner_motion, row_frames: float):
    """uv (N, 2) -> :func:`rolling_displacement` of uv for the tag c (its velocity field fitted
    once: the view's map, the corners and their way back all use it)."""
    c = np.asarray(c, float)
    A, *_ = np.linalg.lstsq(np.column_stack([c, np.ones(4)]), np.asarray(corner_motion, float),
                            rcond=None)
    k, yc = float(row_frames), float(c[:, 1].mean())

    def shift(uv):
        uv = np.asarray(uv, float).reshape(-1, 2)
        v = np.column_stack([uv, np.ones(len(uv))]) @ A
        y = uv[:, 1] - yc
        dy = v[:, 1] * k * y / (1.0 - v[:, 1] * k)
        return np.column_stack([v[:, 0] * k * (y + dy), dy])
    return shift


def _sample(maps: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of maps (H, W, 2) at points q (N, 2) [px, inside the map]."""
    x, y = q[:, 0], q[:, 1]
    x0 = np.clip(np.floor(x).astype(int), 0, maps.shape[1] - 2)
    y0 = np.clip(np.floor(y).astype(int), 0, maps.shape[0] - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    # the four neighbours in float64 (only these: not a float64 copy of the whole map)
    m00, m01, m10, m11 = (maps[r, c].astype(np.float64)
                          for r, c in ((y0, x0), (y0, x0 + 1), (y0 + 1, x0), (y0 + 1, x0 + 1)))
    return (1 - fx) * (1 - fy) * m00 + fx * (1 - fy) * m01 + (1 - fx) * fy * m10 + fx * fy * m11


def _aligned_in_local_view(gray, c, xy, J, bits, camera, config, motion_px, exposure_fractions,
                           appearance, rolling):
    """:func:`refine_tag_ecc` in the local undistorted view: (corners_px (4, 2) [px], corners_norm
    (4, 2), rho, blur_px, margin_level, exposure_frac) or None; xy (4, 2) / J (2, 2): the
    corners' normalised coordinates and the lens's Jacobian over the tag (:func:`_local_lens`)."""
    # local undistorted view around the tag: view pixel p <-> normalised xy with
    # p = J (xy - xy_c) + p0, J ~ the lens's Jacobian d(uv)/d(xy) over the tag. An affine
    # image of the undistorted plane, so a plane still maps by a homography, and it matches
    # the raw image to first order (same pixel density and blur in every direction).
    xy_c = xy.mean(0)
    Ji = np.linalg.inv(J)
    n = bits.shape[0]
    edge_px = np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)
    margin = ((min(config.margin_bits, config.quiet_bits) + 0.5) * float(edge_px.mean()) / n
              + 6 + config.gauss_filt_size)
    # the lens map is smooth: exact projections on a coarse grid (every _MAP_STEP px of the
    # view), bilinearly interpolated by cv2.resize (error ~ step^2/8 * u'' < 2e-3 px for
    # GoPro-like distortion; 16x fewer projections). Coarse sample i sits at view pixel
    # (i + 0.5) * step - 0.5 (cv2.resize's pixel-area alignment); the view gets one extra
    # step of border where resize would only replicate.
    k = _MAP_STEP
    shift = None
    if rolling is not None:
        shift = _rolling_shift(c, *rolling)
        xy = xy - shift(c) @ Ji.T              # the corners at the centre row's time
    pq = (xy - xy_c) @ J.T                          # corners in the view, origin at p0
    p0 = -pq.min(0) + margin + k
    quad = pq + p0
    nc = (np.ceil((quad.max(0) + margin + k) / k).astype(int) + 1)
    gx, gy = np.meshgrid((np.arange(nc[0]) + 0.5) * k - 0.5,
                         (np.arange(nc[1]) + 0.5) * k - 0.5)
    g = (np.column_stack([gx.ravel(), gy.ravel()]) - p0) @ Ji.T + xy_c
    uv, okp = camera.project(np.column_stack([g, np.ones(len(g))]))
    if not np.all(okp):
        return None
    h, w = gray.shape
    if (uv[:, 0].min() < 0 or uv[:, 1].min() < 0 or uv[:, 0].max() > w - 1
            or uv[:, 1].max() > h - 1):
        return None                      # patch leaves the image: keep the detection
    if shift is not None:
        uv = uv + shift(uv)                  # where the read-out shows those points
    coarse = uv.reshape(nc[1], nc[0], 2).astype(np.float32)
    maps = cv2.resize(coarse, (int(nc[0]) * k, int(nc[1]) * k), interpolation=cv2.INTER_LINEAR)
    view = cv2.remap(gray, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(np.float32)
    # the view has the raw image's local pixel density and orientation (J): the motion
    # in view px is the raw one to first order
    r = _ecc(view, quad, bits, config, motion_px, exposure_fractions, appearance)
    if r is None:
        return None
    q, rho, sigma, level, frac = r
    norm = (q - p0) @ Ji.T + xy_c
    # back to raw pixels through the view's own map (bilinear; < 2e-3 px from an exact
    # projection, see above, and a projection call less)
    out = _sample(maps, q)
    if shift is not None:                    # the corners where (and when) their rows were read
        norm, ok = camera.normalize(out)
        if not np.all(ok):
            return None
    return out, norm, rho, sigma, level, frac


def refine_tag_ecc(gray: np.ndarray, corners_px: np.ndarray, bits: np.ndarray, *,
                   camera=None, undistort: bool = True,
                   config: EccConfig = EccConfig(), motion_px=None,
                   exposure_fractions=None, appearance=None, rolling=None) -> EccResult | None:
    """Refine one tag's corners by aligning its bitmap to the image.

    gray: (H, W) uint8 (or float) image; corners_px: (4, 2) [px, OpenCV centres, pupil order]
    the detected corners (start of the search); bits: (n, n) bool tag pattern inside the outer
    edge of the black border, True = white, row 0 at the top of the upright tag
    (``synth.tags.tag36h11_bits``); camera: ``camera.Camera`` of the image (None = align in
    the raw image, ignoring distortion, no corners_norm); undistort: with a camera, align in the
    local undistorted view (True) or in the raw image (False: about half the cost; for small
    tags, whose edges the lens hardly bends, as accurate: measured 0.049 vs 0.047 px median on
    30-60 px tags, 0.084 vs 0.063 on 60-110 px), corners_norm then from the detected corners'
    normalised coordinates moved by the local lens Jacobian. motion_px: (2,) [px] the tag's
    straight image motion during the exposure (the template is smeared by it: a tag moving
    during the exposure); with ``exposure_fractions`` (candidate ratios exposure / frame
    interval, e.g. (0, 0.125, ..., 1)) motion_px is its motion over one frame interval and the
    ratio is fitted with the blur (least residual). appearance: (blur_px, margin_level) of an
    earlier result for this tag, reused instead of the appearance fit (a tracked tag's lens
    blur and quiet-zone brightness change slowly; the fit is half of ECC's cost). rolling:
    (corner_motion (4, 2) [px per frame] of the corners c, row_frames [frame intervals per image
    row]: the rolling shutter's read-out / (H - 1) x frame rate) or None (global shutter): the
    local view is then resampled as if every row of the tag had been read at the time of its
    centre row, so that one homography maps the tag (:func:`rolling_displacement`), and the
    corners are moved back to where the read-out shows them (only with ``undistort``). Returns
    None for the refusals listed in the module docstring; the caller then keeps the detected
    corners.
    """
    c = np.asarray(corners_px, float).reshape(4, 2)
    xy = J = None
    if camera is not None:
        xy, J = _local_lens(camera, c)
        if J is None:
            return None
    if camera is None or not undistort:
        r = _ecc(gray, c, bits, config, motion_px, exposure_fractions, appearance)
        if r is None:
            return None
        out, rho, sigma, level, frac = r
        # corners move by < max_move_px: the lens's Jacobian over the tag maps the move to the
        # normalised plane (measured on clean4k: <= 0.005 px, median 0.0004 px, from an exact
        # normalize of the refined corners, which would cost another 0.3 ms)
        norm = None if J is None else xy + (out - c) @ np.linalg.inv(J).T
    else:
        r = _aligned_in_local_view(gray, c, xy, J, bits, camera, config, motion_px,
                                   exposure_fractions, appearance, rolling)
        if r is None:
            return None
        out, norm, rho, sigma, level, frac = r
    moved = float(np.linalg.norm(out - c, axis=1).max())
    smear = 0.0 if motion_px is None else float(np.hypot(*motion_px)) * (frac if exposure_fractions else 1.0)
    if moved > config.max_move_px + config.move_per_smear * smear:
        return None
    return EccResult(out, norm, rho, moved, sigma, level, frac)


def rig_ecc_config(rig, tag, inner_edges: bool = False, max_px_per_bit: int = 6, max_iter: int = 6):
    """EccConfig of one rig tag (``TagDetector``'s): the white quiet zone around it is
    (cube edge - tag size) / 2 when the rig gives the cube's edge, else the official tag image's 1 bit. inner_edges: a
    quiet zone narrower than a bit (a 13 cm tag on a 15 cm cube: 0.615) is aligned on the tag's
    inner edges (``inner_bits`` 0.5): what lies beyond the cube's edge, blurred into the narrow
    quiet zone, biases the outer edge and with it the range (docs/decisions/accuracy-blur.md)."""
    quiet = 1.0
    cube_edge = getattr(rig, "cube_edge", None)
    if cube_edge:
        quiet = float(np.clip((float(cube_edge) - tag.size) / 2.0 / (tag.size / 8.0), 0.0, 1.0))
    return EccConfig(quiet_bits=quiet, inner_bits=0.5 if inner_edges and quiet < 1.0 else 0.0,
                     max_px_per_bit=int(max_px_per_bit), max_iter=int(max_iter))
