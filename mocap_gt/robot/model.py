"""Object model from a robot URDF: the labelled object's mesh in the object frame.

The object is a set of URDF links merged into one triangle mesh expressed in the URDF link
``frame`` (the object frame, e.g. ANYmal's ``base``):

- ``links="rigid"``: every link joined to ``frame`` through fixed joints (in either direction);
- ``links="all"``: the whole robot (with ``joint_positions`` for the legs, see ``ArticulatedModel``);
- an explicit tuple of link names.

Mesh references ``package://NAME/...`` resolve through explicit package paths (NAME -> DIR), then
``ROS_PACKAGE_PATH``, then a parent folder of the URDF named NAME; plain paths are relative to the
URDF's folder. Meshes (.dae/.stl/.obj/.ply) and URDF primitives (box/cylinder/sphere) are placed with
each visual's origin and the mesh ``scale``. Units: metres everywhere here; millimetres only in the
BOP model files written by ``write_bop_models``.
"""
from __future__ import annotations

import csv
import io
import logging
import os
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
import trimesh
import yourdfpy
from scipy.spatial import ConvexHull, QhullError

from ..core.errors import ConfigError, InputError
from ..io.fileio import atomic_write, brief, check_regular_file, read_text_input
from ..core.geometry import transform_points
from ..io.bop import load_json, save_json

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".dae", ".stl", ".obj", ".ply")
TOYBOT_URDF = Path(__file__).resolve().parents[1] / "data" / "toybot" / "urdf" / "toybot.urdf"


def toybot_urdf() -> Path:
    """Path of the built-in test robot's URDF (package ``toybot``, object frame ``base``)."""
    return TOYBOT_URDF


@dataclass(frozen=True, eq=False)
class ObjectModel:
    """A triangle mesh in the object frame.

    vertices: (N, 3) float64 [m, object frame]; faces: (M, 3) int64 vertex indices;
    name: the robot/model name; links: the links whose visuals make up the mesh;
    skipped: links of the selection that have no visual geometry.
    """

    vertices: np.ndarray
    faces: np.ndarray
    name: str
    links: tuple[str, ...]
    skipped: tuple[str, ...] = ()
    link_vertex_counts: tuple[int, ...] = field(default=())  # vertices per entry of ``links``
    link_face_counts: tuple[int, ...] = field(default=())    # faces per entry of ``links``

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) [m]: min and max corner of the axis-aligned box in the object frame."""
        return np.stack([self.vertices.min(0), self.vertices.max(0)])

    @property
    def extent(self) -> np.ndarray:
        """(3,) [m]: size of the axis-aligned box along object x, y, z."""
        b = self.bounds
        return b[1] - b[0]

    def to_trimesh(self):
        return trimesh.Trimesh(self.vertices, self.faces, process=False)


# ----------------------------------------------------------------------------- paths

def parse_package_paths(items) -> dict[str, Path]:
    """``["NAME=DIR", ...]`` (the CLI's ``--package-path``) -> {NAME: Path(DIR)}."""
    out: dict[str, Path] = {}
    for item in items or ():
        name, sep, d = str(item).partition("=")
        if not sep or not name.strip() or not d.strip():
            raise InputError(f"--package-path wants NAME=DIR, got '{item}'")
        p = Path(d.strip()).expanduser()
        if not p.is_dir():
            raise InputError(f"package folder of '{name.strip()}' not found", file=p)
        out[name.strip()] = p
    return out


def resolve_uri(uri: str, urdf_path: Path, package_paths: dict | None = None) -> Path:
    """File path of a URDF mesh reference (``package://NAME/rel``, ``file://abs`` or a path).

    ``package://`` search order: ``package_paths[NAME]``, the folders of ``ROS_PACKAGE_PATH``
    (a folder named NAME or containing NAME/), a parent folder of the URDF named NAME.
    Raises InputError when the package cannot be found.
    """
    urdf_path = Path(urdf_path)
    if uri.startswith("package://"):
        name, _, rel = uri[len("package://"):].partition("/")
        if package_paths and name in package_paths:
            return Path(package_paths[name]) / rel
        for root in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep):
            if not root:
                continue
            root_p = Path(root).expanduser()
            for cand in (root_p if root_p.name == name else None, root_p / name):
                if cand is not None and cand.is_dir():
                    return cand / rel
        for parent in urdf_path.resolve().parents:
            if parent.name == name:
                return parent / rel
        raise InputError(f"cannot resolve 'package://{name}/' (give --package-path {name}=DIR or set "
                         f"ROS_PACKAGE_PATH)", file=urdf_path)
    if uri.startswith("file://"):
        return Path(uri[len("file://"):])
    p = Path(uri)
    return p if p.is_absolute() else urdf_path.parent / p


# ----------------------------------------------------------------------------- meshes

@lru_cache(maxsize=64)
def _load_mesh_file(path: str, mtime: float) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (N, 3) in file units, faces (M, 3)) of a mesh file, vertices merged by position."""
    # force='mesh' concatenates COLLADA scenes (ANYmal C base.dae has 6 geometries) in the
    # file's own frame, applying its node transforms.
    m = trimesh.load(path, force="mesh")
    # Rebuild without visuals so coincident vertices merge by position only (texture seams
    # would otherwise split them), which keeps triangle adjacency for the rasteriser.
    m = trimesh.Trimesh(np.asarray(m.vertices, float), np.asarray(m.faces, np.int64), process=True)
    v, f = np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)
    v.setflags(write=False)
    f.setflags(write=False)
    return v, f


def mesh_path(filename: str, link: str, urdf_path: Path, package_paths=None) -> Path:
    """The checked path of a link's mesh: a regular file of a supported format, else InputError."""
    path = resolve_uri(filename, urdf_path, package_paths)
    if not path.exists():
        raise InputError(f"mesh of link '{link}' not found: {filename}", file=path)
    check_regular_file(path, f"mesh of link '{link}'")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"mesh of link '{link}' has an unsupported format "
                         f"(want {'/'.join(MESH_SUFFIXES)})", file=path)
    return path


def link_mesh_files(robot, links, urdf_path: Path, package_paths=None) -> list[Path]:
    """The mesh files the visuals of ``links`` reference (checked, in link order, no repeats)."""
    out: list[Path] = []
    for name in links:
        for vis in robot.link_map[name].visuals:
            if vis.geometry is not None and vis.geometry.mesh is not None:
                p = mesh_path(vis.geometry.mesh.filename, name, urdf_path, package_paths)
                if p not in out:
                    out.append(p)
    return out


def _primitive(geometry) -> tuple[np.ndarray, np.ndarray] | None:
    if geometry.box is not None:
        m = trimesh.creation.box(extents=np.asarray(geometry.box.size, float))
    elif geometry.cylinder is not None:
        m = trimesh.creation.cylinder(radius=geometry.cylinder.radius, height=geometry.cylinder.length,
                                      sections=32)
    elif geometry.sphere is not None:
        m = trimesh.creation.icosphere(subdivisions=2, radius=geometry.sphere.radius)
    else:
        return None
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


def _scale_vector(scale, link: str = "?", urdf_path: Path | None = None) -> np.ndarray:
    if scale is None:
        return np.ones(3)
    s = np.atleast_1d(np.asarray(scale, float))
    s = np.full(3, s[0]) if s.size == 1 else s.reshape(3)
    if not np.all(np.isfinite(s)) or np.any(s == 0):
        # 0 flattens the mesh (diameter 0, empty masks); NaN/inf poison every vertex
        raise ConfigError(f"mesh scale of link '{link}' must be finite and non-zero, got "
                          f"{' '.join(f'{v:g}' for v in s)}", file=urdf_path, key=f"{link}.visual.mesh.scale")
    return s


def _check_origin(T, what: str, urdf_path: Path):
    """ConfigError unless a URDF origin (4, 4) is finite (yourdfpy accepts 'nan', 'inf')."""
    if T is not None and not np.all(np.isfinite(np.asarray(T, float))):
        raise ConfigError("origin must be finite numbers (xyz, rpy)", file=urdf_path, key=f"{what}.origin")


def _link_geometry(link, urdf_path: Path, package_paths) -> list[tuple[np.ndarray, np.ndarray]]:
    """Visual meshes of a link in the LINK frame [m]: list of (vertices (N, 3), faces (M, 3))."""
    out = []
    for vis in link.visuals:
        g = vis.geometry
        if g is None:
            continue
        _check_origin(vis.origin, f"{link.name}.visual", urdf_path)
        T_link_vis = np.eye(4) if vis.origin is None else np.asarray(vis.origin, float)
        if g.mesh is not None:
            path = mesh_path(g.mesh.filename, link.name, urdf_path, package_paths)
            try:
                v, f = _load_mesh_file(str(path), path.stat().st_mtime)
            except Exception as e:  # trimesh/pycollada raise many types on broken files
                raise InputError(f"cannot read mesh of link '{link.name}': {brief(str(e), 100)}",
                                 file=path) from None
            if len(f) == 0 or not np.all(np.isfinite(v)):
                # trimesh reads a text file or garbage named .stl as an empty mesh: the link
                # would vanish from every mask without a word
                raise InputError(f"mesh of link '{link.name}' has no triangles or non-finite "
                                 "vertices (not a mesh file?)", file=path)
            v = v * _scale_vector(g.mesh.scale, link.name, urdf_path)
        else:
            prim = _primitive(g)
            if prim is None:
                continue
            v, f = prim
        if len(f) == 0 or not np.all(np.isfinite(v)):
            raise ConfigError(f"visual geometry of link '{link.name}' is empty or not finite "
                              "(box/cylinder/sphere sizes)", file=urdf_path, key=f"{link.name}.visual")
        out.append((transform_points(T_link_vis, v), f))
    return out


def _merge(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """One mesh from (vertices, faces) parts: vertices stacked, face indices offset to match."""
    offs = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    return (np.concatenate([v for v, _ in parts]),
            np.concatenate([f + o for (_, f), o in zip(parts, offs)]))


# ----------------------------------------------------------------------------- URDF

def _load_urdf(urdf: Path):
    urdf = Path(urdf)
    if not urdf.exists():
        raise InputError("URDF not found", file=urdf)
    check_regular_file(urdf, "URDF")
    # yourdfpy logs its parse errors ("Start tag expected ...") to stderr and then raises a
    # less telling exception: keep its records and name the first one in our one-line error.
    records: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = records.append
    ylog = logging.getLogger("yourdfpy")
    ylog.addHandler(handler)
    propagate, ylog.propagate = ylog.propagate, False
    try:
        # Meshes are loaded here (not by yourdfpy) for package resolution and clear errors.
        robot = yourdfpy.URDF.load(str(urdf), load_meshes=False, build_scene_graph=True,
                                   filename_handler=lambda f: f)
    except Exception as e:  # lxml / yourdfpy parse errors
        why = records[0].getMessage() if records else str(e)
        raise InputError(f"cannot parse URDF: {why}", file=urdf) from None
    finally:
        ylog.removeHandler(handler)
        ylog.propagate = propagate
    for r in records:  # warnings of a URDF that did load
        log.warning("%s: %s", urdf, r.getMessage())
    for j in robot.robot.joints:
        _check_origin(j.origin, f"joint {j.name}", urdf)
    return robot


def rigid_links(robot, frame: str) -> list[str]:
    """Links joined to ``frame`` through fixed joints (either direction), ``frame`` first."""
    adj: dict[str, list[str]] = {}
    for j in robot.robot.joints:
        if j.type == "fixed":
            adj.setdefault(j.parent, []).append(j.child)
            adj.setdefault(j.child, []).append(j.parent)
    seen, order, stack = {frame}, [frame], [frame]
    while stack:
        for n in adj.get(stack.pop(), []):
            if n not in seen:
                seen.add(n)
                order.append(n)
                stack.append(n)
    return order


class ArticulatedModel:
    """A URDF link set whose mesh follows the joint configuration (forward kinematics).

    Link meshes are loaded once; ``model(joint_positions)`` returns an ObjectModel in ``frame``
    for one configuration (cached by configuration); the face array is the same for every
    configuration, so a MaskRenderer built once can render any configuration's vertices.
    Joints not given stay at 0 rad / 0 m.
    """

    def __init__(self, urdf: Path, frame: str, links: tuple | str = "rigid",
                 package_paths: dict | None = None, cache_size: int = 256):
        self.urdf_path = Path(urdf)
        self.robot = _load_urdf(self.urdf_path)
        self.frame = frame
        names = [l.name for l in self.robot.robot.links]
        if frame not in self.robot.link_map:
            raise ConfigError(f"object frame '{frame}' is not a link of the URDF "
                              f"(links: {', '.join(names[:12])}{', ...' if len(names) > 12 else ''})",
                              file=self.urdf_path, key="frame")
        if isinstance(links, str):
            if links == "rigid":
                selection = rigid_links(self.robot, frame)
            elif links == "all":
                selection = names
            else:
                selection = [s.strip() for s in links.split(",") if s.strip()]
        else:
            selection = list(links)
        unknown = [n for n in selection if n not in self.robot.link_map]
        if unknown:
            raise ConfigError(f"unknown link(s) {', '.join(unknown)}", file=self.urdf_path, key="links")
        pp = {k: Path(v) for k, v in dict(package_paths or {}).items()}
        self.joint_names = tuple(self.robot.actuated_joint_names)
        self._links, self._skipped, self._meshes = [], [], []
        for name in selection:
            geo = _link_geometry(self.robot.link_map[name], self.urdf_path, pp)
            if not geo:
                self._skipped.append(name)
                continue
            self._links.append(name)
            self._meshes.append(_merge(geo))
        if self._skipped:
            log.info("links without visual geometry skipped: %s", ", ".join(self._skipped))
        if not self._links:
            raise InputError(f"no visual geometry in the links {', '.join(selection)}", file=self.urdf_path)
        # the files whose content determines the model (hashed by ``process`` for resume)
        self.files = (self.urdf_path,) + tuple(link_mesh_files(self.robot, self._links, self.urdf_path, pp))
        self.faces = _merge(self._meshes)[1].astype(np.int64)
        self.faces.setflags(write=False)
        self._cache: dict = {}
        self._cache_size = cache_size

    @property
    def links(self) -> tuple[str, ...]:
        return tuple(self._links)

    def _cfg_key(self, joint_positions: dict | None) -> tuple:
        jp = dict(joint_positions or {})
        unknown = [k for k in jp if k not in self.joint_names]
        if unknown:
            raise InputError(f"unknown joint(s) {', '.join(unknown)} (URDF joints: "
                             f"{', '.join(self.joint_names)})", file=self.urdf_path)
        # 1e-9 rad resolution: equal configurations share one cache entry.
        return tuple(round(float(jp.get(n, 0.0)), 9) for n in self.joint_names)

    def vertices(self, joint_positions: dict | None = None) -> np.ndarray:
        """(N, 3) [m, object frame] vertices for a configuration {joint name: rad or m}."""
        key = self._cfg_key(joint_positions)
        if key in self._cache:
            return self._cache[key]
        self.robot.update_cfg(dict(zip(self.joint_names, key)))
        parts = []
        for name, (v, _) in zip(self._links, self._meshes):
            T = np.asarray(self.robot.get_transform(name, self.frame), float)   # T_frame_link
            parts.append(transform_points(T, v))
        verts = np.concatenate(parts)
        verts.setflags(write=False)
        if len(self._cache) >= self._cache_size:
            self._cache.pop(next(iter(self._cache)))
        self._cache[key] = verts
        return verts

    def model(self, joint_positions: dict | None = None) -> ObjectModel:
        """The ObjectModel of one configuration {joint name: position [rad or m]}."""
        return ObjectModel(self.vertices(joint_positions), self.faces, self.robot.robot.name or "object",
                           self.links, tuple(self._skipped), tuple(len(v) for v, _ in self._meshes),
                           tuple(len(f) for _, f in self._meshes))


def load_object_model(urdf: Path, frame: str, links: tuple | str = "rigid",
                      package_paths: dict | None = None,
                      joint_positions: dict | None = None) -> ObjectModel:
    """Merged visual mesh of ``links`` in the URDF link ``frame`` [m].

    links: "rigid" (fixed-joined to frame), "all", a comma-separated string or a tuple of names;
    package_paths: {package name: folder}; joint_positions: {joint: rad or m}, default all 0.
    Raises InputError (missing URDF/mesh, unresolvable package) or ConfigError (bad frame/links).
    """
    return ArticulatedModel(urdf, frame, links, package_paths).model(joint_positions)


def _spec_urdf(rig, spec) -> Path:
    if spec.urdf is None:
        raise ConfigError("the rig's object has no urdf", file=getattr(rig, "path", None), key="object.urdf")
    p = Path(spec.urdf)
    rig_path = getattr(rig, "path", None)
    if not p.is_absolute() and rig_path is not None and not p.exists():
        p = Path(rig_path).parent / p
    return p


def rig_articulated_model(rig, links: tuple | str | None = None) -> ArticulatedModel:
    """ArticulatedModel of a rig's ``object`` (ObjectSpec); ``links`` overrides the rig's."""
    spec = getattr(rig, "object", None)
    if spec is None:
        raise ConfigError("the rig has no 'object' section (urdf, frame, links)",
                          file=getattr(rig, "path", None), key="object")
    return ArticulatedModel(_spec_urdf(rig, spec), spec.frame, spec.links if links is None else links,
                            dict(spec.package_paths or ()))


def load_rig_model(rig) -> ObjectModel:
    """ObjectModel of a rig's ``object`` section (rig.object: ObjectSpec(urdf, frame, links, package_paths))."""
    return rig_articulated_model(rig).model()


# ----------------------------------------------------------------------------- joint states

class JointStates:
    """Joint positions per frame from a CSV: a ``frame`` or ``time_s`` column + one column per joint.

    Call with ``frame=`` (exact row of that frame) or ``time_s=`` (linear interpolation between
    rows; at most half a median sample interval beyond the first/last row). Values rad or m.
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        if not self.path.exists():
            raise InputError("joint-states CSV not found", file=self.path)
        # utf-8-sig: spreadsheet programs start CSVs with a byte-order mark
        text = read_text_input(self.path, "joint-states CSV")
        rows = [(n, r) for n, r in enumerate(csv.reader(io.StringIO(text, newline="")), start=1)
                if r and not r[0].lstrip().startswith("#")]
        if len(rows) < 2:
            raise InputError("joint-states CSV needs a header and at least one row", file=self.path)
        hline, header = rows[0][0], [h.strip() for h in rows[0][1]]
        dup = sorted({h for h in header if header.count(h) > 1})
        if dup:
            raise InputError(f"column(s) {', '.join(dup)} appear more than once in the header",
                             file=self.path, line=hline)
        if "frame" in header:
            self.key = "frame"
        elif "time_s" in header:
            self.key = "time_s"
        else:
            raise InputError("joint-states CSV needs a 'frame' or 'time_s' column", file=self.path, line=hline)
        ki = header.index(self.key)
        self.joints = tuple(h for i, h in enumerate(header) if i != ki)
        if not self.joints:
            raise InputError("joint-states CSV has no joint columns", file=self.path, line=hline)
        data = []
        for n, r in rows[1:]:
            if len(r) != len(header):
                raise InputError(f"{len(r)} fields, header has {len(header)}", file=self.path, line=n)
            try:
                vals = [float(x) for x in r]
            except ValueError:
                raise InputError("non-numeric value", file=self.path, line=n) from None
            bad = [header[i] for i, v in enumerate(vals) if not np.isfinite(v)]
            if bad:
                raise InputError(f"non-finite value (nan/inf) in column {bad[0]}", file=self.path, line=n)
            if data and vals[ki] <= data[-1][ki]:
                # unsorted rows are a wrong or merged log, not something to sort silently
                what = "duplicate" if vals[ki] == data[-1][ki] else "decreasing"
                raise InputError(f"{what} {self.key} {vals[ki]:g} (previous row: {data[-1][ki]:g}; "
                                 "rows must be in increasing order)", file=self.path, line=n)
            data.append(vals)
        a = np.asarray(data, float)
        self._k = a[:, ki]
        self._q = np.delete(a, ki, axis=1)
        self._frames = {int(round(k)): i for i, k in enumerate(self._k)} if self.key == "frame" else None
        dt = np.diff(self._k)
        self._tol = 0.5 * float(np.median(dt)) if len(dt) else 0.0

    def __call__(self, frame: int | None = None, time_s: float | None = None) -> dict[str, float]:
        if self.key == "frame":
            if frame is None:
                raise InputError("joint states are indexed by frame; no frame given", file=self.path)
            i = self._frames.get(int(frame))
            if i is None:
                raise InputError("no joint-state row for this frame", file=self.path, frame=int(frame))
            return dict(zip(self.joints, map(float, self._q[i])))
        if time_s is None:
            raise InputError("joint states are indexed by time_s; no time given", file=self.path, frame=frame)
        t = float(time_s)
        if t < self._k[0] - self._tol or t > self._k[-1] + self._tol:
            raise InputError(f"time {t:.3f} s outside the joint states ({self._k[0]:.3f}..{self._k[-1]:.3f} s)",
                             file=self.path, frame=frame)
        q = [np.interp(t, self._k, self._q[:, j]) for j in range(self._q.shape[1])]
        return dict(zip(self.joints, map(float, q)))


def load_joint_states(path: Path) -> JointStates:
    """Callable ``(frame=, time_s=) -> {joint: position}`` from a joint-states CSV (see JointStates)."""
    return JointStates(path)


# ----------------------------------------------------------------------------- geometry

def load_mesh_model(path: str | Path, *, scale: float = 1.0):
    """ObjectModel from one mesh file (STL/PLY/OBJ), vertices times ``scale`` (e.g. 0.001 for
    a mm file -> metres; 1 keeps the file's unit). Missing, unreadable or empty files are
    InputErrors naming the file."""
    path = Path(path)
    if not path.exists():
        raise InputError("object mesh not found", file=path)
    check_regular_file(path, "object mesh")
    try:
        mesh = trimesh.load_mesh(str(path), process=False)
    except Exception as e:  # trimesh raises many types for unreadable files
        raise InputError(f"cannot read mesh ({e})", file=path) from None
    if not hasattr(mesh, "faces") or len(mesh.faces) == 0:
        raise InputError("mesh has no triangles", file=path)
    return ObjectModel(np.asarray(mesh.vertices, float) * scale, np.asarray(mesh.faces, np.int64),
                       path.stem, (path.stem,))


def sample_surface(model: ObjectModel, n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) [m, object frame] points sampled uniformly on the surface (area-weighted), seeded."""
    pts, _ = trimesh.sample.sample_surface(model.to_trimesh(), int(n), seed=seed)
    return np.asarray(pts, float)


def diameter(vertices: np.ndarray) -> float:
    """Largest distance between two vertices (N, 3) [any unit], exact.

    The farthest pair lies on the convex hull, so the exact pairwise maximum is taken over the
    hull vertices only (in chunks); degenerate (flat) sets fall back to all vertices.
    """
    v = np.unique(np.asarray(vertices, float).reshape(-1, 3), axis=0)
    if len(v) < 2:
        return 0.0
    try:
        v = v[ConvexHull(v).vertices]
    except (QhullError, ValueError):
        pass  # coplanar/collinear: exact search over all vertices
    best = 0.0
    for i in range(0, len(v), 1024):
        d = ((v[i:i + 1024, None, :] - v[None, :, :]) ** 2).sum(-1)
        best = max(best, float(d.max()))
    return float(np.sqrt(best))


def models_info_entry(model: ObjectModel) -> dict:
    """BOP models_info entry [mm]: diameter, min_x/y/z, size_x/y/z."""
    v_mm = model.vertices * 1000.0
    if not np.all(np.isfinite(v_mm)) or len(v_mm) < 2:
        raise InputError(f"object model '{model.name}' has non-finite or too few vertices")
    lo, hi = v_mm.min(0), v_mm.max(0)
    d = diameter(v_mm)
    if not d > 0:   # every ADD threshold is a fraction of the diameter
        raise InputError(f"object model '{model.name}' has diameter 0 (degenerate mesh or scale)")
    return {"diameter": d, "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
            "size_x": float(hi[0] - lo[0]), "size_y": float(hi[1] - lo[1]), "size_z": float(hi[2] - lo[2])}


def write_bop_models(dataset_dir: Path, model: ObjectModel, obj_id: int = 1) -> Path:
    """Write ``DATASET/models/obj_<id:06d>.ply`` (binary PLY, millimetres, vertex normals) and
    update ``models_info.json``. Files are replaced atomically. Returns the PLY path."""
    if int(obj_id) < 1:
        raise InputError(f"BOP object ids (--obj-id) are positive integers, got {obj_id}")
    models = Path(dataset_dir) / "models"
    models.mkdir(parents=True, exist_ok=True)
    info_p = models / "models_info.json"
    # read (and check) the existing models_info.json before anything is replaced
    info = load_json(info_p, keys_to_int=False) if info_p.exists() else {}
    if not isinstance(info, dict):
        raise ConfigError("models_info.json must be a JSON object {obj_id: info}", file=info_p)
    entry = models_info_entry(model)   # checked (finite, diameter > 0) before any file is written
    mesh = trimesh.Trimesh(model.vertices * 1000.0, model.faces, process=False)
    data = trimesh.exchange.ply.export_ply(mesh, encoding="binary", vertex_normal=True)
    ply = models / f"obj_{obj_id:06d}.ply"
    with atomic_write(ply, "wb") as f:
        f.write(data)
    info[str(obj_id)] = entry
    save_json(info_p, info)
    return ply
