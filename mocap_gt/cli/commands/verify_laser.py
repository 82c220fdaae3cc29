"""Check labels against laser-range measurements taken at the camera.

CSV header: frame (video frame index) or time_s [s], distance_m [m], target, where target is
cube_center, tag:<id> (centre of that tag) or point:x,y,z (a point in the cube frame [m]).
Predicted distance = |T_cam_object @ T_object_cube @ p_cube - offset|; error = predicted - measured.
LABELS is a dataset scene folder (DATASET/<split>/<scene>) or a gt.json-like file.
Writes OUT/report.json (n, bias, RMSE, max |error| in mm, overall and per distance band 0-2,
2-4, 4-6 m, and the measurements whose frame has no label) and OUT/laser_error.png.
"""
from __future__ import annotations

from pathlib import Path


def _vec3(text: str):
    import argparse
    import math
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise argparse.ArgumentTypeError(f"expected x,y,z: three finite numbers in metres, got {text!r}")
    return tuple(v)


def _check_rig_of_object(scene_dir: Path, rig_path: Path, obj_id: int):
    """InputError when the scene records another rig file content for obj_id (a rig of the
    other object would put the cube's tags elsewhere)."""
    from ...core.errors import InputError
    from ...io import bop
    from ...io.video import sha256_file

    src_p = scene_dir / "scene_source.json"
    src = bop.load_json(src_p, keys_to_int=False) if src_p.exists() else {}
    for o in src.get("objects") or ():
        if isinstance(o, dict) and o.get("obj_id") == obj_id and o.get("rig_file_sha256") \
                and o["rig_file_sha256"] != sha256_file(rig_path):
            raise InputError(f"obj_id {obj_id} was labelled with another rig ({o.get('rig_file')})",
                             file=rig_path, key="--rig")


def add_arguments(p):
    p.add_argument("labels", type=Path, help="dataset scene folder or gt.json-like labels file")
    p.add_argument("csv", type=Path, help="laser measurements CSV")
    p.add_argument("--rig", type=Path, required=True, help="rig YAML (tag centres, T_object_cube)")
    p.add_argument("--laser-offset", type=_vec3, default=(0.0, 0.0, 0.0), metavar="X,Y,Z",
                   help="the meter's origin in the camera frame [m] (default 0,0,0 = optical centre)")
    p.add_argument("--out", type=Path, required=True, help="output folder for report.json and laser_error.png")
    p.add_argument("--obj-id", type=int, default=None,
                   help="the object measured, in a scene of several objects (its --rig must be the "
                        "one that labelled it)")


def run(args) -> int:
    from ...io import bop
    from ...tools import laser
    from ...marker.rig import load_rig

    rig = load_rig(args.rig)
    labels = laser.load_labels(args.labels, args.obj_id)
    if args.obj_id is not None and args.labels.is_dir():
        _check_rig_of_object(args.labels, args.rig, args.obj_id)
    ms = laser.read_csv(args.csv, rig, labels)
    rep = laser.verify(ms, labels, rig, args.laser_offset)
    laser.plot(rep, args.out / "laser_error.png")
    bop.save_json(args.out / "report.json", rep, int_keys_sorted=False)
    o = rep["overall"]
    if o["n"]:
        print(f"n={o['n']}  bias {o['bias_mm']:+.2f} mm  RMSE {o['rmse_mm']:.2f} mm  max |e| {o['max_abs_mm']:.2f} mm")
    else:
        print("no measurement falls on a labelled frame")
    for band, s in rep["bands"].items():
        if s["n"]:
            print(f"  {band:>8}: n={s['n']:3d}  bias {s['bias_mm']:+.2f}  RMSE {s['rmse_mm']:.2f}  max {s['max_abs_mm']:.2f} mm")
    if rep["n_unlabelled"]:
        print(f"{rep['n_unlabelled']} measurements on unlabelled frames (listed in report.json): "
              + ", ".join(str(u["frame"]) for u in rep["unlabelled"][:10]))
    print(f"report: {args.out / 'report.json'}")
    return 0
