"""Rig file: the AprilTag cube, its tags, its mount on the object, and the object's URDF.

YAML form (see docs/conventions.md for the frames)::

    tag_family: tag36h11
    tags:   # apriltag_ros tag_bundles layout: each tag's pose in the cube frame
      - {id: 0, size: 0.13, x: 0.075, y: 0.0, z: 0.0, qw: 0.5, qx: 0.5, qy: 0.5, qz: 0.5}
    mount:  # pose of the cube frame in the object frame (T_object_cube)
      xyz: [0.0, 0.0, 0.5]
      quat_wxyz: [1.0, 0.0, 0.0, 0.0]
    object:
      urdf: anymal_c/urdf/anymal.urdf   # relative to the rig file, or builtin:toybot
      frame: base
      links: [base, top_shell]          # or "rigid": every link fixed-joined to `frame`
      package_paths: {anymal_c_simple_description: ../anymal_c}   # optional, package:// roots
    shaft:  # optional: the post that holds the cube (drawn into masks, blurred out)
      shape: cylinder                   # or box
      frame: object                     # or cube: the frame xyz/quat_wxyz are given in
      xyz: [0.0, 0.0, 0.25]             # shaft centre; the shaft's axis is its own z
      quat_wxyz: [1.0, 0.0, 0.0, 0.0]
      radius: 0.015                     # cylinder; a box has size: [sx, sy, sz]
      length: 0.4

Tag entries follow apriltag_ros: ``id`` and ``size`` (outer edge of the black border [m]) are
required; ``x, y, z`` [m] default 0 and ``qw, qx, qy, qz`` default to the identity; a tag may
instead give ``xyz: [..]`` and ``quat_wxyz: [..]``. Quaternions are normalised (zero: error).

``cube:`` shorthand instead of ``tags:``: a cube of edge ``edge`` [m] centred on the cube frame,
one tag per listed face, each face's tag centred on it::

    cube:
      edge: 0.15
      tag_size: 0.13
      faces: {+x: 0, -x: 1, +y: 2, -y: 3, +z: 4}   # face -> tag id, or {id: 0, size: .., rot_deg: 90}

Per face the tag frame (apriltag_ros: x right, y up, z out of the face) is, in cube axes,
``+x: (y, z, x)``, ``-x: (-y, z, -x)``, ``+y: (-x, z, y)``, ``-y: (x, z, -y)``, ``+z: (x, y, z)``,
``-z: (x, -y, -z)`` as (tag x, tag y, tag z): the side faces have the tag's "up" along cube +z.
``rot_deg`` (0/90/180/270) turns a tag about its face normal (counter-clockwise seen from outside).

Unknown keys are errors (ConfigError naming the file and the key): a mistyped key such as
``mout:`` would otherwise label every frame with a wrong object pose. ``strict=False`` (for
files of newer tools) keeps unknown top-level keys in :attr:`Rig.extra` with a warning instead.
Wrong values raise ConfigError naming the file and the key. URDF existence is checked
when the model is loaded (mocap_gt.robot.model), not here.
"""
from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import yaml

from ..core.errors import ConfigError
from ..io.fileio import atomic_write, brief, load_yaml
from ..core.geometry import T_from_xyz_quat, T_to_xyz_quat, make_T, transform_points

TAG_FAMILIES = ("tag36h11", "tag25h9", "tag16h5", "tagCircle21h7", "tagCircle49h12",
                "tagStandard41h12", "tagStandard52h13", "tagCustom48h12")

# number of codes of each family (AprilRobotics apriltag 3): valid ids are 0..n-1
FAMILY_SIZES = {"tag36h11": 587, "tag25h9": 35, "tag16h5": 30, "tagCircle21h7": 38,
                "tagCircle49h12": 65535, "tagStandard41h12": 2115, "tagStandard52h13": 48714,
                "tagCustom48h12": 42211}
MAX_TAG_SIZE_M = 10.0   # a tags: list without cube_edge: sizes above this are a unit mistake

BUILTIN_URDFS = {"toybot": ("data", "toybot", "urdf", "toybot.urdf")}

# face -> (tag x, tag y, tag z) in cube axes
_FACE_AXES = {
    "+x": ((0, 1, 0), (0, 0, 1), (1, 0, 0)),
    "-x": ((0, -1, 0), (0, 0, 1), (-1, 0, 0)),
    "+y": ((-1, 0, 0), (0, 0, 1), (0, 1, 0)),
    "-y": ((1, 0, 0), (0, 0, 1), (0, -1, 0)),
    "+z": ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    "-z": ((1, 0, 0), (0, -1, 0), (0, 0, -1)),
}

_TOP_KEYS = ("tag_family", "tags", "cube", "cube_edge", "mount", "object", "shaft")


@dataclass(frozen=True, eq=False)  # numpy fields: compare explicitly
class RigTag:
    """One tag. size: outer edge of the black border [m]; T_cube_tag (4, 4) [m]: the tag frame
    (apriltag_ros: origin tag centre, x right, y up, z out of the face) in the cube frame."""

    id: int
    size: float
    T_cube_tag: np.ndarray

    def corners_tag(self) -> np.ndarray:
        """(4, 3) [m] corners in the tag frame, pupil-apriltags order BL, BR, TR, TL."""
        s = self.size / 2.0
        return np.array([[-s, -s, 0.0], [s, -s, 0.0], [s, s, 0.0], [-s, s, 0.0]])

    def corners_cube(self) -> np.ndarray:
        """(4, 3) [m] corners in the cube frame, pupil-apriltags order (tag-frame (-s,-s),
        (s,-s), (s,s), (-s,s), s = size/2: bottom-left, bottom-right, top-right, top-left)."""
        return transform_points(self.T_cube_tag, self.corners_tag())


@dataclass(frozen=True)
class ObjectSpec:
    """The labelled object. urdf: resolved path or None; frame: URDF link whose pose is labelled
    (the object frame); links: link names making up the object, or "rigid" (all links fixed-joined
    to ``frame``); package_paths: ((package name, root dir), ...) for package:// URIs."""

    urdf: Path | None
    frame: str
    links: tuple[str, ...] | str = "rigid"
    package_paths: tuple[tuple[str, Path], ...] = ()


@dataclass(frozen=True, eq=False)  # numpy fields: compare explicitly
class ShaftSpec:
    """The post holding the cube. shape "box" | "cylinder"; frame "cube" | "object" (the frame
    T_frame_shaft (4, 4) [m] is given in; origin = shaft centre, shaft axis = its z);
    box: size (sx, sy, sz) [m]; cylinder: radius, length [m] (length along z)."""

    shape: str
    frame: str
    T_frame_shaft: np.ndarray
    size: tuple[float, float, float] | None = None
    radius: float | None = None
    length: float | None = None


@dataclass(frozen=True, eq=False)  # numpy fields: compare explicitly
class Rig:
    """A tag-cube rig. T_object_cube (4, 4) [m]: the cube frame in the object frame."""

    path: Path | None
    tag_family: str
    tags: tuple[RigTag, ...]
    T_object_cube: np.ndarray
    object: ObjectSpec | None = None
    shaft: ShaftSpec | None = None
    cube_edge: float | None = None
    extra: dict = field(default_factory=dict)

    def tag(self, id: int) -> RigTag:
        for t in self.tags:
            if t.id == id:
                return t
        raise KeyError(f"tag {id} is not in the rig")

    @property
    def ids(self) -> frozenset[int]:
        return frozenset(t.id for t in self.tags)

    def T_object_tag(self, id: int) -> np.ndarray:
        """(4, 4) [m] pose of a tag in the object frame."""
        return self.T_object_cube @ self.tag(id).T_cube_tag

    def replace_tags(self, tags) -> "Rig":
        """A copy with other tags (e.g. after bundle self-calibration)."""
        return replace(self, tags=tuple(tags))


# ---------------------------------------------------------------------------- parsing helpers
class _Ctx:
    def __init__(self, path, strict: bool = True):
        self.path, self.strict = path, strict

    def unknown_key(self, key: str, what: str):
        """ConfigError for an unknown key (strict), else a warning that it is ``what``."""
        if self.strict:
            raise self.err(key, "unknown key (a typo would change the labels; remove or fix it)")
        warnings.warn(f"{self.path}: unknown key '{key}' {what}", stacklevel=5)

    def err(self, key: str, msg: str) -> ConfigError:
        return ConfigError(msg, file=self.path, key=key)

    def num(self, v, key: str, *, positive=False, nonneg=False) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.err(key, f"must be a number, got {brief(v)}")
        if positive and v <= 0:
            raise self.err(key, f"must be > 0, got {brief(v)}")
        if nonneg and v < 0:
            raise self.err(key, f"must be >= 0, got {brief(v)}")
        return float(v)

    def int_(self, v, key: str) -> int:
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise self.err(key, f"must be a non-negative integer, got {brief(v)}")
        return int(v)

    def vec(self, v, n: int, key: str) -> np.ndarray:
        if not isinstance(v, (list, tuple)) or len(v) != n:
            raise self.err(key, f"must be a list of {n} numbers, got {brief(v)}")
        return np.array([self.num(x, f"{key}[{i}]") for i, x in enumerate(v)])

    def quat(self, q: np.ndarray, key: str) -> np.ndarray:
        n = float(np.linalg.norm(q))
        if n < 1e-9:
            raise self.err(key, "quaternion is zero")
        if abs(n - 1.0) > 1e-3:
            warnings.warn(f"{self.path}: key '{key}': quaternion norm {n:.6g} != 1, normalised",
                          stacklevel=4)
        return q / n

    def mapping(self, v, key: str) -> dict:
        if not isinstance(v, dict):
            raise self.err(key, f"must be a mapping, got {type(v).__name__}")
        return v

    def unknown(self, d: dict, allowed, key: str):
        for k in d:
            if k not in allowed:
                self.unknown_key(f"{key}.{k}", "ignored")

    def pose(self, d: dict, key: str, *, required: bool) -> np.ndarray:
        if "xyz" not in d and "quat_wxyz" not in d and required:
            raise self.err(key, "needs xyz: [x, y, z] and quat_wxyz: [w, x, y, z]")
        xyz = self.vec(d.get("xyz", [0.0, 0.0, 0.0]), 3, f"{key}.xyz")
        q = self.quat(self.vec(d.get("quat_wxyz", [1.0, 0.0, 0.0, 0.0]), 4, f"{key}.quat_wxyz"),
                      f"{key}.quat_wxyz")
        return T_from_xyz_quat(xyz, q)


def _parse_tag(c: _Ctx, d, i: int) -> RigTag:
    key = f"tags[{i}]"
    d = c.mapping(d, key)
    c.unknown(d, ("id", "size", "x", "y", "z", "qw", "qx", "qy", "qz", "xyz", "quat_wxyz", "name"),
              key)
    for k in ("id", "size"):
        if k not in d:
            raise c.err(f"{key}.{k}", "missing")
    tid = c.int_(d["id"], f"{key}.id")
    size = c.num(d["size"], f"{key}.size", positive=True)
    flat = any(k in d for k in ("x", "y", "z", "qw", "qx", "qy", "qz"))
    if flat and ("xyz" in d or "quat_wxyz" in d):
        raise c.err(key, "give either x, y, z, qw, qx, qy, qz or xyz, quat_wxyz, not both")
    if "xyz" in d or "quat_wxyz" in d:
        T = c.pose(d, key, required=False)
    else:  # apriltag_ros defaults: position 0, identity rotation
        xyz = np.array([c.num(d.get(k, 0.0), f"{key}.{k}") for k in ("x", "y", "z")])
        q = np.array([c.num(d.get(k, 1.0 if k == "qw" else 0.0), f"{key}.{k}")
                      for k in ("qw", "qx", "qy", "qz")])
        T = T_from_xyz_quat(xyz, c.quat(q, f"{key}.qw"))
    return RigTag(tid, size, T)


def cube_tags(edge: float, faces: dict, tag_size: float | None = None) -> tuple[RigTag, ...]:
    """Tags of the ``cube:`` shorthand: faces maps "+x".."-z" -> id or (id, size, rot_deg)."""
    out = []
    for face, spec in faces.items():
        tid, size, rot = spec if isinstance(spec, tuple) else (spec, tag_size, 0.0)
        ax, ay, az = (np.array(a, float) for a in _FACE_AXES[face])
        R = np.stack([ax, ay, az], axis=1)
        c, s = math.cos(math.radians(rot)), math.sin(math.radians(rot))
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        out.append(RigTag(int(tid), float(size), make_T(R @ Rz, az * edge / 2.0)))
    return tuple(out)


def board_tags(rows: int, cols: int, tag_size: float, pitch, first_id: int = 0) -> tuple[RigTag, ...]:
    """Tags of a flat printed board: rows x cols tags of edge ``tag_size`` [m] with centres
    ``pitch`` [m] apart (one value, or (along a row, between rows)), ids row by row from
    ``first_id`` starting top left. The board frame is the tags' common frame (x right, y up, z
    out of the board, apriltag_ros) with its origin at the board's centre."""
    px, py = (float(pitch), float(pitch)) if np.isscalar(pitch) else (float(v) for v in pitch)
    out = []
    for r in range(rows):
        for k in range(cols):
            xy = [(k - (cols - 1) / 2.0) * px, ((rows - 1) / 2.0 - r) * py, 0.0]
            out.append(RigTag(int(first_id + r * cols + k), float(tag_size), make_T(np.eye(3), xy)))
    return tuple(out)


def _parse_cube(c: _Ctx, d) -> tuple[float, tuple[RigTag, ...]]:
    d = c.mapping(d, "cube")
    c.unknown(d, ("edge", "tag_size", "faces"), "cube")
    for k in ("edge", "faces"):
        if k not in d:
            raise c.err(f"cube.{k}", "missing")
    edge = c.num(d["edge"], "cube.edge", positive=True)
    tag_size = None if "tag_size" not in d else c.num(d["tag_size"], "cube.tag_size", positive=True)
    faces = c.mapping(d["faces"], "cube.faces")
    if not faces:
        raise c.err("cube.faces", "no faces listed")
    specs = {}
    for face, v in faces.items():
        key = f"cube.faces.{face}"
        face = str(face)
        if face in ("x", "y", "z"):
            face = "+" + face
        if face not in _FACE_AXES:
            raise c.err(key, f"unknown face (expected one of {', '.join(_FACE_AXES)})")
        if isinstance(v, dict):
            c.unknown(v, ("id", "size", "rot_deg"), key)
            if "id" not in v:
                raise c.err(f"{key}.id", "missing")
            tid = c.int_(v["id"], f"{key}.id")
            size = (c.num(v["size"], f"{key}.size", positive=True) if "size" in v else tag_size)
            rot = c.num(v.get("rot_deg", 0.0), f"{key}.rot_deg")
            if rot % 90 != 0:
                raise c.err(f"{key}.rot_deg", f"must be a multiple of 90, got {brief(rot)}")
        else:
            tid, size, rot = c.int_(v, key), tag_size, 0.0
        if size is None:
            raise c.err("cube.tag_size", f"missing (face {face} gives no size)")
        if size > edge:
            raise c.err(f"{key}", f"tag size {size} m is larger than the cube edge {edge} m")
        specs[face] = (tid, size, rot)
    return edge, cube_tags(edge, specs)


def _builtin_urdf(name: str) -> Path:
    if name not in BUILTIN_URDFS:
        raise KeyError(name)
    return Path(__file__).resolve().parents[1].joinpath(*BUILTIN_URDFS[name])


def _parse_object(c: _Ctx, d, base: Path) -> ObjectSpec:
    d = c.mapping(d, "object")
    c.unknown(d, ("urdf", "frame", "links", "package_paths"), "object")
    urdf = d.get("urdf")
    if urdf is not None:
        if not isinstance(urdf, str) or not urdf.strip():
            raise c.err("object.urdf", f"must be a path string, got {brief(urdf)}")
        if urdf.startswith("builtin:"):
            try:
                urdf = _builtin_urdf(urdf[len("builtin:"):])
            except KeyError:
                raise c.err("object.urdf", f"unknown built-in model '{urdf}' (known: "
                            + ", ".join("builtin:" + k for k in BUILTIN_URDFS) + ")") from None
        else:
            urdf = Path(urdf).expanduser()
            urdf = (urdf if urdf.is_absolute() else base / urdf).resolve()
    if "frame" not in d:
        raise c.err("object.frame", "missing (the URDF link whose pose is labelled)")
    frame = d["frame"]
    if not isinstance(frame, str) or not frame:
        raise c.err("object.frame", f"must be a link name, got {brief(frame)}")
    links = d.get("links", "rigid")
    if links != "rigid":
        if (not isinstance(links, list) or not links
                or not all(isinstance(x, str) and x for x in links)):
            raise c.err("object.links", f"must be a list of link names or 'rigid', got {brief(links)}")
        if len(set(links)) != len(links):
            raise c.err("object.links", "duplicate link names")
        links = tuple(links)
    pk = d.get("package_paths", {}) or {}
    pk = c.mapping(pk, "object.package_paths")
    pkgs = []
    for name, p in pk.items():
        if not isinstance(p, str) or not p:
            raise c.err(f"object.package_paths.{name}", f"must be a directory path, got {brief(p)}")
        p = Path(p).expanduser()
        pkgs.append((str(name), (p if p.is_absolute() else base / p).resolve()))
    return ObjectSpec(urdf, frame, links, tuple(pkgs))


def _parse_shaft(c: _Ctx, d) -> ShaftSpec:
    d = c.mapping(d, "shaft")
    c.unknown(d, ("shape", "frame", "xyz", "quat_wxyz", "size", "radius", "length"), "shaft")
    shape = d.get("shape")
    if shape not in ("box", "cylinder"):
        raise c.err("shaft.shape", f"must be 'box' or 'cylinder', got {brief(shape)}")
    frame = d.get("frame", "object")
    if frame not in ("cube", "object"):
        raise c.err("shaft.frame", f"must be 'cube' or 'object', got {brief(frame)}")
    T = c.pose(d, "shaft", required=True)
    if shape == "box":
        if "size" not in d:
            raise c.err("shaft.size", "missing ([sx, sy, sz] in metres)")
        size = c.vec(d["size"], 3, "shaft.size")
        if np.any(size <= 0):
            raise c.err("shaft.size", f"must be > 0, got {brief(d['size'])}")
        return ShaftSpec("box", frame, T, size=tuple(float(v) for v in size))
    for k in ("radius", "length"):
        if k not in d:
            raise c.err(f"shaft.{k}", "missing (metres)")
    return ShaftSpec("cylinder", frame, T, radius=c.num(d["radius"], "shaft.radius", positive=True),
                     length=c.num(d["length"], "shaft.length", positive=True))


def rig_from_dict(data, path: str | Path | None = None, *, strict: bool = True) -> Rig:
    """Build a Rig from the parsed YAML mapping (relative paths resolve against path's folder).
    strict: unknown keys are ConfigErrors (else warnings, top-level ones kept in ``extra``)."""
    c = _Ctx(path if path is not None else "<rig>", strict)
    base = Path(path).resolve().parent if path is not None else Path.cwd()
    if not isinstance(data, dict):
        raise ConfigError("rig file must be a YAML mapping", file=c.path)
    extra = {k: v for k, v in data.items() if k not in _TOP_KEYS}
    for k in extra:
        c.unknown_key(k, "kept but not used")
    family = data.get("tag_family", "tag36h11")
    if family not in TAG_FAMILIES:
        raise c.err("tag_family", f"unknown family {brief(family)} (expected one of {', '.join(TAG_FAMILIES)})")
    if "tags" in data and "cube" in data:
        raise c.err("cube", "give either tags: or the cube: shorthand, not both")
    cube_edge = None
    if "cube" in data:
        cube_edge, tags = _parse_cube(c, data["cube"])
    elif "tags" in data:
        if not isinstance(data["tags"], list) or not data["tags"]:
            raise c.err("tags", "must be a non-empty list of tags")
        tags = tuple(_parse_tag(c, t, i) for i, t in enumerate(data["tags"]))
    else:
        raise c.err("tags", "missing (give tags: or the cube: shorthand)")
    if data.get("cube_edge") is not None:
        if "cube" in data:
            raise c.err("cube_edge", "given twice (cube.edge and cube_edge)")
        cube_edge = c.num(data["cube_edge"], "cube_edge", positive=True)
    ids = [t.id for t in tags]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    tags_key = "tags" if "tags" in data else "cube.faces"
    if dup:
        raise c.err(tags_key, f"duplicate tag ids {dup}")
    n_codes = FAMILY_SIZES[family]
    for k, t in enumerate(tags):
        if not 0 <= t.id < n_codes:
            raise c.err(f"tags[{k}].id" if "tags" in data else tags_key,
                        f"tag id {t.id} is not in {family} (ids 0..{n_codes - 1})")
    if "tags" in data:   # the cube: shorthand checks its sizes itself
        for k, t in enumerate(tags):
            limit, what = ((cube_edge, f"the cube edge {cube_edge:g} m") if cube_edge is not None
                           else (MAX_TAG_SIZE_M, "any printed tag"))
            if t.size > limit:
                raise c.err(f"tags[{k}].size", f"tag size {t.size:g} m is larger than {what}")
    obj = None if data.get("object") is None else _parse_object(c, data["object"], base)
    if data.get("mount") is None:
        if obj is not None:
            raise c.err("mount", "missing (pose of the cube in the object frame, xyz + quat_wxyz)")
        T_oc = np.eye(4)
    else:
        m = c.mapping(data["mount"], "mount")
        c.unknown(m, ("xyz", "quat_wxyz"), "mount")
        T_oc = c.pose(m, "mount", required=True)
    shaft = None if data.get("shaft") is None else _parse_shaft(c, data["shaft"])
    return Rig(Path(path) if path is not None else None, family, tags, T_oc, obj, shaft,
               cube_edge, extra)


def load_rig(path: str | Path, *, strict: bool = True) -> Rig:
    """Read a rig YAML file; ConfigError (file, key) on bad content or an unknown key (strict),
    InputError if missing or unreadable."""
    path = Path(path)
    data = load_yaml(path, "rig file")
    return rig_from_dict(data, path, strict=strict)


def _rel(p: Path, base: Path) -> str:
    p = Path(p).resolve()
    for name in BUILTIN_URDFS:
        if p == _builtin_urdf(name):
            return "builtin:" + name
    try:
        return Path(os.path.relpath(p, base)).as_posix()
    except ValueError:  # other drive (Windows)
        return str(p)


def _pose_dict(T) -> dict:
    xyz, q = T_to_xyz_quat(np.asarray(T, float))
    return {"xyz": [float(v) for v in xyz], "quat_wxyz": [float(v) for v in q]}


def rig_to_dict(rig: Rig, base: Path) -> dict:
    """The YAML mapping of a rig (paths relative to ``base``, the folder of the file)."""
    out: dict = {"tag_family": rig.tag_family, "tags": []}
    for t in rig.tags:
        xyz, q = T_to_xyz_quat(t.T_cube_tag)
        out["tags"].append({"id": int(t.id), "size": float(t.size),
                            "x": float(xyz[0]), "y": float(xyz[1]), "z": float(xyz[2]),
                            "qw": float(q[0]), "qx": float(q[1]), "qy": float(q[2]), "qz": float(q[3])})
    if rig.cube_edge is not None:
        out["cube_edge"] = float(rig.cube_edge)
    out["mount"] = _pose_dict(rig.T_object_cube)
    if rig.object is not None:
        o = rig.object
        od: dict = {}
        if o.urdf is not None:
            od["urdf"] = _rel(o.urdf, base)
        od["frame"] = o.frame
        od["links"] = o.links if isinstance(o.links, str) else list(o.links)
        if o.package_paths:
            od["package_paths"] = {n: _rel(p, base) for n, p in o.package_paths}
        out["object"] = od
    if rig.shaft is not None:
        s = rig.shaft
        sd = {"shape": s.shape, "frame": s.frame, **_pose_dict(s.T_frame_shaft)}
        if s.shape == "box":
            sd["size"] = [float(v) for v in s.size]
        else:
            sd["radius"] = float(s.radius)
            sd["length"] = float(s.length)
        out["shaft"] = sd
    out.update(rig.extra)
    return out


def save_rig(rig: Rig, path: str | Path) -> Path:
    """Write a rig YAML file (the explicit tags: form; URDF paths relative to the new file).

    Written to a temporary file first and renamed, so an existing file is never half-written.
    Floats are written with repr precision: load_rig(save_rig(r)) reproduces r.
    """
    path = Path(path)
    data = rig_to_dict(rig, path.resolve().parent)
    with atomic_write(path) as f:   # creates the folder
        f.write("# mocap_gt rig file (docs/conventions.md): metres, quaternions (w, x, y, z)\n")
        yaml.safe_dump(data, f, default_flow_style=None, sort_keys=False, width=2147483647)
    return path
