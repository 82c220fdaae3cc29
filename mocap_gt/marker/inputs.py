"""Inputs of ``process``: the videos of a folder, the camera at a video's resolution, the hash of
everything that determines a scene."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

from ..core.errors import InputError
from ..io.fileio import check_regular_file, load_yaml
from ..io.video import VIDEO_EXTS, is_video, sha256_file
from ..tags.detect import DetectorConfig
from .fusion import TrackerConfig
from .options import ProcessOptions
from .smooth import SmootherConfig


def list_videos(input_path: Path) -> list[Path]:
    """One video, or the videos of a folder sorted by name. InputError when there are none."""
    p = Path(input_path)
    if not p.exists():
        raise InputError("input not found", file=p)
    if p.is_dir():
        vids = sorted(q for q in p.iterdir() if q.is_file() and is_video(q))
        if not vids:
            raise InputError(f"no videos ({', '.join(sorted(VIDEO_EXTS))}) in folder", file=p)
        return vids
    if not is_video(p):
        raise InputError(f"not a video file (expected {', '.join(sorted(VIDEO_EXTS))})", file=p)
    check_regular_file(p, "video")   # a FIFO named f.mp4 would block the decoder forever
    return [p]



def camera_for_video(camera, video_size: tuple[int, int], video: Path):
    """The camera at the video's resolution (scaled when calibrated at another resolution of the
    same aspect ratio; ``Camera.scaled`` returns the camera itself at its own resolution);
    InputError naming the video otherwise."""
    try:
        return camera.scaled(tuple(video_size))
    except InputError as e:
        raise InputError(e.message, file=video) from None


def rig_paths(rig) -> list[Path]:
    """The rig files of a run: one path, a list of paths (``--rig a.yaml --rig b.yaml``), or a
    folder of rig YAML files (sorted by name); obj_id k+1 is rig k. InputError for a folder
    without rigs or a path given twice."""
    items = [rig] if isinstance(rig, (str, Path)) else list(rig)
    out: list[Path] = []
    for item in items:
        q = Path(item)
        if q.is_dir():
            found = sorted(f for f in q.iterdir() if f.suffix in (".yaml", ".yml") and f.is_file())
            if not found:
                raise InputError("no rig files (*.yaml) in folder", file=q)
            for f in found:   # e.g. `synth robots` writes camchain.yaml beside rig_1.yaml, rig_2.yaml
                data = load_yaml(f, "rig file")
                if isinstance(data, dict) and "cam0" in data:
                    raise InputError("a Kalibr camchain (cam0), not a rig: every *.yaml of a rig folder is "
                                     "read as a rig; move it out or give the rigs as --rig FILE --rig FILE",
                                     file=f)
            out += found
        else:
            out.append(q)
    seen = set()
    for q in out:
        if q.resolve() in seen:
            raise InputError("rig file given twice", file=q)
        seen.add(q.resolve())
    return out


def check_disjoint_tags(rigs: list, paths: list[Path]) -> None:
    """InputError when two rigs share a tag id (a detection could not be told apart)."""
    owner: dict[int, Path] = {}
    for rig, path in zip(rigs, paths):
        for i in sorted(rig.ids):
            if i in owner:
                raise InputError(f"tag id {i} is also on the rig {owner[i]}: the rigs of one run "
                                 "need distinct tag ids", file=path)
            owner[i] = path


def input_hash(video_sha256: str, camera_path: Path, rig_path, options: ProcessOptions,
               model_files=()) -> str:
    """sha256 over everything that determines a scene's content: the video, camera and rig
    files (``rig_path``: one rig file or the list of rig files of several objects), the options
    and ``model_files`` (the URDF and every mesh of the objects: an edited mesh changes the
    masks)."""
    h = hashlib.sha256()
    h.update(b"mocap-gt process v1\n")
    h.update(video_sha256.encode() + b"\n")
    h.update(sha256_file(Path(camera_path)).encode() + b"\n")
    for rp in ([rig_path] if isinstance(rig_path, (str, Path)) else list(rig_path)):
        h.update(sha256_file(Path(rp)).encode() + b"\n")
    for p in model_files:   # none without masks: hashes of such runs are unchanged
        h.update(b"model " + sha256_file(Path(p)).encode() + b"\n")
    d = options.to_dict()
    # options added later are hashed only when set, so manifests of earlier runs stay valid;
    # the joint-states CSV by its content (a different CSV at the same path reprocesses)
    if d.pop("mask_method") != "raster":
        d["mask_method"] = options.mask_method
    if d.pop("joint_states") is not None:
        d["joint_states_sha256"] = sha256_file(Path(options.joint_states))
    if d.pop("allow_stabilised"):
        d["allow_stabilised"] = True
    for name, default in (("detector", DetectorConfig()), ("tracker", TrackerConfig()),
                          ("smoother", SmootherConfig())):
        if getattr(options, name) != default:
            d[name] = d.pop(name)   # stage configs hashed only when changed
        else:
            d.pop(name)
    h.update(json.dumps(d, sort_keys=True).encode())
    return h.hexdigest()
