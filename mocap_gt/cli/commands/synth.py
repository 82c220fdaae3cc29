"""Render exact synthetic recordings with known ground truth.

  mocap-gt synth calibration --out Y   Kalibr aprilgrid/checkerboard recording + true camchain
  mocap-gt synth rig --out X           tag cube on its object, walking camera + gt.json

Geometry is exact: every pixel is traced through the true lens model (pinhole-radtan,
pinhole-equi, ds, eucm) onto the targets' planes. Units: metres, degrees where stated,
pixels in the OpenCV convention (integer pixel centres). Videos are H.264 (PyAV/libx264); `synth rig`
also writes HEVC 8/10-bit (libx265), full or limited range, and renders the named envelope presets
(--preset; mocap_gt/synth/presets.py) with their clean twins (--twin).
"""
from __future__ import annotations

import argparse
import importlib.util

MODELS = ("pinhole-radtan", "pinhole-equi", "ds", "eucm", "pinhole")


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
        if w <= 0 or h <= 0 or w % 2 or h % 2:
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected WxH with even positive integers (H.264), e.g. 3840x2160, got {text!r}") from None
    return w, h


def _pair(text: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two numbers A,B, got {text!r}") from None
    return a, b


def _positive_int(text: str) -> int:
    try:
        v = int(text)
        if v < 1:
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    return v


def _common(p: argparse.ArgumentParser, frames: int, preset: bool = False):
    """Flags of both kinds; ``preset``: defaults come from --preset (None here)."""
    p.add_argument("--out", required=True, help="output folder (created; files replaced at the end)")
    p.add_argument("--model", choices=MODELS, default="pinhole-radtan",
                   help="Kalibr camera model of the GoPro-like true lens (default: pinhole-radtan, "
                        "fx ~1800 px at 3840 px width, k1 = -0.25)")
    p.add_argument("--resolution", type=_resolution, default=(3840, 2160),
                   help="image size WxH [px] (default: 3840x2160); the lens scales with the width")
    p.add_argument("--frames", type=_positive_int, default=frames, help=f"number of frames (default: {frames})")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate [Hz] (default: 30)")
    p.add_argument("--seed", type=int, default=0, help="random seed of motion, texture, noise (default: 0)")
    dflt = (lambda v, text: None) if preset else (lambda v, text: v)
    by = "the preset's" if preset else None
    p.add_argument("--exposure", default=dflt("1/240", ""), metavar="S",
                   help="shutter time [s] per frame for motion blur (0.0083 or 1/120; 0 = sharp)"
                        + (", or auto-outdoor (0.6-1.0 ms) / auto-indoor (1/60 s up to the frame "
                           "period)" if preset else "") + f" (default: {by or '1/240'})")
    p.add_argument("--noise", type=float, default=dflt(1.5, ""),
                   help="read noise sigma [grey levels]; shot noise scales with it "
                        f"(default: {by or '1.5'})")
    p.add_argument("--crf", type=int, default=dflt(18, ""),
                   help=f"encoder quality 0..51, lower = better (default: {by or '18'})")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="synth_command", metavar="KIND", required=True)
    c = sub.add_parser("calibration", help="a hand-held recording of a Kalibr target",
                       description="Render a hand-held-like recording of a Kalibr aprilgrid (6x6 "
                                   "tags of 0.083 m, spacing 0.3) or checkerboard (6x8 inner "
                                   "corners, 0.06 m) moved through distances and tilts, covering the "
                                   "image corners. Writes video.mp4, camchain.yaml (true camera), "
                                   "target.yaml and gt.json (per frame T_cam_target, m).")
    _common(c, 300)
    c.add_argument("--target", choices=("aprilgrid", "checkerboard"), default="aprilgrid",
                   help="target kind (default: aprilgrid)")
    from ...synth.presets import preset_table

    r = sub.add_parser("rig", help="the tag cube on its object, filmed walking around it",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Render the tag cube on its mount on the object (the object's "
                                   "mesh drawn) along a smooth hand-held trajectory. Writes "
                                   "video.mp4, camchain.yaml (true camera), rig.yaml (the NOMINAL "
                                   "rig) and gt.json (per frame T_cam_object, T_cam_cube [m] at the "
                                   "frame's start, the same at mid read-out, exposure, visible "
                                   "tags with their pixel size; camera speeds). A rig whose tags all "
                                   "lie on one plane (a flat printed board) is drawn as a white "
                                   "sheet and, with --motion orbit, filmed from in front.",
                       epilog="presets (--preset NAME; explicit flags override its settings; all but "
                              "legacy sharpen (0.5) on 2 grey levels of noise (indoor 3), write "
                              "full-range YUV and integrate the blur exactly):\n" + preset_table())
    r.add_argument("--preset", default=None, metavar="NAME",
                   help="a named envelope recording (listed below; default: legacy)")
    _common(r, 300, preset=True)
    r.add_argument("--motion", choices=("orbit", "tripod", "handheld"), default=None,
                   help="orbit: the camera circles the standing object; tripod: the robot walks a "
                        "loop before a still camera; handheld: a person follows the walking robot "
                        "with jerks and brisk turns (default: the preset's)")
    r.add_argument("--speed", type=float, default=None,
                   help="time scale of the walk and the person, 1 = normal (default: the preset's)")
    r.add_argument("--readout-ms", type=float, default=None, metavar="MS",
                   help="rolling-shutter read-out top to bottom [ms], 0 = global shutter "
                        "(default: the preset's)")
    r.add_argument("--blur", choices=("warp", "exact"), default=None,
                   help="motion blur: warp = one render warped to sub-frames (fast), exact = "
                        "sub-frames re-rendered at their own times (default: the preset's)")
    r.add_argument("--sharpen", type=float, default=None, metavar="A",
                   help="unsharp-mask amount after the noise, sigma 1 px; 0 = off (default: the preset's)")
    r.add_argument("--codec", choices=("h264", "hevc"), default=None, help="video codec (default: the preset's)")
    r.add_argument("--bit-depth", type=int, choices=(8, 10), default=None,
                   help="luma bits; 10 needs hevc (default: the preset's)")
    r.add_argument("--range", choices=("full", "limited"), default=None, dest="yuv_range",
                   help="YUV range of the video (default: the preset's)")
    r.add_argument("--twin", action="store_true",
                   help="also render the clean twin OUT_clean: same seed and trajectory, sharp "
                        "(exposure 0), global shutter, no sharpening")
    r.add_argument("--rig", default=None,
                   help="rig YAML (default: rigs/toybot_cube.yaml, the built-in toybot robot)")
    r.add_argument("--distance", type=_pair, default=(1.0, 6.0),
                   help="MIN,MAX distance of the camera to the object origin [m] (default: 1,6)")
    r.add_argument("--placement-error", type=_pair, default=(0.0, 0.0), metavar="MM,DEG",
                   help="glue error of each tag: in-plane shift [mm] and rotation [deg], each "
                        "drawn in [x/2, x]; rendered with the true tags, rig.yaml stays nominal "
                        "(default: 0,0)")
    r.add_argument("--placement-seed", type=int, default=None, metavar="S",
                   help="seed of the glue errors (default: --seed); recordings with the same value "
                        "film the same physical cube")
    r.add_argument("--no-object", action="store_true", help="do not draw the object's mesh")
    m = sub.add_parser("robots", help="several robots with their own tag cubes in one video",
                       description="Render 2-4 copies of the rig (robot k's tag ids + (k-1) x "
                                   "--id-offset) walking a loop before a low tripod camera; the near "
                                   "robot passes in front of the far one. Writes video.mp4, "
                                   "camchain.yaml, rig_1.yaml, rig_2.yaml, ... (obj_id k) and gt.json "
                                   "(per frame and object T_cam_object, T_cam_cube [m], visible tags). "
                                   "Label it with `mocap-gt process video.mp4 --rig rig_1.yaml --rig "
                                   "rig_2.yaml ...`.")
    m.add_argument("--out", required=True, help="output folder (created; files replaced at the end)")
    m.add_argument("--robots", type=_positive_int, default=2, help="number of robots, 1-4 (default: 2)")
    m.add_argument("--solo", type=_positive_int, default=None, metavar="K",
                   help="render robot K alone on its trajectory (the twin for accuracy ratios)")
    m.add_argument("--id-offset", type=_positive_int, default=10,
                   help="tag-id step between the robots' cubes (default: 10)")
    m.add_argument("--rig", default=None, help="rig YAML of robot 1 (default: rigs/toybot_cube.yaml)")
    m.add_argument("--resolution", type=_resolution, default=(1280, 720),
                   help="image size WxH [px] (default: 1280x720)")
    m.add_argument("--frames", type=_positive_int, default=60, help="number of frames (default: 60)")
    m.add_argument("--fps", type=float, default=30.0, help="frame rate [Hz] (default: 30)")
    m.add_argument("--distance", type=_pair, default=(1.2, 3.5),
                   help="NEAR,FAR ends of the walking loop [m] (default: 1.2,3.5)")
    m.add_argument("--seed", type=int, default=0, help="random seed of gait and noise (default: 0)")
    m.set_defaults(_synth_run=_run_robots)
    # robot-arm scenes: registered when mocap_gt/synth/arm.py provides add_arguments/run
    if importlib.util.find_spec("mocap_gt.synth.arm") is not None:
        from ...synth import arm

        a = sub.add_parser("arm", help="robot-arm scenes (see mocap_gt.synth.arm)",
                           description=(arm.__doc__ or "robot-arm scenes").strip())
        arm.add_arguments(a)
        a.set_defaults(_synth_run=arm.run)


def _sensor(args):
    from ...core.errors import InputError
    from ...synth.envelope import ExposureSchedule
    from ...synth.frames import SensorConfig

    exposure = ExposureSchedule.parse(args.exposure)
    if exposure.mode != "fixed":
        raise InputError(f"--exposure {args.exposure}: auto exposure is rendered by `synth rig` only")
    if args.noise < 0:
        raise InputError("--exposure and --noise must be >= 0")
    if not args.fps > 0:
        raise InputError(f"--fps must be > 0, got {args.fps}")
    if not 0 <= args.crf <= 51:
        raise InputError(f"--crf must be in 0..51 (libx264), got {args.crf}")
    return SensorConfig(exposure_s=exposure.seconds, read_noise=args.noise,
                        shot_noise=args.noise / 6.0)


def _rig_settings(args):
    """(preset, settings with the explicit flags applied)."""
    from ...synth.presets import get_preset

    p = get_preset(args.preset)
    over = {"motion": args.motion, "speed": args.speed, "exposure": args.exposure,
            "readout_ms": args.readout_ms, "blur": args.blur, "noise": args.noise,
            "sharpen": args.sharpen, "codec": args.codec, "bit_depth": args.bit_depth,
            "full_range": None if args.yuv_range is None else args.yuv_range == "full",
            "crf": args.crf}
    return p, p.with_(**{k: v for k, v in over.items() if v is not None})


def _print_rig(rec, name):
    c, o = rec.speeds["camera"], rec.speeds["cube_in_camera"]
    print(f"wrote {rec.video}, {rec.camchain.name}, {rec.rig.name}, {rec.gt.name} "
          f"({rec.n_frames} frames, {rec.seconds_per_frame:.2f} s/frame; {name})")
    print(f"  camera {c['m_per_s']['median']:.2f} / {c['m_per_s']['p95']:.2f} m/s and "
          f"{c['deg_per_s']['median']:.0f} / {c['deg_per_s']['p95']:.0f} deg/s (median / p95), "
          f"largest step {c['max_step_mm']:.0f} mm/frame; cube in camera "
          f"{o['m_per_s']['median']:.2f} / {o['m_per_s']['p95']:.2f} m/s, "
          f"{o['deg_per_s']['median']:.0f} / {o['deg_per_s']['p95']:.0f} deg/s")


def run_rig(args) -> int:
    from dataclasses import asdict
    from pathlib import Path

    from ...core.errors import InputError
    from ...synth.presets import clean_twin_kwargs, recording_kwargs
    from ...synth.rig import render_rig_recording

    preset, st = _rig_settings(args)
    if not args.fps > 0:
        raise InputError(f"--fps must be > 0, got {args.fps}")
    if not 0 <= st.crf <= 51:
        raise InputError(f"--crf must be in 0..51 (libx264 / libx265), got {st.crf}")
    for flag, v in (("--noise", st.noise), ("--sharpen", st.sharpen), ("--readout-ms", st.readout_ms)):
        if not v >= 0:
            raise InputError(f"{flag} must be >= 0, got {v}")
    if not st.speed > 0:
        raise InputError(f"--speed must be > 0, got {st.speed}")
    common = dict(rig=args.rig, model=args.model, resolution=args.resolution, frames=args.frames,
                  fps=args.fps, distance=args.distance, placement_error=args.placement_error,
                  seed=args.seed, placement_seed=args.placement_seed, draw_object=not args.no_object)
    out = Path(args.out)
    clean = out.with_name(out.name + "_clean")
    info = {"preset": preset.name, "settings": asdict(st)}
    rec = render_rig_recording(out, **recording_kwargs(st), **common,
                               extra=dict(info, clean_twin=clean.name if args.twin else None))
    _print_rig(rec, preset.name)
    if args.twin:
        rec2 = render_rig_recording(clean, **clean_twin_kwargs(st), **common,
                                    extra=dict(info, twin_of=out.name))
        _print_rig(rec2, f"clean twin of {out.name}")
    return 0


def _run_robots(args) -> int:
    from ...synth.multi import render_multi_robot_recording

    gt = render_multi_robot_recording(args.out, rig=args.rig, robots=args.robots, id_offset=args.id_offset,
                                      resolution=args.resolution, frames=args.frames, fps=args.fps,
                                      distance=args.distance, seed=args.seed, solo=args.solo)
    print(f"wrote {gt.parent}: video.mp4, camchain.yaml, rig_*.yaml, gt.json ({args.frames} frames)")
    return 0


def run(args) -> int:
    if getattr(args, "_synth_run", None):
        return int(args._synth_run(args) or 0)
    if args.synth_command == "calibration":
        from ...synth.calibration import render_calibration_recording

        rec = render_calibration_recording(args.out, model=args.model, resolution=args.resolution,
                                           frames=args.frames, fps=args.fps, seed=args.seed,
                                           target=args.target, sensor=_sensor(args), crf=args.crf)
        print(f"wrote {rec.video}, {rec.camchain.name}, {rec.target.name}, {rec.gt.name} "
              f"({rec.n_frames} frames, {rec.seconds_per_frame:.2f} s/frame)")
        return 0
    return run_rig(args)
