"""Label a robot-arm session: object pose in every image from the robot poses and the hand-eye.

With the camera fixed (T_cam_base from the hand-eye) and the object fixed on the end-effector,
one known object pose in the first frame gives the object in the end-effector once::

    T_ee_obj = inv(T_cam_base @ T_base_ee_0) @ T_cam_obj_0

and then every frame i: ``T_cam_obj_i = T_cam_base @ T_base_ee_i @ T_ee_obj``.

An error of the first pose is a constant rigid offset of the object in its own frame for all
frames (T_cam_obj_i' = T_cam_obj_i @ inv(T_cam_obj_0) @ T_cam_obj_0'), so it never averages out.

First-pose YAML (from any annotation tool)::

    im_id: 0                         # optional, default: the first row of the pose log
    T_cam_obj: [16 floats]           # row-major 4x4, translation [m]
    # or BOP style: cam_R_m2c: [9 floats], cam_t_m2c: [3 floats] [mm]

The scene is written with :class:`mocap_gt.io.bop.SceneWriter` (same layout as the marker labeller:
rgb/, mask/, mask_visib/, scene_camera/gt/gt_info/quality/source JSON, models/) into a temporary
folder and moved into place when complete.
"""
from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from ..core.camera import Rectifier, output_camera
from ..core.errors import ConfigError, InputError, ProcessingError
from ..core.geometry import invert, make_T, transform_points
from ..core.pnp import joint_pnp, planar_pnp
from ..io.bop import SceneWriter, install_scene, mask_info, write_camera_json
from ..io.video import read_image
from ..robot.mask import MaskRenderer
from ..robot.model import write_bop_models
from ..tags.detect import TagDetector
from .handeye import TargetObservation, reproj_residuals
from .robot import read_yaml


def object_in_ee(T_cam_base: np.ndarray, T_base_ee_0: np.ndarray, T_cam_obj_0: np.ndarray) -> np.ndarray:
    """T_ee_obj (4, 4) [m] from the hand-eye, the first robot pose and the first object pose."""
    return invert(T_cam_base @ T_base_ee_0) @ T_cam_obj_0


def label_poses(T_cam_base: np.ndarray, T_base_ee: np.ndarray, T_ee_obj: np.ndarray) -> np.ndarray:
    """T_cam_obj (N, 4, 4) [m] for robot poses T_base_ee (N, 4, 4)."""
    return T_cam_base @ np.asarray(T_base_ee, float).reshape(-1, 4, 4) @ T_ee_obj


def read_first_pose(path: str | Path) -> tuple[int | None, np.ndarray]:
    """(im_id or None, T_cam_obj (4, 4) [m]) from a first-pose YAML (see the module docstring)."""
    path = Path(path)
    if not path.exists():
        raise InputError("first-pose YAML not found", file=path)
    d = read_yaml(path)
    if not isinstance(d, dict):
        raise ConfigError("expected a mapping", file=path)
    try:
        if "T_cam_obj" in d:
            key = "T_cam_obj"
            T = np.asarray(d["T_cam_obj"], float).reshape(4, 4)
        elif "cam_R_m2c" in d and "cam_t_m2c" in d:
            key = "cam_R_m2c"
            R = np.asarray(d["cam_R_m2c"], float).reshape(3, 3)
            key = "cam_t_m2c"
            T = make_T(R, np.asarray(d["cam_t_m2c"], float).reshape(3) / 1000.0)
        else:
            raise ConfigError("needs T_cam_obj (16 floats, m) or cam_R_m2c + cam_t_m2c (mm)", file=path)
    except (TypeError, ValueError):
        raise ConfigError("wrong number or type of values", file=path, key=key) from None
    if not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5) or not np.allclose(T[3], [0, 0, 0, 1]) \
            or np.linalg.det(T[:3, :3]) < 0:
        raise ConfigError("not a rigid transform (rotation must be orthonormal, det +1)", file=path, key=key)
    im_id = d.get("im_id")
    if im_id is not None and not isinstance(im_id, int):
        raise ConfigError("must be an integer", file=path, key="im_id")
    return im_id, T


def write_first_pose(path: str | Path, T_cam_obj: np.ndarray, im_id: int | None = None):
    """Write a first-pose YAML (T_cam_obj row-major [m])."""
    d = {} if im_id is None else {"im_id": int(im_id)}
    d["T_cam_obj"] = [float(v) for v in np.asarray(T_cam_obj).reshape(-1)]
    Path(path).write_text(yaml.safe_dump(d, default_flow_style=None, width=10000))


def _tag_corners(image, rig, detector):
    """(obj (N, 3) [m, object frame], norm (N, 2), ids) of the rig's tags found in one image."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    dets = detector.detect(gray)
    T_oc = np.asarray(rig.T_object_cube, float)
    obj, norm, ids = [], [], []
    for d in dets:
        c = rig.tag(d.tag_id).corners_cube()
        obj.append(transform_points(T_oc, c))
        norm.append(d.corners_norm)
        ids.append(d.tag_id)
    if not ids:
        return None
    return np.concatenate(obj), np.concatenate(norm), ids


def first_pose_from_tags(frames, camera, rig, T_cam_base: np.ndarray):
    """T_cam_obj_0 (4, 4) [m] of the first frame from AprilTags fixed on the object.

    frames: list of (image, T_base_ee (4, 4) [m]); frames[0] is the first-pose frame. The rig
    YAML gives the tags in the cube frame and its mount T_object_cube places them on the object.
    A small tag seen nearly frontally has two plausible poses (IPPE ambiguity); because the
    object is rigid on the end-effector, both candidates are checked against the tag corners of
    the other given frames (e.g. a dozen spread over the session) and the winner is refined there
    by least squares on all corners (T_ee_obj, 6 parameters; hand-eye held fixed).
    Returns (T_cam_obj_0, quality dict).
    """
    det = TagDetector(camera, rig, roi=False)
    first = _tag_corners(frames[0][0], rig, det)
    if first is None:
        raise ProcessingError("--first-from-tags: no tag of the rig found in the first image")
    obj0, norm0, ids0 = first
    if len(ids0) == 1:
        # the tag's own plane: IPPE needs z = 0, so solve in tag coordinates and map back
        t = rig.tag(ids0[0])
        T_obj_tag = np.asarray(rig.T_object_cube, float) @ t.T_cube_tag
        loc = t.corners_tag()
        cands = [T @ invert(T_obj_tag) for T, _ in planar_pnp(loc, norm0)]
    else:
        cands = [joint_pnp(obj0, norm0)[0]]
    if not cands:
        raise ProcessingError("--first-from-tags: no pose from the tags of the first image")
    B0 = frames[0][1]
    data = [(B0, obj0, norm0)]
    for img, B in frames[1:]:
        r = _tag_corners(img, rig, det)
        if r is not None:
            data.append((B, r[0], r[1]))
    Bs = [B for B, _, _ in data]
    obs = [TargetObservation(obj, norm) for _, obj, norm in data]

    def resid(T_ee_obj):  # normalised-coordinate corner residuals over all frames
        return np.concatenate(reproj_residuals(T_cam_base, T_ee_obj, Bs, obs, 1.0))
    scored = sorted(((float(np.sum(resid(object_in_ee(T_cam_base, B0, c)) ** 2)), c) for c in cands),
                    key=lambda x: x[0])
    if len(scored) > 1 and scored[1][0] < 4.0 * scored[0][0]:
        raise ProcessingError("--first-from-tags: the tag pose is ambiguous (two poses fit the first frame "
                              f"and {len(data) - 1} other frames about equally well): use more tags, or a "
                              "first pose YAML")
    Y0 = object_in_ee(T_cam_base, B0, scored[0][1])

    def perturbed(x):  # Y0 turned by rotvec x[:3] and moved by x[3:] [m]
        return make_T(Rotation.from_rotvec(x[:3]).as_matrix() @ Y0[:3, :3], Y0[:3, 3] + x[3:])
    sol = least_squares(lambda x: resid(perturbed(x)), np.zeros(6), method="lm", x_scale="jac")
    Y = perturbed(sol.x)
    f = float(camera.K[0, 0])
    rms = float(np.sqrt(np.mean(sol.fun.reshape(-1, 2) ** 2) * 2)) * f
    if rms > 3.0:
        raise ProcessingError(f"--first-from-tags: tag corners disagree with the robot poses "
                              f"(RMS {rms:.2f} px over {len(data)} frames): check the hand-eye and the rig")
    q = {"tags_first_frame": [int(i) for i in ids0], "frames_used": len(data), "candidates": len(cands),
         "reproj_rms_px": rms}
    if len(scored) > 1:
        q["candidate_rss_ratio"] = float(scored[1][0] / max(scored[0][0], 1e-300))
    return T_cam_base @ B0 @ Y, q


@dataclass(frozen=True)
class LabelResult:
    scene_dir: Path
    n_frames: int
    n_labelled: int
    T_ee_obj: np.ndarray
    first_im_id: int
    missing_images: tuple[int, ...]


def image_path(images_dir: Path, name: str, im_id: int) -> Path:
    """The image file of a pose-log row: its ``name`` in images_dir, else ``<im_id:06d>.<png|jpg|jpeg>``."""
    if name:
        return images_dir / name
    for ext in ("png", "jpg", "jpeg"):
        p = images_dir / f"{im_id:06d}.{ext}"
        if p.exists():
            return p
    return images_dir / f"{im_id:06d}.png"


def label_session(images_dir: str | Path, pose_log, T_cam_base: np.ndarray, model, camera,
                  dataset: str | Path, *, T_cam_obj_0: np.ndarray | None = None, first_im_id: int | None = None,
                  first_from_tags=None, split: str = "train", scene_id: int = 0, image_ext: str = "png",
                  source_meta: dict | None = None, progress: bool = True) -> LabelResult:
    """Label every image of an arm session and write one BOP scene DATASET/<split>/<scene_id:06d>.

    images_dir: folder of the images named by the pose log's ``image`` column (or <im_id:06d>.png);
    pose_log: :class:`mocap_gt.arm.robot.PoseLog` (T_base_ee [m]); T_cam_base (4, 4) [m];
    model: ObjectModel [m]; camera: the camchain's Camera (images with distortion are rectified
    into a pinhole output camera of the same size); T_cam_obj_0: object in the camera at
    ``first_im_id`` (default the first logged frame), or ``first_from_tags``: a Rig with tags on
    the object.
    """
    images_dir = Path(images_dir)
    dataset = Path(dataset)
    ids = list(pose_log.im_ids)
    first = ids[0] if first_im_id is None else int(first_im_id)
    if first not in ids:
        raise InputError(f"first-pose frame {first} is not in the pose log", key="im_id")
    k0 = ids.index(first)
    # ds/eucm always need rectification; pinhole-radtan/equi only with non-zero coefficients
    distorted = camera.model != "pinhole" and (camera.model in ("ds", "eucm")
                                               or any(abs(v) > 0 for v in camera.distortion))
    out_cam = output_camera(camera, camera.resolution, "fit") if distorted else camera
    rect = Rectifier(camera, out_cam) if distorted else None
    size = tuple(int(v) for v in out_cam.resolution)
    missing = [i for i, n in zip(ids, pose_log.images) if not image_path(images_dir, n, i).exists()]
    missing_set = set(missing)
    if ids[k0] in missing:
        raise InputError("image of the first-pose frame is missing", file=image_path(images_dir, pose_log.images[k0], first))
    first_quality = {}
    if T_cam_obj_0 is None:
        if first_from_tags is None:
            raise InputError("give the first object pose (YAML) or --first-from-tags")
        rest = [k for k in range(len(ids)) if k != k0 and ids[k] not in missing_set]
        # the first frame plus up to 12 others spread over the session (see first_pose_from_tags)
        rest = [rest[int(j)] for j in np.unique(np.linspace(0, len(rest) - 1, 12).round())] if rest else []
        order = [k0] + rest
        frames = [(read_image(image_path(images_dir, pose_log.images[k], ids[k])), pose_log.T_base_ee[k])
                  for k in order]
        T_cam_obj_0, first_quality = first_pose_from_tags(frames, camera, first_from_tags, T_cam_base)
    T_ee_obj = object_in_ee(T_cam_base, pose_log.T_base_ee[k0], T_cam_obj_0)
    poses = label_poses(T_cam_base, pose_log.T_base_ee, T_ee_obj)
    renderer = MaskRenderer(model, out_cam.K, size)
    final = dataset / split / f"{int(scene_id):06d}"
    tmp = dataset / split / f".tmp-{int(scene_id):06d}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        writer = SceneWriter(tmp, out_cam.K, image_ext=image_ext)
        n_lab = 0
        for k, (im_id, name) in enumerate(tqdm(list(zip(ids, pose_log.images)), desc="label", unit="frame",
                                             disable=not progress)):
            if im_id in missing_set:
                continue
            p = image_path(images_dir, name, im_id)
            img = read_image(p, gray=False)
            if img.shape[1] != camera.resolution[0] or img.shape[0] != camera.resolution[1]:
                raise InputError(f"image is {img.shape[1]}x{img.shape[0]}, camera is "
                                 f"{camera.resolution[0]}x{camera.resolution[1]}", file=p)
            if rect is not None:
                img = rect.rectify(img)
            T = poses[k]
            q = {"source": "arm", "robot_T_base_ee": [float(v) for v in pose_log.T_base_ee[k].reshape(-1)]}
            if T[2, 3] <= 0:
                writer.add(im_id, img, None, {**q, "gate": "object behind the camera"})
                continue
            full, off = renderer.render(T)
            vis = renderer.render_visible(T)
            info = mask_info(full, size, off, vis)
            if info["px_count_visib"] == 0:
                writer.add(im_id, img, None, {**q, "gate": "object not in the image"})
                continue
            writer.add(im_id, img, T, {**q, "gate": "ok"}, mask=vis, info=info)
            n_lab += 1
        source = {"path": str(images_dir.resolve()), "kind": "arm", "first_im_id": first,
                  "first_pose": "tags" if first_quality else "given", "first_quality": first_quality,
                  "T_cam_base": [float(v) for v in np.asarray(T_cam_base).reshape(-1)],
                  "T_ee_obj": [float(v) for v in T_ee_obj.reshape(-1)],
                  "resolution": list(size), "missing_images": missing,
                  "output_camera": {"K": [float(v) for v in np.asarray(out_cam.K).reshape(-1)],
                                    "resolution": list(size)},
                  "camera": {"model": camera.model, "intrinsics": list(camera.intrinsics),
                             "distortion": list(camera.distortion), "resolution": list(camera.resolution)}}
        if source_meta:
            source.update(source_meta)
        writer.finish(source)
        install_scene(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    write_bop_models(dataset, model)
    write_camera_json(dataset, out_cam.K, size)   # bop_toolkit's get_camera_params
    return LabelResult(final, len(ids) - len(missing), n_lab, T_ee_obj, first, tuple(missing))
