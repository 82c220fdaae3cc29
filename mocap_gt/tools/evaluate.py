"""ADD / ADD-S accuracy of pose predictions in the BOP results CSV format.

Definitions follow the BOP toolkit (``pose_error.add`` / ``adi``; see
``shared/reference/dataset-formats.md`` section 4):

* ADD   = mean_p |(R_est p + t_est) - (R_gt p + t_gt)| over the model vertices p,
* ADD-S = mean_p min_q |(R_gt p + t_gt) - (R_est q + t_est)| (nearest neighbour, scipy cKDTree),
* a pose is correct at threshold k if error < k * diameter (strict, as BOP's pose matching).

Per (scene, image, object) target the prediction with the highest score is evaluated; targets
without a prediction count as incorrect and are reported as the share of frames with no prediction.
Model vertices and diameter come from the dataset's ``models/obj_000001.ply`` and
``models/models_info.json`` (millimetres, BOP convention).
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..core.errors import InputError
from ..core.geometry import make_T, transform_points
from ..io import bop
from ..io.fileio import check_csv_header, open_text_input

THRESHOLDS = (0.1, 0.05, 0.04, 0.03)
RESULTS_HEADER = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")


@dataclass(frozen=True)
class Prediction:
    """One row of a BOP results CSV. R (3, 3); t (3,) [mm]; time [s] (-1 = unknown)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray
    time: float
    line: int


@dataclass(frozen=True)
class EvalResult:
    """Accuracies are shares of all targets (a missing prediction counts as incorrect)."""

    metric: str                     # "add" or "adi" (ADD-S)
    n_targets: int
    n_predicted: int
    n_missing: int
    accuracy: dict                  # threshold (fraction of diameter) -> share correct
    mean_error_mm: float            # mean ADD (or ADD-S) over the predicted targets [mm]
    diameter_mm: float
    n_unmatched_predictions: int    # predictions matching no target (image/object not evaluated)
    per_target: tuple               # ((scene_id, im_id, obj_id, error_mm or None), ...)

    def to_dict(self) -> dict:
        return {"metric": self.metric, "n_targets": self.n_targets, "n_predicted": self.n_predicted,
                "n_missing": self.n_missing,
                "missing_share": self.n_missing / self.n_targets if self.n_targets else 0.0,
                "accuracy": {f"{k:g}": v for k, v in self.accuracy.items()},
                "mean_error_mm": self.mean_error_mm, "diameter_mm": self.diameter_mm,
                "n_unmatched_predictions": self.n_unmatched_predictions,
                "per_target": [{"scene_id": s, "im_id": i, "obj_id": o, "error_mm": e}
                               for s, i, o, e in self.per_target]}


def _floats(text: str, n: int, what: str, path: Path, line: int) -> np.ndarray:
    try:
        vals = [float(v) for v in text.split()]
    except ValueError:
        raise InputError(f"{what} is not {n} space-separated numbers: {text!r}", file=path, line=line) from None
    if len(vals) != n or not np.all(np.isfinite(vals)):
        raise InputError(f"{what} needs {n} finite numbers, got {text!r}", file=path, line=line)
    return np.array(vals)


def read_results_csv(path: Path) -> list[Prediction]:
    """Read a BOP results CSV (header ``scene_id,im_id,obj_id,score,R,t,time``; R row-major,
    t in mm). Malformed rows raise InputError with the line number."""
    path = Path(path)
    if not path.exists():
        raise InputError("file not found", file=path)
    try:
        return _read_results_csv(path)
    except UnicodeDecodeError:
        raise InputError("not a text (CSV) file", file=path) from None


def _read_results_csv(path: Path) -> list[Prediction]:
    out = []
    with open_text_input(path, "results CSV") as f:
        rows = csv.reader(f)
        header = next(rows, None)
        if header is None or tuple(check_csv_header(header, path)) != RESULTS_HEADER:
            raise InputError(f"header must be {','.join(RESULTS_HEADER)}, got {header}", file=path, line=1)
        for row in rows:
            line = rows.line_num
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != 7:
                raise InputError(f"expected 7 columns, got {len(row)}", file=path, line=line)
            try:
                scene_id, im_id, obj_id = int(row[0]), int(row[1]), int(row[2])
                score = float(row[3])
                time = float(row[6]) if row[6].strip() else -1.0
            except ValueError:
                raise InputError("scene_id/im_id/obj_id must be integers, score/time numbers",
                                 file=path, line=line) from None
            R = _floats(row[4], 9, "R", path, line).reshape(3, 3)
            t = _floats(row[5], 3, "t", path, line)
            if abs(np.linalg.det(R) - 1.0) > 1e-3 or np.abs(R @ R.T - np.eye(3)).max() > 1e-3:
                raise InputError("R is not a rotation matrix (row-major, 9 floats)", file=path, line=line)
            out.append(Prediction(scene_id, im_id, obj_id, score, R, t, time, line))
    return out


def load_model(dataset: Path, obj_id: int = bop.OBJ_ID) -> tuple[np.ndarray, dict]:
    """Model vertices (N, 3) [mm] and its models_info entry [mm] of a BOP dataset."""
    pts, _, info = load_model_mesh(dataset, obj_id)
    return pts, info


def load_model_mesh(dataset: Path, obj_id: int = bop.OBJ_ID) -> tuple[np.ndarray, np.ndarray, dict]:
    """Model vertices (N, 3) [mm], faces (M, 3) (M may be 0: ADD needs only the points) and the
    models_info entry (diameter etc. [mm]) of a BOP dataset."""
    dataset = Path(dataset)
    ply = dataset / "models" / f"obj_{obj_id:06d}.ply"
    if not ply.exists():
        raise InputError("object model missing (write it with `mocap-gt model`)", file=ply)
    try:
        mesh = trimesh.load(str(ply), process=False)
    except Exception as e:  # trimesh raises many types on bad files
        raise InputError(f"cannot read PLY ({e})", file=ply) from None
    pts = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), float)
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), np.int64)
    if len(pts) == 0:
        raise InputError("model has no vertices", file=ply)
    info_p = dataset / "models" / "models_info.json"
    infos = bop.load_json(info_p)
    info = infos.get(obj_id) if isinstance(infos, dict) else None
    if not info or "diameter" not in info:
        raise InputError(f"no diameter for obj_id {obj_id}", file=info_p, key=str(obj_id))
    return pts, faces, info


def add_error(R_est, t_est, R_gt, t_gt, pts) -> float:
    """ADD: mean distance of corresponding model points. pts (N, 3), t (3,), same unit."""
    e = transform_points(make_T(R_est, t_est), pts)
    g = transform_points(make_T(R_gt, t_gt), pts)
    return float(np.linalg.norm(e - g, axis=1).mean())


def adds_error(R_est, t_est, R_gt, t_gt, pts) -> float:
    """ADD-S (BOP 'adi'): mean distance from each GT-posed point to the nearest estimated-posed point."""
    e = transform_points(make_T(R_est, t_est), pts)
    g = transform_points(make_T(R_gt, t_gt), pts)
    d, _ = cKDTree(e).query(g, k=1)
    return float(d.mean())


def load_targets(dataset: Path, split: str | None = None, targets: Path | None = None) -> dict:
    """Ground truth to evaluate: {(scene_id, im_id, obj_id): T_cam_object (4, 4) [m]}.

    All labelled frames of the dataset's scenes (or of one split folder); with ``targets`` (a BOP
    target list such as ``val_targets.json``) only those. Scene ids must be unique over the splits read.
    """
    if not Path(dataset).is_dir():
        raise InputError("dataset folder not found", file=dataset)
    scenes = bop.list_scenes(dataset, split)
    if not scenes:
        raise InputError("no scenes found" + (f" in split '{split}'" if split else ""), file=dataset)
    gt, where = {}, {}
    for sd in scenes:
        try:
            sid = int(sd.name)
        except ValueError:
            raise InputError("scene folder name is not a number", file=sd) from None
        if sid in where:
            raise InputError(f"scene id {sid} exists in two splits ({where[sid]}, {sd}); pass --split",
                             file=dataset)
        where[sid] = sd
        sc = bop.read_scene(sd)
        for im, objs in sc.objects.items():
            for obj_id, T in objs:
                gt.setdefault((sid, im, obj_id), T)   # BOP: one instance per object and frame
    if targets is not None:
        lst = bop.load_json(targets, keys_to_int=False)
        if not isinstance(lst, list):
            raise InputError("target list must be a JSON list of {scene_id, im_id, obj_id}", file=targets)
        sel = {}
        for n, t in enumerate(lst):
            try:
                key = (int(t["scene_id"]), int(t["im_id"]), int(t["obj_id"]))
            except (KeyError, TypeError, ValueError):
                raise InputError("entry needs scene_id, im_id, obj_id", file=targets, key=f"[{n}]") from None
            if key not in gt:
                raise InputError(f"target scene {key[0]} image {key[1]} has no ground truth in the dataset",
                                 file=targets, key=f"[{n}]")
            sel[key] = gt[key]
        gt = sel
    if not gt:
        raise InputError("no labelled frames to evaluate", file=targets or dataset)
    return gt


def evaluate(predictions: list[Prediction], gt: dict, pts_mm: np.ndarray, diameter_mm: float,
             symmetric: bool = False, thresholds=THRESHOLDS) -> EvalResult:
    """Score predictions against ground truth.

    gt: {(scene_id, im_id, obj_id): T_cam_object (4, 4) [m]}; pts_mm (N, 3) model vertices [mm];
    diameter_mm [mm]. Best-score prediction per target; correct if error < k * diameter.
    """
    best: dict = {}
    unmatched = 0
    for p in predictions:
        key = (p.scene_id, p.im_id, p.obj_id)
        if key not in gt:
            unmatched += 1
            continue
        if key not in best or p.score > best[key].score:
            best[key] = p
    err_fn = adds_error if symmetric else add_error
    errors = {}
    for key, T in gt.items():
        p = best.get(key)
        if p is None:
            errors[key] = None
            continue
        errors[key] = err_fn(p.R, p.t, T[:3, :3], T[:3, 3] * 1000.0, pts_mm)
    n = len(gt)
    vals = np.array([e for e in errors.values() if e is not None])
    acc = {k: (float(np.sum(vals < k * diameter_mm)) / n if n else 0.0) for k in thresholds}
    per = tuple((k[0], k[1], k[2], errors[k]) for k in sorted(errors))
    return EvalResult("adi" if symmetric else "add", n, len(vals), n - len(vals), acc,
                      float(vals.mean()) if len(vals) else float("nan"), float(diameter_mm), unmatched, per)


def evaluate_objects(predictions: list[Prediction], gt: dict, models: dict, symmetric: bool = False,
                     thresholds=THRESHOLDS) -> dict:
    """:func:`evaluate` per object: models {obj_id: (pts_mm (N, 3), diameter_mm)}; gt and
    predictions as there. Returns {obj_id: EvalResult} for the objects in gt (predictions of
    objects without ground truth count as unmatched in the first object's result)."""
    out = {}
    obj_ids = sorted({k[2] for k in gt})
    for n, obj_id in enumerate(obj_ids):
        pts, diameter = models[obj_id]
        preds = [p for p in predictions if p.obj_id == obj_id or (n == 0 and p.obj_id not in obj_ids)]
        out[obj_id] = evaluate(preds, {k: T for k, T in gt.items() if k[2] == obj_id}, pts, diameter,
                               symmetric, thresholds)
    return out


def format_table(res: EvalResult) -> str:
    name = "ADD-S" if res.metric == "adi" else "ADD"
    lines = [f"{name} accuracy over {res.n_targets} targets (diameter {res.diameter_mm:.1f} mm)",
             f"{'threshold':>12} {'accuracy':>9}"]
    for k, v in res.accuracy.items():
        lines.append(f"{f'{k:g} d':>12} {100 * v:8.2f}%")
    lines.append(f"mean {name}: {res.mean_error_mm:.2f} mm over {res.n_predicted} predicted targets")
    share = res.n_missing / res.n_targets if res.n_targets else 0.0
    lines.append(f"no prediction: {res.n_missing} ({100 * share:.2f}%)")
    if res.n_unmatched_predictions:
        lines.append(f"predictions matching no target (ignored): {res.n_unmatched_predictions}")
    return "\n".join(lines)
