"""Tag-cube rig tools.

rig calibrate: bundle self-calibration of the tag poses on the cube. From the frames of the
videos where two or more tags are seen together, every tag's pose on the cube is estimated by a
bundle adjustment over the tag corners (Huber loss, its scale from the residuals of a plain fit;
residuals weighted by the cosine of the viewing angle squared; tags aligned with an ECC template
smeared by their image motion, as a blurred tag otherwise looks stretched). By default each tag may only turn about its face normal and shift
within its face (a printed tag glued on a flat face; --tag-motion free allows any correction),
and with tags on three non-parallel faces the nominal face planes fix the cube frame, so the
rig's mount T_object_cube still applies (--gauge). A rig whose tags all lie on one plane (a flat
printed board) keeps them on that plane (each tag shifts and turns within it) and reports the
board's per-axis scale (a printer's scale error); by default its tags are held to the nominal
layout scaled per axis (one printed sheet), except tags the data put clearly off it
(--no-layout-prior for hand-glued tags). Tag detections whose corners fit worse than the Huber
scale (a cut or blurred tag) are left out (--no-screen keeps them).
Prints how far each tag was from its nominal pose (translation in mm, rotation in degrees) and
writes a rig file in the same format with the calibrated tag poses (tags never seen together
with others keep their nominal pose). Units: metres and quaternions in the rig file.

example:
  mocap-gt rig calibrate rec1.mp4 rec2.mp4 --camera calib/gopro.yaml --rig rigs/cube.yaml \\
      --out rigs/cube_calibrated.yaml
"""
from __future__ import annotations

import argparse

from .executor_args import add_executor_arguments, executor_config


def add_arguments(p: argparse.ArgumentParser):
    sub = p.add_subparsers(dest="rig_command", metavar="ACTION", required=True)
    c = sub.add_parser("calibrate", help="bundle self-calibration of the tag poses on the cube",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    c.add_argument("videos", nargs="+", metavar="VIDEO", help="videos showing the cube from many sides")
    c.add_argument("--camera", required=True, metavar="CAMCHAIN",
                   help="Kalibr camchain YAML (cam0; scaled to the video resolution if needed)")
    c.add_argument("--rig", required=True, metavar="RIG", help="nominal rig YAML")
    c.add_argument("--out", required=True, metavar="RIG_CALIBRATED", help="calibrated rig YAML to write")
    c.add_argument("--reference", type=int, default=None, metavar="ID",
                   help="reference tag: keeps its nominal pose with --gauge reference and is held "
                        "during the adjustment of free tags (default: the tag seen with others "
                        "most often)")
    c.add_argument("--gauge", choices=("reference", "all", "planes"), default="planes",
                   help="how the calibrated cube frame is tied to the nominal one. planes "
                        "(default): the calibrated layout is aligned to the nominal face planes "
                        "(gluing errors lie mostly within a face; needs 3 non-parallel faces, "
                        "else falls back to reference); all: aligned over all tag corners "
                        "(least squares); reference: the reference tag keeps its nominal pose")
    c.add_argument("--tag-motion", choices=("in-plane", "free"), default="in-plane",
                   help="unknowns per tag. in-plane (default): turn about the face normal [rad] "
                        "and shift within the face [m] (3); free: any rotation and translation (6). "
                        "in-plane needs tags on three non-parallel faces, else falls back to free "
                        "with the reference gauge")
    c.add_argument("--view-weight", type=float, default=2.0, metavar="P",
                   help="residuals of a tag seen at angle a from its normal are weighted by "
                        "cos(a)^P (default: 2; 0 = unweighted)")
    c.add_argument("--stride", type=int, default=1, metavar="N",
                   help="use every N-th frame (default: 1)")
    c.add_argument("--max-frames", type=int, default=400, metavar="N",
                   help="at most N frames with several tags enter the adjustment, evenly spread "
                        "(default: 400)")
    c.add_argument("--max-hamming", type=int, default=0, metavar="BITS",
                   help="accept detections with up to this many corrected bits (default: 0)")
    c.add_argument("--huber-px", type=float, default=None, metavar="PX",
                   help="robust (Huber) loss scale [px] (default: three robust standard "
                        "deviations of the residuals of a plain least-squares fit)")
    c.add_argument("--layout-prior", default=None, metavar="MM,DEG,RMM,RDEG",
                   help="a flat board's printed-sheet prior: each tag held to within MM / DEG "
                        "of the nominal layout scaled per axis, unless the data alone put it more "
                        "than RMM / RDEG (and 5 of its standard deviations) off it (default: "
                        "0.002,0.001,0.1,0.05)")
    c.add_argument("--no-layout-prior", action="store_true",
                   help="every tag of a flat board on its own (hand-glued tags)")
    c.add_argument("--no-screen", action="store_true",
                   help="keep the tag detections whose corners fit worse than the Huber scale")
    c.add_argument("--no-motion-blur", action="store_true",
                   help="align the tags with a still template (default: the template is smeared "
                        "by each tag's image motion, with the exposure fitted to the blur; a "
                        "blurred tag otherwise looks stretched along its motion, which a flat "
                        "board's layout scale takes up)")
    c.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_executor_arguments(c)
    c.set_defaults(_run=run)


def _layout_prior(args):
    """The calibration's layout_prior from --layout-prior / --no-layout-prior."""
    from ...core.errors import InputError
    from ...marker.rigcal import LAYOUT_PRIOR

    if args.no_layout_prior:
        return None
    if args.layout_prior is None:
        return LAYOUT_PRIOR
    try:
        v = tuple(float(x) for x in args.layout_prior.split(","))
    except ValueError:
        v = ()
    if len(v) != 4 or not all(x > 0 for x in v):
        raise InputError(f"--layout-prior needs four positive numbers MM,DEG,RMM,RDEG, got {args.layout_prior!r}")
    return v


def run(args) -> int:
    import sys
    from pathlib import Path

    import numpy as np

    from ...core.errors import InputError
    from ...io.kalibr import read_camchain
    from ...marker.rig import load_rig, save_rig
    from ...marker.executor import make_executor
    from ...marker.rigcal import calibrate_rig, detect_in_videos

    if args.stride < 1:
        raise InputError(f"--stride must be >= 1, got {args.stride}")
    cam_path, rig_path = Path(args.camera), Path(args.rig)
    if not cam_path.exists():
        raise InputError("camera file not found", file=cam_path)
    if not rig_path.exists():
        raise InputError("rig file not found", file=rig_path)
    camera = read_camchain(cam_path)
    rig = load_rig(rig_path)
    videos = [Path(v) for v in args.videos]
    for v in videos:
        if not v.exists():
            raise InputError("video not found", file=v)
    if not args.view_weight >= 0:
        raise InputError(f"--view-weight must be >= 0, got {args.view_weight}")
    if args.huber_px is not None and not args.huber_px > 0:
        raise InputError(f"--huber-px must be > 0, got {args.huber_px}")
    prior = _layout_prior(args)
    if args.reference is not None and args.reference not in rig.ids:
        raise InputError(f"--reference {args.reference} is not a tag of the rig", file=rig_path)
    progress = not args.no_progress and sys.stderr.isatty()
    with make_executor(executor_config(args), inputs=(cam_path, rig_path, *videos)) as ex:
        frames = detect_in_videos(videos, camera, rig, stride=args.stride,
                                  max_hamming=args.max_hamming, motion_blur=not args.no_motion_blur,
                                  progress=progress, executor=ex)
    # the detections carry normalised corners, so the (unscaled) camera only sets the px scale;
    # use the video's scaled focal length for it
    from ...io.video import VideoReader
    with VideoReader(videos[0]) as vr:
        size = (vr.info.width, vr.info.height)
    cam = camera.scaled(size)   # the camera itself at its own resolution
    res = calibrate_rig(cam, rig, frames, reference=args.reference, max_frames=args.max_frames,
                        huber_px=args.huber_px, gauge=args.gauge, tag_motion=args.tag_motion,
                        view_weight=args.view_weight, layout_prior=prior,
                        screen=not args.no_screen)
    out = save_rig(res.rig, Path(args.out))
    print(f"frames used: {res.n_frames} (of {len(frames)}), tag observations: {res.n_observations}, "
          f"reference tag: {res.reference}, gauge: {res.gauge}, tag motion: {res.tag_motion}")
    seen = {c.tag_id for c in res.corrections}
    unseen = sorted(rig.ids - seen)
    if unseen:
        print(f"never seen together with other tags (kept nominal): {unseen}")
    print(f"reprojection RMS: {res.rms_before_px:.3f} px nominal -> {res.rms_after_px:.3f} px calibrated "
          f"(Huber scale {res.huber_px:.3f} px; {res.n_screened} detections left out as bad)")
    if res.layout_prior is not None:
        print(f"printed-sheet prior: tags off the print (each on its own): {list(res.off_print) or 'none'}")
    if res.board_scale is not None:
        sx, sy = res.board_scale
        print(f"flat board: layout scale along the board's x {100 * (sx - 1):+.3f} %, y {100 * (sy - 1):+.3f} % "
              "(tag centres against the nominal pitch, in units of the rig's tag size)")
    print(f"{'tag':>5} {'frames':>7} {'moved [mm]':>11} {'turned [deg]':>13}")
    for c in res.corrections:
        note = "  (reference)" if c.tag_id == res.reference and res.gauge == "reference" else ""
        print(f"{c.tag_id:>5} {c.n_frames:>7} {c.translation * 1e3:>11.2f} "
              f"{np.degrees(c.rotation):>13.3f}{note}")
    print(f"wrote {out}")
    return 0
