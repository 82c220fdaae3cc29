"""Split a dataset's labelled frames into train / validation target lists.

--protocol sequential (default, the ANYmal protocol): per scene the first --train-fraction
(default 0.7) of the labelled frames in frame order train, the rest validation.
--protocol random (the robot-arm protocol): a seeded random draw over all scenes, either
--train-count / --val-count (e.g. 2400 / 600; one may be left out = all the rest) or
--train-fraction (default 0.8).

Writes OUT/train_targets.json and OUT/val_targets.json (BOP target lists:
{scene_id, im_id, obj_id, inst_count, split}) and OUT/train.txt, OUT/val.txt (one
<split>/<scene_id:06d>/<im_id:06d> per line); OUT defaults to the dataset folder.
With --blur-validation --rig RIG the validation frames are also written, marker blurred
(see `mocap-gt blur`), as a dataset under --blur-out (default: DATASET_val_blurred).
"""
from __future__ import annotations

from pathlib import Path


def add_arguments(p):
    p.add_argument("dataset", type=Path, help="BOP dataset folder")
    p.add_argument("--split", default=None, help="only the scenes of this split folder (default: all)")
    p.add_argument("--protocol", choices=("sequential", "random"), default="sequential",
                   help="sequential per-scene split (default) or seeded random split")
    p.add_argument("--train-fraction", type=float, default=None,
                   help="share of labelled frames for training (default 0.7 sequential, 0.8 random)")
    p.add_argument("--train-count", type=int, default=None, help="random: number of training frames (default: all not drawn for validation)")
    p.add_argument("--val-count", type=int, default=None, help="random: number of validation frames (default: all not drawn for training)")
    p.add_argument("--seed", type=int, default=0, help="random: seed (default 0)")
    p.add_argument("--out", type=Path, default=None, help="folder for the target lists (default: the dataset)")
    p.add_argument("--blur-validation", action="store_true", help="also write the validation frames blurred")
    p.add_argument("--rig", type=Path, default=None, help="rig YAML (needed by --blur-validation)")
    p.add_argument("--blur-out", type=Path, default=None,
                   help="output dataset of the blurred validation frames (default DATASET_val_blurred)")
    p.add_argument("--margin", type=int, default=8, help="blur margin [px] (default 8)")
    p.add_argument("--method", choices=("gaussian", "inpaint"), default="gaussian",
                   help="blur method (default: gaussian; see `mocap-gt blur`)")


def run(args) -> int:
    from ...tools import split as sp
    from ...core.errors import InputError

    if args.protocol == "sequential" and (args.train_count is not None or args.val_count is not None):
        raise InputError("--train-count/--val-count need --protocol random", key="--train-count")
    if args.protocol == "random" and args.train_fraction is not None and (
            args.train_count is not None or args.val_count is not None):
        raise InputError("give either counts or --train-fraction", key="--train-fraction")
    if args.blur_validation and args.rig is None:
        raise InputError("--blur-validation needs --rig RIG", key="--rig")
    if args.blur_validation and args.margin < 0:  # checked before any target list is written
        raise InputError(f"margin must be >= 0 px, got {args.margin}", key="--margin")
    rig = None
    blur_out = None
    if args.blur_validation:
        from ...marker.rig import load_rig
        rig = load_rig(args.rig)
        blur_out = args.blur_out or args.dataset.with_name(args.dataset.name + "_val_blurred")
        if blur_out.exists():
            raise InputError("blur output exists already", file=blur_out)
    frames = sp.labelled_frames(args.dataset, args.split)
    if args.blur_validation:   # before any target list is written: blur takes one rig
        for sd, ims in frames.items():
            if any(objs != (1,) for objs in ims.values()):
                raise InputError("--blur-validation blurs one rig (obj_id 1) but the scene labels "
                                 "several objects: split, then `mocap-gt blur` with --rig per object", file=sd)
    if args.protocol == "sequential":
        s = sp.sequential_split(frames, 0.7 if args.train_fraction is None else args.train_fraction)
    else:
        s = sp.random_split(frames, args.seed, args.train_count, args.val_count, args.train_fraction)
    written = sp.write_split(s, args.out or args.dataset)
    n_obj = {o for ims in frames.values() for objs in ims.values() for o in objs}
    print(f"{len(s.train)} train, {len(s.val)} validation frames from {len(frames)} scenes"
          + (f" ({len(n_obj)} objects: one target per object and frame)" if len(n_obj) > 1 else "") + " -> "
          + ", ".join(str(p) for p in written))
    if args.blur_validation:
        from ...tools import blur
        reports = []
        for sd, ims in sp.val_frames_by_scene(s, args.dataset).items():
            r = blur.blur_scene(sd, rig, blur_out / sd.parent.name / sd.name, margin_px=args.margin,
                                method=args.method, im_ids=ims)
            reports.append(r.to_dict())
        blur.copy_dataset_files(args.dataset, blur_out)
        # validation targets are labelled frames, so n_unlabelled is 0
        rep = blur.write_dataset_report(blur_out / "blur_report.json", args.rig, args.method, args.margin, reports)
        print(f"blurred validation set: {blur_out} ({rep['n_blurred']} frames blurred)")
    return 0
