"""Measure the synthetic envelope presets (docs/decisions/synth-envelope.md).

    python benchmarks/synth_envelope.py presets [--frames 300] [--seeds 3]
        camera speeds (m/s, deg/s: median / p95), largest step between frames, cube speed in
        the camera, and the cube's motion blur at 4K (image motion of the cube's corners
        during each frame's exposure [px]: median / p95 / max), from the true trajectories
        (no rendering).
    python benchmarks/synth_envelope.py blur [--resolution 1920x1080] [--preset handheld-brisk]
        exactness of the motion blur on the frames with the most motion: "warp" (one render
        warped by fitted homographies) and "exact" (re-rendered sub-frames, 1 px apart)
        against a dense reference (0.1 px apart), grey levels in the cube's box, no noise.
    python benchmarks/synth_envelope.py speed [--resolution 3840x2160] [--frames 6]
        seconds per frame of each preset (frames sampled evenly over a 300-frame recording),
        with the legacy recording as the baseline of the same run.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace

import numpy as np

from mocap_gt.core.geometry import invert, transform_points
from mocap_gt.marker.rig import load_rig
from mocap_gt.synth.envelope import ExposureSchedule, speed_report
from mocap_gt.synth.frames import FrameSynth, SensorConfig, gopro_camera
from mocap_gt.synth.presets import ENVELOPE, PRESETS
from mocap_gt.synth.rig import default_rig_path, rig_motion


def _paths(preset, frames, seed, cam, rig):
    fps = 30.0
    cp, op = rig_motion(preset.motion, rig, cam, frames / fps, (1.0, 6.0), seed, preset.speed, 0.0, fps)
    return cp, (lambda t: invert(cp(t)) @ op(t) @ rig.T_object_cube)


def cube_blur_px(cam, T_cc, t, exposure, readout) -> float:
    """Largest image motion [px] of the cube's 8 corners during the exposure of their rows
    (read-out: each corner's row time from the mid-readout projection)."""
    e = 0.075
    corners = np.array([[x, y, z] for x in (-e, e) for y in (-e, e) for z in (-e, e)])
    uv_mid, ok = cam.project(transform_points(T_cc(t + readout / 2), corners))
    best = 0.0
    for k in np.nonzero(ok)[0]:
        tr = t + float(np.clip(uv_mid[k, 1], 0, cam.height - 1)) / (cam.height - 1) * readout
        a, oa = cam.project(transform_points(T_cc(tr - exposure / 2), corners[k:k + 1]))
        b, ob = cam.project(transform_points(T_cc(tr + exposure / 2), corners[k:k + 1]))
        if oa[0] and ob[0]:
            best = max(best, float(np.linalg.norm(b[0] - a[0])))
    return best


def cmd_presets(a) -> None:
    rig = load_rig(default_rig_path())
    cam = gopro_camera("pinhole-radtan", (3840, 2160))
    fps = 30.0
    ts = np.arange(a.frames) / fps
    print(f"{a.frames} frames at {fps:g} fps, seeds 0..{a.seeds - 1}, blur at 3840x2160")
    print(f"{'preset':15s} {'camera m/s':>12s} {'deg/s':>10s} {'step mm':>8s} {'cube m/s':>11s} "
          f"{'deg/s':>9s} {'cube dist m':>12s} {'blur px med/p95/max':>20s}")
    for name in ENVELOPE:
        p = PRESETS[name]
        rows = []
        for seed in range(a.seeds):
            cp, T_cc = _paths(p, a.frames, seed, cam, rig)
            exp = ExposureSchedule.parse(p.exposure).per_frame(a.frames, fps, seed)
            c = speed_report(np.array([cp(t) for t in ts]), fps)
            o = speed_report(np.array([T_cc(t) for t in ts]), fps)
            d = np.array([np.linalg.norm(T_cc(t)[:3, 3]) for t in ts])
            blur = np.array([cube_blur_px(cam, T_cc, t, e, p.readout_ms * 1e-3) for t, e in zip(ts, exp)])
            rows.append((c, o, d, blur))
        for c, o, d, blur in rows:
            print(f"{name:15s} {c['m_per_s']['median']:5.2f}/{c['m_per_s']['p95']:5.2f} "
                  f"{c['deg_per_s']['median']:4.0f}/{c['deg_per_s']['p95']:4.0f} {c['max_step_mm']:8.0f} "
                  f"{o['m_per_s']['median']:5.2f}/{o['m_per_s']['p95']:5.2f} "
                  f"{o['deg_per_s']['median']:4.0f}/{o['deg_per_s']['p95']:4.0f} "
                  f"{d.min():5.2f}-{d.max():5.2f} "
                  f"{np.median(blur):6.1f}/{np.percentile(blur, 95):5.1f}/{blur.max():5.1f}")


def _scene(preset, cam, frames, seed):
    """The rig recording's scene function (as render_rig_recording builds it)."""
    import mocap_gt.synth.rig as R

    got = {}

    def grab(*args, **kw):
        got["scene"] = args[5]
        raise KeyboardInterrupt

    orig = R.encode_recording
    R.encode_recording = grab
    try:
        with tempfile.TemporaryDirectory() as tmp:
            R.render_rig_recording(tmp, camera=cam, frames=frames, seed=seed, motion=preset.motion,
                                   speed=preset.speed)
    except KeyboardInterrupt:
        pass
    finally:
        R.encode_recording = orig
    return got["scene"]


def cmd_blur(a) -> None:
    w, h = (int(v) for v in a.resolution.split("x"))
    cam = gopro_camera("pinhole-radtan", (w, h))
    p = PRESETS[a.preset]
    rig = load_rig(default_rig_path())
    scene = _scene(p, cam, 300, 0)
    E = ExposureSchedule.parse(p.exposure).seconds or 1 / 120
    _, T_cc = _paths(p, 300, 0, cam, rig)
    ts = np.arange(300) / 30.0
    blur = np.array([cube_blur_px(cam, T_cc, t, E, 0.0) for t in ts])
    pick = np.argsort(blur)[::-1][:a.frames]
    base = SensorConfig(exposure_s=E, blur_sigma_px=0.0, read_noise=0.0, shot_noise=0.0)
    modes = {"warp": replace(base, blur_mode="warp"), "exact 1 px": replace(base, blur_mode="exact"), "exact g1": replace(base, blur_mode="exact", warp_group=1),
             "reference 0.1 px": replace(base, blur_mode="exact", exact_step_px=0.1, max_renders=512, warp_group=1)}
    print(f"{a.preset} at {w}x{h}, exposure {E * 1e3:.2f} ms, frames with the most cube blur")
    for k in pick:
        t = ts[k]
        imgs, secs = {}, {}
        for m, sen in modes.items():
            fs = FrameSynth(cam, 0, sen)
            t0 = time.perf_counter()
            imgs[m] = fs.frame(scene, t, as_float=True)[0]
            secs[m] = time.perf_counter() - t0
        # the cube's box (with the blur) at the frame time
        e = 0.075
        corners = np.array([[x, y, z] for x in (-e, e) for y in (-e, e) for z in (-e, e)])
        uv, ok = cam.project(transform_points(T_cc(t), corners))
        m = int(blur[k]) + 4
        x0, y0 = (np.floor(uv.min(0)).astype(int) - m).clip(0)
        x1, y1 = np.ceil(uv.max(0)).astype(int) + m
        ref = imgs["reference 0.1 px"][y0:y1, x0:x1]
        line = f"frame {k:3d} cube blur {blur[k]:5.1f} px:"
        for name in ("warp", "exact 1 px", "exact g1"):
            d = np.abs(imgs[name][y0:y1, x0:x1] - ref)
            line += f"  {name}: max {d.max():5.1f} rms {np.sqrt((d ** 2).mean()):5.2f} grey ({secs[name]:.2f} s)"
        print(line + f"  reference {secs['reference 0.1 px']:.1f} s")


def cmd_speed(a) -> None:
    from mocap_gt.synth.envelope import GreyVideoWriter
    from mocap_gt.synth.presets import recording_kwargs

    w, h = (int(v) for v in a.resolution.split("x"))
    cam = gopro_camera("pinhole-radtan", (w, h))
    names = ["legacy"] + list(a.presets or ENVELOPE)
    idx = np.linspace(0, 299, a.frames).round().astype(int)
    print(f"s/frame at {w}x{h}: render of frames {idx.tolist()} of a 300-frame recording (seed 0) "
          "+ encoding of those frames; the per-camera ray cache built before")
    FrameSynth(cam, 0)
    base = None
    with tempfile.TemporaryDirectory() as tmp:
        for n in names:
            p = PRESETS[n]
            kw = recording_kwargs(p)
            scene = _scene(p, cam, 300, 0)
            exp = kw["exposure"].per_frame(300, 30.0, 0)
            fs = FrameSynth(cam, 0, kw["sensor"])
            as_float = kw["codec"].bit_depth > 8
            t0 = time.perf_counter()
            imgs = [fs.frame(scene, i / 30.0, exposure_s=float(exp[i]), as_float=as_float)[0] for i in idx]
            t_render = (time.perf_counter() - t0) / len(idx)
            t0 = time.perf_counter()
            with GreyVideoWriter(f"{tmp}/{n}.mp4", 30.0, (w, h), kw["codec"]) as vw:
                for img in imgs:
                    vw.write(img)
            t_enc = (time.perf_counter() - t0) / len(idx)
            s = t_render + t_enc
            base = base or s
            print(f"  {n:15s} {s:6.2f} s/frame (render {t_render:5.2f}, encode {t_enc:4.2f}; "
                  f"{s / base:.1f}x legacy)", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("presets")
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--seeds", type=int, default=3)
    b = sub.add_parser("blur")
    b.add_argument("--resolution", default="1920x1080")
    b.add_argument("--preset", default="handheld-brisk")
    b.add_argument("--frames", type=int, default=3)
    s = sub.add_parser("speed")
    s.add_argument("--resolution", default="3840x2160")
    s.add_argument("--frames", type=int, default=6, help="frames sampled evenly over 300")
    s.add_argument("--presets", nargs="*")
    a = ap.parse_args()
    {"presets": cmd_presets, "blur": cmd_blur, "speed": cmd_speed}[a.cmd](a)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
