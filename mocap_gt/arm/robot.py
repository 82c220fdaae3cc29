"""Robot description (YAML) and the controller's pose logs.

Robot YAML (see ``mocap_gt/data/robots/gp7.yaml``)::

    name: GP7 (nominal)
    axes: [S, L, U, R, B, T]           # names of axes 1..6
    pulses_per_degree: [6 floats]      # motor pulses per joint degree, axis 1..6 (sign included)
    home_pulses: [6 ints]              # axes 1-3 are held here by the plan
    dh:                                # optional, standard Denavit-Hartenberg, one row per axis:
      - {a: 0.040, alpha_deg: -90, d: 0.330, theta_offset_deg: 0}   # a, d [m]
    T_flange_ee: [16 floats]           # optional, row-major, translation [m]; default identity

The DH table only drives the simulator and the ``pulses`` fallback of :func:`read_pose_log`;
a real controller's Cartesian log is more accurate than a nominal DH model.

Pose log (CSV with a header; one row per frame; ``#`` lines are comments). Columns, any order:

* ``im_id`` (optional; default the row number) and ``image`` (optional file name);
* Cartesian: ``x, y, z`` [mm] and ``rx, ry, rz`` [deg] of the end-effector in the robot base;
  the rotation is, by default, the z-y-x convention of the original work (Yaskawa's Rx/Ry/Rz):
  ``R_base_ee = Rz(rz) @ Ry(ry) @ Rx(rx)`` (rotations about the fixed base axes x, then y, then z;
  scipy ``Rotation.from_euler("ZYX", [rz, ry, rx], degrees=True)``). Other controllers: pass an
  ``euler`` sequence in scipy's notation whose letters name the angle columns, e.g. ``"XYZ"``
  gives ``Rx(rx) @ Ry(ry) @ Rz(rz)``, ``"zyx"`` (extrinsic) gives ``Rx(rx) @ Ry(ry) @ Rz(rz)``;
* or a matrix: ``t00 .. t33`` (16 values of T_base_ee row-major, translation [mm]);
* or joints only: ``a1 .. a6`` [pulses], converted by the robot YAML's factors and DH table.
"""
from __future__ import annotations

import csv
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..core.errors import ConfigError, InputError
from ..core.geometry import make_T
from ..io.fileio import check_csv_header, load_yaml, open_text_input

N_AXES = 6
CART_COLS = ("x", "y", "z", "rx", "ry", "rz")
MAT_COLS = tuple(f"t{r}{c}" for r in range(4) for c in range(4))
PULSE_COLS = tuple(f"a{i}" for i in range(1, N_AXES + 1))
DEFAULT_EULER = "ZYX"


@dataclass(frozen=True)
class DHRow:
    """One standard DH row: a, d [m]; alpha, theta_offset [rad]."""

    a: float
    alpha: float
    d: float
    theta_offset: float


@dataclass(frozen=True)
class Robot:
    name: str
    axes: tuple[str, ...]
    pulses_per_degree: tuple[float, ...]   # (6,) pulses per joint degree
    home_pulses: tuple[int, ...]           # (6,)
    dh: tuple[DHRow, ...] | None
    T_flange_ee: np.ndarray                # (4, 4) [m]
    path: Path | None = None

    def pulses_to_rad(self, pulses) -> np.ndarray:
        """Joint angles [rad] (N, 6) or (6,) from motor pulses of the same shape."""
        p = np.asarray(pulses, float)
        return np.deg2rad(p / np.asarray(self.pulses_per_degree, float))

    def rad_to_pulses(self, q) -> np.ndarray:
        """Motor pulses (rounded to int) from joint angles [rad]."""
        return np.rint(np.rad2deg(np.asarray(q, float)) * np.asarray(self.pulses_per_degree)).astype(np.int64)

    def forward(self, pulses) -> np.ndarray:
        """T_base_ee (4, 4) [m] from one pulse target (6,) by the DH table (or (N, 4, 4) for (N, 6))."""
        if self.dh is None:
            raise ConfigError("robot has no 'dh' table: cannot compute poses from pulses", file=self.path)
        p = np.asarray(pulses, float)
        if p.ndim == 2:
            return np.stack([self.forward(row) for row in p])
        q = self.pulses_to_rad(p)
        T = np.eye(4)
        for qi, row in zip(q, self.dh):
            T = T @ dh_transform(row, qi)
        return T @ self.T_flange_ee


def dh_transform(row: DHRow, q: float) -> np.ndarray:
    """Standard DH link transform T_{i-1}_i: Rz(theta) Tz(d) Tx(a) Rx(alpha), theta = q + offset."""
    th = q + row.theta_offset
    ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(row.alpha), np.sin(row.alpha)
    return np.array([[ct, -st * ca, st * sa, row.a * ct],
                     [st, ct * ca, -ct * sa, row.a * st],
                     [0.0, sa, ca, row.d],
                     [0.0, 0.0, 0.0, 1.0]])


def default_robot_path() -> Path:
    """The nominal GP7 description shipped with the package."""
    return Path(__file__).resolve().parents[1] / "data" / "robots" / "gp7.yaml"


def _floats(data, key, n, path):
    v = data.get(key)
    try:
        arr = [float(x) for x in v]
    except (TypeError, ValueError):
        raise ConfigError(f"expected a list of {n} numbers", file=path, key=key) from None
    if len(arr) != n:
        raise ConfigError(f"expected {n} values, got {len(arr)}", file=path, key=key)
    return arr


def read_yaml(path: Path):
    """The YAML of a robot/pose/hand-eye file through the project's safe loader (size cap,
    alias-expansion limit); InputError/ConfigError (file, line) in one line."""
    return load_yaml(path, "file")


def read_csv_lines(path: Path) -> list[str]:
    """Non-empty, non-comment lines of a text CSV; InputError if it is not text."""
    try:
        with open_text_input(path, "CSV file") as f:
            lines = [ln for ln in f if ln.strip() and not ln.lstrip().startswith("#")]
        if lines:
            check_csv_header(next(csv.reader(lines[:1])), path)
        return lines
    except UnicodeDecodeError:
        raise InputError("not a text (CSV) file", file=path) from None
    except OSError as e:
        raise InputError(f"cannot read: {e.strerror}", file=path) from None


def load_robot(path: str | Path | None = None) -> Robot:
    """Read a robot YAML (default: the shipped nominal GP7)."""
    path = default_robot_path() if path is None else Path(path)
    if not path.exists():
        raise InputError("robot YAML not found", file=path)
    data = read_yaml(path)
    if not isinstance(data, dict):
        raise ConfigError("expected a mapping", file=path)
    ppd = _floats(data, "pulses_per_degree", N_AXES, path)
    if any(v == 0 for v in ppd):
        raise ConfigError("pulses_per_degree must be non-zero", file=path, key="pulses_per_degree")
    home = data.get("home_pulses", [0] * N_AXES)
    home = [int(round(v)) for v in _floats({"home_pulses": home}, "home_pulses", N_AXES, path)]
    axes = tuple(str(a) for a in data.get("axes", [f"axis{i}" for i in range(1, N_AXES + 1)]))
    dh = None
    if data.get("dh") is not None:
        rows = data["dh"]
        if not isinstance(rows, list) or len(rows) != N_AXES:
            raise ConfigError(f"expected {N_AXES} DH rows", file=path, key="dh")
        dh_rows = []
        for i, r in enumerate(rows):
            try:
                dh_rows.append(DHRow(float(r["a"]), np.deg2rad(float(r["alpha_deg"])), float(r["d"]),
                                     np.deg2rad(float(r.get("theta_offset_deg", 0.0)))))
            except (KeyError, TypeError, ValueError):
                raise ConfigError("DH row needs numbers a, alpha_deg, d (theta_offset_deg optional)",
                                  file=path, key=f"dh[{i}]") from None
        dh = tuple(dh_rows)
    T_fe = np.eye(4)
    if data.get("T_flange_ee") is not None:
        T_fe = np.asarray(_floats(data, "T_flange_ee", 16, path)).reshape(4, 4)
    return Robot(str(data.get("name", path.stem)), axes, tuple(ppd), tuple(home), dh, T_fe, path)


def euler_matrix(rx_ry_rz_deg, euler: str = DEFAULT_EULER) -> np.ndarray:
    """Rotation(s) from (rx, ry, rz) [deg] angles (3,) or (N, 3).

    ``euler``: 3 letters of scipy's notation (upper case intrinsic, lower case extrinsic); each
    letter also names the angle used for it, so the default ``"ZYX"`` is
    ``Rz(rz) @ Ry(ry) @ Rx(rx)``.
    """
    a = np.asarray(rx_ry_rz_deg, float)
    seq = str(euler)
    if len(seq) != 3 or not (seq.isupper() or seq.islower()) or set(seq.lower()) - set("xyz") \
            or seq.lower()[0] == seq.lower()[1] or seq.lower()[1] == seq.lower()[2]:
        raise InputError(f"bad Euler sequence '{euler}' (3 letters of xyz, all upper = intrinsic "
                         "or all lower = extrinsic)", key="euler")
    idx = ["xyz".index(ch) for ch in seq.lower()]
    return Rotation.from_euler(seq, a[..., idx], degrees=True).as_matrix()


def matrix_to_euler(R: np.ndarray, euler: str = DEFAULT_EULER) -> np.ndarray:
    """(rx, ry, rz) [deg] of a rotation (3, 3) or (N, 3, 3) in the given convention (inverse of euler_matrix)."""
    seq = str(euler)
    with warnings.catch_warnings():
        # at gimbal lock scipy sets the third angle to 0: still an exact representation of R
        warnings.simplefilter("ignore", UserWarning)
        ang = Rotation.from_matrix(R).as_euler(seq, degrees=True)
    out = np.empty_like(ang)
    for k, ch in enumerate(seq.lower()):
        out[..., "xyz".index(ch)] = ang[..., k]
    return out


@dataclass(frozen=True)
class PoseLog:
    """Robot poses read from a log. T_base_ee: (N, 4, 4) [m]; im_ids (N,); images: file names or ''."""

    im_ids: tuple[int, ...]
    images: tuple[str, ...]
    T_base_ee: np.ndarray
    pulses: np.ndarray | None  # (N, 6) when the log has them


def read_pose_log(path: str | Path, *, euler: str = DEFAULT_EULER, robot: Robot | None = None) -> PoseLog:
    """Read a controller pose log (CSV, see the module docstring) into T_base_ee [m]."""
    path = Path(path)
    if not path.exists():
        raise InputError("pose log not found", file=path)
    lines = read_csv_lines(path)
    reader = csv.DictReader(lines)
    if reader.fieldnames is None:
        raise InputError("empty pose log", file=path)
    cols = {c.strip().lower(): c for c in reader.fieldnames}
    have = lambda names: all(n in cols for n in names)  # noqa: E731
    has_pulses = have(PULSE_COLS)
    mode = "cart" if have(CART_COLS) else "mat" if have(MAT_COLS) else "pulse" if have(PULSE_COLS) else None
    if mode is None:
        raise InputError("pose log needs columns x,y,z,rx,ry,rz [mm, deg] or t00..t33 or a1..a6", file=path)
    if mode == "pulse" and robot is None:
        raise InputError("pose log has only pulses: a robot YAML with a DH table is needed", file=path)
    ids, images, Ts, pulses = [], [], [], []
    for n, row in enumerate(reader):
        line = n + 2
        def num(name):
            try:
                v = float(row[cols[name]])
            except (TypeError, ValueError):
                raise InputError(f"column '{name}' is not a number", file=path, line=line) from None
            if not np.isfinite(v):
                raise InputError(f"column '{name}' is not finite", file=path, line=line)
            return v
        ids.append(int(num("im_id")) if "im_id" in cols else n)
        images.append(str(row[cols["image"]]).strip() if "image" in cols else "")
        if has_pulses:
            pulses.append([num(c) for c in PULSE_COLS])
        if mode == "cart":
            v = [num(c) for c in CART_COLS]
            T = make_T(euler_matrix(v[3:], euler), np.asarray(v[:3]) / 1000.0)
        elif mode == "mat":
            T = np.asarray([num(c) for c in MAT_COLS]).reshape(4, 4)
            T[:3, 3] /= 1000.0
            if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5):
                raise InputError("t00..t33 is not a rigid transform", file=path, line=line)
        else:
            T = robot.forward(pulses[-1])
        Ts.append(T)
    if not Ts:
        raise InputError("pose log has no rows", file=path)
    if len(set(ids)) != len(ids):
        raise InputError("duplicate im_id in pose log", file=path, key="im_id")
    return PoseLog(tuple(ids), tuple(images), np.asarray(Ts), np.asarray(pulses) if pulses else None)


class PoseLogWriter:
    """Writes a pose log row by row (each row flushed to disk, so an interrupted collection keeps
    what it recorded): x,y,z [mm] and rx,ry,rz [deg] rounded to ``decimals`` as a controller
    would. Rows go to ``<path>.partial``; :meth:`close` renames it to ``path``."""

    def __init__(self, path: str | Path, *, images: bool = False, pulses: bool = False,
                 euler: str = DEFAULT_EULER, decimals: tuple[int, int] = (3, 4)):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.partial = self.path.with_name(self.path.name + ".partial")
        self.images, self.pulses, self.euler, self.decimals = images, pulses, euler, decimals
        euler_matrix([0, 0, 0], euler)  # validates the sequence
        self._f = open(self.partial, "w", newline="")
        self._w = csv.writer(self._f)
        self._f.write(f"# robot poses: x,y,z [mm], rx,ry,rz [deg], R = {euler} ({_formula(euler)})\n")
        self._w.writerow(["im_id"] + (["image"] if images else []) + (list(PULSE_COLS) if pulses else [])
                         + list(CART_COLS))
        self._f.flush()

    def write(self, im_id: int, T_base_ee: np.ndarray, image: str | None = None, pulses=None):
        """One row: T_base_ee (4, 4) [m]; image name and pulses (6,) when the log has them."""
        T = np.asarray(T_base_ee, float)
        ang = matrix_to_euler(T[:3, :3], self.euler)
        row = [int(im_id)] + ([image] if self.images else [])
        if self.pulses:
            row += [int(v) for v in pulses]
        row += [f"{v * 1000.0:.{self.decimals[0]}f}" for v in T[:3, 3]]
        row += [f"{v:.{self.decimals[1]}f}" for v in ang]
        self._w.writerow(row)
        self._f.flush()

    def close(self, complete: bool = True):
        """Close; ``complete``: rename the .partial file to the log's path (else it stays)."""
        if not self._f.closed:
            self._f.close()
        if complete:
            self.partial.replace(self.path)


def write_pose_log(path: str | Path, T_base_ee: np.ndarray, *, im_ids=None, images=None, pulses=None,
                   euler: str = DEFAULT_EULER, decimals: tuple[int, int] = (3, 4)):
    """Write a whole pose log (see PoseLogWriter); T_base_ee (N, 4, 4) [m]."""
    T = np.asarray(T_base_ee, float).reshape(-1, 4, 4)
    im_ids = list(range(len(T))) if im_ids is None else list(im_ids)
    w = PoseLogWriter(path, images=images is not None, pulses=pulses is not None, euler=euler, decimals=decimals)
    try:
        for k in range(len(T)):
            w.write(im_ids[k], T[k], None if images is None else images[k], None if pulses is None else pulses[k])
    except BaseException:
        w.close(complete=False)
        w.partial.unlink(missing_ok=True)
        raise
    w.close()


def _formula(euler: str) -> str:
    if euler.isupper():
        return " @ ".join(f"R{c.lower()}(r{c.lower()})" for c in euler)
    return " @ ".join(f"R{c}(r{c})" for c in reversed(euler))
