"""Object model from the robot URDF: inspect it, write the BOP model files.

The object is a set of URDF links merged into one mesh in the object frame (a URDF link, e.g.
``base``): ``--links rigid`` (default) = every link fixed-joined to the frame, ``all`` = the whole
robot at zero joint positions, or a comma-separated list. ``package://NAME/`` mesh paths resolve
through --package-path NAME=DIR, then ROS_PACKAGE_PATH, then a parent folder of the URDF named
NAME. Units: metres in the printout, millimetres in the BOP files.

examples:
  mocap-gt model info --urdf anymal_c_simple_description/urdf/anymal.urdf --frame base
  mocap-gt model info --rig rig.yaml
  mocap-gt model export --rig rig.yaml --out dataset      # dataset/models/obj_000001.ply (mm)
"""
from __future__ import annotations

import argparse


def _source_args(p: argparse.ArgumentParser):
    g = p.add_argument_group("object source (--rig, or --urdf with --frame/--links)")
    g.add_argument("--rig", metavar="RIG", help="rig YAML whose 'object' section names the URDF, frame, links")
    g.add_argument("--urdf", metavar="URDF", help="robot URDF (alternative to --rig); 'builtin:toybot' "
                   "for the built-in test robot")
    g.add_argument("--frame", default=None, help="object frame: URDF link whose pose is labelled "
                   "(default: base)")
    g.add_argument("--links", default=None, help="'rigid' (links fixed-joined to the frame; default), "
                   "'all', or comma-separated link names")
    g.add_argument("--package-path", action="append", default=[], metavar="NAME=DIR",
                   help="folder of ROS package NAME for package://NAME/ mesh paths (repeatable; "
                        "searched before ROS_PACKAGE_PATH and the URDF's parent folders)")


def add_arguments(p: argparse.ArgumentParser):
    sub = p.add_subparsers(dest="model_command", metavar="ACTION", required=True)
    i = sub.add_parser("info", help="print links, vertex/face counts, extent and diameter [m]",
                       description="Print the object's links (vertices/faces each), skipped links "
                                   "without visuals, the bounding box and extent [m] in the object "
                                   "frame and the diameter [m] (largest vertex distance, exact).")
    _source_args(i)
    e = sub.add_parser("export", help="write DATASET/models/obj_<id>.ply (mm) and models_info.json",
                       description="Write the BOP model files: DATASET/models/obj_<id:06d>.ply (binary "
                                   "PLY, millimetres, vertex normals) and models_info.json (diameter, "
                                   "min_x/y/z, size_x/y/z [mm]); an existing models_info.json keeps "
                                   "its other objects.")
    _source_args(e)
    e.add_argument("--out", required=True, metavar="DATASET", help="dataset folder (models/ is created)")
    e.add_argument("--obj-id", type=int, default=1, help="BOP object id (default 1)")


def _load(args):
    from pathlib import Path

    from ..errors import InputError
    from ..model import ArticulatedModel, parse_package_paths, rig_articulated_model, toybot_urdf

    cli_pp = parse_package_paths(args.package_path)
    if args.rig and args.urdf:
        raise InputError("give --rig or --urdf, not both")
    if args.rig:
        from ..rig import load_rig
        rig = load_rig(args.rig)
        if args.frame:
            raise InputError("--frame comes from the rig's object section; omit it with --rig")
        art = rig_articulated_model(rig, links=args.links) if not cli_pp else None
        if art is None:
            spec = rig.object
            if spec is None or spec.urdf is None:
                raise InputError("the rig has no object.urdf", file=args.rig)
            pp = dict(spec.package_paths or ())
            pp.update(cli_pp)
            art = ArticulatedModel(spec.urdf, spec.frame, args.links or spec.links, pp)
        return art
    if not args.urdf:
        raise InputError("give --rig RIG or --urdf URDF")
    urdf = toybot_urdf() if args.urdf == "builtin:toybot" else Path(args.urdf)
    return ArticulatedModel(urdf, args.frame or "base", args.links or "rigid", cli_pp)


def run(args) -> int:
    import numpy as np

    from ..model import diameter, write_bop_models

    art = _load(args)
    model = art.model()
    if args.model_command == "export":
        ply = write_bop_models(args.out, model, obj_id=args.obj_id)
        print(f"{ply}: {len(model.vertices)} vertices, {len(model.faces)} faces [mm]; "
              f"{ply.parent / 'models_info.json'}: diameter {diameter(model.vertices) * 1000:.1f} mm")
        return 0
    print(f"model '{model.name}' from {art.urdf_path}, object frame '{art.frame}'")
    w = max(len(n) for n in model.links)
    print(f"  {'link':<{w}}  vertices     faces")
    for n, nv, nf in zip(model.links, model.link_vertex_counts, model.link_face_counts):
        print(f"  {n:<{w}}  {nv:8d}  {nf:8d}")
    print(f"  {'total':<{w}}  {len(model.vertices):8d}  {len(model.faces):8d}")
    if model.skipped:
        print(f"skipped (no visual): {', '.join(model.skipped)}")
    lo, hi = model.bounds
    ext = model.extent
    print("bounds [m]:  min " + " ".join(f"{x:+.4f}" for x in lo) + "  max " + " ".join(f"{x:+.4f}" for x in hi))
    print(f"extent [m]:  x {ext[0]:.4f}  y {ext[1]:.4f}  z {ext[2]:.4f}")
    print(f"diameter [m]: {diameter(model.vertices):.4f}")
    if art.joint_names:
        print(f"joints (at 0 here): {', '.join(art.joint_names)}")
    return 0 if np.all(np.isfinite(model.vertices)) else 1
