"""Check labels against laser-range measurements.

The user holds a laser distance meter at the camera and measures the distance to a point of the
cube at some frames. CSV columns (header required, other columns ignored):

* ``frame`` (video frame index) or ``time_s`` (video time [s]; matched to the nearest frame
  within half a frame period),
* ``distance_m`` [m],
* ``target``: ``cube_center`` (origin of the cube frame = cube centre), ``tag:<id>`` (that tag's
  centre) or ``point:x,y,z`` (a point in the cube frame [m]).

Predicted distance = |T_cam_object @ T_object_cube @ p_cube - o| with o the meter's origin in the
camera frame (``laser_offset``, default the optical centre). Error = predicted - measured.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import numpy as np

from ..core.errors import InputError
from ..io.fileio import save_figure, check_csv_header, open_text_input
from ..core.geometry import transform_points
from ..io import bop

BANDS_M = ((0.0, 2.0), (2.0, 4.0), (4.0, 6.0))


@dataclass(frozen=True)
class Measurement:
    line: int                 # CSV line number (1 = header)
    frame: int
    distance_m: float
    target: str               # as written in the CSV
    p_cube: np.ndarray        # (3,) [m] target point in the cube frame


@dataclass(frozen=True)
class Labels:
    """Per-frame labels of a recording. poses: frame -> T_cam_object (4, 4) [m] or None;
    times: frame -> t [s]; n_frames: frames of the video (frames are 0..n_frames-1)."""

    source: Path
    poses: dict
    times: dict
    n_frames: int


def load_labels(path: Path, obj_id: int | None = None) -> Labels:
    """Labels from a dataset scene folder or a gt.json-like file ({"frames": [{"index", "time_s",
    "T_cam_object": 16 floats row-major [m] or null}], "fps"}). obj_id: the object of a scene
    that labels several (None: its only one; InputError when it has several)."""
    path = Path(path)
    if path.is_dir():
        sc = bop.read_scene(path)
        if obj_id is None and len(sc.obj_ids) > 1:
            raise InputError(f"the scene labels objects {', '.join(map(str, sc.obj_ids))}: choose the "
                             "one the --rig and the measurements belong to with --obj-id", file=path)
        if not sc.K:
            raise InputError("scene has no frames", file=path / "scene_camera.json")
        obj = bop.OBJ_ID if obj_id is None else int(obj_id)
        poses = {i: dict(sc.objects.get(i, ())).get(obj) for i in sc.im_ids}
        ts = sc.source.get("timestamps") or {}
        fps = sc.source.get("fps")
        times = {}
        for i in sc.im_ids:
            if str(i) in ts:
                times[i] = float(ts[str(i)])
            elif fps:
                times[i] = i / float(fps)
        n = int(sc.source.get("frames_decoded") or sc.source.get("n_frames") or (max(sc.im_ids) + 1))
        return Labels(path, poses, times, n)
    data = bop.load_json(path, keys_to_int=False)
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list):
        raise InputError("labels must be a dataset scene folder or a JSON with a 'frames' list", file=path)
    fps = data.get("fps")
    poses, times = {}, {}
    for k, f in enumerate(data["frames"]):
        try:
            i = int(f["index"])
            T = f.get("T_cam_object")
            poses[i] = None if T is None else np.asarray(T, float).reshape(4, 4)
            if "time_s" in f:
                times[i] = float(f["time_s"])
            elif fps:
                times[i] = i / float(fps)
        except (KeyError, TypeError, ValueError):
            raise InputError("frame entry needs 'index' and 'T_cam_object' (16 numbers or null)",
                             file=path, key=f"frames[{k}]") from None
    if not poses:
        raise InputError("no frames", file=path, key="frames")
    return Labels(path, poses, times, max(poses) + 1)


def _target_point(text: str, rig, path: Path, line: int) -> np.ndarray:
    t = text.strip()
    if t == "cube_center":
        return np.zeros(3)
    if t.startswith("tag:"):
        try:
            tid = int(t[4:])
        except ValueError:
            raise InputError(f"bad tag target {t!r} (expected tag:<id>)", file=path, line=line) from None
        if tid not in rig.ids:
            raise InputError(f"unknown tag {tid} (rig tags: {sorted(rig.ids)})", file=path, line=line)
        return rig.tag(tid).T_cube_tag[:3, 3].copy()
    if t.startswith("point:"):
        try:
            p = np.array([float(v) for v in t[6:].split(",")])
        except ValueError:
            p = np.zeros(0)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise InputError(f"bad point target {t!r} (expected point:x,y,z in metres)", file=path, line=line)
        return p
    raise InputError(f"unknown target {t!r} (cube_center, tag:<id> or point:x,y,z)", file=path, line=line)


def read_csv(path: Path, rig, labels: Labels) -> list[Measurement]:
    """Parse the measurements. Errors (with the CSV line) for malformed rows, unknown tags and
    frames/times outside the video."""
    path = Path(path)
    if not path.exists():
        raise InputError("file not found", file=path)
    try:
        return _read_csv(path, rig, labels)
    except UnicodeDecodeError:
        raise InputError("not a text (CSV) file", file=path) from None


def _read_csv(path: Path, rig, labels: Labels) -> list[Measurement]:
    out = []
    with open_text_input(path, "laser CSV") as f:
        reader = csv.reader(f)
        cols = check_csv_header(next(reader, []), path)
        if "distance_m" not in cols or "target" not in cols or ("frame" in cols) == ("time_s" in cols):
            raise InputError(f"header must have distance_m, target and one of frame / time_s; got {cols}",
                             file=path, line=1)
        by_time = "time_s" in cols
        key = "time_s" if by_time else "frame"
        ti = cols.index("target")
        if by_time:
            if not labels.times:
                raise InputError("labels have no timestamps: use a frame column", file=labels.source)
            fr = np.array(sorted(labels.times))
            tt = np.array([labels.times[i] for i in fr])
            period = float(np.median(np.diff(tt))) if len(tt) > 1 else 1.0
        for cells in reader:
            line = reader.line_num
            if all(not c.strip() for c in cells):
                continue
            # an unquoted point:x,y,z spreads over three cells: join them back
            if len(cells) == len(cols) + 2 and cells[ti].strip().startswith("point:"):
                cells = cells[:ti] + [",".join(cells[ti:ti + 3])] + cells[ti + 3:]
            if len(cells) != len(cols):
                hint = (" (a point target is point:x,y,z with three numbers)"
                        if len(cells) > ti and cells[ti].strip().startswith("point:") else "")
                raise InputError(f"expected {len(cols)} columns, got {len(cells)}{hint}", file=path, line=line)
            row = dict(zip(cols, cells))
            try:
                d = float(row["distance_m"])
                if by_time:
                    t = float(row["time_s"])
                else:
                    frame = int(row["frame"])
            except ValueError:
                raise InputError(f"{key} / distance_m not a number: {row[key]!r}, {row['distance_m']!r}",
                                 file=path, line=line) from None
            if not np.isfinite(d) or d <= 0:
                raise InputError(f"distance_m must be > 0, got {row['distance_m']!r}", file=path, line=line)
            if by_time:
                k = int(np.argmin(np.abs(tt - t)))
                if not np.isfinite(t) or abs(tt[k] - t) > 0.5 * period:
                    raise InputError(f"time {t} s is outside the video ({tt[0]:.3f}..{tt[-1]:.3f} s)",
                                     file=path, line=line)
                frame = int(fr[k])
            elif not 0 <= frame < labels.n_frames:
                raise InputError(f"frame {frame} is outside the video (0..{labels.n_frames - 1})",
                                 file=path, line=line)
            out.append(Measurement(line, frame, d, row["target"].strip(),
                                   _target_point(row["target"], rig, path, line)))
    if not out:
        raise InputError("no measurements", file=path)
    return out


def predicted_distance(T_cam_object: np.ndarray, T_object_cube: np.ndarray, p_cube: np.ndarray,
                       offset: np.ndarray) -> float:
    """|T_cam_object T_object_cube p_cube - offset| [m]; p_cube (3,) [m], offset (3,) [m] camera frame."""
    p = transform_points(T_cam_object @ T_object_cube, p_cube)[0]
    return float(np.linalg.norm(p - np.asarray(offset, float)))


def _stats(err_mm: np.ndarray) -> dict:
    if len(err_mm) == 0:
        return {"n": 0, "bias_mm": None, "rmse_mm": None, "max_abs_mm": None}
    return {"n": int(len(err_mm)), "bias_mm": float(err_mm.mean()), "rmse_mm": float(np.sqrt(np.mean(err_mm ** 2))),
            "max_abs_mm": float(np.abs(err_mm).max())}


def verify(measurements: list[Measurement], labels: Labels, rig, offset=(0.0, 0.0, 0.0)) -> dict:
    """Report dict: overall and per-band stats (bands by measured distance), rows, unlabelled."""
    offset = np.asarray(offset, float).reshape(-1)
    if offset.size != 3 or not np.all(np.isfinite(offset)):
        raise InputError(f"laser offset must be three finite numbers [m], got {offset.tolist()}",
                         key="--laser-offset")
    rows, unlabelled = [], []
    for m in measurements:
        T = labels.poses.get(m.frame)
        if T is None:
            unlabelled.append({"line": m.line, "frame": m.frame, "distance_m": m.distance_m, "target": m.target})
            continue
        pred = predicted_distance(T, rig.T_object_cube, m.p_cube, offset)
        rows.append({"line": m.line, "frame": m.frame, "target": m.target, "distance_m": m.distance_m,
                     "predicted_m": pred, "error_mm": (pred - m.distance_m) * 1000.0})
    err = np.array([r["error_mm"] for r in rows])
    dist = np.array([r["distance_m"] for r in rows])
    bands = {}
    for lo, hi in BANDS_M:
        sel = (dist >= lo) & (dist < hi) if len(dist) else np.zeros(0, bool)
        bands[f"{lo:g}-{hi:g} m"] = _stats(err[sel] if len(err) else err)
    far = dist >= BANDS_M[-1][1] if len(dist) else np.zeros(0, bool)
    if far.any():
        bands[f">={BANDS_M[-1][1]:g} m"] = _stats(err[far])
    return {"labels": str(labels.source), "laser_offset_m": [float(v) for v in offset],
            "error_definition": "predicted - measured [mm]", "overall": _stats(err), "bands": bands,
            "n_unlabelled": len(unlabelled), "unlabelled": unlabelled, "measurements": rows}


def plot(report: dict, path: Path):
    """PNG: error [mm] against measured distance [m]."""
    matplotlib.use("Agg")

    rows = report["measurements"]
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    if rows:
        ax.scatter([r["distance_m"] for r in rows], [r["error_mm"] for r in rows], s=14, label="measurement")
    ax.axhline(0.0, color="k", lw=0.8)
    o = report["overall"]
    if o["n"]:
        ax.axhline(o["bias_mm"], color="C1", ls="--", lw=1, label=f"bias {o['bias_mm']:.1f} mm")
        ax.set_title(f"label vs laser: n={o['n']}, RMSE {o['rmse_mm']:.1f} mm, max |e| {o['max_abs_mm']:.1f} mm")
    ax.set_xlabel("laser distance [m]")
    ax.set_ylabel("predicted - measured [mm]")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, plt.close)
