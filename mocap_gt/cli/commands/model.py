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
  mocap-gt model mask --urdf builtin:toybot --links all --joint LF_HFE=0.8 --xyz 0 0 2 --out m.png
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
    e.add_argument("--obj-id", type=int, default=1, help="BOP object id, >= 1 (default 1)")
    m = sub.add_parser("mask", help="render the silhouette at one pose into a PNG (0/255) to check by eye",
                       description="Render the object's silhouette in a pinhole camera (no distortion) "
                                   "at one pose and print the BOP scene_gt_info fields; --compare also "
                                   "renders the other mask method and prints the IoU of the two.")
    _source_args(m)
    m.add_argument("--out", required=True, metavar="PNG", help="mask image to write (0/255)")
    m.add_argument("--size", default="640x480", help="image size WxH [px] (default 640x480)")
    m.add_argument("--focal", type=float, default=500.0, help="focal length [px] (default 500; "
                   "principal point at the image centre)")
    m.add_argument("--xyz", type=float, nargs=3, default=(0.0, 0.0, 2.0), metavar=("X", "Y", "Z"),
                   help="object origin in the camera (OpenCV axes: x right, y down, z forward) [m] "
                        "(default 0 0 2)")
    m.add_argument("--rpy-deg", type=float, nargs=3, default=(90.0, 0.0, 0.0), metavar=("R", "P", "Y"),
                   help="object rotation in the camera, extrinsic x-y-z Euler angles [deg] (default "
                        "90 0 0: object z up in the image, side view)")
    m.add_argument("--joint", action="append", default=[], metavar="NAME=VALUE",
                   help="joint position [rad or m] (repeatable; with --links all; others at 0)")
    m.add_argument("--mask-method", choices=("raster", "points"), default="raster",
                   help="raster: exact projected triangles (default); points: the original method, "
                        "projected surface samples dilated")
    m.add_argument("--compare", action="store_true", help="also print the IoU against the other method")


def _load(args):
    from pathlib import Path

    from ...core.errors import ConfigError, InputError
    from ...robot.model import ArticulatedModel, parse_package_paths, toybot_urdf

    cli_pp = parse_package_paths(args.package_path)
    if args.rig and args.urdf:
        raise InputError("give --rig or --urdf, not both")
    if args.rig:
        from ...marker.rig import load_rig
        if args.frame:
            raise InputError("--frame comes from the rig's object section; omit it with --rig")
        spec = load_rig(args.rig).object
        if spec is None or spec.urdf is None:
            raise ConfigError("the rig has no object.urdf", file=args.rig, key="object.urdf")
        pp = dict(spec.package_paths or ())
        pp.update(cli_pp)                     # the command line wins over the rig file
        return ArticulatedModel(spec.urdf, spec.frame, args.links or spec.links, pp)
    if not args.urdf:
        raise InputError("give --rig RIG or --urdf URDF")
    urdf = toybot_urdf() if args.urdf == "builtin:toybot" else Path(args.urdf)
    return ArticulatedModel(urdf, args.frame or "base", args.links or "rigid", cli_pp)


def run(args) -> int:
    import numpy as np

    from ...robot.model import diameter, write_bop_models

    art = _load(args)
    if args.model_command == "mask":
        return _mask(args, art)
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


def _mask(args, art) -> int:
    from pathlib import Path

    import cv2
    import numpy as np
    from scipy.spatial.transform import Rotation

    from ...io.bop import mask_info
    from ...core.errors import InputError
    from ...core.geometry import make_T
    from ...robot.mask import MaskRenderer

    try:
        W, H = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        raise InputError(f"--size wants WxH, got '{args.size}'") from None
    if W < 1 or H < 1:
        raise InputError(f"--size wants a positive WxH [px], got '{args.size}'")
    if not args.focal > 0:
        raise InputError(f"--focal must be > 0 [px], got {args.focal}")
    out = Path(args.out)
    if out.suffix.lower() not in (".png", ".bmp", ".tif", ".tiff", ".pgm"):
        raise InputError("mask image must be a lossless image file (.png, .bmp, .tif, .pgm)", file=out)
    if out.is_dir():
        raise InputError("is a folder; give the mask image file", file=out)
    if out.parent and not out.parent.exists():
        raise InputError("output folder does not exist", file=out.parent)
    joints = {}
    for item in args.joint:
        name, sep, val = item.partition("=")
        try:
            joints[name.strip()] = float(val)
        except ValueError:
            raise InputError(f"--joint wants NAME=VALUE, got '{item}'") from None
        if not sep:
            raise InputError(f"--joint wants NAME=VALUE, got '{item}'")
    model = art.model(joints)
    K = np.array([[args.focal, 0, (W - 1) / 2], [0, args.focal, (H - 1) / 2], [0, 0, 1]])
    T = make_T(Rotation.from_euler("xyz", args.rpy_deg, degrees=True).as_matrix(), args.xyz)
    r = MaskRenderer(model, K, (W, H), method=args.mask_method)
    full, off = r.render(T)
    vis = full[off[1]:off[1] + H, off[0]:off[0] + W]
    if not cv2.imwrite(str(out), vis.astype(np.uint8) * 255):
        raise InputError("cannot write the mask image", file=out)
    info = mask_info(full, (W, H), off)
    print(f"{out}: {args.mask_method} mask {W}x{H}, " + ", ".join(f"{k} {v}" for k, v in info.items()))
    if args.compare:
        other = "points" if args.mask_method == "raster" else "raster"
        o = MaskRenderer(model, K, (W, H), method=other).render_visible(T)
        iou = (o & vis).sum() / max(1, (o | vis).sum())
        print(f"IoU {args.mask_method} vs {other}: {iou:.4f}")
    return 0
