"""Render exact synthetic recordings with known ground truth.

  mocap-gt synth calibration --out Y   Kalibr aprilgrid/checkerboard recording + true camchain
  mocap-gt synth rig --out X           tag cube on its object, walking camera + gt.json

Geometry is exact: every pixel is traced through the true lens model (pinhole-radtan,
pinhole-equi, ds, eucm) onto the targets' planes. Units: metres, degrees where stated,
pixels in the OpenCV convention (integer pixel centres). Videos are H.264 (PyAV/libx264).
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


def _common(p: argparse.ArgumentParser, frames: int):
    p.add_argument("--out", required=True, help="output folder (created; files replaced at the end)")
    p.add_argument("--model", choices=MODELS, default="pinhole-radtan",
                   help="Kalibr camera model of the GoPro-like true lens (default: pinhole-radtan, "
                        "fx ~1800 px at 3840 px width, k1 = -0.25)")
    p.add_argument("--resolution", type=_resolution, default=(3840, 2160),
                   help="image size WxH [px] (default: 3840x2160); the lens scales with the width")
    p.add_argument("--frames", type=_positive_int, default=frames, help=f"number of frames (default: {frames})")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate [Hz] (default: 30)")
    p.add_argument("--seed", type=int, default=0, help="random seed of motion, texture, noise (default: 0)")
    p.add_argument("--exposure", type=float, default=1.0 / 240.0,
                   help="shutter time [s] for motion blur, 0 = sharp (default: 1/240)")
    p.add_argument("--noise", type=float, default=1.5,
                   help="read noise sigma [grey levels]; shot noise scales with it (default: 1.5)")
    p.add_argument("--crf", type=int, default=18, help="H.264 quality 0..51, lower = better (default: 18)")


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
    r = sub.add_parser("rig", help="the tag cube on its object, filmed walking around it",
                       description="Render the tag cube on its mount on the object (the object's "
                                   "mesh drawn) along a smooth hand-held trajectory. Writes "
                                   "video.mp4, camchain.yaml (true camera), rig.yaml (the NOMINAL "
                                   "rig) and gt.json (per frame T_cam_object, T_cam_cube [m], "
                                   "visible tags with their pixel size). A rig whose tags all lie on "
                                   "one plane (a flat printed board) is drawn as a white sheet "
                                   "and filmed hand-held from in front instead.")
    _common(r, 300)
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
    # robot-arm scenes: registered when mocap_gt/synth/arm.py provides add_arguments/run
    if importlib.util.find_spec("mocap_gt.synth.arm") is not None:
        from ...synth import arm

        a = sub.add_parser("arm", help="robot-arm scenes (see mocap_gt.synth.arm)",
                           description=(arm.__doc__ or "robot-arm scenes").strip())
        arm.add_arguments(a)
        a.set_defaults(_synth_run=arm.run)


def _sensor(args):
    from ...core.errors import InputError
    from ...synth.render import SensorConfig

    if args.exposure < 0 or args.noise < 0:
        raise InputError("--exposure and --noise must be >= 0")
    if not args.fps > 0:
        raise InputError(f"--fps must be > 0, got {args.fps}")
    if not 0 <= args.crf <= 51:
        raise InputError(f"--crf must be in 0..51 (libx264), got {args.crf}")
    return SensorConfig(exposure_s=args.exposure, read_noise=args.noise,
                        shot_noise=args.noise / 6.0)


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
    from ...synth.rig import render_rig_recording

    rec = render_rig_recording(args.out, rig=args.rig, model=args.model, resolution=args.resolution,
                               frames=args.frames, fps=args.fps, distance=args.distance,
                               placement_error=args.placement_error, seed=args.seed,
                               placement_seed=args.placement_seed,
                               sensor=_sensor(args), crf=args.crf, draw_object=not args.no_object)
    print(f"wrote {rec.video}, {rec.camchain.name}, {rec.rig.name}, {rec.gt.name} "
          f"({rec.n_frames} frames, {rec.seconds_per_frame:.2f} s/frame)")
    return 0
