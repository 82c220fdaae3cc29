"""Frames integrated over the true motion: exact sub-frame renders and a rolling shutter.

:func:`timed_frame` renders a frame whose row r is exposed over [t_r - E/2, t_r + E/2] with
t_r = t_start + r / (H - 1) * readout (readout 0: a global shutter). The span
[t_start - E/2, t_start + readout + E/2] is sampled at times tau_k so that the scene's image
moves at most ``exact_step_px`` between two (its fastest point, probed over the span; with a
rolling shutter and a short exposure finer, down to 0.25 px, so that each row's few samples
do not blend visibly). Every
sample is a global image of the scene at tau_k; row r takes the samples inside its own
exposure window, each weighted by the overlap of its time slot [tau_k -+ step/2] with the
window (weights of a row sum to 1), so the rolling shutter is exact to the sampling step, with
no row bands. Groups of ``warp_group`` consecutive samples share one exact render (an
"anchor", at the group's middle time, of the rows the group's samples need): the other
samples of the group are the anchor warped by a homography fitted to the scene's projected
points over that short time (at most ~(group / 2) x step px of motion, so the fit's misfit
of parallax and rotation stays a small fraction of a pixel); samples are grouped only when a
row's exposure spans at least 3 groups' worth of them (a cubic warp's resampling smooths a
little, negligible under a long blur); warp_group 1 re-renders every sample. Each anchor's super-sampling lattice is shifted (Cranley-Patterson) and has fewer
rays, so the anchors that a row averages together sample each edge pixel at least as
densely as one sharp render. The background panorama is rendered in bands of rows with their own times.

Exactness against a dense reference and cost: docs/decisions/synth-envelope.md.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from .render import fibonacci_offsets

if TYPE_CHECKING:   # annotations only: frames.FrameSynth calls timed_frame (no import cycle)
    from .frames import FrameSynth, SensorConfig


def _motion_speed(fs: FrameSynth, scene, t0: float, t1: float, n: int = 9):
    """Largest image speed [px/s] of the scene's points over [t0, t1] (probed at n times) and
    the largest rotation speed of the camera [rad/s]."""
    if t1 <= t0:
        return 0.0, 0.0
    _, pp, mm = scene(0.5 * (t0 + t1))
    pts = fs._outline_points(pp, mm)
    ts = np.linspace(t0, t1, n)
    uv_prev = ok_prev = R_prev = None
    v_px = w_rad = 0.0
    dt = ts[1] - ts[0]
    for tt in ts:
        T_wc, pp, mm = scene(tt)
        uv, ok = fs._project_items(list(pp) + list(mm), pts)
        if uv_prev is not None:
            sel = ok & ok_prev
            if np.any(sel):
                v_px = max(v_px, float(np.linalg.norm(uv[sel] - uv_prev[sel], axis=1).max()) / dt)
            c = np.clip((np.trace(R_prev.T @ T_wc[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
            w_rad = max(w_rad, float(np.arccos(c)) / dt)
        uv_prev, ok_prev, R_prev = uv, ok, T_wc[:3, :3]
    return v_px, w_rad


def _bands(n_rows: int, n: int, align: int = 1) -> list[tuple[int, int]]:
    """n (or fewer) bands of rows [r0, r1) covering 0..n_rows, starts multiples of ``align``."""
    n = int(np.clip(n, 1, max(1, n_rows // align)))
    edges = np.unique(np.round(np.linspace(0, n_rows, n + 1) / align).astype(int) * align)
    edges[-1] = n_rows
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def plan(fs: FrameSynth, sen: SensorConfig, scene, t: float) -> dict:
    """Samples of a frame starting at t: {"times" (K,) [s], "slot" [s] (time step),
    "groups" [[k...]] (samples sharing one exact render), "bg_bands", "speed_px_s"}."""
    E, R = float(sen.exposure_s), float(sen.readout_s)
    H = fs.camera.height
    t0, t1 = t - E / 2, t + R + E / 2
    v_px, w_rad = _motion_speed(fs, scene, t0, t1)
    span = t1 - t0
    step = float(sen.exact_step_px)
    if R > 0:   # a short exposure blends the few samples of a row's window: sample finer
        step = min(step, max(0.25, v_px * E / 4.0))
    n = 1 if span <= 0 or v_px * span <= step else int(np.ceil(v_px * span / step))
    n = int(min(n, sen.max_renders * max(1, sen.warp_group)))   # (a cap, rarely reached)
    slot = span / n if n > 1 else max(span, 1e-9)
    times = t0 + (np.arange(n) + 0.5) * slot if n > 1 else np.array([t + R / 2])
    # warps resample (cubic): their smoothing is negligible only when a row averages many
    # samples, so group by warp_group only from 3 samples per group within one exposure
    per_window = v_px * E / step
    g = int(np.clip(np.floor(per_window / 3.0), 1, max(1, int(sen.warp_group))))
    groups = [list(range(a, min(n, a + g))) for a in range(0, n, g)]
    # the background moves with the camera's rotation only: ~fu * w [px/s]
    n_bg = 1 if R <= 0 else int(np.ceil(fs.camera.fu_fv_pu_pv[0] * w_rad * R / 1.0))
    return {"times": times, "slot": slot, "groups": groups, "bg_bands": _bands(H, n_bg),
            "speed_px_s": v_px}


def _row_weights(fs: FrameSynth, sen: SensorConfig, t: float, tau: float, slot: float):
    """(rows r0, r1, weights (r1 - r0,) float32) of the sample at time tau: the overlap of
    its slot [tau - slot/2, tau + slot/2] with each row's exposure window, / E (a hat of
    width 2 slot around each row's time when E = 0)."""
    H = fs.camera.height
    E, R = float(sen.exposure_s), float(sen.readout_s)
    tr = t + np.arange(H) / max(H - 1, 1) * R
    if E > 0:
        w = np.clip(np.minimum(tau + slot / 2, tr + E / 2) - np.maximum(tau - slot / 2, tr - E / 2), 0, None) / E
    else:
        w = np.clip(1.0 - np.abs(tr - tau) / slot, 0, None)
    nz = np.nonzero(w > 1e-7)[0]
    if not len(nz):
        return 0, 0, np.zeros(0, np.float32)
    r0, r1 = int(nz[0]), int(nz[-1]) + 1
    return r0, r1, w[r0:r1].astype(np.float32)


def _row_time(t: float, r0: int, r1: int, H: int, readout: float) -> float:
    """Mid-exposure time of rows [r0, r1) (their mean row's time)."""
    return t + 0.5 * (r0 + r1 - 1) / max(H - 1, 1) * readout


def _background(fs: FrameSynth, sen: SensorConfig, scene, t: float, bands) -> np.ndarray:
    cam = fs.camera
    W, H = cam.resolution
    ray = np.append(fs.renderer.xy[H // 2, W // 2].astype(float), 1.0)
    bg = np.empty((H, W), np.float32)
    E = sen.exposure_s
    for r0, r1 in bands:
        tb = _row_time(t, r0, r1, H, sen.readout_s)
        R_mid = scene(tb)[0][:3, :3]
        motion = (0.0, 0.0)
        if E > 0:  # image motion of the centre ray over the exposure (as the warped frame)
            R0, R1 = scene(tb - E / 2)[0][:3, :3], scene(tb + E / 2)[0][:3, :3]
            uv0, _ = cam.project((R0.T @ R_mid @ ray)[None])
            uv1, _ = cam.project((R1.T @ R_mid @ ray)[None])
            motion = tuple(uv1[0] - uv0[0])
        bg[r0:r1] = fs.panorama.render(fs.renderer, R_mid, motion, rows=(r0, r1))
    return bg


def _fit_warp(fs: FrameSynth, scene, pts, uv_a, ok_a, tau: float):
    """Homography (3, 3) moving the image at the anchor (projected points uv_a, ok_a) to time
    tau, or None when fewer than 4 points are seen at both."""
    _, pp, mm = scene(tau)
    uv, ok = fs._project_items(list(pp) + list(mm), pts)
    sel = ok & ok_a
    if np.count_nonzero(sel) < 4:
        return None
    Hm, _ = cv2.findHomography(uv_a[sel], uv[sel], 0)
    return Hm


def timed_frame(fs: FrameSynth, sen: SensorConfig, scene, t: float):
    """(float32 (H, W) in [0, 1] before noise, stats) of the frame starting at t (see the
    module docstring). stats: per patch the pixel-centre counts of the anchor nearest to the
    middle row's time (with a rolling shutter: of the scene at the middle row's time)."""
    cam = fs.camera
    W, H = cam.resolution
    p = plan(fs, sen, scene, t)
    times, slot, groups = p["times"], p["slot"], p["groups"]
    bg = _background(fs, sen, scene, t, p["bg_bands"])
    accP = np.zeros((H, W), np.float32)
    accA = np.zeros((H, W), np.float32)
    samples = fs.renderer.samples
    # exact renders that one row averages (its exposure window over the groups' time span)
    per_row = int(np.floor(sen.exposure_s / (slot * max(len(g) for g in groups))))
    n_rays = samples if per_row <= 1 else max(5, -(-2 * samples // per_row))
    base = fibonacci_offsets(n_rays)
    golden = np.array([0.6180339887498949, 0.7548776662466927])
    t_mid = t + sen.readout_s / 2
    mid_group = int(np.argmin([abs(np.mean(times[g]) - t_mid) for g in groups]))
    stats: dict = {}
    box = None   # union of the drawn regions (lens blur)
    margin = int(np.ceil(p["speed_px_s"] * slot * (max(len(g) for g in groups) / 2 + 0.5))) + 2
    for gi, grp in enumerate(groups):
        weights = [_row_weights(fs, sen, t, float(times[k]), slot) for k in grp]
        weights = [(k, w) for k, w in zip(grp, weights) if len(w[2])]
        if not weights:
            continue
        ta = float(np.mean(times[grp]))
        T_wc, pp, mm = scene(ta)
        fp = fs.renderer.footprint(pp, mm)
        if fp is None:
            continue
        ry0 = min(w[0] for _, w in weights)
        ry1 = max(w[1] for _, w in weights)
        warped = len(grp) > 1
        m = margin if warped else 0
        x0, x1 = max(fp[0] - m, 0), min(fp[2] + m, W)
        y0, y1 = max(fp[1] - m, ry0 - 1 - m, 0), min(fp[3] + m, ry1 + 1 + m, H)
        if y1 <= y0 or x1 <= x0:
            continue
        offsets = np.mod(base + 0.5 + gi * golden, 1.0) - 0.5 if gi else base
        res = fs.renderer.render(None, pp, mm, T_wc[:3, :3].T @ fs.light_world, (x0, y0, x1, y1),
                                 offsets=offsets)
        if res is None:
            continue
        if gi == mid_group:
            stats = res.stats
        PA = np.ascontiguousarray(np.stack([res.image, res.alpha], axis=2))
        if warped:
            pts = fs._outline_points(pp, mm)
            uv_a, ok_a = fs._project_items(list(pp) + list(mm), pts)
            S = np.array([[1.0, 0, x0], [0, 1.0, y0], [0, 0, 1.0]])
            Si = np.array([[1.0, 0, -x0], [0, 1.0, -y0], [0, 0, 1.0]])
        for k, (r0, r1, w) in weights:
            img = PA
            if warped and abs(times[k] - ta) > 1e-12:
                Hm = _fit_warp(fs, scene, pts, uv_a, ok_a, float(times[k]))
                if Hm is not None:
                    img = cv2.warpPerspective(PA, Si @ Hm @ S, (x1 - x0, y1 - y0), flags=cv2.INTER_CUBIC)
            a, b = max(r0, y0), min(r1, y1)
            if b <= a:
                continue
            ww = w[a - r0:b - r0, None]
            accP[a:b, x0:x1] += img[a - y0:b - y0, :, 0] * ww
            accA[a:b, x0:x1] += img[a - y0:b - y0, :, 1] * ww
            box = (x0, a, x1, b) if box is None else (
                min(box[0], x0), min(box[1], a), max(box[2], x1), max(box[3], b))
    if sen.readout_s > 0:
        # an anchor covers only some rows: the statistics are a pixel-centre pass (one ray per
        # edge pixel) of the whole scene at the middle row's time
        T_wc, pp, mm = scene(t_mid)
        res = fs.renderer.render(None, pp, mm, T_wc[:3, :3].T @ fs.light_world,
                                 offsets=np.zeros((1, 2)))
        stats = res.stats if res is not None else {}
    img = accP + (1.0 - accA) * bg
    fs.lens_blur(img, box, sen)
    return img, stats
