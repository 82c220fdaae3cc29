"""Export a BOP dataset to the layouts other training code reads.

* ``linemod``: the DenseFusion "Linemod_preprocessed" layout EfficientPose's Linemod generator reads:
  ``data/<XX>/rgb/0000.png``, ``mask/0000.png`` (foreground exactly 255), ``gt.yml``, ``info.yml``,
  ``train.txt`` / ``test.txt`` (stems), ``models/obj_<XX>.ply`` + ``models/models_info.yml``; mm.
  The generator finds a mask by replacing "rgb" with "mask" in the whole image path, so an output
  path containing "rgb" anywhere else is refused (``allow_rgb_path`` only warns).
* ``pvnet``: clean-pvnet's custom layout: ``rgb/{i}.jpg``, ``mask/{i}.png``, ``pose/pose{i}.npy``
  (3x4 [R|t], metres), ASCII ``model.ply`` (metres), ``camera.txt`` (K), ``diameter.txt`` (m);
  frames 0..N-1 without gaps.
* ``coco``: COCO instance annotations (boxes, uncompressed RLE masks of mask_visib) referencing the
  dataset's images; ``file_name`` is relative to the dataset folder (``image_root`` in ``info``).

Only labelled frames are exported. A dataset of several objects: ``coco`` writes every object
(category_id = obj_id); ``linemod`` and ``pvnet`` hold one object, chosen by ``obj_id``. Train/test membership comes from BOP target lists
(``DATASET/train_targets.json`` / ``val_targets.json`` by default, see ``mocap-gt split``).
Output is built in a temporary sibling folder and renamed when complete.
"""
from __future__ import annotations

import errno
import os
import re
import shutil
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh
import yaml

from ..core.errors import InputError, ProcessingError
from ..io import bop
from ..io.fileio import pid_alive
from ..io.png import write_png
from .evaluate import load_model_mesh

FORMATS = ("linemod", "pvnet", "coco")


@dataclass(frozen=True)
class ExportFrame:
    """One labelled object in one frame. K (3, 3) [px]; T_cam_object (4, 4) [m]; part 'train' | 'test'."""

    split: str
    scene_id: int
    im_id: int
    rgb: Path
    mask: Path | None          # mask_visib if present, else mask; None = no mask
    K: np.ndarray
    T_cam_object: np.ndarray
    part: str
    obj_id: int = bop.OBJ_ID


def _read_target_keys(path: Path) -> set:
    lst = bop.load_json(path, keys_to_int=False)
    if not isinstance(lst, list):
        raise InputError("target list must be a JSON list", file=path)
    keys = set()
    for n, t in enumerate(lst):
        try:
            obj = t.get("obj_id")
            keys.add((t.get("split"), int(t["scene_id"]), int(t["im_id"]), None if obj is None else int(obj)))
        except (KeyError, TypeError, ValueError, AttributeError):
            raise InputError("entry needs scene_id and im_id", file=path, key=f"[{n}]") from None
    return keys


def _member(keys: set, sp: str, sid: int, im: int, obj: int) -> bool:
    """Whether a target list (split, scene_id, im_id, obj_id; split/obj_id None = any) holds
    this object in this frame."""
    return any((s, sid, im, o) in keys for s in (sp, None) for o in (obj, None))


def collect_frames(dataset: Path, split: str | None = None, train_targets: Path | None = None,
                   test_targets: Path | None = None, obj_id: int | None = None) -> list[ExportFrame]:
    """Labelled frames of the dataset, each marked train or test: one ExportFrame per labelled
    object of a frame (``obj_id``: that object only; None: every object), its mask the one of
    its scene_gt entry.

    Default target lists: DATASET/train_targets.json and val_targets.json when both exist (then only
    the listed frames are exported); otherwise every labelled frame is 'train'.
    """
    dataset = Path(dataset)
    if not dataset.is_dir():
        raise InputError("dataset folder not found", file=dataset)
    if train_targets is None and test_targets is None:
        a, b = dataset / "train_targets.json", dataset / "val_targets.json"
        if a.exists() and b.exists():
            train_targets, test_targets = a, b
    tr = _read_target_keys(train_targets) if train_targets else None
    te = _read_target_keys(test_targets) if test_targets else set()
    scenes = bop.list_scenes(dataset, split)
    if not scenes:
        raise InputError("no scenes found" + (f" in split folder '{split}'" if split else ""), file=dataset)

    out, seen = [], set()   # seen: (split, scene_id, im_id, obj_id) of every labelled object
    for sd in scenes:
        try:
            sid = int(sd.name)
        except ValueError:
            raise InputError("scene folder name is not a number", file=sd) from None
        sc = bop.read_scene(sd)
        for im in sorted(sc.objects):
            for k, (o, T) in enumerate(sc.objects[im]):
                seen.add((sd.parent.name, sid, im, o))
                if obj_id is not None and o != obj_id:
                    continue
                if _member(te, sd.parent.name, sid, im, o):
                    part = "test"
                elif tr is None or _member(tr, sd.parent.name, sid, im, o):
                    part = "train"
                else:
                    continue
                m = None
                for visib in (True, False):
                    p = sc.mask_path(im, visib, k)
                    if p.exists():
                        m = p
                        break
                out.append(ExportFrame(sd.parent.name, sid, im, sc.rgb_path(im), m, sc.K[im], T, part, o))
    if split is None:  # every listed target must be a labelled object of the dataset
        for path, keys in ((train_targets, tr or set()), (test_targets, te)):
            for sp, sid, im, o in sorted(keys, key=lambda k: (str(k[0]), k[1], k[2], k[3] or 0)):
                if not any(_member({(sp, sid, im, o)}, s[0], s[1], s[2], s[3]) for s in seen
                           if s[1] == sid and s[2] == im):
                    raise InputError(f"target scene {sid} image {im}" + (f" obj_id {o}" if o is not None else "")
                                     + f" is not a labelled frame of {dataset}", file=path)
    if not out:
        raise InputError("no labelled frames to export" + (f" of obj_id {obj_id}" if obj_id is not None else ""),
                         file=dataset)
    return out


def one_object(frames: list[ExportFrame], fmt: str) -> int:
    """The obj_id of frames that must hold one object (Linemod/PVNet); InputError naming the
    objects otherwise."""
    ids = sorted({f.obj_id for f in frames})
    if len(ids) > 1:
        raise InputError(f"the dataset labels objects {', '.join(map(str, ids))}; a {fmt} export holds "
                         "one: choose it with --obj-id", key="--obj-id")
    return ids[0]


def _load_mask(f: ExportFrame) -> np.ndarray:
    """(H, W) bool silhouette of a frame (any non-zero pixel = object)."""
    if f.mask is None:
        raise InputError("no mask for a labelled frame (masks come from `mocap-gt process` with a rig that "
                         "has an 'object' section, without --no-masks)",
                         file=f.rgb.parent.parent / "mask_visib", frame=f.im_id)
    m = cv2.imread(str(f.mask), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise InputError("cannot read mask", file=f.mask, frame=f.im_id)
    return m > 0


def _read_rgb(f: ExportFrame) -> np.ndarray:
    img = cv2.imread(str(f.rgb), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError("cannot read image", file=f.rgb, frame=f.im_id)
    return img


def _model_info(dataset: Path, obj_id: int = bop.OBJ_ID) -> tuple[np.ndarray, np.ndarray, dict, Path]:
    """(vertices (N, 3) [mm], faces (M, 3), models_info entry with extents [mm], PLY path)."""
    pts, faces, info = load_model_mesh(dataset, obj_id)
    info = dict(info)
    lo, hi = pts.min(0), pts.max(0)
    for k, v in zip(("min_x", "min_y", "min_z"), lo):
        info.setdefault(k, float(v))
    for k, v in zip(("size_x", "size_y", "size_z"), hi - lo):
        info.setdefault(k, float(v))
    return pts, faces, info, Path(dataset) / "models" / f"obj_{obj_id:06d}.ply"


_WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EFBIG, errno.EIO}


class _Staging:
    """Build output in a temporary sibling folder; rename over ``out`` only when complete.

    ``with _Staging(...) as st:`` fills ``st.dir``; leaving the block normally commits, an
    exception removes the temporary folder."""

    def __init__(self, out: Path, overwrite: bool, dataset: Path | None = None):
        self.out = Path(out)
        if dataset is not None:
            o, d = self.out.resolve(), Path(dataset).resolve()
            if o == d or o in d.parents or d in o.parents:
                # --overwrite would replace (part of) the input dataset
                raise InputError("output folder must be outside the input dataset "
                                 f"{dataset}", file=self.out, key="--out")
        if self.out.exists() and any(self.out.iterdir()) and not overwrite:
            raise InputError("output folder exists and is not empty (use --overwrite)", file=self.out)
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self._remove_leftovers()
        self.dir = Path(tempfile.mkdtemp(dir=self.out.parent,
                                         prefix=f".{self.out.name}.tmp-{os.getpid()}-"))
        os.chmod(self.dir, 0o755)  # mkdtemp creates 0700; the renamed output keeps the mode

    def _remove_leftovers(self):
        """Staging folders of an export that was killed (their pid is gone), and the
        ``.<out>.old`` of a commit that was cut short; only these exact name patterns."""
        pat = re.compile(r"^\." + re.escape(self.out.name) + r"\.tmp-(\d+)-[A-Za-z0-9_]+$")
        for p in self.out.parent.iterdir():
            m = pat.match(p.name)
            if m and p.is_dir() and not p.is_symlink() and int(m.group(1)) != os.getpid() \
                    and not pid_alive(int(m.group(1))):
                shutil.rmtree(p, ignore_errors=True)

    def commit(self):
        old = None
        if self.out.exists():
            old = self.out.with_name("." + self.out.name + ".old")
            if old.exists():
                shutil.rmtree(old)
            os.replace(self.out, old)
        os.replace(self.dir, self.out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)

    def abort(self):
        shutil.rmtree(self.dir, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            try:
                self.commit()
            except BaseException as e:
                self.abort()
                self._name_output(e)
                raise
        else:
            self.abort()
            self._name_output(exc)

    def _name_output(self, exc):
        """A write error (full disk, read-only) names the output folder, not the input file
        being copied."""
        if isinstance(exc, OSError) and exc.errno in _WRITE_ERRNOS:
            raise ProcessingError(f"cannot write the export ({exc.strerror}); nothing was written",
                                  file=self.out) from None


def _yaml_dump(path: Path, data):
    with open(path, "w") as f:
        yaml.safe_dump(data, f, default_flow_style=None, sort_keys=True, width=2147483647)


def _bbox_xywh_inclusive(mask: np.ndarray) -> list[int]:
    ys, xs = np.nonzero(mask)
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def check_linemod_path(out: Path, allow: bool = False):
    """EfficientPose replaces 'rgb' by 'mask' in the whole image path: refuse paths with 'rgb'."""
    for p in {str(Path(out)), str(Path(out).resolve())}:
        if "rgb" in p:
            msg = (f"output path contains 'rgb' ({p}): EfficientPose's Linemod generator replaces every "
                   "'rgb' in the image path by 'mask' and would not find the masks")
            if not allow:
                raise InputError(msg + " (choose another path or pass --allow-rgb-path)", file=out)
            warnings.warn(msg, stacklevel=2)


def export_linemod(frames: list[ExportFrame], dataset: Path, out: Path, obj_id: int | None = None,
                   overwrite: bool = False, allow_rgb_path: bool = False) -> dict:
    """Write the Linemod_preprocessed layout of the frames' one object (data/<obj_id:02d>; obj_id:
    the folder number, default the object's own id). Returns {'n_train', 'n_test', 'map': [...]}."""
    check_linemod_path(out, allow_rgb_path)
    src_id = one_object(frames, "linemod")
    obj_id = src_id if obj_id is None else obj_id
    if not 1 <= obj_id <= 99:
        raise InputError(f"object id must be 1..99 for the XX folder, got {obj_id}", key="--obj-id")
    _, _, info, ply = _model_info(dataset, src_id)
    with _Staging(out, overwrite, dataset) as st:
        d = st.dir / "data" / f"{obj_id:02d}"
        (d / "rgb").mkdir(parents=True)
        (d / "mask").mkdir()
        digits = max(4, len(str(len(frames) - 1)))
        gt, cam, parts, mapping = {}, {}, {"train": [], "test": []}, []
        for n, f in enumerate(frames):
            stem = f"{n:0{digits}d}"
            img = _read_rgb(f)
            m = _load_mask(f)
            if m.shape != img.shape[:2]:
                raise InputError(f"mask size {m.shape[::-1]} differs from the image {img.shape[1::-1]}",
                                 file=f.mask, frame=f.im_id)
            if not m.any():
                raise InputError("mask is empty for a labelled frame", file=f.mask, frame=f.im_id)
            if n == 0 and abs(img.shape[1] * 3 - img.shape[0] * 4) > 4:
                warnings.warn(f"images are {img.shape[1]}x{img.shape[0]}: EfficientPose's Linemod generator "
                              "assumes the 640/480 aspect ratio (image_aspect_ratio)", stacklevel=2)
            if f.rgb.suffix.lower() == ".png":
                shutil.copy2(f.rgb, d / "rgb" / f"{stem}.png")
            else:
                write_png(d / "rgb" / f"{stem}.png", img)
            write_png(d / "mask" / f"{stem}.png", m)
            T = f.T_cam_object
            gt[n] = [{"cam_R_m2c": [float(v) for v in T[:3, :3].reshape(-1)],
                      "cam_t_m2c": [float(v) * 1000.0 for v in T[:3, 3]],
                      "obj_bb": _bbox_xywh_inclusive(m), "obj_id": int(obj_id)}]
            cam[n] = {"cam_K": [float(v) for v in f.K.reshape(-1)], "depth_scale": 1.0}
            parts[f.part].append(stem)
            mapping.append({"index": n, "split": f.split, "scene_id": f.scene_id, "im_id": f.im_id, "part": f.part})
        _yaml_dump(d / "gt.yml", gt)
        _yaml_dump(d / "info.yml", cam)
        for part in ("train", "test"):
            (d / f"{part}.txt").write_text("".join(s + "\n" for s in parts[part]))
        (st.dir / "models").mkdir()
        shutil.copy2(ply, st.dir / "models" / f"obj_{obj_id:02d}.ply")
        keys = ("diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z")
        _yaml_dump(st.dir / "models" / "models_info.yml", {int(obj_id): {k: float(info[k]) for k in keys}})
        bop.save_json(st.dir / "export_map.json", {"format": "linemod", "frames": mapping}, int_keys_sorted=False)
    return {"n_train": len(parts["train"]), "n_test": len(parts["test"]), "map": mapping}


def export_pvnet(frames: list[ExportFrame], dataset: Path, out: Path, overwrite: bool = False,
                 jpg_quality: int = 95) -> dict:
    """Write clean-pvnet's custom layout (metres). All frames, numbered 0..N-1."""
    K0 = frames[0].K
    for f in frames:
        if not np.allclose(f.K, K0, rtol=0, atol=1e-9):
            raise InputError("PVNet's camera.txt holds one K but the frames' cam_K differ "
                             f"(scene {f.scene_id} image {f.im_id})", key="cam_K")
    pts, faces, info, _ = _model_info(dataset, one_object(frames, "pvnet"))
    with _Staging(out, overwrite, dataset) as st:
        for sub in ("rgb", "mask", "pose"):
            (st.dir / sub).mkdir()
        mapping = []
        for n, f in enumerate(frames):
            m = _load_mask(f)
            if f.rgb.suffix.lower() in (".jpg", ".jpeg"):
                shutil.copy2(f.rgb, st.dir / "rgb" / f"{n}.jpg")
            else:
                cv2.imwrite(str(st.dir / "rgb" / f"{n}.jpg"), _read_rgb(f), [cv2.IMWRITE_JPEG_QUALITY, jpg_quality])
            write_png(st.dir / "mask" / f"{n}.png", m)
            np.save(st.dir / "pose" / f"pose{n}.npy", np.asarray(f.T_cam_object[:3, :4], np.float64))
            mapping.append({"index": n, "split": f.split, "scene_id": f.scene_id, "im_id": f.im_id})
        mesh = trimesh.Trimesh(pts / 1000.0, faces, process=False)
        mesh.export(st.dir / "model.ply", encoding="ascii")
        np.savetxt(st.dir / "camera.txt", K0)
        (st.dir / "diameter.txt").write_text(f"{float(info['diameter']) / 1000.0:.9g}\n")
        bop.save_json(st.dir / "export_map.json", {"format": "pvnet", "frames": mapping}, int_keys_sorted=False)
    return {"n": len(frames), "map": mapping}


def rle_encode(mask: np.ndarray) -> dict:
    """Uncompressed COCO RLE of a (H, W) bool mask: run lengths over the column-major (Fortran)
    flattening, the first run counting zeros (0 when the first pixel is set). Written by hand so
    pycocotools stays optional; numpy run-length via the change points."""
    m = np.asarray(mask, bool)
    flat = m.reshape(-1, order="F").astype(np.int8)
    change = np.flatnonzero(np.diff(flat)) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    counts = np.diff(bounds).tolist()
    if flat.size and flat[0] == 1:
        counts = [0] + counts
    return {"counts": [int(c) for c in counts], "size": [int(m.shape[0]), int(m.shape[1])]}


def rle_decode(rle: dict) -> np.ndarray:
    """Inverse of rle_encode: (H, W) bool."""
    H, W = rle["size"]
    vals = np.zeros(len(rle["counts"]), bool)
    vals[1::2] = True
    flat = np.repeat(vals, rle["counts"])
    if flat.size != H * W:
        raise InputError(f"RLE counts sum to {flat.size}, expected {H * W}")
    return flat.reshape((H, W), order="F")


def export_coco(frames: list[ExportFrame], dataset: Path, out: Path, overwrite: bool = False,
                category: str = "object") -> dict:
    """Write COCO instance annotations: OUT/train.json (+ OUT/val.json when test frames exist).
    One image per frame, one annotation per labelled object (category_id = obj_id; with several
    objects the categories are named ``<category>_<obj_id>``)."""
    dataset = Path(dataset)
    obj_ids = sorted({f.obj_id for f in frames})
    categories = [{"id": int(o), "name": category if len(obj_ids) == 1 else f"{category}_{o}",
                   "supercategory": category} for o in obj_ids]
    with _Staging(out, overwrite, dataset) as st:
        root = os.path.relpath(dataset.resolve(), Path(out).resolve())
        result, skipped = {}, []
        for part, name in (("train", "train"), ("test", "val")):
            fs = [f for f in frames if f.part == part]
            if not fs and part == "test":
                continue
            images, anns, image_ids = [], [], {}
            for f in fs:
                m = _load_mask(f)
                H, W = m.shape
                key = (f.split, f.scene_id, f.im_id)
                if key not in image_ids:
                    image_ids[key] = len(images) + 1
                    images.append({"id": image_ids[key],
                                   "file_name": f.rgb.resolve().relative_to(dataset.resolve()).as_posix(),
                                   "width": int(W), "height": int(H), "scene_id": f.scene_id, "im_id": f.im_id})
                if not m.any():
                    skipped.append({"scene_id": f.scene_id, "im_id": f.im_id, "obj_id": f.obj_id})
                    continue
                anns.append({"id": len(anns) + 1, "image_id": image_ids[key], "category_id": int(f.obj_id),
                             "iscrowd": 0, "area": int(m.sum()), "bbox": _bbox_xywh_inclusive(m),
                             "segmentation": rle_encode(m)})
            doc = {"info": {"description": "mocap_gt export", "image_root": root},
                   "licenses": [], "categories": categories,
                   "images": images, "annotations": anns}
            bop.save_json(st.dir / f"{name}.json", doc, int_keys_sorted=False)
            result[name] = {"images": len(images), "annotations": len(anns)}
        result["skipped_empty_masks"] = skipped
    return result
