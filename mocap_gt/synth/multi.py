"""Synthetic recordings of several robots in one video: each carries its own tag cube (distinct
tag ids), they walk loops before a camera on a tripod and pass in front of each other.

Output folder: ``video.mp4``, ``camchain.yaml``, ``rig_1.yaml``, ``rig_2.yaml``, ... (obj_id k
is ``rig_<k>.yaml``), ``gt.json``::

    {"camera": "camchain.yaml", "fps": 30.0, "resolution": [w, h],
     "objects": [{"obj_id": 1, "rig": "rig_1.yaml"}, ...],
     "frames": [{"index": 0, "time_s": 0.0,
                 "objects": [{"obj_id": 1, "T_cam_object": [16], "T_cam_cube": [16],
                              "visible_tags": {"<id>": pixel_size_px}}, ...]}]}

Poses as in :mod:`mocap_gt.synth.rig` (row-major 4x4 [m], global shutter, at the frame time).
Robots walk the loop of :func:`~mocap_gt.synth.trajectory.walking_robot`: robot 1 reaches its
near end and robot 2 its far end in the middle of the recording, so that they line up with the
camera (low and level, at the bases' height): the near robot's body hides the far one's. With
``solo`` = k the same recording is rendered with robot k alone (its twin for accuracy ratios).
"""
from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ..core.geometry import invert, make_T, transform_points
from ..io.bop import save_json
from ..io.kalibr import write_camchain
from ..marker.rig import Rig, RigTag, load_rig, save_rig
from .calibration import _check_frames_fps, _output_paths, _resolve_camera, _tmp
from .envelope import CodecConfig, ExposureSchedule, encode_recording
from .frames import FrameSynth, SensorConfig
from .rig import VISIBLE_FRACTION, _quad_area, _scene_items, default_rig_path
from .trajectory import WalkSettings, tripod_camera, walking_robot


def renumbered_rig(rig: Rig, offset: int) -> Rig:
    """The rig with every tag id increased by ``offset`` (a second cube printed with other tags)."""
    tags = tuple(RigTag(t.id + offset, t.size, t.T_cube_tag) for t in rig.tags)
    if max(t.id for t in tags) > 586:
        raise InputError(f"tag id offset {offset} leaves the tag36h11 family (ids 0-586)")
    return replace(rig, tags=tags)




def render_multi_robot_recording(out, *, rig: str | Path | Rig | None = None, robots: int = 2,
                                 id_offset: int = 10, resolution=(1280, 720), frames: int = 90,
                                 fps: float = 30.0, distance=(1.2, 3.5), seed: int = 0,
                                 sensor: SensorConfig | None = None, codec: CodecConfig | None = None,
                                 solo: int | None = None, align_s: float = 1.5,
                                 progress: bool | None = None) -> Path:
    """Render ``robots`` copies of ``rig`` (default: the toybot cube), robot k's tag ids
    increased by (k-1) * id_offset, walking before a tripod camera (GoPro-like lens at
    ``resolution``), into folder ``out``; distance: the loop's near and far ends [m]. solo:
    render robot ``solo`` (1-based) alone (same trajectory, camera, noise seed); align_s [s]:
    when the robots line up with the camera. Returns the gt.json path."""
    _check_frames_fps(frames, fps)
    if not 1 <= int(robots) <= 4:
        raise InputError(f"robots must be 1..4, got {robots}")
    base = load_rig(rig or default_rig_path()) if not isinstance(rig, Rig) else rig
    ids = sorted(t.id for t in base.tags)
    if int(robots) > 1 and int(id_offset) <= ids[-1] - ids[0]:
        # cubes sharing a tag id cannot be told apart (process refuses such rigs)
        raise InputError(f"tag id offset {id_offset} makes the cubes share tag ids (the rig's ids span "
                         f"{ids[0]}-{ids[-1]}): use an offset of at least {ids[-1] - ids[0] + 1}", key="--id-offset")
    rigs = [renumbered_rig(base, k * int(id_offset)) for k in range(int(robots))]
    cam = _resolve_camera("pinhole-radtan", resolution, None)
    sen = sensor or SensorConfig()
    codec = codec or CodecConfig()
    exposures = ExposureSchedule("fixed", sen.exposure_s).per_frame(frames, fps, seed)
    d0, d1 = (float(v) for v in distance)
    # per robot (faces, tags, meshes, ground height), as a single-robot recording has them
    items = [_scene_items(r, r.tags, True) for r in rigs]
    ground_z = max(it[3] for it in items)
    settings = WalkSettings(distance=(d0, d1), width=0.5)
    walk = walking_robot(settings, 1.0, ground_z, seed)
    # robot k reaches the near (k even) or far (k odd) end of the loop in the middle of the
    # recording, the others along the same loop: they line up with the camera there
    lap, mid = settings.lap_s, float(align_s)
    # the far robots walk 0.6 m to the side: the near one passes in front of them
    paths = [(lambda t, dt=(k % 2) * lap / 2 + (k // 2) * lap / 8 - mid, k=k:
              make_T(np.eye(3), [0.0, -0.6 * (k % 2), 0.0]) @ walk(t + dt)) for k in range(len(rigs))]
    # the camera low, at the bases' height, aimed level: the near robot's body hides the far
    # one's while the far cube, higher in the image, stays in view
    T_wc = tripod_camera((d0, d1), ground_z, ground_z)
    if solo is not None and not 1 <= int(solo) <= len(rigs):
        raise InputError(f"solo must name one of the {len(rigs)} robots (1..{len(rigs)}), got {solo}")
    shown = [int(solo) - 1] if solo is not None else list(range(len(rigs)))

    def scene(t):
        patches, meshes = [], []
        for k in shown:
            faces, tags, mesh_list, _ = items[k]
            T_co = invert(T_wc) @ paths[k](t)
            T_cc = T_co @ rigs[k].T_object_cube
            patches += [(p, T_cc @ T) for p, T in tags] + [(p, T_cc @ T) for p, T in faces]
            meshes += [(m, T_co) for m in mesh_list]
        return T_wc, patches, meshes

    def record(i, t, stats):
        objs = []
        for k in shown:
            T_co = invert(T_wc) @ paths[k](t)
            T_cc = T_co @ rigs[k].T_object_cube
            visible = {}
            for tag in rigs[k].tags:
                st = stats.get(f"tag{tag.id}")
                if st is None or not st.front_facing or st.pixels_total == 0:
                    continue
                if st.pixels_drawn < VISIBLE_FRACTION * st.pixels_total:
                    continue
                uv, ok = cam.project(transform_points(T_cc, tag.corners_cube()))
                if ok.all() and cam.in_image(uv).all():
                    visible[str(tag.id)] = round(float(np.sqrt(_quad_area(uv))), 3)
            objs.append({"obj_id": k + 1, "T_cam_object": [float(v) for v in T_co.ravel()],
                         "T_cam_cube": [float(v) for v in T_cc.ravel()], "visible_tags": visible})
        return {"index": i, "time_s": t, "objects": objs}

    out = Path(out)
    names = {"video": "video.mp4", "camchain": "camchain.yaml", "gt": "gt.json"}
    names.update({f"rig{k + 1}": f"rig_{k + 1}.yaml" for k in range(len(rigs))})
    files = _output_paths(out, names)
    tmp_video = _tmp(files["video"])
    records, _ = encode_recording(tmp_video, frames, fps, cam, FrameSynth(cam, seed, sen), scene, record,
                                  exposures, codec, desc="synth robots", progress=progress)
    write_camchain(files["camchain"], cam)
    for k, r in enumerate(rigs):
        save_rig(r, files[f"rig{k + 1}"])
    save_json(files["gt"], {
        "camera": "camchain.yaml", "fps": float(fps), "resolution": list(cam.resolution),
        "objects": [{"obj_id": k + 1, "rig": f"rig_{k + 1}.yaml"} for k in shown],
        "solo": solo, "frames": records})
    os.replace(tmp_video, files["video"])
    return files["gt"]
