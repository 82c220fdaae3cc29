"""Label videos of the tag cube into a BOP dataset (the marker labeller).

INPUT is one video or a folder of videos (sorted by name); video k becomes scene k
(DATASET/<split>/000001, 000002, ...). Per frame: AprilTag (tag36h11) detection on the
full-resolution grey image, fused pose of the rig's object in the camera, output frame rectified
into a distortion-free pinhole camera of --size. Poses in scene_gt.json are in millimetres
(BOP); everything else in metres, radians and pixels (OpenCV pixel centres).

A rerun skips scenes finished earlier with the same inputs (video, camera, rig, URDF and
meshes, options) whose files are intact (DATASET/manifest.json records their count and a
checksum; damaged scenes are redone). All inputs are checked before anything is created. DATASET
must be new, empty or a mocap-gt dataset; a scene folder holding files mocap-gt did not write is
refused, never replaced. One run at a time per dataset (DATASET/.mocap-gt.lock holds its pid; a
lock left by a killed run is taken over). Ctrl-C or SIGTERM stop the workers of --jobs N; they
also exit when their run is killed. Exit code 4 when a video failed or was damaged (its frames
before the damage are kept), 2 for bad input, 130 when interrupted.
Videos run in this process, in --jobs worker processes, or as Ray tasks on a cluster
(--executor ray: the workers read the inputs and write the scenes into DATASET themselves, so
with several machines all of them must be on a filesystem every node sees at the same path).

example:
  mocap-gt process videos/ --camera calib/gopro.yaml --rig rigs/anymal_c_cube.yaml --out dataset
  mocap-gt process /nfs/videos/ --camera /nfs/gopro.yaml --rig /nfs/cube.yaml --out /nfs/dataset \\
      --executor ray --ray-address 10.0.0.5:6379
  mocap-gt process videos/ ... --detector roi_margin=0.4 --smoother q_acc=2.0   # advanced settings
"""
from __future__ import annotations

import argparse

from .executor_args import add_executor_arguments, executor_config
from ..config_args import add_config_option, config_help, parse_config


def _size(s: str) -> tuple[int, int]:
    try:
        w, h = s.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 640x480, got {s!r}") from None


def add_arguments(p: argparse.ArgumentParser):
    p.add_argument("input", metavar="INPUT", help="a video file or a folder of videos")
    p.add_argument("--camera", required=True, metavar="CAMCHAIN",
                   help="Kalibr camchain YAML of the camera (scaled automatically when calibrated "
                        "at another resolution of the same aspect ratio)")
    p.add_argument("--rig", required=True, metavar="RIG", action="append",
                   help="rig YAML (tag poses on the cube, object); repeat it (or give a folder of rig "
                        "files) for several objects in the same videos: obj_id 1, 2, ... in that "
                        "order, each rig with its own tag ids")
    p.add_argument("--out", required=True, metavar="DATASET", help="output dataset folder (BOP layout)")
    p.add_argument("--size", type=_size, default=(640, 480), metavar="WxH",
                   help="output image size [px], even numbers (default: 640x480)")
    p.add_argument("--stride", type=int, default=1, metavar="N",
                   help="label every N-th frame (default: 1 = every frame)")
    add_executor_arguments(p)
    p.add_argument("--fusion", choices=("joint", "average"), default="joint",
                   help="joint: one PnP over all tag corners (default); average: per-tag poses "
                        "averaged (the original method)")
    p.add_argument("--smooth", choices=("none", "rts"), default="none",
                   help="fixed-interval (RTS) smoothing of the whole track on SE(3), with outlier "
                        "rejection (default: none; frames labelled from the track itself, e.g. "
                        "uncertain single faces, are smoothed in either mode)")
    p.add_argument("--split", default="train", help="BOP split folder name (default: train)")
    p.add_argument("--image-format", choices=("png", "jpg"), default="png",
                   help="output frame format (default: png; jpg quality 95)")
    p.add_argument("--no-masks", action="store_true",
                   help="do not render masks / scene_gt_info even when the rig has an object model")
    p.add_argument("--max-hamming", type=int, default=0, metavar="BITS",
                   help="accept tag detections with up to this many corrected bits (default: 0)")
    p.add_argument("--mask-method", choices=("raster", "points"), default="raster",
                   help="raster: the mesh triangles projected and filled, exact silhouettes "
                        "(default); points: the original work's projection of 20000 sampled "
                        "surface points dilated by 2 px (for comparison)")
    p.add_argument("--joint-states", metavar="CSV", default=None,
                   help="joint positions of the recording (header: a 'frame' column = source-video "
                        "frame index, or 'time_s' = video timestamp [s], interpolated linearly; then "
                        "one column per URDF joint [rad or m]; 'frame' wins when both exist): masks "
                        "of the whole robot, legs included, by forward kinematics. The pose label "
                        "stays the object frame's. One video as INPUT (default: none = masks of "
                        "the rig's object links only)")
    p.add_argument("--allow-stabilised", action="store_true",
                   help="label GoPro footage recorded with HyperSmooth / electronic stabilisation "
                        "(refused by default: the camera rotates and crops each frame, so the "
                        "calibration does not hold; errors grow with the rotation)")
    p.add_argument("--readout-ms", type=float, default=None, metavar="MS",
                   help="rolling-shutter read-out time of the rows top to bottom [ms]; each tag "
                        "corner is then fitted at its row's time and each label is the pose when the "
                        "cube's rows were read (scene_quality.json label_time_s). 0 = global "
                        "shutter (default: a GoPro file's own read-out (SROT), else the calibration "
                        "sidecar's, else 0)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    g = p.add_argument_group("advanced stage settings (NAME=VALUE, repeatable; changed ones enter the input hash)")
    add_config_option(g, "--detector", None, "tag detector")
    add_config_option(g, "--tracker", None, "pose tracker")
    add_config_option(g, "--smoother", None, "smoother (--smooth rts)")
    # the settings list imports the stage modules (OpenCV, pupil-apriltags): built only for --help
    plain = p.format_help
    p.format_help = lambda: plain() + "\n" + _advanced_epilog() + "\n"


def _advanced_epilog() -> str:
    from ...marker.fusion import TrackerConfig
    from ...marker.options import RESERVED
    from ...marker.smooth import SmootherConfig
    from ...tags.detect import DetectorConfig

    return ("--detector settings:\n" + config_help(DetectorConfig, RESERVED["detector"])
            + "\n\n--tracker settings:\n" + config_help(TrackerConfig, RESERVED["tracker"])
            + "\n\n--smoother settings:\n" + config_help(SmootherConfig))


def run(args) -> int:
    import sys

    from ...core.errors import ProcessingError
    from ...marker.batch import process_videos, summary_table
    from ...marker.options import RESERVED, ProcessOptions

    from ...core.errors import InputError
    from ...marker.fusion import TrackerConfig
    from ...marker.smooth import SmootherConfig
    from ...tags.detect import DetectorConfig

    configs = {}
    for group, cls in (("detector", DetectorConfig), ("tracker", TrackerConfig), ("smoother", SmootherConfig)):
        try:
            configs[group] = parse_config(cls, getattr(args, group), RESERVED.get(group))
        except (argparse.ArgumentTypeError, ValueError) as e:
            raise InputError(f"--{group}: {e}") from None
    opts = ProcessOptions(size=tuple(args.size), stride=args.stride, fusion=args.fusion,
                          smooth=args.smooth, split=args.split, image_format=args.image_format,
                          masks=not args.no_masks, max_hamming=args.max_hamming,
                          mask_method=args.mask_method, joint_states=args.joint_states,
                          allow_stabilised=args.allow_stabilised, readout_ms=args.readout_ms,
                          **configs)
    progress = not args.no_progress and sys.stderr.isatty()
    rigs = args.rig[0] if len(args.rig) == 1 else args.rig
    results = process_videos(args.input, args.camera, rigs, args.out, opts,
                             executor=executor_config(args), progress=progress, log=lambda s: print(s, file=sys.stderr))
    print(summary_table(results))
    failed = [r for r in results if r.failed]
    if failed:
        raise ProcessingError(f"{len(failed)} of {len(results)} videos failed or were damaged: "
                              + ", ".join(f"{r.scene} ({r.error or r.damage})" for r in failed))
    return 0
