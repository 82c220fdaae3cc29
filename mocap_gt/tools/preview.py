"""Draw a scene's labels over its frames into a video, to check a sequence by eye.

Per labelled frame: the object's 3D bounding box (from ``DATASET/models/models_info.json``, or
the rig's tag corners when the dataset has no models), its axes (x red, y green, z blue) at the
object origin, and the mask outline when ``mask/`` has the frame. Unlabelled frames get a red
border and the gate reason. Projection with the scene's cam_K (the frames are distortion-free).
Several objects: each labelled object drawn with its own box (its models_info entry, else its
rig's tags) and mask entry; the caption names the objects not labelled in the frame.
"""
from __future__ import annotations

import math

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ..core.errors import InputError
from ..core.geometry import transform_points
from ..io.bop import load_json, read_scene
from ..io.video import VideoWriter, read_image
from ..marker.rig import load_rig

_RED, _GREEN, _BLUE = (0, 0, 255), (0, 200, 0), (255, 0, 0)
_BOX = (0, 255, 255)
_OUTLINE = (255, 0, 255)


@dataclass(frozen=True)
class PreviewResult:
    path: Path
    frames: int
    labelled: int
    with_mask: int
    box_source: str   # "models_info" | "rig" | "none"


def box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(8, 3) corners of the axis-aligned box lo..hi (3,) [m]; corner k has bit b set -> hi on axis b."""
    return np.array([[hi[0] if k & 1 else lo[0], hi[1] if k & 2 else lo[1], hi[2] if k & 4 else lo[2]]
                     for k in range(8)])


_EDGES = [(a, a | (1 << b)) for a in range(8) for b in range(3) if not a & (1 << b)]


def object_box(scene_dir: Path, source: dict, obj_id: int = 1) -> tuple[np.ndarray | None, str]:
    """((2, 3) [m] min/max corner of the object's box in the object frame, where it came from)."""
    info_p = Path(scene_dir).resolve().parents[1] / "models" / "models_info.json"
    if info_p.exists():
        e = load_json(info_p, keys_to_int=False).get(str(obj_id))
        if e:
            lo = np.array([e["min_x"], e["min_y"], e["min_z"]], float) / 1000.0
            return np.stack([lo, lo + np.array([e["size_x"], e["size_y"], e["size_z"]]) / 1000.0]), "models_info"
    rig_file = source.get("rig_file") if obj_id == 1 else None
    for o in source.get("objects") or ():   # several objects: obj_id k+1 = rig k
        if isinstance(o, dict) and o.get("obj_id") == obj_id:
            rig_file = o.get("rig_file")
    if rig_file and Path(rig_file).exists():
        rig = load_rig(rig_file)
        pts = np.vstack([transform_points(rig.T_object_cube, t.corners_cube()) for t in rig.tags])
        return np.stack([pts.min(0), pts.max(0)]), "rig"
    return None, "none"


def _project(K: np.ndarray, T: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """uv (N, 2) [px] and in-front mask (N,) of object points p (N, 3) [m] under T_cam_obj."""
    pc = transform_points(T, p)
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (pc[:, :2] / z[:, None]) * np.diag(K)[:2] + K[:2, 2]
    return uv, z > 1e-3


def _line(img, a, b, color, th=2):
    # shift=4: sub-pixel endpoints (OpenCV pixel centres)
    s = 16.0
    pa = tuple(int(round(v * s)) for v in a)
    pb = tuple(int(round(v * s)) for v in b)
    if max(map(abs, pa + pb)) < 2 ** 30:
        cv2.line(img, pa, pb, color, th, cv2.LINE_AA, shift=4)


def draw_frame(img: np.ndarray, K: np.ndarray, T_cam_obj: np.ndarray | None,
               box: np.ndarray | None, mask: np.ndarray | None, text: str, gate: str = "") -> np.ndarray:
    """Draw the labels of one frame onto a copy of img (H, W, 3) BGR. K (3, 3) [px];
    T_cam_obj (4, 4) [m] or None (unlabelled); box (2, 3) [m] or None; mask (H, W) or None."""
    out = img.copy()
    h, w = out.shape[:2]
    if T_cam_obj is None:
        cv2.rectangle(out, (0, 0), (w - 1, h - 1), _RED, 6)
        cv2.putText(out, f"unlabelled ({gate or 'no pose'})", (10, h - 14), cv2.FONT_HERSHEY_SIMPLEX,
                    0.6, _RED, 2, cv2.LINE_AA)
    else:
        if mask is not None:
            cs, _ = cv2.findContours((mask > 0).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(out, cs, -1, _OUTLINE, 1, cv2.LINE_AA)
        L = 0.1
        if box is not None:
            corners = box_corners(box[0], box[1])
            uv, ok = _project(K, T_cam_obj, corners)
            for a, b in _EDGES:
                if ok[a] and ok[b]:
                    _line(out, uv[a], uv[b], _BOX, 2)
            L = 0.5 * float(np.max(box[1] - box[0]))
        axes = np.array([[0, 0, 0], [L, 0, 0], [0, L, 0], [0, 0, L]], float)
        uv, ok = _project(K, T_cam_obj, axes)
        for k, col in ((1, _RED), (2, _GREEN), (3, _BLUE)):
            if ok[0] and ok[k]:
                _line(out, uv[0], uv[k], col, 3)
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
    cv2.rectangle(out, (6, 8), (14 + tw, 14 + th + base), (0, 0, 0), -1)
    cv2.putText(out, text, (10, 12 + th), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def render_preview(scene_dir: Path, out: Path, *, fps: float | None = None,
                   progress: bool = False) -> PreviewResult:
    """Write ``out`` (H.264) with the labels of every frame of the scene drawn on it.

    fps: output frame rate (default: the source's fps divided by the processing stride).
    """
    scene_dir = Path(scene_dir)
    if not scene_dir.is_dir():
        raise InputError("scene folder not found", file=scene_dir)
    scene = read_scene(scene_dir)
    if not scene.im_ids:
        raise InputError("scene has no frames", file=scene_dir)
    obj_ids = scene.obj_ids or [1]
    boxes = {o: object_box(scene_dir, scene.source, o) for o in obj_ids}
    box_src = boxes[obj_ids[0]][1]
    if fps is None:
        stride = int(scene.source.get("options", {}).get("stride", 1) or 1)
        fps = float(scene.source.get("fps", 30.0)) / stride
    if not (math.isfinite(fps) and 0 < fps <= 1000):
        raise InputError(f"--fps must be a frame rate in (0, 1000] frames/s, got {fps}")
    n_lab = n_mask = 0
    writer = None
    try:
        for im_id in tqdm(scene.im_ids, desc=scene_dir.name, unit="frame", disable=not progress):
            img = read_image(scene.rgb_path(im_id), gray=False)
            if writer is None:
                h, w = img.shape[:2]
                if w % 2 or h % 2:
                    raise InputError(f"frames are {w}x{h}; H.264 needs even sizes", file=scene_dir)
                writer = VideoWriter(out, fps, (w, h))
            labels = scene.objects.get(im_id, ())
            q = scene.quality.get(im_id, {})
            masks = []
            for k in range(len(labels)):
                mp = scene.mask_path(im_id, k=k)
                masks.append(cv2.imread(str(mp), cv2.IMREAD_GRAYSCALE) if mp.exists() else None)
            n_mask += bool(labels) and masks[0] is not None
            n_lab += bool(labels)
            tags = q.get("tags", [])
            rms = q.get("reproj_rms_px")
            text = f"{scene_dir.name} im {im_id}"
            if labels and len(obj_ids) == 1:
                text += f"  tags {len(tags)}" + (f"  rms {rms:.2f}px" if rms is not None else "")
                if q.get("smoothed"):
                    text += "  smoothed"
            elif labels:
                missing = [str(o) for o in obj_ids if o not in dict(labels)]
                text += f"  objects {' '.join(str(o) for o, _ in labels)}" + (
                    f"  (unlabelled: {' '.join(missing)})" if missing else "")
            if not labels:
                img = draw_frame(img, scene.K[im_id], None, None, None, text, q.get("gate", ""))
            for (o, T), mask in zip(labels, masks):
                img = draw_frame(img, scene.K[im_id], T, boxes[o][0], mask, text)
            writer.write(img)
    finally:
        if writer is not None:
            writer.close()
    return PreviewResult(Path(out), len(scene.im_ids), n_lab, n_mask, box_src)
