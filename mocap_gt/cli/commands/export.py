"""Export a dataset's labelled frames to Linemod (EfficientPose), PVNet or COCO layouts.

--format linemod: OUT/data/<XX>/{rgb,mask}/0000.png (mask foreground 255), gt.yml, info.yml
  (cam_K), train.txt / test.txt, OUT/models/obj_<XX>.ply and models_info.yml; millimetres.
  Paths containing "rgb" outside the rgb folder are refused (EfficientPose replaces every "rgb"
  in the image path by "mask"); --allow-rgb-path only warns.
--format pvnet: OUT/rgb/{i}.jpg, mask/{i}.png, pose/pose{i}.npy (3x4 [R|t], metres), ASCII
  model.ply (metres), camera.txt (K), diameter.txt (metres); frames 0..N-1.
--format coco: OUT/train.json (and val.json): COCO instances, bbox [x, y, w, h] px, uncompressed
  RLE of the visible mask; file_name relative to the dataset folder; one annotation per object
  (category_id = obj_id).
Several objects (process --rig a --rig b): linemod and pvnet export one, chosen by --obj-id.
Train/test come from DATASET/train_targets.json + val_targets.json when present (mocap-gt split)
or --train-targets / --test-targets; otherwise every labelled frame is train.
OUT/export_map.json maps exported indices back to (split, scene, image).
"""
from __future__ import annotations

from pathlib import Path


def add_arguments(p):
    p.add_argument("dataset", type=Path, help="BOP dataset folder (needs masks and models/)")
    p.add_argument("--format", required=True, choices=("linemod", "pvnet", "coco"), help="output layout")
    p.add_argument("--out", type=Path, required=True, help="output folder (built aside, renamed when complete)")
    p.add_argument("--split", default=None, help="only scenes of this split folder (default: all)")
    p.add_argument("--train-targets", type=Path, default=None, help="BOP target list of training frames")
    p.add_argument("--test-targets", type=Path, default=None, help="BOP target list of test/validation frames")
    p.add_argument("--obj-id", type=int, default=None,
                   help="export this object only (linemod: also the number of data/<XX>); needed for "
                        "linemod and pvnet when the dataset labels several objects (coco writes all, "
                        "category_id = obj_id)")
    p.add_argument("--allow-rgb-path", action="store_true", help="linemod: warn instead of refusing 'rgb' in --out")
    p.add_argument("--overwrite", action="store_true", help="replace an existing non-empty --out")


def run(args) -> int:
    from ...tools import export

    if args.format == "linemod":
        export.check_linemod_path(args.out, args.allow_rgb_path)
    frames = export.collect_frames(args.dataset, args.split, args.train_targets, args.test_targets, args.obj_id)
    if args.format == "linemod":
        r = export.export_linemod(frames, args.dataset, args.out, args.obj_id, args.overwrite, args.allow_rgb_path)
        msg = f"{r['n_train']} train + {r['n_test']} test frames"
    elif args.format == "pvnet":
        r = export.export_pvnet(frames, args.dataset, args.out, args.overwrite)
        msg = f"{r['n']} frames"
    else:
        r = export.export_coco(frames, args.dataset, args.out, args.overwrite)
        msg = ", ".join(f"{k}: {v['images']} images / {v['annotations']} annotations"
                        for k, v in r.items() if k != "skipped_empty_masks")
        if r["skipped_empty_masks"]:
            msg += f"; {len(r['skipped_empty_masks'])} frames with an empty visible mask have no annotation"
    print(f"{args.format}: {msg} -> {args.out}")
    return 0
