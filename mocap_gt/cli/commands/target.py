"""Calibration-target tools: ``target detect`` prints the detected target per frame.

``mocap-gt target detect IMAGE_OR_RECORDING --target YAML --json`` prints, per frame, the
detected aprilgrid tag ids with their four refined corners [px, OpenCV convention: integer =
pixel centre] and the matching target points [m] (Kalibr's target frame and corner order
BL, BR, TR, TL), or the checkerboard corners. The calibrator uses the same detector.
"""
from __future__ import annotations

import argparse
import json
import sys


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="target_cmd", metavar="ACTION", required=True)
    d = sub.add_parser("detect", help="detect the target in an image, image folder or video",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    d.add_argument("input", help="image file, image folder (incl. Kalibr cam0/) or video file")
    d.add_argument("--target", required=True, help="Kalibr target YAML")
    d.add_argument("--json", action="store_true",
                   help="print one JSON document (frames with tags, corners, target points)")
    d.add_argument("--every", type=int, default=1, metavar="N",
                   help="every N-th frame of a video/folder (default: 1)")
    d.add_argument("--max-frames", type=int, default=None, metavar="N",
                   help="stop after N examined frames (default: all)")
    d.add_argument("--min-tags", type=int, default=None,
                   help="tags for a view to count as usable (default: Kalibr's max(rows, cols)+1)")


def run(args) -> int:
    from pathlib import Path

    from ...calib.calibrate import scan_recording
    from ...calib.target_detect import TargetDetector, target_description
    from ...core.errors import InputError
    from ...io.kalibr import read_target
    from ...io.video import IMAGE_EXTS, read_image

    if args.every < 1 or (args.max_frames is not None and args.max_frames < 1):
        raise InputError("--every and --max-frames must be >= 1")
    target = read_target(args.target)
    src = Path(args.input)
    if not src.exists():
        raise InputError("input not found", file=src)
    damage = None
    if src.is_file() and src.suffix.lower() in IMAGE_EXTS:
        img = read_image(src)
        obs = [TargetDetector(target, min_tags=args.min_tags).detect(img)]
        size = (img.shape[1], img.shape[0])
    else:
        scan = scan_recording(src, target, every=args.every, max_frames=args.max_frames,
                              progress=sys.stderr.isatty(), min_tags=args.min_tags,
                              same_size=False)
        obs, size, damage = list(scan.observations), scan.resolution, scan.damage
    n_with = sum(1 for o in obs if o.n_points)
    if args.json:
        doc = {"input": str(src), "target": target_description(target),
               "image_size": list(size), "pixel_convention": "opencv (integer = pixel centre)",
               "frames_examined": len(obs), "frames_with_target": n_with, "damage": damage,
               "frames": [o.to_json(target) for o in obs]}
        json.dump(doc, sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        for o in obs:
            tags = f" tags {len(o.tag_ids)}" if o.tag_ids else ""
            print(f"frame {o.frame}: {o.n_points} corners{tags}{' usable' if o.usable else ''}")
        print(f"{n_with} of {len(obs)} frames had the target ({target_description(target)})")
    if damage:
        print(f"mocap-gt target: warning: {src}: recording damaged ({damage})", file=sys.stderr)
        return 2
    return 0
