"""Intrinsic calibration from target observations: view selection, initialisation, joint
refinement over camera.py's models, outlier-corner rejection, uncertainties.

Pipeline (:func:`calibrate_observations`):

1. keep usable views (enough tags, kalibr.md §3); drop those blurred beyond ``max_blur_px``
   (default :func:`blur_limit_px`: 2 px at 1080p, 4 px at 4K)
   (views.view_blur: the tag edges' width beyond the sharpest views', and the target's motion
   between examined frames times the exposure when it is known); select at most ``max_views``
   well-spread ones (views.select_views: greedy farthest point on where the homography puts
   the board's outer corners; near-duplicates never used).
2. initial focal length: principal point at the image centre ((w-1)/2, (h-1)/2); candidates from
   a sweep over an equidistant (f-theta) lens, scored by how well each view's back-projected
   corners fit a plane homography (works for wide GoPro lenses where Zhang's homography
   initialisation is biased by distortion), plus Zhang's (cv2.initCameraMatrix2D) for narrow
   lenses; each candidate is refined on a subset of views and the best kept.
3. per-view pose by PnP on normalised coordinates (rays within 80 degrees of the axis, like
   Kalibr), joint Levenberg-Marquardt refinement (bundle.py, Schur complement) of intrinsics +
   all poses in the pinhole-equi model, conversion to the requested model by fitting it to the
   same rays, a joint refinement in the requested model.
4. ``selection="information"`` (default): every sharp candidate view is posed with that camera
   and its information on the intrinsics (its own pose marginalised) computed; views are then
   picked one at a time by how much they lower the mean projection variance over the image
   (or raise log det, "d-optimal"), blurred ones down-weighted, near-duplicates skipped
   (views.greedy_select) -- Kalibr's information-gain idea without re-optimising per candidate.
5. final joint refinement with outlier rejection as Kalibr: remove corners with
   |e_x| > 4 sigma_x or |e_y| > 4 sigma_y and refine again until none is removed. As in Kalibr
   (``--min-views-outlier``, default 20), the rule runs only when more than
   ``min_views_outlier`` views are used: with fewer the error statistics are too poor, and on
   the real LifeCam set (14 views, two with a smooth 1-2 px misfit, probably motion during the
   exposure) the rule trimmed whole regions of those views and moved the principal point by
   10-15 px.
6. covariance (uncertainty.Covariance): the Gauss-Newton (J^T J)^-1 scaled by the residual
   variance, or, when larger, the views-as-clusters sandwich (a view's corner errors are
   correlated: blur, codec); the 1-sigma of the parameters are its diagonal (Kalibr fixes the
   corner noise at 1 px instead). uncertainty.py turns it into projection-uncertainty maps.

Every corner counts equally; partial views are used like full ones.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from types import SimpleNamespace

import cv2
import numpy as np

from ..core.camera import Camera
from ..core.errors import CalibrationError, InputError
from ..core.geometry import T_from_rvec, transform_points
from .bundle import _N_INTR, _fit_model_to_rays, _run_ba, view_information
from .scan import scan_recording
from .target_detect import is_aprilgrid, target_description
from .uncertainty import Covariance, covariance_of
from .views import (
    board_outline,
    greedy_select,
    projection_weight,
    select_views,
    view_blur,
    view_descriptor,
)

# pinhole-radtan8 (OpenCV's rational model) is an extension Kalibr does not read (camera.py)
SUPPORTED_MODELS = tuple(_N_INTR)


@dataclass(frozen=True)
class CalibrationOptions:
    model: str = "pinhole-radtan"
    max_views: int = 60            # views kept for the joint refinement
    min_views: int = 5             # fewer usable views -> CalibrationError
    min_view_distance: float = 0.01  # descriptor distance of near-duplicates (image-normalised)
    fill_views: bool = False       # information selection: near-duplicates fill up to max_views
    # (off: frames of one hold count as independent, the sigma gets over-confident; calib_trust.md)
    outlier_sigma: float = 4.0     # Kalibr: 4 sigma per axis
    outlier_rounds: int = 5
    min_views_outlier: int = 20    # Kalibr --min-views-outlier: the rule needs > this many views
    max_ray_angle_deg: float = 80.0  # PnP initialisation uses rays within this of the axis
    selection: str = "information"  # "information" (gain on the intrinsics) | "spread"
    criterion: str = "projection"   # information gain: "projection" (mean variance) | "d-optimal"
    max_blur_px: float | None = None  # views blurred more are not used (views.view_blur) [px];
    # None = :func:`blur_limit_px` (2 px up to 1920 px wide, proportionally more above), 0 = all
    blur_weight_px: float = 2.0     # information of a view scaled by 1 / (1 + (blur / this)^2)
    exposure_s: float | None = None  # shutter time [s] when known: blur from the target's motion
    fit_weight: bool = False        # information scaled by how well the initial camera fits the view
    view_weights: bool = False      # refinement weights each view by 1 / its corner variance


@dataclass(frozen=True)
class ViewResult:
    """One view used in the refinement. T_cam_target (4, 4) [m]; point_ids (N,);
    image_points (N, 2) [px]; residuals (N, 2) = measured - predicted [px]; inlier (N,) bool."""

    frame: int
    time_s: float
    T_cam_target: np.ndarray
    point_ids: np.ndarray
    object_points: np.ndarray
    image_points: np.ndarray
    residuals: np.ndarray
    inlier: np.ndarray


@dataclass(frozen=True)
class CalibrationResult:
    camera: Camera
    sigma_intrinsics: tuple        # 1-sigma, same order as camera.intrinsics
    sigma_distortion: tuple        # 1-sigma, same order as camera.distortion
    views: tuple                   # ViewResult, the selected views
    reproj_mean: tuple             # (mx, my) [px], signed mean over inlier corners
    reproj_std: tuple              # (sx, sy) [px], population std
    reproj_rms: float              # [px], sqrt(mean(ex^2 + ey^2))
    n_usable: int                  # usable views before selection
    n_outliers: int                # corners removed
    stats: dict = field(default_factory=dict)  # reading/detection figures (filled by callers)
    outlier_rule: str = "applied"  # "applied" | "off (N views <= min_views_outlier)" | "off"
    covariance: Covariance | None = None  # of the final refinement (uncertainty.py)
    view_stats: dict = field(default_factory=dict)  # selection figures (views.py)


# ---------------------------------------------------------------------------- initialisation
def _equi_backproject(uv, f, c):
    d = (uv - c) / f
    theta = np.linalg.norm(d, axis=1)
    ok = theta < np.deg2rad(85)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(theta > 1e-9, np.tan(theta) / np.where(theta > 1e-9, theta, 1), 1.0)
    return d * s[:, None], ok


def _equi_project(m, f, c):
    r = np.linalg.norm(m, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(r > 1e-9, np.arctan(r) / np.where(r > 1e-9, r, 1), 1.0)
    return m * s[:, None] * f + c


def focal_sweep(observations: list, resolution) -> float:
    """Focal length [px] of the f-theta lens whose back-projection makes the views' corners
    most planar-projective (median homography residual in pixels)."""
    w, h = resolution
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    cands = np.geomspace(0.15 * w, 3.0 * w, 48)
    scores = []
    for f in cands:
        errs = []
        for o in observations:
            m, ok = _equi_backproject(o.image_points, f, c)
            if ok.sum() < 8:
                errs.append(np.inf)
                continue
            H, _ = cv2.findHomography(o.object_points[ok, :2], m[ok], 0)
            if H is None:
                errs.append(np.inf)
                continue
            pm = cv2.perspectiveTransform(o.object_points[ok, :2].reshape(-1, 1, 2), H).reshape(-1, 2)
            errs.append(np.sqrt(np.mean(np.sum((_equi_project(pm, f, c) - o.image_points[ok]) ** 2, 1))))
        scores.append(np.median(errs))
    return float(cands[int(np.nanargmin(scores))])


def zhang_focal(observations: list, resolution) -> float | None:
    obj = [o.object_points.astype(np.float32) for o in observations]
    img = [o.image_points.astype(np.float32) for o in observations]
    try:
        K = cv2.initCameraMatrix2D(obj, img, tuple(int(v) for v in resolution), 1.0)
    except cv2.error:
        return None
    f = float(K[0, 0])
    return f if np.isfinite(f) and f > 0 else None


def _pnp(cam: Camera, obs, max_angle_deg: float):
    """(rvec, tvec) of T_cam_target from normalised coordinates (K = I), or None."""
    xy, ok = cam.normalize(obs.image_points)
    ok &= np.linalg.norm(np.nan_to_num(xy, nan=1e9), axis=1) < math.tan(math.radians(max_angle_deg))
    if ok.sum() < 4:
        return None
    obj = obs.object_points[ok]
    pts = xy[ok]
    try:
        good, rv, tv = cv2.solvePnP(obj, pts, np.eye(3), None, flags=cv2.SOLVEPNP_IPPE)
        if not good:
            return None
        rv, tv = cv2.solvePnPRefineLM(obj, pts, np.eye(3), None, rv, tv)
    except cv2.error:
        return None
    if tv[2, 0] <= 0:
        return None
    return rv.ravel(), tv.ravel()


def _pose_views(cam: Camera, views: list, max_angle_deg: float) -> tuple[list, list]:
    """(poses, kept views): the views :func:`_pnp` can pose, with their (rvec, tvec)."""
    poses, keep = [], []
    for o in views:
        p = _pnp(cam, o, max_angle_deg)
        if p is not None:
            poses.append(p)
            keep.append(o)
    return poses, keep


def _target_in_cam(o, rv, tv) -> np.ndarray:
    """(N, 3) [m] target points of observation ``o`` in the camera frame of pose (rv, tv)."""
    return transform_points(T_from_rvec(rv, tv), o.object_points)


def _initial_equi(observations: list, resolution, opts: CalibrationOptions):
    """Best pinhole-equi camera from the focal candidates, refined on (a subset of) the views."""
    w, h = resolution
    c = ((w - 1) / 2.0, (h - 1) / 2.0)
    sub = observations if len(observations) <= 20 else \
        [observations[i] for i in np.linspace(0, len(observations) - 1, 20).round().astype(int)]
    cands = [focal_sweep(sub, resolution)]
    fz = zhang_focal(sub, resolution)
    if fz is not None and 0.05 * w < fz < 20 * w:
        cands.append(fz)
    best = None
    for f in cands:
        cam = Camera("pinhole-equi", (f, f, c[0], c[1]), (0.0, 0.0, 0.0, 0.0), tuple(resolution))
        poses, keep = _pose_views(cam, sub, opts.max_ray_angle_deg)
        if len(keep) < 3:
            continue
        try:
            cam2, _, sol, _ = _run_ba("pinhole-equi", resolution, cam, keep, poses, max_iter=30)
        except (InputError, ValueError):
            continue
        cost = np.sqrt(np.mean(sol.fun ** 2))
        if best is None or cost < best[0]:
            best = (cost, cam2)
    if best is None:
        raise CalibrationError("focal-length initialisation failed (no candidate gave poses "
                               "for at least 3 views)")
    return best[1]


def _stats(residuals: list, inliers: list):
    e = np.concatenate([r[m] for r, m in zip(residuals, inliers)])
    return e.mean(0), e.std(0), float(np.sqrt(np.mean(np.sum(e ** 2, 1))))


def calibrate_observations(observations: list, target, resolution, options: CalibrationOptions
                           = CalibrationOptions()) -> CalibrationResult:
    """Calibrate ``options.model`` from TargetObservation's (all of one camera, ``resolution``
    (w, h) [px]). Raises CalibrationError when too few usable views exist or it diverges."""
    model = options.model
    if model not in SUPPORTED_MODELS:
        raise InputError(f"unsupported camera model '{model}' (expected one of "
                         f"{', '.join(SUPPORTED_MODELS)})")
    usable = [o for o in observations if o.usable and o.n_points >= 8]
    if len(usable) < options.min_views:
        raise CalibrationError(f"too few usable views: {len(usable)} found, at least "
                               f"{options.min_views} needed")
    cands, vstats = _sharp_views(observations, usable, options, resolution)
    sel = select_views(cands, target, options.max_views, options.min_view_distance)
    views = [cands[i] for i in sel]
    if len(views) < options.min_views:
        raise CalibrationError(f"too few distinct views: {len(views)} of {len(cands)} usable views "
                               f"differ, at least {options.min_views} needed")
    cam, poses, views = _initial_camera(views, resolution, options)
    if options.selection == "information" and len(cands) > len(views):
        cam, poses, views = _informative_views(cam, cands, target, resolution, options, vstats)
    vstats["selection"] = options.selection if options.selection == "spread" else \
        f"information ({options.criterion})"
    return _refine(cam, poses, views, resolution, options, len(usable), vstats)


def blur_limit_px(resolution, px_at_1080p: float = 2.0) -> float:
    """Default blur limit [px] for images of ``resolution`` (w, h): ``px_at_1080p`` up to
    1920 px wide, scaled with the width above (the same motion smears a 4K frame over twice the
    pixels). Views blurred by 2-4 px at 1080p biased the focal length of hand-held recordings
    (docs/decisions/calib_trust.md)."""
    return px_at_1080p * max(1.0, float(resolution[0]) / 1920.0)


def _sharp_views(observations: list, usable: list, options: CalibrationOptions, resolution):
    """(usable views not blurred beyond ``options.max_blur_px``, selection figures)."""
    b = view_blur(observations, options.exposure_s)
    pos = {id(o): k for k, o in enumerate(observations)}
    blur = np.array([b["blur"][pos[id(o)]] for o in usable])
    limit = blur_limit_px(resolution) if options.max_blur_px is None else options.max_blur_px
    keep = ~(blur > limit) if limit else np.ones(len(usable), bool)
    if keep.sum() < max(options.min_views, 0.25 * len(usable)):
        keep = np.ones(len(usable), bool)   # too few sharp views: use them all, say so
    fin = blur[np.isfinite(blur)]
    vstats = {"max_blur_px": float(limit or np.inf), "n_blurred": int((~keep).sum()),
              "blur_px_p50": float(np.median(fin)) if len(fin) else None,
              "blur_px_p90": float(np.percentile(fin, 90)) if len(fin) else None,
              "edge_width_ref_px": float(b["edge_ref_px"]) if np.isfinite(b["edge_ref_px"]) else None,
              "exposure_s": options.exposure_s}
    cands = [o for o, k in zip(usable, keep) if k]
    vstats["_blur"] = {id(o): float(x) for o, x in zip(usable, blur)}
    return cands, vstats


def _initial_camera(views: list, resolution, options: CalibrationOptions):
    """(camera of options.model, poses, posed views): equidistant initialisation, joint
    refinement, conversion to the model, one joint refinement in it (no outlier rule)."""
    model = options.model
    cam = _initial_equi(views, resolution, options)
    poses, views = _pose_views(cam, views, options.max_ray_angle_deg)
    if len(views) < options.min_views:
        raise CalibrationError(f"pose initialisation failed: {len(views)} views posed, "
                               f"{options.min_views} needed")
    cam, poses, _, _ = _run_ba("pinhole-equi", resolution, cam, views, poses)
    if model != "pinhole-equi":
        rays = []
        for o, (rv, tv) in zip(views, poses):
            p = _target_in_cam(o, rv, tv)
            rays.append(p / np.linalg.norm(p, axis=1, keepdims=True))
        cam = _fit_model_to_rays(model, np.concatenate(rays),
                                 np.concatenate([o.image_points for o in views]),
                                 resolution, cam.intrinsics[0], cam.intrinsics[2:4])
        if options.selection == "information":
            cam, poses, _, _ = _run_ba(model, resolution, cam, views, poses, max_iter=1000)
    return cam, poses, views


def _informative_views(cam: Camera, cands: list, target, resolution, options, vstats):
    """(cam, poses, views): at most ``max_views`` of ``cands`` picked by information gain on
    the intrinsics at ``cam`` (views.greedy_select), blurred views down-weighted by
    1 / (1 + (blur / blur_weight_px)^2) (a view's corner variance grows with its blur)."""
    poses, posed = _pose_views(cam, cands, options.max_ray_angle_deg)
    info = view_information(options.model, resolution, cam, posed, poses)
    outline = board_outline(target)
    desc = np.array([view_descriptor(o, outline) if view_descriptor(o, outline) is not None
                     else np.full(8, 1e3) for o in posed])
    blur = np.nan_to_num(np.array([vstats["_blur"].get(id(o), np.nan) for o in posed]), nan=0.0)
    weight = 1.0 / (1.0 + (blur / options.blur_weight_px) ** 2)
    if options.fit_weight:
        # a view the initial camera fits worse than the typical view has worse corners
        # (blur, codec, a bad refinement): its information counts less, (median / rms)^2
        rms = np.array([np.sqrt(np.mean(np.sum(r ** 2, 1)))
                        for r in _all_residuals(cam, posed, poses)])
        weight *= np.minimum(1.0, (np.median(rms) / np.maximum(rms, 1e-9)) ** 2)
    M = projection_weight(cam) if options.criterion == "projection" else None
    idx = greedy_select(info, options.max_views, weight=weight, descriptors=desc,
                        min_distance=options.min_view_distance, criterion=options.criterion, M=M,
                        fill=options.fill_views)
    vstats["n_candidates"] = len(posed)
    return cam, [poses[i] for i in idx], [posed[i] for i in idx]


def _refine(cam, poses, views, resolution, options, n_usable, vstats) -> CalibrationResult:
    """Final joint refinement with Kalibr's outlier rule (corners removed for good)."""
    model = options.model
    masks = [np.ones(o.n_points, bool) for o in views]
    n_out = 0
    if options.outlier_rounds <= 0 or options.outlier_sigma <= 0:
        rounds, rule = 0, "off"
    elif len(views) <= options.min_views_outlier:
        rounds = 0
        rule = (f"off ({len(views)} views <= {options.min_views_outlier}, Kalibr's "
                f"--min-views-outlier)")
    else:
        rounds, rule = options.outlier_rounds, "applied"
    weights = None
    if options.view_weights:
        weights = _view_weights(_all_residuals(cam, views, poses), masks)
    for rnd in range(rounds + 1):
        sub = [_subset(o, m) for o, m in zip(views, masks)]
        # 1000: the rational model (pinhole-radtan8) has a flat valley (numerator and
        # denominator coefficients trade off); on the LifeCam set without img1 LM needs 319
        cam, poses, sol, prob = _run_ba(model, resolution, cam, sub, poses, max_iter=1000,
                                        view_weights=weights)
        res = _all_residuals(cam, views, poses)
        if rnd == rounds:
            break
        sd = np.concatenate([r[m] for r, m in zip(res, masks)]).std(0)
        n_bad = 0
        for r, m in zip(res, masks):
            bad = m & ((np.abs(r[:, 0]) > options.outlier_sigma * sd[0])
                       | (np.abs(r[:, 1]) > options.outlier_sigma * sd[1]))
            m[bad] = False
            n_bad += int(bad.sum())
        n_out += n_bad
        if n_bad == 0:
            break
    if not sol.success and sol.status <= 0:
        raise CalibrationError(f"refinement did not converge ({sol.message})")

    cov = covariance_of(sol, poses)
    sig = np.sqrt(np.maximum(np.diag(cov.intrinsics), 0))
    mean, std, rms = _stats(res, masks)
    blur = vstats.pop("_blur", {})
    vstats["view_blur_px"] = [round(blur.get(id(o), float("nan")), 3) for o in views]
    vr = []
    for o, (rv, tv), r, m in zip(views, poses, res, masks):
        vr.append(ViewResult(o.frame, o.time_s, T_from_rvec(rv, tv), o.point_ids, o.object_points,
                             o.image_points, r, m.copy()))
    ni = len(cam.intrinsics)
    return CalibrationResult(cam, tuple(sig[:ni]), tuple(sig[ni:]), tuple(vr), tuple(mean),
                             tuple(std), rms, n_usable, n_out, outlier_rule=rule,
                             covariance=cov, view_stats=vstats)


def _view_weights(residuals: list, masks: list) -> np.ndarray:
    """(K,) weight of each view in the refinement: (median view RMS / its RMS)^2, at most 1
    and at least 0.05 -- a view with worse corners (blur, codec, a bad refinement) counts as
    its larger corner variance says, instead of as much as the sharp ones."""
    rms = np.array([np.sqrt(np.mean(np.sum(r[m] ** 2, 1))) if m.any() else np.inf
                    for r, m in zip(residuals, masks)])
    return np.clip((np.median(rms) / np.maximum(rms, 1e-9)) ** 2, 0.05, 1.0)


def _subset(o, m):
    return SimpleNamespace(object_points=o.object_points[m], image_points=o.image_points[m])


def _all_residuals(cam: Camera, views, poses) -> list:
    out = []
    for o, (rv, tv) in zip(views, poses):
        uv, _ = cam.project(_target_in_cam(o, rv, tv))
        out.append(o.image_points - uv)  # measured - predicted (Kalibr's sign)
    return out


def model_disagreement(est: Camera, true: Camera, step_px: float = 8.0) -> float:
    """Largest pixel distance [px] between where ``true`` and ``est`` project the same ray, over
    a grid of pixels covering the whole image (``step_px`` apart, borders included): each
    grid pixel is unprojected with the true model and projected with the estimate. Pixels
    outside the true model's domain are skipped; rays the estimate cannot project count as inf."""
    if tuple(est.resolution) != tuple(true.resolution):
        raise InputError(f"resolutions differ: {est.resolution} vs {true.resolution}")
    w, h = true.resolution
    us = np.unique(np.concatenate([np.arange(0, w - 1, step_px), [w - 1]]))
    vs = np.unique(np.concatenate([np.arange(0, h - 1, step_px), [h - 1]]))
    uu, vv = np.meshgrid(us, vs)
    uv = np.stack([uu.ravel(), vv.ravel()], 1).astype(float)
    rays, ok = true.unproject(uv)
    uv2, ok2 = est.project(np.where(ok[:, None], rays, [0.0, 0.0, 1.0]))
    d = np.linalg.norm(uv2 - uv, axis=1)
    d[ok & ~ok2] = np.inf
    return float(np.max(d[ok])) if ok.any() else float("inf")


def calibrate_recording(source, target, options: CalibrationOptions = CalibrationOptions(), *,
                        every: int | None = None, max_frames: int | None = None,
                        workers: int = 2, progress: bool = True,
                        max_auto_frames: int = 600,
                        time_budget_s: float | None = None) -> CalibrationResult:
    """Scan a recording (:func:`scan_recording`) and calibrate (:func:`calibrate_observations`).

    Raises CalibrationError when no frame shows the target ("0 of N frames had the target ...")
    or too few usable views exist. The scan figures are in ``result.stats``."""
    scan = scan_recording(source, target, every=every, max_frames=max_frames, workers=workers,
                          progress=progress, max_auto_frames=max_auto_frames,
                          time_budget_s=time_budget_s)
    n = len(scan.observations)
    n_with = sum(1 for o in scan.observations if o.n_points > 0)
    n_usable = sum(1 for o in scan.observations if o.usable)
    dmg = f" (recording damaged: {scan.damage})" if scan.damage else ""
    if n_with == 0:
        raise CalibrationError(f"0 of {n} frames had the target (expected "
                               f"{target_description(target)}){dmg}", file=source)
    if n_usable < options.min_views:
        need = (f"at least {max(target.tag_rows, target.tag_cols) + 1} tags"
                if is_aprilgrid(target) else "the whole board")
        raise CalibrationError(f"too few usable views: {n_usable} of {n} frames show {need} "
                               f"({n_with} show some of the target); at least {options.min_views} "
                               f"needed{dmg}", file=source)
    t0 = time.perf_counter()
    res = calibrate_observations(list(scan.observations), target, scan.resolution, options)
    stats = {"source": scan.source, "kind": scan.kind, "n_frames_total": scan.n_frames_total,
             "every": scan.every, "n_frames_examined": n, "n_frames_with_target": n_with,
             "n_views_usable": n_usable, "n_views_used": len(res.views),
             "damage": scan.damage, "seconds_scan": round(scan.seconds, 3),
             "seconds_calibrate": round(time.perf_counter() - t0, 3)}
    return dataclasses.replace(res, stats=stats)
