"""Calibration outputs: Kalibr's results-cam.txt, report PNGs and report.json.

results-cam.txt follows kalibr.md §4 line by line (``reprojection error: [mx, my] +- [sx, sy]`` =
signed per-axis mean and population std of measured - predicted [px] over the inlier corners
of the used views). The ``+-`` of the parameters are 1-sigma from the Gauss-Newton covariance
scaled by the residual variance (Kalibr assumes 1 px corner noise instead).

Plots (PNG, matplotlib Agg), as the pages of Kalibr's report-cam.pdf and a coverage map:
``reprojection_errors.png`` (corners on the image canvas and error x vs y, coloured by view),
``error_over_image.png`` (mean error norm per image cell), ``polar_error.png`` /
``azimuthal_error.png`` (error norm against the ray's polar / azimuthal angle, with histograms),
``coverage.png`` (corners used per image cell, with the cells never seen).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import numpy as np

from ..core.camera import Camera
from ..core.geometry import transform_points
from .target_detect import is_aprilgrid
from .uncertainty import trust_figures, trust_text_lines

_KALIBR_TYPE = {
    "pinhole-radtan": "DistortedPinholeCameraGeometry",
    "pinhole-equi": "EquidistantDistortedPinholeCameraGeometry",
    "ds": "DoubleSphereCameraGeometry",
    "eucm": "ExtendedUnifiedCameraGeometry",
    "pinhole": "PinholeCameraGeometry",
    # no Kalibr class: OpenCV's rational model is this project's extension (see camera.py)
    "pinhole-radtan8": "RationalPinholeCameraGeometry_mocap_gt_extension_not_kalibr",
}


def _arr(v) -> str:
    """numpy str() of a 1-D array, as Kalibr prints it, without line wrapping."""
    return np.array2string(np.asarray(v, float), max_line_width=10 ** 6)


def results_text(result, target, rostopic: str = "/cam0/image_raw", trust=None) -> str:
    """The text of Kalibr's results-cam.txt for one camera; with ``trust``
    (uncertainty.TrustReport) a section of our own follows Kalibr's last line."""
    cam: Camera = result.camera
    proj, sproj = cam.intrinsics, result.sigma_intrinsics
    # ds/eucm: no distortion, the shape parameters are part of the projection in Kalibr
    dist, sdist = ((cam.distortion, result.sigma_distortion) if cam.model.startswith("pinhole")
                   else ((), ()))
    mx, my = result.reproj_mean
    sx, sy = result.reproj_std
    lines = [
        "Calibration results ",
        "====================",
        "Camera-system parameters:",
        f"cam0 ({rostopic}):",
        f"    type: <class 'aslam_cv.libaslam_cv_python.{_KALIBR_TYPE[cam.model]}'>",
        f"    distortion: {_arr(dist)} +- {_arr(sdist)}",
        f"    projection: {_arr(proj)} +- {_arr(sproj)}",
        "    reprojection error: [%f, %f] +- [%f, %f]" % (mx, my, sx, sy),
        "", "", "",
        "Target configuration",
        "====================",
        "",
    ]
    if is_aprilgrid(target):
        lines += ["  Type: aprilgrid", "  Tags: ", f"    Rows: {target.tag_rows}",
                  f"    Cols: {target.tag_cols}", f"    Size: {target.tag_size} [m]",
                  f"    Spacing {target.tag_size * target.tag_spacing} [m]"]
    else:
        lines += ["  Type: checkerboard", "  Rows", f"    Count: {target.rows}",
                  f"    Distance: {target.row_spacing} [m]", "  Cols",
                  f"    Count: {target.cols}", f"    Distance: {target.col_spacing} [m]"]
    if trust is not None:
        lines += trust_text_lines(result, trust)
    return "\n".join(lines) + "\n"


def write_results_txt(path, result, target, rostopic: str = "/cam0/image_raw", trust=None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(results_text(result, target, rostopic, trust))
    return path


def results_path_for(camchain_path) -> Path:
    """Kalibr's naming: calib/gopro.yaml -> calib/gopro-results-cam.txt."""
    p = Path(camchain_path)
    stem = p.stem[:-len("-camchain")] if p.stem.endswith("-camchain") else p.stem
    return p.with_name(stem + "-results-cam.txt")


def view_rms(result) -> np.ndarray:
    """(K,) reprojection RMS [px] of each used view over its inlier corners."""
    return np.array([float(np.sqrt(np.mean(np.sum(v.residuals[v.inlier] ** 2, axis=1))))
                     if v.inlier.any() else float("nan") for v in result.views])


def inconsistent_views(result, factor: float = 3.0) -> list[tuple[int, float]]:
    """[(frame, rms [px])] of the views whose reprojection RMS exceeds ``factor`` times the
    median view RMS: a smooth misfit of a whole view (motion during the exposure, rolling
    shutter, a bent target) that per-corner outlier rules do not catch. On the LifeCam set
    img6.png and img7.png have 1.04 / 1.06 px against a median of 0.24 px."""
    r = view_rms(result)
    if len(r) < 3 or not np.isfinite(r).any():
        return []
    med = float(np.nanmedian(r))
    return [(int(v.frame), float(x)) for v, x in zip(result.views, r) if x > factor * med]


def radial_error_profile(result, bins: int = 8) -> list[tuple[float, float, float]]:
    """[(radius [px], mean signed radial error [px], its standard error [px])] of the inlier
    corners in ``bins`` equally filled rings around the principal point. A distortion model
    that fits leaves means near 0 in every ring; one that does not leaves a wave of several
    standard errors (LifeCam set with pinhole-radtan: -0.26 .. +0.24 px, 10 sigma; with
    pinhole-radtan8 all rings within 0.01 px)."""
    fx, fy, cx, cy = result.camera.fu_fv_pu_pv
    uv = np.concatenate([v.image_points[v.inlier] for v in result.views])
    e = np.concatenate([v.residuals[v.inlier] for v in result.views])
    d = uv - (cx, cy)
    r = np.linalg.norm(d, axis=1)
    er = np.sum(e * d, axis=1) / np.maximum(r, 1e-9)
    if len(r) < 8 * bins:
        return []
    edges = np.quantile(r, np.linspace(0, 1, bins + 1))
    out = []
    for k, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
        m = (r >= a) & ((r < b) if k < bins - 1 else (r <= b))
        if m.sum() >= 2:
            out.append((float(0.5 * (a + b)), float(er[m].mean()),
                        float(er[m].std(ddof=1) / np.sqrt(m.sum()))))
    return out


def radial_misfit(result, min_px: float = 0.1, min_sigma: float = 5.0) -> float | None:
    """Largest ring mean [px] of :func:`radial_error_profile` when it exceeds both ``min_px``
    and ``min_sigma`` standard errors (the distortion model does not fit), else None."""
    bad = [abs(m) for _, m, se in radial_error_profile(result)
           if abs(m) > min_px and abs(m) > min_sigma * se]
    return max(bad) if bad else None


def summary_lines(result, trust=None) -> list[str]:
    """Short human summary printed at the end of ``mocap-gt calibrate`` (with the verdict of
    ``trust``, an uncertainty.TrustReport, when given)."""
    cam = result.camera
    st = result.stats or {}
    out = [f"model {cam.model}, {cam.resolution[0]}x{cam.resolution[1]}",
           f"  intrinsics {_arr(cam.intrinsics)} +- {_arr(result.sigma_intrinsics)}"]
    if cam.distortion:
        out.append(f"  distortion {_arr(cam.distortion)} +- {_arr(result.sigma_distortion)}")
    if st:
        how = "key frames only, " if "key frames" in st.get("kind", "") else ""
        out.append(f"  frames examined {st['n_frames_examined']} ({how}every {st['every']}), with target "
                   f"{st['n_frames_with_target']}, usable {st['n_views_usable']}, used "
                   f"{st['n_views_used']}")
    rule = result.outlier_rule
    removed = (f"{result.n_outliers} outlier corners removed" if rule == "applied"
               else f"outlier rejection {rule}")
    out.append("  reprojection error [%.4f, %.4f] +- [%.4f, %.4f] px, rms %.4f px, %s"
               % (*result.reproj_mean, *result.reproj_std, result.reproj_rms, removed))
    bad = inconsistent_views(result)
    if bad:
        med = float(np.nanmedian(view_rms(result)))
        out.append(f"  warning: {len(bad)} view(s) fit much worse than the others (rms > 3x the "
                   f"median {med:.2f} px): " + ", ".join(f"frame {f} ({r:.2f} px)" for f, r in bad)
                   + "; motion blur, rolling shutter or a bent target? check them")
    mis = radial_misfit(result)
    if mis is not None:
        others = [m for m in ("pinhole-radtan8", "pinhole-equi") if m != result.camera.model]
        out.append(f"  hint: the errors vary with the distance from the principal point (ring mean "
                   f"up to {mis:.2f} px): {result.camera.model} does not fit this lens's distortion;"
                   f" try --model {' or '.join(others)}")
    vs = result.view_stats or {}
    if vs.get("n_blurred"):
        out.append(f"  {vs['n_blurred']} blurred view(s) not used (blur > {vs['max_blur_px']:.1f} px)")
    if trust is not None:
        m = trust.umap
        out.append("  projection uncertainty (1 sigma): median %.3f px, p95 %.3f px over the image"
                   % (m.percentile(50), m.percentile(95)))
        if trust.halves is not None:
            out.append("  split halves agree within %.3f px (p95), largest %.3f px"
                       % (np.nanpercentile(trust.halves.diff_px, 95), np.nanmax(trust.halves.diff_px)))
        out += ["  " + trust.lines[0]] + ["  " + ln.strip() for ln in trust.lines[1:]]
    return out


# ---------------------------------------------------------------------------- report
def _collect(result):
    uv, err, view, inl, rays = [], [], [], [], []
    for k, v in enumerate(result.views):
        uv.append(v.image_points)
        err.append(v.residuals)
        view.append(np.full(len(v.image_points), k))
        inl.append(v.inlier)
        p = transform_points(v.T_cam_target, v.object_points)
        rays.append(p / np.linalg.norm(p, axis=1, keepdims=True))
    return (np.concatenate(uv), np.concatenate(err), np.concatenate(view), np.concatenate(inl),
            np.concatenate(rays))


def coverage_fraction(result, cells=(16, 9)) -> float:
    """Fraction of image cells (grid ``cells`` = (nx, ny)) holding at least one inlier corner."""
    uv, _, _, inl, _ = _collect(result)
    w, h = result.camera.resolution
    H, _, _ = np.histogram2d(uv[inl, 0], uv[inl, 1], bins=cells, range=[[-0.5, w - 0.5], [-0.5, h - 0.5]])
    return float(np.mean(H > 0))


def report_figures(result, trust=None) -> dict:
    """Numbers of report.json (with the uncertainty blocks of ``trust`` when given)."""
    cam = result.camera
    uv, err, view, inl, rays = _collect(result)
    en = np.linalg.norm(err[inl], axis=1)
    polar = np.degrees(np.arccos(np.clip(rays[inl, 2], -1, 1)))
    return {
        "camera": {"model": cam.model, "resolution": list(cam.resolution),
                   "intrinsics": list(cam.intrinsics), "distortion": list(cam.distortion),
                   "sigma_intrinsics": list(result.sigma_intrinsics),
                   "sigma_distortion": list(result.sigma_distortion)},
        "reprojection_error_px": {"mean": list(result.reproj_mean), "std": list(result.reproj_std),
                                  "rms": result.reproj_rms, "median_norm": float(np.median(en)),
                                  "p95_norm": float(np.percentile(en, 95)),
                                  "max_norm": float(en.max())},
        "corners_used": int(inl.sum()), "outlier_corners_removed": int(result.n_outliers),
        "outlier_rule": result.outlier_rule,
        "views_used": len(result.views), "views_usable": int(result.n_usable),
        "view_frames": [int(v.frame) for v in result.views],
        "view_rms_px": [round(float(x), 4) for x in view_rms(result)],
        "inconsistent_views": [{"frame": f, "rms_px": round(r, 4)} for f, r in inconsistent_views(result)],
        "radial_error_profile_px": [{"radius": round(a, 2), "mean": round(m, 4), "sem": round(se, 4)}
                                    for a, m, se in radial_error_profile(result)],
        "radial_misfit_px": radial_misfit(result),
        "coverage_fraction_16x9": coverage_fraction(result),
        "max_polar_angle_deg": float(polar.max()),
        "recording": result.stats or {},
        "view_selection": result.view_stats or {},
    } | (trust_figures(result, trust) if trust is not None else {})


def write_report(out_dir, result, target=None, trust=None) -> list[Path]:
    """Write the PNG plots and report.json into ``out_dir``; returns the paths written."""
    matplotlib.use("Agg")

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cam = result.camera
    w, h = cam.resolution
    uv, err, view, inl, rays = _collect(result)
    en = np.linalg.norm(err, axis=1)
    written = []

    def save(fig, name):
        p = out / name
        fig.savefig(p, dpi=110, bbox_inches="tight")
        plt.close(fig)
        written.append(p)

    # 1. reprojection errors (Kalibr page "camN: reprojection errors")
    fig, ax = plt.subplots(1, 2, figsize=(14, 5.5))
    sc = ax[0].scatter(uv[inl, 0], uv[inl, 1], c=view[inl], s=3, cmap="viridis")
    if (~inl).any():
        ax[0].scatter(uv[~inl, 0], uv[~inl, 1], marker="x", c="r", s=12, label="outliers removed")
        ax[0].legend(loc="upper right")
    ax[0].set(xlim=(-0.5, w - 0.5), ylim=(h - 0.5, -0.5), aspect="equal", xlabel="u [px]",
              ylabel="v [px]", title="corners of all views (colour = view)")
    ax[1].scatter(err[inl, 0], err[inl, 1], c=view[inl], s=3, cmap="viridis")
    lim = max(1e-3, float(np.percentile(np.abs(err[inl]), 99.5)) * 1.2)
    ax[1].set(xlim=(-lim, lim), ylim=(-lim, lim), aspect="equal", xlabel="error x [px]",
              ylabel="error y [px]", title="reprojection errors (measured - predicted)")
    ax[1].axhline(0, c="k", lw=0.5)
    ax[1].axvline(0, c="k", lw=0.5)
    fig.colorbar(sc, ax=ax[1], label="view index")
    save(fig, "reprojection_errors.png")

    # 2. error over the image (mean error norm per cell)
    nx, ny = 32, max(2, round(32 * h / w))
    S, xe, ye = np.histogram2d(uv[inl, 0], uv[inl, 1], bins=(nx, ny), weights=en[inl],
                               range=[[-0.5, w - 0.5], [-0.5, h - 0.5]])
    C, _, _ = np.histogram2d(uv[inl, 0], uv[inl, 1], bins=(nx, ny),
                             range=[[-0.5, w - 0.5], [-0.5, h - 0.5]])
    with np.errstate(invalid="ignore", divide="ignore"):
        M = np.where(C > 0, S / C, np.nan)
    fig, ax = plt.subplots(figsize=(9, 9 * h / w + 1))
    im = ax.imshow(M.T, extent=(-0.5, w - 0.5, h - 0.5, -0.5), cmap="magma", interpolation="nearest")
    ax.set(xlabel="u [px]", ylabel="v [px]", title="mean reprojection error norm per cell [px] "
                                                     "(blank = no corners)")
    fig.colorbar(im, ax=ax, label="px", shrink=0.8)
    save(fig, "error_over_image.png")

    # 3. polar / azimuthal error (Kalibr's pages), angles of the ray in the camera frame
    polar = np.degrees(np.arccos(np.clip(rays[:, 2], -1, 1)))
    azim = np.degrees(np.arctan2(rays[:, 1], rays[:, 0]))
    for name, ang, label in (("polar_error.png", polar, "polar angle [deg]"),
                             ("azimuthal_error.png", azim, "azimuthal angle [deg]")):
        fig, ax = plt.subplots(2, 1, figsize=(9, 7), sharex=True,
                               gridspec_kw={"height_ratios": [3, 1]})
        ax[0].scatter(ang[inl], en[inl], s=2, c=view[inl], cmap="viridis")
        ax[0].set(ylabel="reprojection error norm [px]", title=f"error against {label}")
        ax[1].hist(ang[inl], bins=60, color="0.4")
        ax[1].set(xlabel=label, ylabel="corners")
        save(fig, name)

    # 4. coverage of the image by the corners used
    cx, cy = 16, 9
    H, _, _ = np.histogram2d(uv[inl, 0], uv[inl, 1], bins=(cx, cy),
                             range=[[-0.5, w - 0.5], [-0.5, h - 0.5]])
    fig, ax = plt.subplots(figsize=(9, 9 * h / w + 1))
    im = ax.imshow(np.where(H > 0, H, np.nan).T, extent=(-0.5, w - 0.5, h - 0.5, -0.5),
                   cmap="viridis", interpolation="nearest")
    ax.scatter(uv[inl, 0], uv[inl, 1], s=0.3, c="w", alpha=0.5)
    ax.set(xlabel="u [px]", ylabel="v [px]",
           title=f"coverage: corners per cell ({100 * np.mean(H > 0):.0f}% of {cx}x{cy} cells seen; "
                 "blank = never seen)")
    fig.colorbar(im, ax=ax, label="corners", shrink=0.8)
    save(fig, "coverage.png")

    if trust is not None:
        save(_uncertainty_figure(plt, result, trust), "uncertainty.png")
    figs = report_figures(result, trust)
    p = out / "report.json"
    p.write_text(json.dumps(figs, indent=2, default=_json_default))
    written.append(p)
    return written


def _uncertainty_figure(plt, result, trust):
    """Projection-uncertainty map (uncovered cells marked) and the halves' disagreement map."""
    m, hc = trust.umap, trust.halves
    w, h = result.camera.resolution
    n = 2 if hc is not None else 1
    fig, axs = plt.subplots(1, n, figsize=(8 * n, 4.6 * h / w + 1.2), squeeze=False,
                            constrained_layout=True)
    ext = (m.u[0], m.u[-1], m.v[-1], m.v[0])
    ax = axs[0, 0]
    im = ax.imshow(m.sigma_px, extent=ext, cmap="viridis", interpolation="bilinear")
    cs = ax.contour(m.u, m.v, m.sigma_px, levels=[0.05, 0.1, 0.2, 0.5], colors="w", linewidths=0.8)
    ax.clabel(cs, fmt="%.2f", fontsize=7)
    uu, vv = np.meshgrid(m.u, m.v)
    ax.scatter(uu[~m.covered], vv[~m.covered], marker="x", s=8, c="r", lw=0.6,
               label="never covered by the target")
    ax.legend(loc="lower right", fontsize=7)
    ax.set(xlim=(-0.5, w - 0.5), ylim=(h - 0.5, -0.5), xlabel="u [px]", ylabel="v [px]",
           title=f"1-sigma projection uncertainty [px] (p95 {m.percentile(95):.3f})")
    fig.colorbar(im, ax=ax, shrink=0.7, label="px")
    if hc is not None:
        ax = axs[0, 1]
        im = ax.imshow(hc.diff_px, extent=ext, cmap="magma", interpolation="bilinear")
        ax.set(xlim=(-0.5, w - 0.5), ylim=(h - 0.5, -0.5), xlabel="u [px]",
               title=f"split halves: disagreement [px] ({100 * hc.within_3sigma:.0f}% within 3 sigma)")
        fig.colorbar(im, ax=ax, shrink=0.7, label="px")
    fig.suptitle(trust.lines[0], fontsize=9)
    return fig


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        v = float(o)
        return v if math.isfinite(v) else None
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))
