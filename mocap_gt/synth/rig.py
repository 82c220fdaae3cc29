"""Synthetic rig recordings: the tag cube on its mount on the object, filmed by a camera
circling the standing object (motion "orbit"), on a tripod before the walking robot
("tripod") or hand-held by a person following it ("handheld"; :func:`rig_motion`).

Output folder (docs/architecture.md): ``video.mp4``, ``camchain.yaml`` (true camera),
``rig.yaml`` (the NOMINAL rig, what the user believes), ``gt.json`` (written and read by
``synth.truth``)::

    {"camera": "camchain.yaml", "rig": "rig.yaml", "fps": 30.0, "resolution": [w, h],
     "pixel_size": "<definition>", "time_reference": "<definition>",
     "tag_placement_errors": {"<id>": {"T_true_nominal": [16 floats]}},
     "motion": ..., "readout_s": ..., "exposure": ..., "sensor": {...}, "codec": {...},
     "speeds": {"camera": {...}, "cube_in_camera": {...}},
     "frames": [{"index": 0, "time_s": 0.0, "T_cam_object": [16], "T_cam_cube": [16],
                 "visible_tags": {"<id>": pixel_size_px}, "exposure_s": ..., "readout_s": ...,
                 "time_mid_s": ..., "T_cam_object_mid": [16], "T_cam_cube_mid": [16],
                 "readout_times_s": [21], "T_cam_object_readout": [[16], ...]}]}   (read-out > 0)

Poses are row-major 4x4 [m] at ``time_s``, the frame's start (row 0's mid-exposure; with a
global shutter the middle of the whole frame's exposure), ``*_mid`` at the middle row's time,
``T_cam_object_readout`` at ``readout_times_s`` over the read-out (docs/conventions.md, "Time of
a frame"). Orbit: the world is the object frame (the object
stands still, z up); tripod / handheld: the world is the ground (z up) and the object walks.
Tags are rendered at their TRUE poses T_cube_tag_true = T_cube_tag_nominal @ inv(T_true_nominal);
``rig.yaml`` holds the nominal ones. A tag is "visible" when it faces the camera, all four
corners project into the image and at least 90 % of its pixel centres show the tag (not
occluded); its pixel size is the square root of the area [px^2] of the quadrilateral of its
four projected corners.
"""
from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from ..core.camera import Camera
from ..core.errors import InputError
from ..core.geometry import invert, look_at, make_T, transform_points
from ..io.kalibr import write_camchain
from ..marker.rig import Rig, RigTag, load_rig, save_rig
from ..marker.rigcal import is_planar
from ..robot.model import load_rig_model
from .calibration import _check_frames_fps, _output_paths, _resolve_camera, _tmp
from .envelope import CodecConfig, ExposureSchedule, encode_recording, speed_report
from .frames import FrameSynth, SensorConfig
from .render import Mesh, Patch
from .textures import UniformTexture, tag_texture
from .trajectory import (
    HandheldSettings,
    SmoothNoise,
    WalkSettings,
    handheld_camera,
    jitter,
    tripod_camera,
    walking_robot,
)
from .truth import frame_record, write_gt

PIXEL_SIZE_DEFINITION = ("sqrt of the area [px^2] of the quadrilateral of the tag's 4 projected "
                         "corners (outer edge of the black border)")
VISIBLE_FRACTION = 0.9
TIME_REFERENCE = ("time_s is the frame's start: the middle of row 0's exposure (of every row "
                  "with a global shutter); row r is exposed around time_s + r / (H - 1) * "
                  "readout_s; T_cam_object / T_cam_cube are at time_s, *_mid at time_mid_s = "
                  "time_s + readout_s / 2 (the middle row); with a read-out T_cam_object_readout "
                  "holds T_cam_object at readout_times_s, evenly spaced from time_s to "
                  "time_s + readout_s (truth at any row's time: synth.truth.pose_at)")
READOUT_TRUTH_SAMPLES = 21   # truth poses per frame over the read-out (1 ms apart at 20 ms)


@dataclass(frozen=True)
class RigRecording:
    """Paths of a written rig recording, the true camera and the truth."""

    out: Path
    video: Path
    camchain: Path
    rig: Path
    gt: Path
    camera: Camera
    n_frames: int
    seconds_per_frame: float   # wall time of rendering + encoding per frame [s]
    speeds: dict = field(default_factory=dict)   # gt.json "speeds" (camera, cube in camera)


def default_rig_path() -> Path:
    """rigs/toybot_cube.yaml of the source tree (the built-in toybot robot with a 15 cm cube)."""
    return Path(__file__).resolve().parents[2] / "rigs" / "toybot_cube.yaml"


def placement_errors(rig: Rig, mm: float, deg: float, seed: int,
                     tilt_deg: float = 0.0) -> dict[int, np.ndarray]:
    """Per tag id the error T_true_nominal (4, 4): how the glued tag sits off its nominal pose.

    A printed tag glued on a flat face stays in the face plane, so the error is a rigid motion
    within that plane: in the nominal tag frame the true tag is shifted by a length uniform in
    [mm/2, mm] [mm] in a random direction and turned about the face normal by an angle uniform
    in [deg/2, deg] [deg] (random sign). ``tilt_deg`` > 0 adds an out-of-plane tilt of that size
    about a random in-plane axis (a tag on a face that is not flat; not used by the CLI).
    mm = deg = tilt_deg = 0: no error (identity).
    """
    rng = np.random.default_rng(seed + 7919)
    out = {}
    for tag in rig.tags:
        if mm <= 0 and deg <= 0 and tilt_deg <= 0:
            out[tag.id] = np.eye(4)
            continue
        phi = rng.uniform(0, 2 * np.pi)
        d = rng.uniform(0.5, 1.0) * mm * 1e-3
        ang = np.radians(rng.uniform(0.5, 1.0) * deg) * rng.choice([-1.0, 1.0])
        R = Rotation.from_rotvec([0.0, 0.0, ang])
        if tilt_deg > 0:
            psi = rng.uniform(0, 2 * np.pi)
            R = Rotation.from_rotvec(np.radians(tilt_deg) * np.array([np.cos(psi), np.sin(psi), 0.0])) * R
        T_nominal_true = make_T(R.as_matrix(), [d * np.cos(phi), d * np.sin(phi), 0.0])
        out[tag.id] = invert(T_nominal_true)
    return out


def _cube_edge(rig: Rig) -> float:
    if rig.cube_edge:
        return float(rig.cube_edge)
    # tags centred on the faces of a cube centred on the cube frame: edge = 2 |t|
    return float(2.0 * np.median([np.linalg.norm(t.T_cube_tag[:3, 3]) for t in rig.tags]))


def _cube_faces(edge: float) -> list[tuple[str, np.ndarray]]:
    """The 6 faces of a cube of ``edge`` [m] centred on the cube frame: (name, T_cube_face)."""
    faces = []
    for k, axis in enumerate(np.eye(3)):
        for sgn in (1.0, -1.0):
            z = sgn * axis
            x = np.roll(axis, 1)
            y = np.cross(z, x)
            faces.append((f"face{'+-'[sgn < 0]}{'xyz'[k]}", make_T(np.stack([x, y, z], 1), z * edge / 2)))
    return faces


def _shaft_mesh(rig: Rig) -> Mesh | None:
    s = rig.shaft
    if s is None:
        return None
    if s.shape == "box":
        m = trimesh.creation.box(extents=s.size)
    else:
        m = trimesh.creation.cylinder(radius=s.radius, height=s.length, sections=24)
    T = s.T_frame_shaft if s.frame == "object" else rig.T_object_cube @ s.T_frame_shaft
    return Mesh.from_arrays(transform_points(T, m.vertices), m.faces, albedo=0.3, max_edge=0.08)


def rig_trajectory(rig: Rig, camera: Camera, duration: float, distance, seed: int):
    """A hand-held camera walking around the standing object: t [s] -> T_world_cam (4, 4).

    World = object frame (z up). The camera's distance to the object origin sweeps from
    distance[0] to distance[1] and back over the recording, it circles ~270 deg around, at
    0.3-1.2 m above the object origin, aiming at the cube with a wandering offset (the cube
    is not always in the image centre) and a small hand shake.
    """
    rng = np.random.default_rng(seed)
    d0, d1 = (float(v) for v in distance)
    aim = rig.T_object_cube[:3, 3]
    fu = camera.fu_fv_pu_pv[0]
    half_fov = np.arctan(0.5 * camera.width / fu)
    az0 = rng.uniform(0, 2 * np.pi)
    sweep = np.radians(270.0) * rng.choice([-1.0, 1.0])
    n_h, n_aim, n_d = SmoothNoise(rng, 1, 0.05, 0.2), SmoothNoise(rng, 3, 0.05, 0.3), SmoothNoise(rng, 1, 0.1, 0.4)
    shake_r, shake_t = SmoothNoise(rng, 3, 1.5, 5.0), SmoothNoise(rng, 3, 1.5, 5.0)
    T = max(duration, 1e-3)

    def T_world_cam(t: float) -> np.ndarray:
        u = t / T
        d = d0 + (d1 - d0) * (0.5 - 0.5 * np.cos(2 * np.pi * u)) + 0.05 * (d1 - d0) * n_d(t)[0]
        d = float(np.clip(d, d0, d1))
        height = 0.75 + 0.3 * np.tanh(n_h(t)[0])
        height = min(height, 0.7 * d)
        rho = np.sqrt(max(d * d - height * height, 1e-6))
        az = az0 + sweep * u
        eye = np.array([rho * np.cos(az), rho * np.sin(az), height])
        Tw = look_at(eye, aim)
        a = n_aim(t)
        off = Rotation.from_rotvec([0.25 * half_fov * np.tanh(a[0]), 0.35 * half_fov * np.tanh(a[1]),
                                    np.radians(4.0) * a[2]]).as_matrix()
        Tw = Tw @ make_T(off, np.zeros(3))
        return jitter(Tw, np.radians(0.15) * shake_r(t), 0.002 * shake_t(t))

    return T_world_cam


def board_trajectory(rig: Rig, camera: Camera, duration: float, distance, seed: int):
    """A hand-held camera in front of a flat board rig (tags on one plane): t [s] ->
    T_world_cam (4, 4). World = object frame. The camera's distance to the board centre sweeps
    between distance[0] and distance[1], it looks at the board from up to ~35 deg off its
    normal, and its aim wanders over and beyond the board (parts of the board leave the image
    and come back: tags enter and leave the view), with a small hand shake."""
    rng = np.random.default_rng(seed)
    d0, d1 = (float(v) for v in distance)
    T_ob = rig.T_object_cube @ _plane_frame(rig)
    half = 0.5 * np.ptp(np.array([t.T_cube_tag[:3, 3] for t in rig.tags]) @ _plane_frame(rig)[:3, :3], axis=0)
    n_d, n_view, n_aim = SmoothNoise(rng, 1, 0.05, 0.3), SmoothNoise(rng, 2, 0.05, 0.25), SmoothNoise(rng, 3, 0.1, 0.5)
    shake_r, shake_t = SmoothNoise(rng, 3, 1.5, 5.0), SmoothNoise(rng, 3, 1.5, 5.0)

    def T_world_cam(t: float) -> np.ndarray:
        d = d0 + (d1 - d0) * (0.5 + 0.5 * np.tanh(n_d(t)[0]))
        a = np.radians(30.0) * np.tanh(n_view(t))          # viewing angles about the board's y, x
        eye = d * np.array([np.sin(a[0]) * np.cos(a[1]), np.sin(a[1]), np.cos(a[0]) * np.cos(a[1])])
        g = n_aim(t)
        aim = np.array([(half[0] + 0.15) * np.tanh(g[0]), (half[1] + 0.15) * np.tanh(g[1]), 0.0])
        up = np.array([np.sin(np.radians(15.0) * g[2]), np.cos(np.radians(15.0) * g[2]), 0.0])
        Tw = T_ob @ look_at(eye, aim, up)
        return jitter(Tw, np.radians(0.15) * shake_r(t), 0.002 * shake_t(t))

    return T_world_cam


def with_jerks(path, jerks, seed: int, fps: float):
    """The trajectory ``path`` (t -> T_world_cam) with hand jerks: each (time_s, speed
    [m/frame], frames) moves the camera by ``speed`` per frame for ``frames`` frames in a random
    direction across its line of sight, turning it by up to 1 deg per frame, and the hand
    stays there (a jerk, not a spike)."""
    rng = np.random.default_rng(seed + 104729)
    moves = []
    for t0, speed, n in jerks:
        phi = rng.uniform(0, 2 * np.pi)
        d = np.array([np.cos(phi), np.sin(phi), 0.3 * rng.uniform(-1, 1)])
        rot = np.radians(rng.uniform(-1.0, 1.0, 3)) * n
        moves.append((float(t0), n / fps, speed * n * d / np.linalg.norm(d), rot))

    def T_world_cam(t: float) -> np.ndarray:
        T = path(t)
        for t0, dur, dp, rot in moves:
            u = float(np.clip((t - t0) / dur, 0.0, 1.0))
            if u > 0:
                T = jitter(T, u * rot, u * dp)
        return T

    return T_world_cam


def _plane_frame(rig: Rig) -> np.ndarray:
    """T_cube_plane (4, 4) of a flat board rig: the first tag's axes at the tags' centroid."""
    return make_T(rig.tags[0].T_cube_tag[:3, :3], np.mean([t.T_cube_tag[:3, 3] for t in rig.tags], axis=0))


def _board_items(rig: Rig, margin: float = 0.03) -> list:
    """The white sheet under a flat board's tags: [(Patch, T_cube_patch)]."""
    T_cp = _plane_frame(rig)
    inv = invert(T_cp)
    pts = np.vstack([transform_points(inv, t.corners_cube()) for t in rig.tags])
    lo, hi = pts[:, :2].min(0) - margin, pts[:, :2].max(0) + margin
    return [(Patch(UniformTexture((lo[0], hi[0], lo[1], hi[1]), 0.85), name="board"), T_cp)]


MOTIONS = ("orbit", "tripod", "handheld")


def rig_motion(motion: str, rig: Rig, camera: Camera, duration: float, distance, seed: int,
               speed: float = 1.0, ground_z: float = 0.0, fps: float = 30.0):
    """(t -> T_world_cam, t -> T_world_object) of a recording (4, 4) [m].

    orbit: :func:`rig_trajectory` (world = object frame, the object stands still); tripod:
    the robot walks a loop (:func:`~mocap_gt.synth.trajectory.walking_robot`, near and far
    ends at ``distance``) before a camera on a tripod 1 m above the ground; handheld: the same
    robot followed by a person with a hand-held camera
    (:func:`~mocap_gt.synth.trajectory.handheld_camera`; its loop is stretched so that the
    camera-to-robot distance spans about ``distance``). speed: time scale of the walk and
    the person (not of orbit). ground_z [m]: height of the object origin above the ground;
    fps [Hz]: the video's (jerks happen between two frames).
    """
    if motion not in MOTIONS:
        raise InputError(f"unknown motion '{motion}' (expected {', '.join(MOTIONS)})")
    if not speed > 0:
        raise InputError(f"motion speed must be > 0, got {speed}")
    if motion == "orbit":
        path = rig_trajectory(rig, camera, duration, distance, seed)
        return path, lambda t: np.eye(4)
    d0, d1 = (float(v) for v in distance)
    aim = rig.T_object_cube[:3, 3]
    if motion == "tripod":
        robot = walking_robot(WalkSettings(distance=(d0, d1)), speed, ground_z, seed)
        T_wc = tripod_camera((d0, d1), 1.0, ground_z + aim[2])
        return (lambda t: T_wc), robot
    hs = HandheldSettings()
    # the person stands at follow x the robot's distance: stretch the loop to keep d0..d1
    k = 1.0 / (1.0 - hs.follow)
    robot = walking_robot(WalkSettings(distance=(0.6 * d0 * k, 0.85 * d1 * k)), speed, ground_z, seed)
    half_fov = float(np.arctan(0.5 * camera.width / camera.fu_fv_pu_pv[0]))
    return handheld_camera(hs, robot, aim, speed, half_fov, duration, seed, 1.0 / fps), robot


def _quad_area(uv: np.ndarray) -> float:
    x, y = uv[:, 0], uv[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _scene_items(nominal: Rig, true_tags, draw_object: bool, planar: bool = False):
    """(cube faces [(Patch, T_cube_face)] -- a flat board's sheet when ``planar`` --, tags
    [(Patch, T_cube_tag)], meshes [Mesh] in the object frame, height [m] of the object origin
    above the ground (its mesh's lowest point))."""
    if planar:
        items, edge = _board_items(nominal), 0.0
    else:
        edge = _cube_edge(nominal)
        items = [(Patch(UniformTexture((-edge / 2, edge / 2, -edge / 2, edge / 2), 0.82), name=n), T)
                 for n, T in _cube_faces(edge)]
    # tags are decals on the faces: they win over the cube body (placement tilt lifts them a
    # little in and out of the face plane), and are depth-tested against the meshes
    tag_items = [(Patch(tag_texture(t.id, t.size), name=f"tag{t.id}", depth_bias=0.25 * edge or 0.01),
                  t.T_cube_tag) for t in true_tags]
    meshes = []
    ground_z = 0.0
    if draw_object and nominal.object is not None:
        om = load_rig_model(nominal)
        meshes.append(Mesh.from_arrays(om.vertices, om.faces, albedo=0.55, max_edge=0.15))
        ground_z = max(0.0, -float(np.min(om.vertices[:, 2])))
    shaft = _shaft_mesh(nominal)
    if shaft is not None:
        meshes.append(shaft)
    return items, tag_items, meshes, ground_z


def _checked_inputs(rig, distance, placement_error):
    """(nominal Rig, (min, max) distance [m], (mm, deg) glue error) after checking them
    (InputError naming the value); rig None: the default rig."""
    d0, d1 = (float(v) for v in distance)
    if not 0.2 <= d0 <= d1:
        raise InputError(f"distance must be min,max with 0.2 <= min <= max [m], got {distance!r}")
    mm, deg = (float(v) for v in placement_error)
    if mm < 0 or deg < 0 or deg > 10:
        raise InputError(f"placement error must be mm >= 0 and 0 <= deg <= 10, got {placement_error!r}")
    if rig is None:
        rig = default_rig_path()
        if not rig.exists():
            raise InputError("default rig rigs/toybot_cube.yaml not found (installed without the "
                             "source tree?): pass a rig file", file=rig)
    nominal = rig if isinstance(rig, Rig) else load_rig(rig)
    if nominal.tag_family != "tag36h11":
        raise InputError(f"only tag36h11 rigs can be rendered (rig family {nominal.tag_family})",
                         file=nominal.path, key="tag_family")
    return nominal, (d0, d1), (mm, deg)


def _paths(nominal, cam, planar, motion, duration, distance, seed, speed, ground_z, fps, jerks):
    """(t -> T_world_cam, t -> T_world_object) of a recording: a flat board is filmed from in
    front (``board_trajectory``), anything else moves as ``rig_motion``; jerks: hand jerks
    added to the camera path (``with_jerks``)."""
    if planar and motion == "orbit":   # a board is filmed from in front, not walked around
        cam_path, obj_path = board_trajectory(nominal, cam, duration, distance, seed), (lambda t: np.eye(4))
    else:
        cam_path, obj_path = rig_motion(motion, nominal, cam, duration, distance, seed, speed, ground_z, fps)
    if jerks:
        cam_path = with_jerks(cam_path, jerks, seed, fps)
    return cam_path, obj_path


def _readout_truth(T_cam_object, t: float, readout: float) -> dict:
    """gt.json keys of the truth over a frame's read-out (a label's time anywhere in it):
    ``READOUT_TRUTH_SAMPLES`` times [s] from the frame's start t over ``readout`` [s] and the
    object's pose (4, 4) [m] in the camera at each; {} for a global shutter."""
    if readout <= 0:
        return {}
    ts_r = t + np.linspace(0.0, readout, READOUT_TRUTH_SAMPLES)
    return {"readout_times_s": [float(v) for v in ts_r],
            "T_cam_object_readout": [[float(v) for v in T_cam_object(tr).ravel()] for tr in ts_r]}


def render_rig_recording(out, *, rig: str | Path | Rig | None = None, model: str = "pinhole-radtan",
                         resolution=(3840, 2160), frames: int = 300, fps: float = 30.0,
                         distance=(1.0, 6.0), placement_error=(0.0, 0.0), seed: int = 0,
                         placement_seed: int | None = None,
                         camera: Camera | None = None, sensor: SensorConfig | None = None,
                         samples: int | None = None, crf: int = 18, preset: str = "ultrafast",
                         draw_object: bool = True, progress: bool | None = None,
                         motion: str = "orbit", speed: float = 1.0,
                         exposure: ExposureSchedule | None = None, codec: CodecConfig | None = None,
                         extra: dict | None = None, jerks=()) -> RigRecording:
    """Render a rig recording into folder ``out`` (see the module docstring).

    rig: rig file or Rig (default :func:`default_rig_path`); model/resolution: the GoPro-like
    lens of :func:`gopro_camera` unless ``camera`` is given; distance: (min, max) [m] of the
    camera to the object origin; placement_error: (mm, deg) of the tags' glue errors (see
    :func:`placement_errors`); placement_seed: seed of the glue errors (default: ``seed``; give
    several recordings the same value to film the same physical cube); draw_object: draw the object's mesh (needs its URDF); samples:
    sub-pixel rays per edge pixel (default 21, 13 above 1920 px width); crf, preset: H.264
    (ignored when ``codec`` is given). motion, speed: :func:`rig_motion`; exposure: per-frame
    shutter (default: the sensor's exposure_s every frame); extra: more top-level gt.json keys.
    A rig whose tags all lie on one plane (a flat board, ``rigcal.is_planar``) is drawn as a
    white sheet under its tags and, with motion "orbit", filmed from in front
    (:func:`board_trajectory`); jerks: hand jerks [(time_s, speed m/frame, frames)] added to the
    camera path (:func:`with_jerks`).
    """
    _check_frames_fps(frames, fps)
    nominal, (d0, d1), (mm, deg) = _checked_inputs(rig, distance, placement_error)
    cam = _resolve_camera(model, resolution, camera)
    sen = sensor or SensorConfig()
    codec = codec or CodecConfig(crf=crf, preset=preset, legacy=True)
    exposures = (exposure or ExposureSchedule("fixed", sen.exposure_s)).per_frame(frames, fps, seed)
    if sen.readout_s < 0 or sen.readout_s > 1.0 / fps + 1e-12:
        raise InputError(f"read-out must be in 0..{1e3 / fps:.1f} ms (the frame period), "
                         f"got {sen.readout_s * 1e3:g} ms")

    errors = placement_errors(nominal, mm, deg, seed if placement_seed is None else placement_seed)
    true_tags = [RigTag(t.id, t.size, t.T_cube_tag @ invert(errors[t.id])) for t in nominal.tags]
    planar = len(nominal.tags) >= 2 and is_planar(nominal.tags)
    items, tag_items, meshes, ground_z = _scene_items(nominal, true_tags, draw_object, planar)

    cam_path, obj_path = _paths(nominal, cam, planar, motion, frames / fps, (d0, d1), seed, speed,
                                ground_z, fps, jerks)
    T_oc = nominal.T_object_cube
    synth = FrameSynth(cam, seed, sen, samples=samples)

    def T_cam_object(t):
        return invert(cam_path(t)) @ obj_path(t)

    def scene(t):
        T_wc = cam_path(t)
        T_co = invert(T_wc) @ obj_path(t)
        T_cc = T_co @ T_oc
        patches = [(p, T_cc @ T) for p, T in tag_items] + [(p, T_cc @ T) for p, T in items]
        return T_wc, patches, [(m, T_co) for m in meshes]

    corners = {tag.id: tag.corners_cube() for tag in true_tags}
    readout = float(sen.readout_s)

    def record(i, t, stats):
        T_co = T_cam_object(t)
        T_cc = T_co @ T_oc
        visible = {}
        for tag in true_tags:
            st = stats.get(f"tag{tag.id}")
            if st is None or not st.front_facing or st.pixels_total == 0:
                continue
            if st.pixels_drawn < VISIBLE_FRACTION * st.pixels_total:
                continue
            uv, ok = cam.project(transform_points(T_cc, corners[tag.id]))
            if ok.all() and cam.in_image(uv).all():
                visible[str(tag.id)] = round(float(np.sqrt(_quad_area(uv))), 3)
        T_co_mid = T_cam_object(t + readout / 2)
        return frame_record(i, t, T_co, T_cc, visible,
                            exposure_s=float(exposures[i]), readout_s=readout, time_mid_s=t + readout / 2,
                            T_cam_object_mid=T_co_mid, T_cam_cube_mid=T_co_mid @ T_oc,
                            **_readout_truth(T_cam_object, t, readout))

    out = Path(out)
    paths = _output_paths(out, {"video": "video.mp4", "camchain": "camchain.yaml",
                                "rig": "rig.yaml", "gt": "gt.json"})
    tmp_video = _tmp(paths["video"])
    records, spf = encode_recording(tmp_video, frames, fps, cam, synth, scene, record, exposures,
                                    codec, desc="synth rig", progress=progress)
    ts = np.arange(frames) / fps
    speeds = {"camera": speed_report(np.array([cam_path(t) for t in ts]), fps),
              "cube_in_camera": speed_report(np.array([T_cam_object(t) @ T_oc for t in ts]), fps)}

    write_camchain(paths["camchain"], cam)
    save_rig(nominal, paths["rig"])
    write_gt(paths["gt"], records, fps=fps, resolution=cam.resolution, placement_errors=errors,
             pixel_size=PIXEL_SIZE_DEFINITION, time_reference=TIME_REFERENCE, motion=motion,
             speed=float(speed), readout_s=readout,
             exposure=(exposure or ExposureSchedule("fixed", sen.exposure_s)).describe(),
             sensor=dict(asdict(sen)), codec=asdict(codec), speeds=speeds, **(extra or {}))
    os.replace(tmp_video, paths["video"])
    return RigRecording(out, paths["video"], paths["camchain"], paths["rig"], paths["gt"], cam,
                        frames, spf, speeds)
