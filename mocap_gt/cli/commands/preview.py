"""Render a scene's labels over its frames into a video to check a sequence by eye.

Draws the object's 3D bounding box (yellow, from DATASET/models/models_info.json or the rig's
tags), its axes at the object origin (x red, y green, z blue; half the box size long), the mask
outline (magenta) when present; unlabelled frames get a red border and the reason.

example:
  mocap-gt preview dataset/train/000001 --out preview.mp4
"""
from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser):
    p.add_argument("scene", metavar="SCENE", help="a scene folder, DATASET/<split>/<scene>")
    p.add_argument("--out", required=True, metavar="VIDEO", help="output video (H.264 .mp4)")
    p.add_argument("--fps", type=float, default=None,
                   help="output frame rate [1/s] (default: source fps / processing stride)")


def run(args) -> int:
    import sys

    from ...tools.preview import render_preview

    r = render_preview(args.scene, args.out, fps=args.fps, progress=sys.stderr.isatty())
    print(f"{r.path}: {r.frames} frames, {r.labelled} labelled, {r.with_mask} with mask outline, "
          f"box from {r.box_source}")
    return 0
