"""ADD / ADD-S accuracy of pose predictions against a dataset's labels.

Reads predictions in the BOP results CSV format (header ``scene_id,im_id,obj_id,score,R,t,time``;
R 9 space-separated floats row-major, t 3 floats in mm, time in s or -1) and reports the share of
targets whose ADD (or ADD-S with --symmetric) is below 0.1, 0.05, 0.04 and 0.03 of the object
diameter (strict <, BOP toolkit), the mean ADD in mm and the share of targets with no prediction.
The best-score prediction per (scene, image, object) is used. Model and diameter per object: the
dataset's models/obj_<obj_id:06d>.ply and models/models_info.json (mm); several objects are
reported one by one.
"""
from __future__ import annotations

from pathlib import Path


def add_arguments(p):
    p.add_argument("dataset", type=Path, help="BOP dataset folder (the labels are the ground truth)")
    p.add_argument("results", type=Path, help="BOP results CSV (t in mm)")
    p.add_argument("--split", default=None, help="split folder to evaluate (default: all; scene ids must be unique)")
    p.add_argument("--targets", type=Path, default=None,
                   help="BOP target list to restrict to, e.g. DATASET/val_targets.json (default: every labelled frame)")
    p.add_argument("--symmetric", action="store_true", help="ADD-S (nearest-neighbour) instead of ADD")
    p.add_argument("--out", type=Path, default=None, help="write the report JSON here (default: print only)")


def run(args) -> int:
    from ...io import bop
    from ...tools import evaluate

    preds = evaluate.read_results_csv(args.results)
    gt = evaluate.load_targets(args.dataset, args.split, args.targets)
    models = {}
    for obj_id in sorted({k[2] for k in gt}):
        pts, info = evaluate.load_model(args.dataset, obj_id)
        models[obj_id] = (pts, float(info["diameter"]))
    results = evaluate.evaluate_objects(preds, gt, models, symmetric=args.symmetric)
    for obj_id, res in results.items():
        if len(results) > 1:
            print(f"object {obj_id}:")
        print(evaluate.format_table(res))
    if args.out is not None:
        report = (next(iter(results.values())).to_dict() if len(results) == 1
                  else {"objects": {str(o): r.to_dict() for o, r in results.items()}})
        bop.save_json(args.out, report, int_keys_sorted=False)
        print(f"report: {args.out}")
    return 0
