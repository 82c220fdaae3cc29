"""BOP-layout dataset files: the contract between labellers and every later command.

Layout (one scene per source video or arm session)::

    DATASET/<split>/<scene_id:06d>/rgb/<im_id:06d>.<png|jpg>
                                  /mask/<im_id:06d>_<k:06d>.png        (0/255; k = entry in scene_gt[im_id])
                                  /mask_visib/<im_id:06d>_<k:06d>.png  (0/255; visible part: other objects occlude)
                                  /scene_camera.json   {im_id: {cam_K: 9 floats row-major, depth_scale}}
                                  /scene_gt.json       {im_id: [{obj_id: 1, cam_R_m2c: 9, cam_t_m2c: 3 [mm]}]} ([] = unlabelled)
                                  /scene_gt_info.json  {im_id: [{bbox_obj, bbox_visib, px_count_all, px_count_valid,
                                                                 px_count_visib, visib_fract}]}
                                  /scene_quality.json  {im_id: {...per-frame quality: tags, reprojection, gating...}}
                                  /scene_source.json   {path, size, sha256, fps, resolution, timestamps {im_id: t_s}, ...}
    DATASET/models/obj_<obj_id:06d>.ply (mm), models_info.json  (obj_id 1, 2, ... = the rigs in order)
    DATASET/manifest.json  finished scenes and their input hashes

im_id is the source video's frame index. Inside the code poses are metres; millimetres only here.
"""
from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..core.errors import InputError
from .fileio import atomic_write, check_regular_file
from .png import encode_png, write_png

OBJ_ID = 1


def save_json(path: Path, data, *, int_keys_sorted: bool = True):
    """Write JSON atomically (temp file + rename), keys of dicts sorted numerically when digits."""
    path = Path(path)
    if path.is_dir():
        raise InputError("is a folder; expected a JSON file path", file=path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(data, dict) and int_keys_sorted and all(str(k).isdigit() for k in data):
        data = {str(k): data[k] for k in sorted(data, key=lambda k: int(k))}
    with atomic_write(path) as f:
        json.dump(data, f, indent=1)
        f.write("\n")


def load_json(path: Path, keys_to_int: bool = True):
    path = Path(path)
    if not path.exists():
        raise InputError("file not found", file=path)
    check_regular_file(path, "JSON file")   # a FIFO would block open()
    try:
        with open(path, encoding="utf-8-sig") as f:
            data = json.load(f)
    except json.JSONDecodeError as e:
        raise InputError(f"not valid JSON ({e.msg}, line {e.lineno})", file=path) from None
    except UnicodeDecodeError:
        raise InputError("not a text (JSON) file", file=path) from None
    except OSError as e:
        raise InputError(f"cannot read: {e.strerror}", file=path) from None
    if keys_to_int and isinstance(data, dict) and all(k.isdigit() for k in data):
        data = {int(k): v for k, v in data.items()}
    return data


@dataclass(frozen=True)
class ObjectLabel:
    """One object's label in one frame (:meth:`SceneWriter.add_objects`)."""

    obj_id: int
    T_cam_obj: np.ndarray                    # (4, 4) [m], object frame -> camera
    mask: np.ndarray | None = None           # (H, W) bool full silhouette in the image
    mask_visib: np.ndarray | None = None     # (H, W) bool visible part (None: the mask)
    info: dict | None = None                 # scene_gt_info entry (``mask_info``)


def T_to_gt(T_cam_obj: np.ndarray, obj_id: int = OBJ_ID) -> dict:
    """A BOP scene_gt entry from T_cam_object (4x4, metres)."""
    return {"obj_id": int(obj_id), "cam_R_m2c": [float(v) for v in T_cam_obj[:3, :3].reshape(-1)],
            "cam_t_m2c": [float(v) * 1000.0 for v in T_cam_obj[:3, 3]]}


def gt_to_T(entry: dict) -> np.ndarray:
    """T_cam_object (4x4, metres) from a BOP scene_gt entry (cam_t_m2c in mm)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(entry["cam_R_m2c"], float).reshape(3, 3)
    T[:3, 3] = np.asarray(entry["cam_t_m2c"], float).reshape(3) / 1000.0
    return T


def mask_info(mask_full: np.ndarray | None, image_size: tuple[int, int], offset=(0, 0),
              mask_visib: np.ndarray | None = None) -> dict:
    """scene_gt_info fields from a silhouette.

    mask_full: (H', W') bool silhouette on a canvas possibly larger than the image, whose pixel
    (0, 0) is image pixel ``-offset`` (so truncated parts count in bbox_obj/px_count_all);
    image_size: (width, height). mask_visib: (H, W) bool in the image, default: the crop.
    Boxes are (x, y, w, h) with w = xmax - xmin as in the BOP toolkit.
    """
    W, H = image_size
    ox, oy = offset
    def bbox(m, dx=0, dy=0):
        # from the row/column projections: 5-10x faster than np.nonzero of the whole mask
        ys, xs = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
        if len(xs) == 0:
            return [-1, -1, -1, -1]
        return [int(xs[0] - dx), int(ys[0] - dy), int(xs[-1] - xs[0]), int(ys[-1] - ys[0])]
    if mask_full is None:
        return {"bbox_obj": [-1, -1, -1, -1], "bbox_visib": [-1, -1, -1, -1], "px_count_all": 0,
                "px_count_valid": 0, "px_count_visib": 0, "visib_fract": 0.0}
    crop = mask_full[oy:oy + H, ox:ox + W]
    vis = crop if mask_visib is None else mask_visib
    n_all = int(np.count_nonzero(mask_full))
    n_vis = int(np.count_nonzero(vis))
    # BOP: px_count_valid = silhouette pixels in the image with valid depth; without a depth
    # image every in-image pixel is valid (the truncated part outside the image is not)
    n_valid = int(np.count_nonzero(crop))
    return {"bbox_obj": bbox(mask_full, ox, oy), "bbox_visib": bbox(vis), "px_count_all": n_all,
            "px_count_valid": n_valid, "px_count_visib": n_vis,
            "visib_fract": float(n_vis / n_all) if n_all else 0.0}


@dataclass
class SceneWriter:
    """Accumulates one scene and writes its JSON files on ``finish``.

    scene_dir: the (temporary) folder of the scene; K: (3, 3) output camera matrix [px];
    image_ext: 'png' or 'jpg'.
    """

    scene_dir: Path
    K: np.ndarray
    image_ext: str = "png"
    jpg_quality: int = 95
    camera: dict = field(default_factory=dict)
    gt: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    quality: dict = field(default_factory=dict)

    def __post_init__(self):
        self.scene_dir = Path(self.scene_dir)
        (self.scene_dir / "rgb").mkdir(parents=True, exist_ok=True)
        self._cam_K = [float(v) for v in np.asarray(self.K).reshape(-1)]   # every frame's cam_K
        self._mask_dirs = False   # mask/ and mask_visib/ made

    def add(self, im_id: int, image: np.ndarray | None, T_cam_obj: np.ndarray | None,
            quality: dict, mask: np.ndarray | None = None, info: dict | None = None,
            mask_visib: np.ndarray | None = None):
        """Add a frame of one object (obj_id 1). T_cam_obj None = unlabelled. mask: (H, W)
        bool/uint8 in the image."""
        if image is not None:
            self.write_image(int(im_id), image)
        labels = [] if T_cam_obj is None else [ObjectLabel(OBJ_ID, T_cam_obj, mask, mask_visib, info)]
        self.add_objects(im_id, labels, quality)

    def add_objects(self, im_id: int, labels: list[ObjectLabel], quality: dict):
        """Add a frame's labels, one entry per labelled object (unlabelled objects: absent),
        with its per-frame quality record. Thread-safe across frames: only this frame's
        entries are set."""
        im_id = int(im_id)
        self.camera[im_id] = {"cam_K": list(self._cam_K), "depth_scale": 1.0}
        self.gt[im_id] = [T_to_gt(lab.T_cam_obj, lab.obj_id) for lab in labels]
        infos = [lab.info for lab in labels]
        self.info[im_id] = infos if all(i is not None for i in infos) else []
        self.quality[im_id] = quality
        for k, lab in enumerate(labels):
            if lab.mask is None:
                continue
            if not self._mask_dirs:   # once per scene (a race of two threads is harmless)
                for sub in ("mask", "mask_visib"):
                    (self.scene_dir / sub).mkdir(exist_ok=True)
                self._mask_dirs = True
            png = None
            for sub, m in (("mask", lab.mask), ("mask_visib", lab.mask_visib)):
                if m is not None or png is None:  # mask_visib None = the mask: encode once
                    png = encode_png(np.asarray(m) > 0)
                (self.scene_dir / sub / f"{im_id:06d}_{k:06d}.png").write_bytes(png)

    def image_path(self, im_id: int) -> Path:
        return self.scene_dir / "rgb" / f"{int(im_id):06d}.{self.image_ext}"

    def write_image(self, im_id: int, image: np.ndarray, bgr: bool = True):
        """Write the frame's image only (thread-safe: touches no label dict): (H, W, 3) uint8,
        BGR (``bgr=False``: RGB)."""
        if self.image_ext == "jpg":
            path = self.image_path(im_id)
            if not bgr:
                image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
            if not cv2.imwrite(str(path), image, [cv2.IMWRITE_JPEG_QUALITY, self.jpg_quality]):
                raise OSError(f"cv2.imwrite failed for {path}")
        else:
            write_png(self.image_path(im_id), image, bgr=bgr)

    def finish(self, source: dict):
        save_json(self.scene_dir / "scene_camera.json", self.camera)
        save_json(self.scene_dir / "scene_gt.json", self.gt)
        save_json(self.scene_dir / "scene_gt_info.json", self.info)
        save_json(self.scene_dir / "scene_quality.json", self.quality)
        save_json(self.scene_dir / "scene_source.json", source, int_keys_sorted=False)


@dataclass(frozen=True)
class Scene:
    """A scene read back. poses: im_id -> T_cam_object (4x4, m) of obj_id 1, only labelled
    frames; objects: every object's (obj_id, T_cam_object) per frame, in scene_gt order (k of
    the mask files)."""

    scene_dir: Path
    K: dict            # im_id -> (3, 3)
    poses: dict        # im_id -> (4, 4) [m] of obj_id 1
    info: dict         # im_id -> dict (scene_gt_info entry of obj_id 1) or absent
    quality: dict      # im_id -> dict
    source: dict
    objects: dict = field(default_factory=dict)   # im_id -> tuple((obj_id, (4, 4) [m]), ...)

    @property
    def obj_ids(self) -> list[int]:
        """The object ids labelled anywhere in the scene, sorted."""
        return sorted({o for objs in self.objects.values() for o, _ in objs})

    @property
    def im_ids(self) -> list[int]:
        return sorted(self.K)

    def rgb_path(self, im_id: int) -> Path:
        for ext in ("png", "jpg"):
            p = self.scene_dir / "rgb" / f"{im_id:06d}.{ext}"
            if p.exists():
                return p
        raise InputError("image missing", file=self.scene_dir / "rgb" / f"{im_id:06d}.png")

    def mask_path(self, im_id: int, visib: bool = False, k: int = 0) -> Path:
        """The mask of the k-th scene_gt entry of the frame (k = 0: obj_id 1 in one-object scenes)."""
        return self.scene_dir / ("mask_visib" if visib else "mask") / f"{im_id:06d}_{k:06d}.png"


def _frames(data, path: Path, kind: type) -> dict:
    """Check a per-frame BOP file: {im_id (digits): kind}; InputError naming file and key."""
    if not isinstance(data, dict):
        raise InputError("must be a JSON object {im_id: ...}", file=path)
    for i, v in data.items():
        if not isinstance(i, int):
            raise InputError("keys must be image ids (digits)", file=path, key=str(i))
        if not isinstance(v, kind):
            raise InputError(f"must be a JSON {'list' if kind is list else 'object'}", file=path, key=str(i))
    return data


def _floats(entry: dict, name: str, n: int, path: Path, im_id: int) -> np.ndarray:
    """entry[name] as n finite floats, else InputError naming file, image and key."""
    try:
        a = np.asarray(entry[name], float).reshape(-1)
    except KeyError:
        raise InputError("missing", file=path, key=f"{im_id}.{name}") from None
    except (TypeError, ValueError):
        a = None
    if a is None or a.size != n or not np.all(np.isfinite(a)):
        raise InputError(f"must be {n} finite numbers, got {entry[name]!r:.60}",
                         file=path, key=f"{im_id}.{name}")
    return a


def read_scene(scene_dir: Path) -> Scene:
    scene_dir = Path(scene_dir)
    if not (scene_dir / "scene_gt.json").exists():
        raise InputError("not a dataset scene (no scene_gt.json)", file=scene_dir)
    cam = load_json(scene_dir / "scene_camera.json")
    gt = load_json(scene_dir / "scene_gt.json")
    info_p = scene_dir / "scene_gt_info.json"
    info = load_json(info_p) if info_p.exists() else {}
    q_p = scene_dir / "scene_quality.json"
    quality = load_json(q_p) if q_p.exists() else {}
    s_p = scene_dir / "scene_source.json"
    source = load_json(s_p, keys_to_int=False) if s_p.exists() else {}
    K = {}
    for i, v in _frames(cam, scene_dir / "scene_camera.json", dict).items():
        K[i] = _floats(v, "cam_K", 9, scene_dir / "scene_camera.json", i).reshape(3, 3)
    poses, objects, first = {}, {}, {}
    gt_p = scene_dir / "scene_gt.json"
    for i, entries in _frames(gt, gt_p, list).items():
        objs = []
        for k, e in enumerate(entries):
            if not isinstance(e, dict):
                raise InputError("each entry must be a JSON object", file=gt_p, key=str(i))
            obj_id = e.get("obj_id")
            if isinstance(obj_id, bool) or not isinstance(obj_id, int) or obj_id < 1:
                raise InputError(f"obj_id must be a positive integer, got {obj_id!r}", file=gt_p,
                                 key=f"{i}[{k}].obj_id")
            T = np.eye(4)
            T[:3, :3] = _floats(e, "cam_R_m2c", 9, gt_p, i).reshape(3, 3)
            T[:3, 3] = _floats(e, "cam_t_m2c", 3, gt_p, i) / 1000.0
            objs.append((obj_id, T))
            if obj_id == OBJ_ID and i not in poses:
                poses[i], first[i] = T, k
        if objs:
            objects[i] = tuple(objs)
    inf = {i: v[first[i]] for i, v in _frames(info, info_p, list).items() if v and i in first and first[i] < len(v)}
    return Scene(scene_dir, K, poses, inf, quality, source, objects)


def write_camera_json(dataset: Path, K: np.ndarray, size: tuple[int, int]) -> Path:
    """DATASET/camera.json as bop_toolkit's ``get_camera_params`` reads it (fx, fy, cx, cy,
    width, height, depth_scale) from the output camera K (3, 3) [px] and size (width, height)."""
    K = np.asarray(K, float)
    data = {"cx": float(K[0, 2]), "cy": float(K[1, 2]), "depth_scale": 1.0, "fx": float(K[0, 0]),
            "fy": float(K[1, 1]), "height": int(size[1]), "width": int(size[0])}
    save_json(Path(dataset) / "camera.json", data)
    return Path(dataset) / "camera.json"


def install_scene(tmp: Path, final: Path):
    """Move a complete scene folder into place, replacing an older one without ever leaving it
    half-replaced: the old one is renamed away first, then the new one renamed in."""
    tmp, final = Path(tmp), Path(final)
    old = None
    if final.exists():
        old = final.with_name(f".old-{final.name}-{os.getpid()}")
        os.replace(final, old)
    os.replace(tmp, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def list_scenes(dataset: Path, split: str | None = None) -> list[Path]:
    """Scene folders of a dataset (all splits, or one)."""
    dataset = Path(dataset)
    if not dataset.is_dir():
        raise InputError("dataset folder not found", file=dataset)
    splits = [dataset / split] if split else [p for p in sorted(dataset.iterdir()) if p.is_dir()]
    out = []
    for sp in splits:
        if sp.is_dir():
            out += [p for p in sorted(sp.iterdir()) if p.is_dir() and (p / "scene_gt.json").exists()]
    return out
