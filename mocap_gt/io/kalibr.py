"""Kalibr YAML files: camchain (cameras) and calibration targets (aprilgrid, checkerboard).

Camchain, as ``kalibr_calibrate_cameras`` writes it (keys sorted, flow-style lists)::

    cam0:
      cam_overlaps: []
      camera_model: pinhole            # pinhole | ds | eucm   (omni: not supported here)
      distortion_coeffs: [k1, k2, k3, k4]
      distortion_model: equidistant    # radtan | equidistant | none   (fov: not supported here)
      intrinsics: [fu, fv, pu, pv]     # ds: [xi, alpha, fu, fv, pu, pv]; eucm: [alpha, beta, fu, fv, pu, pv]
      resolution: [width, height]
      rostopic: /cam0/image_raw

camera_model + distortion_model map to :class:`mocap_gt.core.camera.Camera` models:
pinhole+radtan -> "pinhole-radtan", pinhole+equidistant -> "pinhole-equi", pinhole+none ->
"pinhole", ds+none -> "ds", eucm+none -> "eucm". Extension that Kalibr itself does NOT read:
pinhole+radtan8 -> "pinhole-radtan8" with distortion_coeffs [k1, k2, p1, p2, k3, k4, k5, k6]
(OpenCV's rational model, cv2 order); Kalibr users should use the 4-parameter models. As Kalibr's reader, fu, fv, pu, pv must be YAML
floats >= 0 (``500`` is refused, write ``500.0``) and resolution two ints. Floats are written
with repr precision, so write then read gives the identical Camera.

Targets: see :class:`AprilGridTarget` and :class:`CheckerboardTarget`.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from ..core.camera import Camera
from ..core.errors import ConfigError, InputError
from .fileio import atomic_write, brief, load_yaml

_TO_MODEL = {("pinhole", "radtan"): "pinhole-radtan", ("pinhole", "equidistant"): "pinhole-equi",
             ("pinhole", "none"): "pinhole", ("ds", "none"): "ds", ("eucm", "none"): "eucm",
             # extension, NOT read by Kalibr: OpenCV's 8-coefficient rational model
             ("pinhole", "radtan8"): "pinhole-radtan8"}
_FROM_MODEL = {v: k for k, v in _TO_MODEL.items()}
FOCAL_RANGE_PX = (1.0, 1e6)     # accepted focal lengths fu, fv [px]
MAX_RESOLUTION_PX = 32768       # accepted image width/height [px]
_N_INTR = {"pinhole": 4, "omni": 5, "ds": 6, "eucm": 6}
_N_DIST = {"radtan": 4, "equidistant": 4, "fov": 1, "none": 0, "radtan8": 8}


def _load_yaml(path: Path, what: str):
    data = load_yaml(path, what)
    if not isinstance(data, dict):
        raise ConfigError(f"{what} must be a YAML mapping", file=path)
    return data


def _dump_yaml(data: dict, path: Path, header: str | None = None) -> Path:
    """Write like Kalibr (yaml.dump, sorted keys, flow lists, no wrapping), via a temp file."""
    path = Path(path)
    with atomic_write(path) as f:
        if header:
            f.write(header)
        yaml.safe_dump(data, f, default_flow_style=None, width=2147483647)
    return path


def _is_float(v) -> bool:
    return isinstance(v, float) and math.isfinite(v)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


# ---------------------------------------------------------------------------- camchain
@dataclass(frozen=True, eq=False)  # numpy field: compare explicitly
class CamchainEntry:
    """One camera of a camchain: its name (cam0, ...), Camera, rostopic, cam_overlaps and
    T_cn_cnm1 (4, 4) [m] (camera n-1 -> camera n) or None, other keys kept in ``extra``."""

    name: str
    camera: Camera
    rostopic: str = "/cam0/image_raw"
    cam_overlaps: tuple[int, ...] = ()
    T_cn_cnm1: np.ndarray | None = None
    extra: dict = field(default_factory=dict)


def camera_from_kalibr(d, *, file=None, name: str = "cam0") -> Camera:
    """A Camera from one camchain camera mapping (checks as Kalibr's ConfigReader)."""

    def err(key, msg):
        return ConfigError(msg, file=file, key=f"{name}.{key}")

    if not isinstance(d, dict):
        raise ConfigError("must be a mapping of camera parameters", file=file, key=name)
    for k in ("camera_model", "intrinsics", "resolution"):
        if k not in d:
            raise err(k, "missing")
    cm = d["camera_model"]
    if cm not in _N_INTR:
        raise err("camera_model", f"must be one of pinhole, omni, eucm, ds; got {brief(cm)}")
    dm = d.get("distortion_model", "none")
    if dm not in _N_DIST:
        raise err("distortion_model", f"must be one of radtan, equidistant, fov, none, radtan8 "
                                        f"(radtan8: this project's extension); got {brief(dm)}")
    intr = d["intrinsics"]
    if not isinstance(intr, list) or len(intr) != _N_INTR[cm]:
        raise err("intrinsics", f"camera_model {cm} needs a list of {_N_INTR[cm]} values, got {brief(intr)}")
    if not all(_is_num(v) for v in intr):
        raise err("intrinsics", f"values must be numbers, got {brief(intr)}")
    # Kalibr: "focal length / principle point" must be floats (isinstance float) and >= 0
    for label, v in zip(("fu", "fv", "pu", "pv"), intr[-4:]):
        if not _is_float(v):
            raise err("intrinsics", f"{label} must be a YAML float (e.g. {v}.0), got {brief(v)}")
        if v < 0:
            raise err("intrinsics", f"{label} must be >= 0, got {brief(v)}")
    if intr[-4] == 0 or intr[-3] == 0:
        raise err("intrinsics", "focal lengths must be > 0")
    for label, v in zip(("fu", "fv"), intr[-4:-2]):
        # no lens is outside 1 px .. 1e6 px (1e-300 would overflow every projection)
        if not FOCAL_RANGE_PX[0] <= v <= FOCAL_RANGE_PX[1]:
            raise err("intrinsics", f"{label} = {v!r} px is not a focal length (expected "
                                    f"{FOCAL_RANGE_PX[0]:g} to {FOCAL_RANGE_PX[1]:g} px)")
    if cm == "ds" and not 0.0 <= intr[1] < 1.0:
        raise err("intrinsics", f"ds alpha must be in [0, 1), got {brief(intr[1])}")
    if cm == "eucm":
        if not 0.0 <= intr[0] < 1.0:
            raise err("intrinsics", f"eucm alpha must be in [0, 1), got {brief(intr[0])}")
        if intr[1] < 0.0:
            raise err("intrinsics", f"eucm beta must be >= 0, got {brief(intr[1])}")
    dist = d.get("distortion_coeffs", [])
    if dist is None:
        dist = []
    if not isinstance(dist, list) or len(dist) != _N_DIST[dm] or not all(_is_num(v) for v in dist):
        raise err("distortion_coeffs",
                  f"distortion_model {dm} needs a list of {_N_DIST[dm]} numbers, got {brief(dist)}")
    res = d["resolution"]
    if (not isinstance(res, list) or len(res) != 2 or not all(_is_int(v) for v in res)
            or min(res) <= 0):
        raise err("resolution", f"must be [width, height], two positive ints, got {brief(res)}")
    if max(res) > MAX_RESOLUTION_PX:
        raise err("resolution", f"{res[0]}x{res[1]} is larger than any camera "
                                f"(at most {MAX_RESOLUTION_PX} px a side)")
    model = _TO_MODEL.get((cm, dm))
    if model is None:
        raise err("distortion_model" if cm in ("pinhole", "ds", "eucm") else "camera_model",
                  f"Kalibr model {cm}-{dm} is not supported (supported: "
                  + ", ".join(_TO_MODEL.values()) + ")")
    try:
        return Camera(model, tuple(float(v) for v in intr), tuple(float(v) for v in dist),
                      (int(res[0]), int(res[1])))
    except InputError as e:
        raise ConfigError(e.message, file=file, key=name) from None


def camera_to_kalibr(camera: Camera, rostopic: str = "/cam0/image_raw",
                     cam_overlaps=()) -> dict:
    """The camchain mapping of one camera (Python floats/ints, Kalibr's keys)."""
    cm, dm = _FROM_MODEL[camera.model]
    return {"cam_overlaps": [int(i) for i in cam_overlaps], "camera_model": cm,
            "distortion_coeffs": [float(v) for v in camera.distortion], "distortion_model": dm,
            "intrinsics": [float(v) for v in camera.intrinsics],
            "resolution": [int(camera.resolution[0]), int(camera.resolution[1])],
            "rostopic": str(rostopic)}


_CAM_KEYS = ("cam_overlaps", "camera_model", "distortion_coeffs", "distortion_model",
             "intrinsics", "resolution", "rostopic", "T_cn_cnm1")
_KNOWN_CAM_KEYS = set(_CAM_KEYS) | {"T_cam_imu", "timeshift_cam_imu", "line_delay"}


def read_camchain_entries(path: str | Path) -> list[CamchainEntry]:
    """All cameras of a camchain YAML, in order cam0, cam1, ..."""
    path = Path(path)
    data = _load_yaml(path, "camchain")
    names = sorted((k for k in data if isinstance(k, str) and k.startswith("cam")
                    and k[3:].isdigit()), key=lambda k: int(k[3:]))
    if not names:
        raise ConfigError("no camera (expected key cam0)", file=path, key="cam0")
    if names != [f"cam{i}" for i in range(len(names))]:
        raise ConfigError(f"cameras must be numbered cam0, cam1, ... without gaps, got {names}",
                          file=path, key=names[-1])
    for k in data:
        if k not in names:
            warnings.warn(f"{path}: unknown top-level key '{k}' ignored", stacklevel=2)
    out = []
    for i, name in enumerate(names):
        d = data[name]
        cam = camera_from_kalibr(d, file=path, name=name)
        topic = d.get("rostopic", f"/{name}/image_raw")
        if not isinstance(topic, str):
            raise ConfigError(f"must be a string, got {brief(topic)}", file=path, key=f"{name}.rostopic")
        ov = d.get("cam_overlaps", []) or []
        if not isinstance(ov, list) or not all(_is_int(v) and 0 <= v < len(names) and v != i
                                               for v in ov):
            raise ConfigError(f"must be a list of other camera indices, got {brief(ov)}", file=path,
                              key=f"{name}.cam_overlaps")
        T = d.get("T_cn_cnm1")
        if T is not None:
            A = np.asarray(T, dtype=object)
            if (A.shape != (4, 4) or not all(_is_num(v) for v in A.ravel())):
                raise ConfigError("must be a 4x4 list of lists of numbers", file=path,
                                  key=f"{name}.T_cn_cnm1")
            T = A.astype(float)
            if not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6) or \
                    not np.allclose(T[3], [0, 0, 0, 1]):
                raise ConfigError("is not a rigid transform", file=path, key=f"{name}.T_cn_cnm1")
        elif i > 0:
            warnings.warn(f"{path}: {name} has no T_cn_cnm1", stacklevel=2)
        for k in d:
            if k not in _KNOWN_CAM_KEYS:
                warnings.warn(f"{path}: unknown key '{name}.{k}' kept", stacklevel=2)
        # T_cam_imu, timeshift_cam_imu, line_delay (other Kalibr tools) and unknown keys
        extra = {k: v for k, v in d.items() if k not in _CAM_KEYS}
        out.append(CamchainEntry(name, cam, topic, tuple(ov), T, extra))
    return out


def read_camchain(path: str | Path, camera: int | str = 0) -> Camera:
    """The Camera ``camera`` (index or name, default cam0) of a Kalibr camchain YAML."""
    entries = read_camchain_entries(path)
    name = camera if isinstance(camera, str) else f"cam{camera}"
    for e in entries:
        if e.name == name:
            return e.camera
    raise ConfigError(f"no camera {name} (file has {', '.join(e.name for e in entries)})",
                      file=path, key=name)


def write_camchain(path: str | Path, cameras, rostopics=None) -> Path:
    """Write a camchain YAML as Kalibr does.

    cameras: a Camera, a list of Cameras, or a list of CamchainEntry (keeps topics, overlaps,
    baselines, extra keys). rostopics: optional list, default /camN/image_raw.
    """
    if isinstance(cameras, (Camera, CamchainEntry)):
        cameras = [cameras]
    data = {}
    for i, c in enumerate(cameras):
        name = f"cam{i}"
        if isinstance(c, CamchainEntry):
            d = camera_to_kalibr(c.camera, c.rostopic, c.cam_overlaps)
            d.update(c.extra)
            if c.T_cn_cnm1 is not None:
                d["T_cn_cnm1"] = [[float(v) for v in row] for row in np.asarray(c.T_cn_cnm1)]
        else:
            topic = rostopics[i] if rostopics else f"/{name}/image_raw"
            d = camera_to_kalibr(c, topic)
        data[name] = d
    return _dump_yaml(data, Path(path))


# ---------------------------------------------------------------------------- targets
@dataclass(frozen=True)
class AprilGridTarget:
    """Kalibr aprilgrid (tag36h11, 2-bit black border).

    tag_rows, tag_cols: tags along y and x; tag_size: tag edge incl. the black border [m];
    tag_spacing: gap / tag_size (unitless). Target frame: origin at the outer bottom-left corner
    of tag 0, x right (+cols), y up (+rows), z = x cross y (out of the printed page); ids row-major
    from the bottom-left.
    """

    tag_rows: int
    tag_cols: int
    tag_size: float
    tag_spacing: float
    target_type: str = field(default="aprilgrid", init=False)

    @property
    def n_tags(self) -> int:
        return self.tag_rows * self.tag_cols

    @property
    def pitch(self) -> float:
        """Distance between neighbouring tag origins [m] = (1 + tag_spacing) * tag_size."""
        return (1.0 + self.tag_spacing) * self.tag_size

    def tag_corners(self, tag_id: int) -> np.ndarray:
        """(4, 3) [m] corners of one tag in the target frame, Kalibr order j = 0 BL, 1 BR, 2 TR,
        3 TL (counter-clockwise, y up): P = (X0 + dx_j, Y0 + dy_j, 0), X0 = (id % cols) * pitch,
        Y0 = (id // cols) * pitch."""
        if not 0 <= tag_id < self.n_tags:
            raise KeyError(f"tag {tag_id} is not on a {self.tag_rows}x{self.tag_cols} aprilgrid")
        x0 = (tag_id % self.tag_cols) * self.pitch
        y0 = (tag_id // self.tag_cols) * self.pitch
        s = self.tag_size
        return np.array([[x0, y0, 0.0], [x0 + s, y0, 0.0], [x0 + s, y0 + s, 0.0], [x0, y0 + s, 0.0]])

    def object_points(self) -> dict[int, np.ndarray]:
        """tag id -> (4, 3) [m] corners in the target frame (Kalibr order, see tag_corners)."""
        return {i: self.tag_corners(i) for i in range(self.n_tags)}

    def point_index(self, tag_id: int, corner: int) -> int:
        """Kalibr's grid point index of a tag corner (row-major over 2*rows x 2*cols points)."""
        tc, tr = tag_id % self.tag_cols, tag_id // self.tag_cols
        c2 = 2 * self.tag_cols
        return (2 * tr) * c2 + 2 * tc + (0, 1, c2 + 1, c2)[corner]

    def to_kalibr(self) -> dict:
        return {"target_type": "aprilgrid", "tagCols": int(self.tag_cols),
                "tagRows": int(self.tag_rows), "tagSize": float(self.tag_size),
                "tagSpacing": float(self.tag_spacing)}


@dataclass(frozen=True)
class CheckerboardTarget:
    """Checkerboard with rows x cols **inner** corners (Kalibr targetRows, targetCols).

    row_spacing: distance between corner rows [m] (along y); col_spacing: between corner
    columns [m] (along x). Target frame: origin at the first inner corner, x along a row, y
    along a column, z = x cross y.
    """

    rows: int
    cols: int
    row_spacing: float
    col_spacing: float
    target_type: str = field(default="checkerboard", init=False)

    @property
    def n_points(self) -> int:
        return self.rows * self.cols

    @property
    def pattern_size(self) -> tuple[int, int]:
        """(points per row, points per column) = (cols, rows), the patternSize of
        cv2.findChessboardCorners."""
        return (self.cols, self.rows)

    def object_points(self) -> np.ndarray:
        """(rows * cols, 3) [m] in cv2.findChessboardCorners(img, (cols, rows)) order: row by
        row, point r * cols + c = (c * col_spacing, r * row_spacing, 0).

        Kalibr stores point r * cols + c as (r * rowSpacing, c * colSpacing, 0), i.e. with x
        and y swapped: the same board in a mirrored target frame; intrinsics are the same.
        """
        r, c = np.meshgrid(np.arange(self.rows), np.arange(self.cols), indexing="ij")
        return np.stack([c.ravel() * self.col_spacing, r.ravel() * self.row_spacing,
                         np.zeros(self.n_points)], axis=1)

    def to_kalibr(self) -> dict:
        return {"target_type": "checkerboard", "targetRows": int(self.rows),
                "targetCols": int(self.cols), "rowSpacingMeters": float(self.row_spacing),
                "colSpacingMeters": float(self.col_spacing)}


def target_from_dict(data, file=None) -> AprilGridTarget | CheckerboardTarget:
    """A target from a Kalibr target mapping; checks types and ranges as Kalibr does."""

    def err(key, msg):
        return ConfigError(msg, file=file, key=key)

    if not isinstance(data, dict):
        raise ConfigError("target file must be a YAML mapping", file=file)
    tt = data.get("target_type")
    if tt is None:
        raise err("target_type", "missing (aprilgrid or checkerboard)")
    if tt == "circlegrid":
        raise err("target_type", "circlegrid targets are not supported (use aprilgrid or checkerboard)")
    if tt not in ("aprilgrid", "checkerboard"):
        raise err("target_type", f"must be aprilgrid or checkerboard, got {brief(tt)}")
    if tt == "aprilgrid":
        keys = ("tagCols", "tagRows", "tagSize", "tagSpacing")
    else:
        keys = ("targetRows", "targetCols", "rowSpacingMeters", "colSpacingMeters")
    for k in data:
        if k not in keys and k != "target_type":
            warnings.warn(f"{file}: unknown key '{k}' ignored", stacklevel=3)
    vals = {}
    for k in keys:
        if k not in data:
            raise err(k, "missing")
        v = data[k]
        if k in ("tagCols", "tagRows", "targetRows", "targetCols"):
            if not _is_int(v):
                raise err(k, f"must be an integer, got {brief(v)}")
            if v < 3:
                raise err(k, f"must be >= 3, got {v}")
        else:
            if not _is_float(v):
                raise err(k, f"must be a YAML float (e.g. {v}.0), got {brief(v)}"
                          if _is_int(v) else f"must be a float, got {brief(v)}")
            if v <= 0:
                raise err(k, f"must be > 0, got {v}")
        vals[k] = v
    if tt == "aprilgrid":
        if vals["tagSpacing"] > 1.0:
            raise err("tagSpacing", f"is the gap as a fraction of tagSize, must be <= 1, got "
                                    f"{vals['tagSpacing']} (metres given instead of a ratio?)")
        return AprilGridTarget(vals["tagRows"], vals["tagCols"], vals["tagSize"], vals["tagSpacing"])
    return CheckerboardTarget(vals["targetRows"], vals["targetCols"], vals["rowSpacingMeters"],
                              vals["colSpacingMeters"])


def read_target(path: str | Path) -> AprilGridTarget | CheckerboardTarget:
    """Read a Kalibr target YAML (aprilgrid or checkerboard)."""
    path = Path(path)
    return target_from_dict(_load_yaml(path, "target file"), file=path)


def write_target(target: AprilGridTarget | CheckerboardTarget, path: str | Path) -> Path:
    """Write a target YAML with Kalibr's keys."""
    return _dump_yaml(target.to_kalibr(), Path(path))


def load_camera(path: Path):
    """cam0 of a Kalibr camchain YAML; InputError when the file is missing or malformed."""
    path = Path(path)
    if not path.exists():
        raise InputError("camera file not found", file=path)
    return read_camchain(path)

