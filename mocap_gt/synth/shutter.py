"""Frames integrated over the true motion: exact sub-frame renders and a rolling shutter.

:func:`timed_frame` renders a frame whose row r is exposed over
[t_r - E/2, t_r + E/2] with t_r = t_start + r / (H - 1) * readout (readout 0: global shutter):

* the exposure is split into n sub-frames (so that the scene's image moves at most
  ``exact_step_px`` between two), each an exact render of the scene at its own time (no warp:
  parallax, rotation and occlusion changes of camera and object are all exact), their
  premultiplied colour and coverage averaged. Each sub-frame's super-sampling lattice is
  shifted (Cranley-Patterson) and has fewer rays, so the n renders together sample each edge
  pixel at least as densely as one sharp render;
* with a rolling shutter the image is cut into bands of rows, each rendered at its band's
  time (the image moves at most ``band_px`` between two bands); a band is rendered with one
  row of margin above and below so that edges across band borders are super-sampled; the
  background panorama gets its own bands (aligned to its 8-row interpolation grid).

Cost: n x (one render of the footprint) plus a per-band overhead; measured in
docs/decisions/synth-envelope.md.
"""
from __future__ import annotations

import numpy as np

from .render import FrameSynth, PatchStat, SensorConfig, fibonacci_offsets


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
    """Sub-frames and bands of a frame starting at t: {"n_sub", "bands", "bg_bands",
    "speed_px_s"}."""
    E, R = float(sen.exposure_s), float(sen.readout_s)
    H = fs.camera.height
    v_px, w_rad = _motion_speed(fs, scene, t - E / 2, t + R + E / 2)
    n_sub = 1 if E <= 0 else int(np.clip(np.ceil(v_px * E / sen.exact_step_px), 1, sen.max_renders))
    n_band = 1 if R <= 0 else int(np.ceil(v_px * R / sen.band_px))
    # the background moves with the camera's rotation only: ~fu * w [px/s]
    n_bg = 1 if R <= 0 else int(np.ceil(fs.camera.fu_fv_pu_pv[0] * w_rad * R / 1.0))
    return {"n_sub": n_sub, "bands": _bands(H, n_band), "bg_bands": _bands(H, n_bg, align=8),
            "speed_px_s": v_px}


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


def timed_frame(fs: FrameSynth, sen: SensorConfig, scene, t: float):
    """(float32 (H, W) in [0, 1] before noise, stats) of the frame starting at t (see the
    module docstring). stats: per patch the pixel-centre counts of the middle sub-frame
    summed over the bands (margin rows counted in both bands)."""
    cam = fs.camera
    W, H = cam.resolution
    p = plan(fs, sen, scene, t)
    n_sub, E = p["n_sub"], float(sen.exposure_s)
    bg = _background(fs, sen, scene, t, p["bg_bands"])
    accP = np.zeros((H, W), np.float32)
    accA = np.zeros((H, W), np.float32)
    samples = fs.renderer.samples
    n_rays = samples if n_sub == 1 else max(5, -(-2 * samples // n_sub))
    base = fibonacci_offsets(n_rays)
    golden = np.array([0.6180339887498949, 0.7548776662466927])
    stats: dict[str, PatchStat] = {}
    box = None   # union of the rendered regions (lens blur)
    for j in range(n_sub):
        dt = (j + 0.5) / n_sub * E - E / 2
        offsets = np.mod(base + 0.5 + j * golden, 1.0) - 0.5 if j else base
        for r0, r1 in p["bands"]:
            T_wc, pp, mm = scene(_row_time(t, r0, r1, H, sen.readout_s) + dt)
            fp = fs.renderer.footprint(pp, mm)
            if fp is None:
                continue
            y0, y1 = max(fp[1], r0 - 1, 0), min(fp[3], r1 + 1, H)
            if y1 <= y0:
                continue
            region = (fp[0], y0, fp[2], y1)
            res = fs.renderer.render(None, pp, mm, T_wc[:3, :3].T @ fs.light_world, region,
                                     offsets=offsets)
            if res is None:
                continue
            a, b = max(y0, r0), min(y1, r1)          # the band's own rows of the crop
            accP[a:b, fp[0]:fp[2]] += res.image[a - y0:b - y0]
            accA[a:b, fp[0]:fp[2]] += res.alpha[a - y0:b - y0]
            box = (fp[0], a, fp[2], b) if box is None else (
                min(box[0], fp[0]), min(box[1], a), max(box[2], fp[2]), max(box[3], b))
            if j == n_sub // 2:
                for name, st in res.stats.items():
                    old = stats.get(name, PatchStat(False, 0, 0))
                    stats[name] = PatchStat(old.front_facing or st.front_facing,
                                            old.pixels_total + st.pixels_total,
                                            old.pixels_drawn + st.pixels_drawn)
    inv = np.float32(1.0 / n_sub)
    img = accP * inv + (1.0 - accA * inv) * bg
    fs.lens_blur(img, box, sen)
    return img, stats
