"""``mocap-gt`` command line: one subcommand per stage, each a thin layer over library functions.

Every command module in ``mocap_gt.cli.commands`` defines ``add_arguments(parser)`` (light imports
only, so ``--help`` is fast) and ``run(args) -> int``. Errors of the ``MocapGtError`` hierarchy
become one line on stderr and the error's exit code; Ctrl-C exits 130.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from .. import __version__
from ..core.errors import MocapGtError, show_path

# (command name, module in mocap_gt.cli.commands, one-line help)
COMMANDS = [
    ("demo", "demo", "run the whole product on built-in synthetic recordings"),
    ("synth", "synth", "render exact synthetic recordings (calibration grid, tag-cube rig, robot arm)"),
    ("calibrate", "calibrate", "Kalibr-compatible intrinsic calibration from a recording of a target"),
    ("target", "target", "detect a calibration target (aprilgrid/checkerboard) and print corners"),
    ("process", "process", "label a folder of videos: tag detection -> fused pose -> BOP dataset"),
    ("rig", "rig", "tag-cube rig tools: bundle self-calibration of the tag poses"),
    ("preview", "preview", "render a scene's labels over its frames into a video to check by eye"),
    ("model", "model", "object model from the URDF: inspect, BOP models, masks"),
    ("blur", "blur", "blur the marker assembly out of labelled frames (validation sets)"),
    ("split", "split", "split scenes into train/validation target lists"),
    ("verify-laser", "verify_laser", "check labels against laser-range measurements"),
    ("eval", "evaluate", "ADD / ADD-S accuracy of pose predictions (BOP results CSV)"),
    ("export", "export", "export a dataset to Linemod (EfficientPose), PVNet or COCO layouts"),
    ("coverage", "coverage", "plots of how the camera saw the object"),
    ("arm", "arm", "robot-arm labeller: plan, hand-eye, label, collect"),
]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mocap-gt",
        description="Ground-truth 6D pose datasets from camera footage. Units: metres, radians "
                    "inside; millimetres only in BOP/Linemod files; pixels in OpenCV convention.")
    p.add_argument("--version", action="version", version=f"mocap-gt {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, mod_name, help_ in COMMANDS:
        try:
            mod = importlib.import_module(f"mocap_gt.cli.commands.{mod_name}")
        except ModuleNotFoundError as e:
            if e.name == f"mocap_gt.cli.commands.{mod_name}":
                continue  # stage not built yet
            raise
        sp = sub.add_parser(name, help=help_, description=(mod.__doc__ or help_).strip(),
                            formatter_class=argparse.RawDescriptionHelpFormatter)
        mod.add_arguments(sp)
        sp.set_defaults(_run=mod.run)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except MocapGtError as e:
        print(f"mocap-gt {args.command}: error: {e}", file=sys.stderr)
        return e.exit_code
    except OSError as e:  # safety net: a path that cannot be read/written (exists as a file, read-only, ...)
        where = f"{show_path(e.filename)}: " if getattr(e, "filename", None) else ""
        print(f"mocap-gt {args.command}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"mocap-gt {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
