"""Ground truth of a synthetic rig recording (``gt.json``) and accuracy against it.

One place for what the demo, the benchmark and study scripts and the tests measure:

- :func:`write_gt` / :func:`frame_record` write ``gt.json`` (``synth.rig`` uses them);
  :func:`read_gt` reads it into a :class:`GroundTruth` (bad files: ``InputError`` naming the file
  and key).
- :func:`frame_errors`: per frame the error of an estimated ``T_cam_object`` against the truth
  (translation [m], rotation [rad], signed range error [m]) or "unlabelled".
- :func:`band_stats`: per distance band of the object from the camera the medians, percentiles and
  labelled shares of those errors.

The file (row-major 4x4 poses [m] at ``time_s``, the frame's start: the middle of the exposure of
row 0, of every row with a global shutter; with a rolling shutter ``*_mid`` poses at the middle
row's ``time_mid_s``, docs/conventions.md "Time of a frame")::

    {"camera": "camchain.yaml", "rig": "rig.yaml", "fps": 30.0, "resolution": [w, h],
     "pixel_size": "<definition>", "tag_placement_errors": {"<id>": {"T_true_nominal": [16]}},
     "frames": [{"index": 0, "time_s": 0.0, "T_cam_object": [16], "T_cam_cube": [16],
                 "visible_tags": {"<id>": pixel_size_px}}, ...]}

More top-level or per-frame keys may be present (``write_gt(**extra)``, ``frame_record(**extra)``);
the reader keeps them in ``GroundTruth.data`` / ``TruthFrame.data``.

Distance bands: :data:`BANDS` (1-2, 2-4, 4-6 m) is the one set every headline figure uses;
:data:`FINE_BANDS` (1-2, 2-3, 3-4, 4-6 m) splits the middle band for studies that need it. A frame
belongs to the band lo <= d < hi of its true distance d = ||t_cam_object|| [m].
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ..core.geometry import invert, pose_error, se3_exp, se3_log
from ..io.bop import load_json, save_json

GT_FILE = "gt.json"
BANDS = ((1.0, 2.0), (2.0, 4.0), (4.0, 6.0))
FINE_BANDS = ((1.0, 2.0), (2.0, 3.0), (3.0, 4.0), (4.0, 6.0))
ALL = (-np.inf, np.inf)        # the band of every frame, named "all"
FLIP_DEG = 5.0                 # a labelled frame with a larger rotation error is a "flip"
TAG_PX = 30.0                  # "a tag of 30 px or more": the frames a labeller should label


def band_name(lo: float, hi: float) -> str:
    """'1-2 m' for (1, 2); 'all' for :data:`ALL`."""
    return "all" if np.isinf(hi) else f"{lo:g}-{hi:g} m"


def _T(flat, where: str, path) -> np.ndarray:
    a = np.asarray(flat, float)
    if a.size != 16 or not np.isfinite(a).all():
        raise InputError("expected 16 finite numbers (row-major 4x4 pose)", file=path, key=where)
    return a.reshape(4, 4)


# ---------------------------------------------------------------------------- records
@dataclass(frozen=True)
class TruthFrame:
    """One frame of the truth."""

    index: int                    # source-video frame index
    time_s: float                 # frame time [s] (middle of row 0's exposure: docs/conventions.md)
    T_cam_object: np.ndarray      # (4, 4) [m]
    T_cam_cube: np.ndarray | None  # (4, 4) [m]; None when the file has none
    visible_tags: dict[int, float]  # tag id -> pixel size [px] of the tags the camera sees
    data: dict = field(repr=False, default_factory=dict)  # the frame's entry as in the file

    @property
    def distance_m(self) -> float:
        """True distance of the object origin from the camera [m]."""
        return float(np.linalg.norm(self.T_cam_object[:3, 3]))

    @property
    def largest_tag_px(self) -> float:
        """Pixel size [px] of the largest visible tag; 0 when none is visible."""
        return max(self.visible_tags.values(), default=0.0)


@dataclass(frozen=True)
class GroundTruth:
    """A parsed ``gt.json``."""

    path: Path | None
    fps: float
    resolution: tuple[int, int]                 # (width, height) [px]
    placement_errors: dict[int, np.ndarray]     # tag id -> T_true_nominal (4, 4)
    frames: dict[int, TruthFrame]               # by index, in file order
    data: dict = field(repr=False, default_factory=dict)  # the whole file as parsed

    def true_tag_poses(self, rig) -> dict[int, np.ndarray]:
        """True T_cube_tag (4, 4) [m] per tag id of ``rig`` (the nominal rig):
        nominal @ inv(T_true_nominal); the nominal pose where the file lists no error."""
        out = {t.id: t.T_cube_tag for t in rig.tags}
        for k, T in self.placement_errors.items():
            out[k] = rig.tag(k).T_cube_tag @ invert(T)
        return out


def pose_at(frame: TruthFrame, t: float) -> np.ndarray:
    """True T_cam_object (4, 4) [m] of ``frame`` at time t [s] (a label's time): with a rolling
    shutter interpolated between the frame's read-out samples (``T_cam_object_readout`` at
    ``readout_times_s``, 1 ms apart: along the geodesic, T = Exp(u Log(T_b T_a^-1)) T_a); with a
    global shutter only the frame's time (or its mid read-out). Other times: InputError."""
    d = frame.data
    ts = d.get("readout_times_s")
    if ts:
        ts = np.asarray(ts, float)
        if not ts[0] - 1e-9 <= t <= ts[-1] + 1e-9:
            raise InputError(f"frame {frame.index}: time {t:.6f} s is outside its read-out "
                             f"[{ts[0]:.6f}, {ts[-1]:.6f}] s")
        Ts = np.asarray(d["T_cam_object_readout"], float).reshape(-1, 4, 4)
        j = int(np.clip(np.searchsorted(ts, t) - 1, 0, len(ts) - 2))
        u = (t - ts[j]) / (ts[j + 1] - ts[j])
        return se3_exp(u * se3_log(Ts[j + 1] @ invert(Ts[j]))) @ Ts[j]
    if abs(t - frame.time_s) <= 1e-9:
        return frame.T_cam_object
    if d.get("T_cam_object_mid") is not None and abs(t - float(d.get("time_mid_s", np.nan))) <= 1e-9:
        return np.asarray(d["T_cam_object_mid"], float).reshape(4, 4)
    raise InputError(f"frame {frame.index}: no truth at {t:.6f} s (the file has none over the read-out)")


def truth_at(truth: GroundTruth, times: Mapping) -> dict[int, TruthFrame]:
    """{index: TruthFrame} of the frames in ``times`` ({index: time [s]}) with T_cam_object at
    that time (:func:`pose_at`); for :func:`frame_errors` against labels at their own times."""
    return {i: replace(truth.frames[i], T_cam_object=pose_at(truth.frames[i], float(t)))
            for i, t in times.items() if i in truth.frames}


def _flat(T) -> list[float]:
    return [float(v) for v in np.asarray(T).ravel()]


def frame_record(index: int, time_s: float, T_cam_object, T_cam_cube,
                 visible_tags: Mapping, **extra) -> dict:
    """One ``frames[]`` entry of gt.json: poses (4, 4) [m] flattened row-major, visible tags
    {id: pixel size [px]}; ``extra`` keys are added after them (numpy arrays, e.g. more poses,
    flattened row-major)."""
    return {"index": int(index), "time_s": time_s, "T_cam_object": _flat(T_cam_object),
            "T_cam_cube": _flat(T_cam_cube), "visible_tags": {str(k): v for k, v in visible_tags.items()},
            **{k: _flat(v) if isinstance(v, np.ndarray) else v for k, v in extra.items()}}


def write_gt(path, frames: list[dict], *, fps: float, resolution, camera: str = "camchain.yaml",
             rig: str = "rig.yaml", pixel_size: str | None = None, placement_errors: Mapping | None = None,
             **extra) -> Path:
    """Write gt.json atomically. frames: :func:`frame_record` entries; pixel_size: the definition
    of the visible tags' pixel size; placement_errors: {tag id: T_true_nominal (4, 4)};
    ``extra``: more top-level keys (written after ``tag_placement_errors``, before ``frames``)."""
    data = {"camera": camera, "rig": rig, "fps": float(fps), "resolution": [int(v) for v in resolution]}
    if pixel_size is not None:
        data["pixel_size"] = pixel_size
    data["tag_placement_errors"] = {str(k): {"T_true_nominal": _flat(T)} for k, T in (placement_errors or {}).items()}
    data.update(extra)
    data["frames"] = frames
    save_json(Path(path), data)
    return Path(path)


def read_gt(path) -> GroundTruth:
    """Read gt.json (``path`` is the file or the recording folder holding it)."""
    path = Path(path)
    if path.is_dir():
        path = path / GT_FILE
    data = load_json(path, keys_to_int=False)
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list):
        raise InputError("not a synthetic ground truth (no 'frames' list)", file=path, key="frames")
    frames = {}
    for k, f in enumerate(data["frames"]):
        where = f"frames[{k}]"
        try:
            index = int(f["index"])
            T_co = _T(f["T_cam_object"], f"{where}.T_cam_object", path)
            T_cc = _T(f["T_cam_cube"], f"{where}.T_cam_cube", path) if "T_cam_cube" in f else None
            vis = {int(t): float(px) for t, px in (f.get("visible_tags") or {}).items()}
            time_s = float(f.get("time_s", np.nan))
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"bad frame entry ({type(e).__name__}: {e})", file=path, key=where) from None
        frames[index] = TruthFrame(index, time_s, T_co, T_cc, vis, f)
    errors = {int(k): _T(v["T_true_nominal"], f"tag_placement_errors.{k}", path)
              for k, v in (data.get("tag_placement_errors") or {}).items()}
    res = tuple(int(v) for v in data.get("resolution", (0, 0)))
    return GroundTruth(path, float(data.get("fps", np.nan)), res, errors, frames, data)


# ---------------------------------------------------------------------------- errors
@dataclass(frozen=True)
class FrameError:
    """Error of one frame's estimate against the truth (None: the frame has no estimate)."""

    index: int
    distance_m: float           # true ||t_cam_object|| [m]
    largest_tag_px: float       # largest visible tag [px] (0: none visible)
    t_m: float | None           # translation error [m]
    r_rad: float | None         # rotation error [rad]
    range_m: float | None       # signed range error ||t_est|| - ||t_true|| [m] (+ = too far)

    @property
    def labelled(self) -> bool:
        return self.t_m is not None


def frame_errors(poses: Mapping, truth: GroundTruth | Mapping | Iterable) -> list[FrameError]:
    """Per truth frame (in the truth's order) the error of ``poses[index]`` (T_cam_object (4, 4)
    [m]; absent or None = unlabelled). truth: a GroundTruth, {index: TruthFrame} or TruthFrames
    (pass a subset to evaluate only those frames)."""
    if isinstance(truth, GroundTruth):
        truth = truth.frames
    if isinstance(truth, Mapping):
        truth = truth.values()
    out = []
    for g in truth:
        T = poses.get(g.index)
        if T is None:
            out.append(FrameError(g.index, g.distance_m, g.largest_tag_px, None, None, None))
            continue
        T = np.asarray(T, float)
        t, r = pose_error(T, g.T_cam_object)
        rng = float(np.linalg.norm(T[:3, 3])) - g.distance_m
        out.append(FrameError(g.index, g.distance_m, g.largest_tag_px, t, r, rng))
    return out


@dataclass(frozen=True)
class BandStats:
    """The errors of the frames of one distance band (arrays over its labelled frames)."""

    name: str                   # "1-2 m", ..., "all"
    lo: float                   # band: lo <= distance < hi [m]
    hi: float
    frames: int
    labelled: int
    frames_visible: int         # frames where the truth lists a visible tag
    labelled_visible: int
    frames_tag30: int           # frames with a visible tag of >= TAG_PX
    labelled_tag30: int
    index: np.ndarray           # (labelled,) frame indices
    distance_m: np.ndarray      # (labelled,) true distance [m]
    t_mm: np.ndarray            # (labelled,) translation error [mm]
    r_deg: np.ndarray           # (labelled,) rotation error [deg]
    range_mm: np.ndarray        # (labelled,) signed range error [mm]

    def _stat(self, a, fn):
        return float(fn(a)) if len(a) else None

    @property
    def labelled_share(self) -> float | None:
        return self.labelled / self.frames if self.frames else None

    @property
    def labelled_share_visible(self) -> float | None:
        return self.labelled_visible / self.frames_visible if self.frames_visible else None

    @property
    def labelled_share_tag30(self) -> float | None:
        return self.labelled_tag30 / self.frames_tag30 if self.frames_tag30 else None

    @property
    def t_median_mm(self) -> float | None:
        return self._stat(self.t_mm, np.median)

    @property
    def t_max_mm(self) -> float | None:
        return self._stat(self.t_mm, np.max)

    @property
    def t_median_pct(self) -> float | None:
        """Median translation error as % of the distance."""
        if not len(self.t_mm):
            return None
        return float(np.median(self.t_mm / (self.distance_m * 1e3)) * 100)

    @property
    def r_median_deg(self) -> float | None:
        return self._stat(self.r_deg, np.median)

    @property
    def r_max_deg(self) -> float | None:
        return self._stat(self.r_deg, np.max)

    @property
    def range_median_mm(self) -> float | None:
        """Median signed range error [mm] (the bias along the viewing ray)."""
        return self._stat(self.range_mm, np.median)

    @property
    def flips(self) -> int:
        """Labelled frames with a rotation error above FLIP_DEG."""
        return int(np.sum(self.r_deg > FLIP_DEG))

    def t_percentile_mm(self, q: float) -> float | None:
        return self._stat(self.t_mm, lambda a: np.percentile(a, q))

    def r_percentile_deg(self, q: float) -> float | None:
        return self._stat(self.r_deg, lambda a: np.percentile(a, q))


def band_stats(errors: list[FrameError], bands=BANDS, *, include_all: bool = True) -> list[BandStats]:
    """BandStats per band (lo, hi) [m] of ``bands`` (empty bands too), then "all" when asked."""
    out = []
    for lo, hi in list(bands) + ([ALL] if include_all else []):
        sel = [e for e in errors if lo <= e.distance_m < hi]
        lab = [e for e in sel if e.labelled]
        out.append(BandStats(
            band_name(lo, hi), float(lo), float(hi), len(sel), len(lab),
            sum(e.largest_tag_px > 0 for e in sel), sum(e.largest_tag_px > 0 for e in lab),
            sum(e.largest_tag_px >= TAG_PX for e in sel), sum(e.largest_tag_px >= TAG_PX for e in lab),
            np.array([e.index for e in lab], int), np.array([e.distance_m for e in lab], float),
            np.array([e.t_m for e in lab], float) * 1e3, np.degrees([e.r_rad for e in lab]).astype(float),
            np.array([e.range_m for e in lab], float) * 1e3))
    return out
