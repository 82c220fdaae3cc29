"""Blur the marker assembly (tag cube and its shaft) out of labelled frames.

For validation sets: a network must not be able to use the markers. Per frame the cube (a box of
edge ``rig.cube_edge`` joined with the extent of the tags) and the rig's shaft (box or cylinder,
when the rig has one) are projected with the frame's label T_cam_object; each convex part gives a
convex image polygon; their union, grown by ``margin_px``, is the region that is blurred (strong
Gaussian) or inpainted (cv2.inpaint). Every pixel outside the region keeps its decoded value.

Image formats: blurred frames are written as PNG (lossless), so outside the region the output
pixels equal the decoded input pixels exactly, also for JPG input (re-encoding a JPG would change
every pixel). Frames that need no change (marker out of view) are copied byte for byte.

Frames without a label cannot be blurred from their label. They are never passed through
silently: ``unlabelled="drop"`` (default) leaves them out of the output, ``"full"`` blurs the whole
frame, ``"copy"`` copies them unchanged; either way they are listed in the summary.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ..core.errors import InputError
from ..core.geometry import transform_points
from ..io import bop
from ..io.fileio import atomic_write
from ..io.video import VideoReader, VideoWriter
from ..tags.detect import pupil_detector

METHODS = ("gaussian", "inpaint")
UNLABELLED = ("drop", "full", "copy")
NEAR_M = 0.02          # points closer than this to the camera plane are clipped away [m]
CYLINDER_SIDES = 24    # polygon approximation of a cylinder's end circles (circumscribed)


def _check_method(method: str):
    if method not in METHODS:
        raise InputError(f"unknown blur method '{method}' (one of {', '.join(METHODS)})", key="--method")


def _box_corners(size) -> np.ndarray:
    """(8, 3) corners of an axis-aligned box of extents size (3,) [m] centred at the origin."""
    s = np.asarray(size, float).reshape(3) / 2.0
    return np.array([[x, y, z] for x in (-s[0], s[0]) for y in (-s[1], s[1]) for z in (-s[2], s[2])])


def marker_parts(rig) -> list[np.ndarray]:
    """Convex parts of the marker assembly as point sets (N_i, 3) [m] in the object frame.

    Cube: box of edge ``rig.cube_edge`` centred at the cube origin (when set), joined with every tag's
    corners. Shaft (``rig.shaft``): box of extents ``size`` centred at the shaft frame, or a cylinder
    of ``radius`` and ``length`` along the shaft z axis centred at the shaft frame, given in the
    cube or object frame (rig.py ShaftSpec).
    """
    T_object_cube = np.asarray(rig.T_object_cube, float)
    cube = [t.corners_cube() for t in rig.tags]
    if getattr(rig, "cube_edge", None):
        cube.append(_box_corners([rig.cube_edge] * 3))
    if not cube:
        raise InputError("rig has no tags and no cube_edge: nothing to blur", file=getattr(rig, "path", None))
    parts = [transform_points(T_object_cube, np.vstack(cube))]
    sh = getattr(rig, "shaft", None)
    if sh is not None:
        if sh.shape == "box":
            p = _box_corners(sh.size)
        elif sh.shape == "cylinder":
            # circumscribed polygon so the true circle lies inside the hull
            r = float(sh.radius) / np.cos(np.pi / CYLINDER_SIDES)
            a = np.arange(CYLINDER_SIDES) * 2 * np.pi / CYLINDER_SIDES
            ring = np.c_[r * np.cos(a), r * np.sin(a)]
            h = float(sh.length) / 2.0
            p = np.vstack([np.c_[ring, np.full(len(a), -h)], np.c_[ring, np.full(len(a), h)]])
        else:
            raise InputError(f"unknown shaft shape '{sh.shape}'", file=getattr(rig, "path", None), key="shaft.shape")
        p = transform_points(np.asarray(sh.T_frame_shaft, float), p)
        if sh.frame == "cube":
            p = transform_points(T_object_cube, p)
        elif sh.frame != "object":
            raise InputError(f"unknown shaft frame '{sh.frame}'", file=getattr(rig, "path", None), key="shaft.frame")
        parts.append(p)
    return parts


def _clip_near(p_cam: np.ndarray, near: float) -> np.ndarray:
    """Points of a convex body in front of the plane z = near.

    The body is the hull of p_cam (N, 3); the part in front is the hull of the points in front plus
    the crossings of every point pair with the plane (segments between hull points lie in the body,
    and the crossings include those of the hull edges), so the hull stays exact."""
    z = p_cam[:, 2]
    front = p_cam[z >= near]
    i, j = np.nonzero((z[:, None] >= near) & (z[None, :] < near))
    if len(i):
        a, b = p_cam[i], p_cam[j]
        s = (near - a[:, 2]) / (b[:, 2] - a[:, 2])
        front = np.vstack([front, a + s[:, None] * (b - a)])
    return front


def marker_region(rig, T_cam_object: np.ndarray, K: np.ndarray, image_size: tuple[int, int],
                  margin_px: int = 8, camera=None, parts=None) -> np.ndarray:
    """Image region covered by the marker assembly, grown by margin_px.

    T_cam_object (4, 4) [m]; K (3, 3) pinhole matrix [px] of the (rectified) image; image_size
    (width, height). ``camera``: a camera.Camera with distortion instead of K (then the parts are
    sampled densely and the hull of the projected samples is used). Returns (H, W) bool.
    """
    W, H = image_size
    region = np.zeros((H, W), np.uint8)
    big = np.array([[-2 * W, -2 * H], [3 * W, -2 * H], [3 * W, 3 * H], [-2 * W, 3 * H]], np.float32)
    for p_obj in (parts if parts is not None else marker_parts(rig)):
        p = _clip_near(transform_points(T_cam_object, p_obj), NEAR_M)
        if len(p) < 3:
            continue
        if camera is None:
            uv = p[:, :2] / p[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
            uv[:, 0] += K[0, 1] * p[:, 1] / p[:, 2]
        else:
            # distortion bends straight edges: sample segments between all point pairs
            s = np.linspace(0.0, 1.0, 9)
            i, j = np.triu_indices(len(p), 1)
            dense = (p[i, None, :] * (1 - s)[None, :, None] + p[j, None, :] * s[None, :, None]).reshape(-1, 3)
            uv, ok = camera.project(dense)
            uv = uv[ok]
            if len(uv) < 3:
                continue
        hull = cv2.convexHull(uv.astype(np.float32))
        # keep coordinates bounded before rasterising (exact: convex clip against a big rectangle)
        area, poly = cv2.intersectConvexConvex(hull.reshape(-1, 2), big)
        if poly is None or area <= 0:
            continue
        cv2.fillConvexPoly(region, np.round(poly.reshape(-1, 2)).astype(np.int32), 1)
    if margin_px > 0 and region.any():
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin_px + 1, 2 * margin_px + 1))
        region = cv2.dilate(region, k)
    return region.astype(bool)


def blur_region(img: np.ndarray, region: np.ndarray, method: str = "gaussian") -> np.ndarray:
    """Copy of img (H, W[, C]) uint8 with the region (H, W) bool blurred; pixels outside unchanged.

    gaussian: sigma = max(4, size/5) px where size is the region's larger bounding-box side, so the
    cells of any tag inside (at most size/8 wide) are smeared far below decodability; computed on a
    downscaled crop for speed. inpaint: cv2.inpaint (Telea) fills the region from its border.
    """
    _check_method(method)
    out = img.copy()
    if not region.any():
        return out
    ys, xs = np.nonzero(region)
    H, W = region.shape
    size = max(xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)
    sigma = max(4.0, size / 5.0)
    pad = int(np.ceil(3 * sigma)) if method == "gaussian" else 8
    x0, x1 = max(0, xs.min() - pad), min(W, xs.max() + pad + 1)
    y0, y1 = max(0, ys.min() - pad), min(H, ys.max() + pad + 1)
    crop = img[y0:y1, x0:x1]
    m = region[y0:y1, x0:x1]
    if method == "gaussian":
        f = max(1.0, sigma / 4.0)
        small = cv2.resize(crop, (max(1, round(crop.shape[1] / f)), max(1, round(crop.shape[0] / f))),
                           interpolation=cv2.INTER_AREA)
        small = cv2.GaussianBlur(small, (0, 0), sigma / f, borderType=cv2.BORDER_REFLECT)
        filled = cv2.resize(small, (crop.shape[1], crop.shape[0]), interpolation=cv2.INTER_LINEAR)
    else:
        filled = cv2.inpaint(crop, m.astype(np.uint8), 5, cv2.INPAINT_TELEA)
    out[y0:y1, x0:x1][m] = filled[m]
    return out


@dataclass(frozen=True)
class BlurSummary:
    """What a blur run did. Frame lists are im_ids."""

    scene: str
    out_dir: str
    method: str
    margin_px: int
    n_frames: int                   # frames considered
    blurred: tuple                  # labelled frames whose marker region was blurred
    out_of_view: tuple              # labelled frames with the marker outside the image (copied)
    unlabelled: tuple               # frames without a label
    unlabelled_policy: str
    still_detected: tuple = ()      # with verify: (im_id, (tag ids...)) of written frames where a rig tag decodes

    def to_dict(self) -> dict:
        return {"scene": self.scene, "out_dir": self.out_dir, "method": self.method, "margin_px": self.margin_px,
                "n_frames": self.n_frames, "n_blurred": len(self.blurred), "n_out_of_view": len(self.out_of_view),
                "n_unlabelled": len(self.unlabelled), "unlabelled_policy": self.unlabelled_policy,
                "blurred": list(self.blurred), "out_of_view": list(self.out_of_view),
                "unlabelled": list(self.unlabelled),
                "still_detected": [{"im_id": i, "tags": list(t)} for i, t in self.still_detected]}


def _write_png_atomic(path: Path, img: np.ndarray):
    ok, png = cv2.imencode(".png", img)
    if not ok:
        raise InputError("cannot write image", file=path)
    with atomic_write(path, "wb") as f:
        f.write(png.tobytes())


def _filter(d: dict, keep: set) -> dict:
    return {k: v for k, v in d.items() if k in keep}


class TagCheck:
    """Runs pupil-apriltags on output frames and returns the rig tags that still decode."""

    def __init__(self, rig):
        rigs = list(rig) if isinstance(rig, (list, tuple)) else [rig]
        self.ids = frozenset().union(*(r.ids for r in rigs))
        self.det = pupil_detector(families=" ".join(dict.fromkeys(r.tag_family for r in rigs)))

    def __call__(self, img: np.ndarray) -> tuple:
        g = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        return tuple(sorted({d.tag_id for d in self.det.detect(g) if d.tag_id in self.ids}))


def _scene_rigs(scene, rig) -> tuple[list, int]:
    """(rigs, number of objects the scene was labelled for: process --rig a --rig b records
    them). Several objects: a frame counts as labelled only when every object is (an unlabelled
    object's marker may be in view), its region the union of the objects' regions."""
    rigs = list(rig) if isinstance(rig, (list, tuple)) else [rig]
    objs = scene.source.get("objects") if isinstance(scene.source.get("objects"), list) else []
    n_obj = max([len(objs), 1] + scene.obj_ids)
    if n_obj > len(rigs):
        raise InputError(f"the scene was labelled for {n_obj} objects but {len(rigs)} rig(s) were given "
                         "(--rig once per object, in obj_id order)", file=scene.scene_dir, key="--rig")
    return rigs, n_obj


def _copy_labels(scene, work: Path, written: list):
    """The label files and masks of the written frames into the output scene folder ``work``."""
    keep = set(written)
    for name in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json", "scene_quality.json"):
        p = scene.scene_dir / name
        if p.exists():
            bop.save_json(work / name, _filter(bop.load_json(p), keep))
    sp = scene.scene_dir / "scene_source.json"
    if sp.exists():
        shutil.copy2(sp, work / sp.name)
    for sub in ("mask", "mask_visib"):
        for i in written:
            for k in range(max(1, len(scene.objects.get(i, ())))):
                m = scene.scene_dir / sub / f"{i:06d}_{k:06d}.png"
                if m.exists():
                    (work / sub).mkdir(exist_ok=True)
                    shutil.copy2(m, work / sub / m.name)


def blur_scene(scene_dir: Path, rig, out_scene_dir: Path | None, *, margin_px: int = 8,
               method: str = "gaussian", im_ids=None, unlabelled: str = "drop",
               progress: bool = False, verify: bool = False) -> BlurSummary:
    """Blur the marker in the frames of one dataset scene.

    out_scene_dir: the output scene folder (must not exist; built in a temporary sibling and renamed
    when complete), or None to blur in place (each image replaced atomically; with "drop" the
    unlabelled frames are then kept unchanged, as deleting input is never done). im_ids: the frames
    to process (default: all of scene_camera.json); the output scene holds only the written frames.
    verify: run the tag detector on every written labelled frame (also those left unchanged) and
    list frames where a rig tag still decodes (e.g. a wrong label put the region off the marker).
    rig: a Rig, or a list for a scene of several objects (rig k = obj_id k+1); a frame is then
    labelled only when every object of the scene is (else the ``unlabelled`` policy applies).
    """
    _check_method(method)
    if unlabelled not in UNLABELLED:
        raise InputError(f"unknown policy '{unlabelled}' (one of {', '.join(UNLABELLED)})", key="--unlabelled")
    if margin_px < 0:
        raise InputError(f"margin must be >= 0 px, got {margin_px}", key="--margin")
    scene = bop.read_scene(scene_dir)
    rigs, n_obj = _scene_rigs(scene, rig)
    ids = scene.im_ids if im_ids is None else sorted(int(i) for i in im_ids)
    missing = [i for i in ids if i not in scene.K]
    if missing:
        raise InputError(f"frames {missing[:5]} are not in the scene", file=scene.scene_dir / "scene_camera.json")
    paths = {i: scene.rgb_path(i) for i in ids}        # raises on a missing image before anything is written
    parts = [marker_parts(r) for r in rigs]
    in_place = out_scene_dir is None
    if not in_place:
        out_scene_dir = Path(out_scene_dir)
        if out_scene_dir.exists():
            raise InputError("output scene exists already (choose another --out)", file=out_scene_dir)
        out_scene_dir.parent.mkdir(parents=True, exist_ok=True)
        work = Path(tempfile.mkdtemp(dir=out_scene_dir.parent, prefix="." + out_scene_dir.name + ".tmp"))
        os.chmod(work, 0o755)  # mkdtemp creates 0700; the renamed scene folder keeps the mode
        (work / "rgb").mkdir()
    else:
        work = scene.scene_dir
    blurred, out_of_view, unl, written, still = [], [], [], [], []
    check = TagCheck(rig) if verify else None
    try:
        for i in tqdm(ids, desc=f"blur {scene.scene_dir.name}", disable=not progress, unit="frame"):
            src = paths[i]
            labels = dict(scene.objects.get(i, ()))
            T = labels if len(labels) == n_obj else None   # {obj_id: T_cam_object} of every object
            if T is None:
                unl.append(i)
                if unlabelled != "full":   # drop / copy: the frame is not blurred
                    if in_place or unlabelled == "copy":
                        written.append(i)  # in place, the input frame stays as it is
                    if unlabelled == "copy" and not in_place:
                        shutil.copy2(src, work / "rgb" / src.name)
                    continue
            written.append(i)
            img = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise InputError("cannot read image", file=src, frame=i)
            H, W = img.shape[:2]
            if T is None:
                region = np.ones((H, W), bool)
            else:
                region = np.zeros((H, W), bool)
                for o, T_o in T.items():
                    region |= marker_region(rigs[o - 1], T_o, scene.K[i], (W, H), margin_px, parts=parts[o - 1])
            if not region.any():
                out_of_view.append(i)
                if not in_place:
                    shutil.copy2(src, work / "rgb" / src.name)
                if check is not None and (ids_left := check(img)):
                    still.append((i, ids_left))
                continue
            if T is not None:
                blurred.append(i)
            out = blur_region(img, region, method)
            if check is not None and (ids_left := check(out)):
                still.append((i, ids_left))
            dst = work / "rgb" / f"{i:06d}.png"
            _write_png_atomic(dst, out)
            if in_place and src != dst:
                src.unlink()         # the lossless PNG replaces the JPG of the same frame
        if not in_place:
            _copy_labels(scene, work, written)
            os.replace(work, out_scene_dir)
    except BaseException:
        if not in_place:
            shutil.rmtree(work, ignore_errors=True)
        raise
    return BlurSummary(str(scene.scene_dir), str(scene.scene_dir if in_place else out_scene_dir), method,
                       margin_px, len(ids), tuple(blurred), tuple(out_of_view), tuple(unl), unlabelled,
                       tuple(still))


def copy_dataset_files(dataset: Path, out: Path):
    """Copy what is not per scene (models/, camera.json, other root JSON/TXT files) from a
    dataset to a blurred copy. Call after the scenes are written: target lists
    (``*_targets.json``, ``<name>.txt`` of ``split/scene/im_id`` lines) keep only the frames the
    copy holds; the manifest (the source's resume bookkeeping) is not copied."""
    dataset, out = Path(dataset), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if (dataset / "models").is_dir() and not (out / "models").exists():
        shutil.copytree(dataset / "models", out / "models")
    have = _frames_of(out)
    for p in sorted(dataset.iterdir()):
        if not p.is_file() or p.suffix not in (".json", ".txt") or p.name == "manifest.json":
            continue
        if (out / p.name).exists():
            continue
        if p.name.endswith("_targets.json"):
            targets = bop.load_json(p, keys_to_int=False)
            if isinstance(targets, list):
                bop.save_json(out / p.name, [t for t in targets if isinstance(t, dict) and _target_key(t) in have])
                continue
        if p.suffix == ".txt" and _is_frame_list(p):
            keep = [ln for ln in p.read_text().splitlines() if _line_key(ln) in have]
            with atomic_write(out / p.name) as f:
                f.write("".join(ln + "\n" for ln in keep))
            continue
        shutil.copy2(p, out / p.name)


def _frames_of(dataset: Path) -> set:
    """{(split, scene_id, im_id)} of every scene of a dataset (scene_camera.json keys)."""
    out = set()
    for sd in bop.list_scenes(dataset):
        cam = bop.load_json(sd / "scene_camera.json")
        if sd.name.isdigit() and isinstance(cam, dict):
            out |= {(sd.parent.name, int(sd.name), int(i)) for i in cam}
    return out


def _target_key(t: dict):
    try:
        return (str(t.get("split", "train")), int(t["scene_id"]), int(t["im_id"]))
    except (KeyError, TypeError, ValueError):
        return None


def _line_key(line: str):
    parts = line.strip().split("/")
    if len(parts) != 3 or not parts[1].isdigit() or not parts[2].isdigit():
        return None
    return (parts[0], int(parts[1]), int(parts[2]))


def _is_frame_list(p: Path) -> bool:
    try:
        lines = [ln for ln in p.read_text().splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError):
        return False
    return bool(lines) and all(_line_key(ln) is not None for ln in lines)


def write_dataset_report(path: Path, rig_path, method: str, margin_px: int, reports: list[dict]) -> dict:
    """Write (and return) the blur_report.json of a blurred dataset from its scenes' BlurSummary.to_dict()."""
    rep = {"rig": rig_path if isinstance(rig_path, list) else str(rig_path), "method": method, "margin_px": margin_px,
           "n_blurred": sum(r["n_blurred"] for r in reports),
           "n_unlabelled": sum(r["n_unlabelled"] for r in reports), "scenes": reports}
    bop.save_json(path, rep, int_keys_sorted=False)
    return rep


def blur_video(video: Path, poses: dict, camera, rig, out_video: Path, *, margin_px: int = 8,
               method: str = "gaussian", unlabelled: str = "full", progress: bool = False) -> BlurSummary:
    """Blur the marker in a raw video from per-frame labels.

    poses: frame index -> T_cam_object (4, 4) [m] or None (unlabelled); frames missing from poses are
    unlabelled too. camera: camera.Camera of the video (distortion handled; scaled to the video's
    resolution when it has the same aspect ratio). unlabelled: "full" (default: blur the whole frame)
    or "copy"; "drop" is refused since leaving frames out would shift the video's timing. The output
    is re-encoded H.264 (lossy: pixels outside the region are not byte-identical; use a dataset scene
    for that), written to a temporary file and renamed when complete.
    """
    _check_method(method)
    if unlabelled not in ("full", "copy"):
        raise InputError("for a video, unlabelled frames must be 'full' or 'copy' (dropping frames would "
                         "shift the timing)", key="--unlabelled")
    if margin_px < 0:
        raise InputError(f"margin must be >= 0 px, got {margin_px}", key="--margin")
    out_video = Path(out_video)
    if out_video.exists():
        raise InputError("output video exists already", file=out_video)
    parts = marker_parts(rig)
    reader = VideoReader(video)
    info = reader.info
    cam = camera.scaled((info.width, info.height))   # itself at its own resolution
    pinhole = cam.model == "pinhole"
    out_video.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_video.with_name("." + out_video.stem + ".tmp" + out_video.suffix)
    blurred, out_of_view, unl, n = [], [], [], 0
    try:
        with VideoWriter(tmp, info.fps, (info.width, info.height)) as w:
            for fr in tqdm(reader.frames(gray=False), desc=f"blur {Path(video).name}", disable=not progress,
                           total=info.n_frames or None, unit="frame"):
                n += 1
                T = poses.get(fr.index)
                img = fr.image
                if T is None:
                    unl.append(fr.index)
                    region = np.ones(img.shape[:2], bool) if unlabelled == "full" else np.zeros(img.shape[:2], bool)
                else:
                    region = marker_region(rig, T, cam.K, (info.width, info.height), margin_px,
                                           camera=None if pinhole else cam, parts=parts)
                    (blurred if region.any() else out_of_view).append(fr.index)
                w.write(blur_region(img, region, method) if region.any() else img)
        if reader.damage:
            raise InputError(f"video damaged: {reader.damage}", file=video)
        os.replace(tmp, out_video)
    except BaseException:
        if tmp.exists():
            tmp.unlink()
        raise
    finally:
        reader.close()
    return BlurSummary(str(video), str(out_video), method, margin_px, n, tuple(blurred), tuple(out_of_view),
                       tuple(unl), unlabelled)
