"""GoPro metadata (GPMF) of a video, and the checks that a calibration applies to the footage.

GoPro cameras (HERO5 and later) write telemetry in an MP4 track ("GoPro MET", GPMF = GoPro
Metadata Format: per-frame shutter and ISO, image/camera orientation, IMU) and, from HERO8/MAX
on, their settings in the file header (``moov/udta/GPMF``: lens mode, field of view, sensor
read-out time, stabilisation). Both are parsed by py-gpmf-parser, a binding of GoPro's own C
parser (choice and measurements: docs/decisions/gopro_metadata.md).

Per-frame streams (SHUT, ISOE/ISOG, IORI, CORI) carry one sample per video frame: sample k is
taken as frame k (GoPro: these fields are the video's own and sync metadata with the video; the
shared HERO5 and MAX clips hold one sample fewer / more than frames). IMU streams get a rate and
the time of their first sample relative to the first SHUT sample (frame 0) when the file has
GPMF time stamps (STMP), else relative to the MP4 track start, estimated from sample counts.

Quaternions are GoPro's, (w, x, y, z) in the camera's IMU axes (not the OpenCV camera axes):
CORI = camera orientation relative to the start of the capture, IORI = image orientation
relative to the camera body (the electronic stabilisation's turn of the image against the
sensor). :func:`readout_time` gives the rolling-shutter read-out (the video's, else the
calibration recording's).
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import av
import numpy as np
import yaml

from ..core.errors import ConfigError, InputError, VideoError
from .fileio import atomic_write

try:  # Linux x86_64 wheels; elsewhere an optional install (pip install py-gpmf-parser)
    import py_gpmf_parser as _g
except ImportError:  # pragma: no cover - depends on the platform
    _g = None

INSTALL_HINT = "pip install py-gpmf-parser"
LENS_MODES = {"W": "Wide", "L": "Linear", "S": "SuperView", "H": "HyperView",
              "N": "Narrow", "M": "Medium"}
STRETCHED_MODES = {"S", "H"}   # non-radial 4:3 -> 16:9 (8:7 -> 16:9) stretch: no Kalibr model
PER_FRAME_KEYS = ("SHUT", "ISOE", "ISOG", "IORI", "CORI", "SROT")
IMU_KEYS = ("GYRO", "ACCL", "MAGN")
SIDECAR_SUFFIX = "-gopro.yaml"
FOV_TOLERANCE_DEG = 1.0        # diagonal field of view that still counts as the same sensor crop
STABILISED_ROTATION_DEG = 1.0  # IORI turn above which an image counts as stabilised


@dataclass(frozen=True)
class ImuStream:
    """One IMU stream: ``rate_hz`` [Hz] and ``start_s`` [s], the time of its first sample
    relative to ``GoProMetadata.imu_time_reference``; ``samples``: how many the file holds."""

    rate_hz: float
    start_s: float
    samples: int


@dataclass(frozen=True, eq=False)
class GoProMetadata:
    """What a GoPro file says about how it was recorded. Arrays are per video frame k (sample k;
    their length may differ from the frame count by the camera's own rounding). None: the file
    does not state it (older models write no header settings)."""

    path: str
    camera: str | None                 # model (MINF), e.g. "GoPro Max"
    firmware: str | None               # e.g. "H19.03.01.30.00" (HD5.* = HERO5 Black)
    readout_s: float | None            # sensor read-out time, top to bottom row [s] (SROT)
    lens_mode: str | None              # VFOV code: W, L, S, H, N, M (see LENS_MODES)
    fov_diag_deg: float | None         # diagonal field of view [deg] (ZFOV)
    projection: str | None             # lens projection (PRJT), e.g. "GPRO"
    eis_enabled: bool | None           # electronic stabilisation switched on (EISE)
    eis_applied: str | None            # what was applied (EISA), e.g. "HS HLevel", "N/A"
    horizon: str | None                # horizon control (HCTL), e.g. "Level"
    shutter_s: np.ndarray = field(repr=False)      # (N,) exposure time [s] (SHUT)
    iso: np.ndarray = field(repr=False)            # (N,) sensor ISO (ISOE)
    sensor_gain: np.ndarray = field(repr=False)    # (N,) sensor gain (ISOG, HERO5; ~ISO/100)
    iori_wxyz: np.ndarray = field(repr=False)      # (N, 4) image orientation vs the body
    cori_wxyz: np.ndarray = field(repr=False)      # (N, 4) camera orientation vs the start
    imu: dict = field(default_factory=dict)        # name (GYRO, ACCL, ...) -> ImuStream
    imu_time_reference: str = ""       # what ImuStream.start_s is relative to
    settings: dict = field(default_factory=dict, repr=False)  # every header setting, raw

    @property
    def lens_mode_name(self) -> str | None:
        return None if self.lens_mode is None else LENS_MODES.get(self.lens_mode, self.lens_mode)

    @property
    def image_rotation_deg(self) -> np.ndarray:
        """(N,) angle [deg] by which each frame's image is turned against the sensor (IORI)."""
        return quat_angle_deg(self.iori_wxyz)

    @property
    def stabilised(self) -> bool | None:
        """True when the camera stabilised the image (EIS on and applied, or the image turns
        against the sensor by more than STABILISED_ROTATION_DEG); None when unknown."""
        if self.eis_enabled is not None:
            applied = (self.eis_applied or "").strip().upper()
            if self.eis_enabled and applied not in ("N/A", "NA", "N", "OFF"):
                return True
        rot = self.image_rotation_deg
        if rot.size and float(rot.max()) > STABILISED_ROTATION_DEG:
            return True
        if self.eis_enabled is None and not rot.size:
            return None
        return False

    def to_json(self, frames=None) -> dict:
        """The record for scene_source.json: settings, and per frame (source-video index in
        ``per_frame.frame``; ``frames``: those to list, default all samples) shutter [s], ISO,
        image rotation [deg] and the IORI/CORI quaternions (w, x, y, z). Absent values: null."""
        n = max(len(self.shutter_s), len(self.iso), len(self.sensor_gain), len(self.iori_wxyz))
        idx = list(range(n)) if frames is None else [int(k) for k in frames]

        def col(a, fn=float):
            if not len(a):
                return None
            return [fn(a[k]) if 0 <= k < len(a) else None for k in idx]

        def quat(q):
            return [round(float(v), 6) for v in q]

        rot = self.image_rotation_deg
        return {
            "camera": self.camera, "firmware": self.firmware, "readout_s": self.readout_s,
            "lens_mode": self.lens_mode, "lens_mode_name": self.lens_mode_name,
            "fov_diag_deg": self.fov_diag_deg, "projection": self.projection,
            "eis_enabled": self.eis_enabled, "eis_applied": self.eis_applied,
            "horizon": self.horizon, "stabilised": self.stabilised,
            "max_image_rotation_deg": float(rot.max()) if rot.size else None,
            "imu": {k: {"rate_hz": s.rate_hz, "start_s": s.start_s, "samples": s.samples}
                    for k, s in self.imu.items()},
            "imu_time_reference": self.imu_time_reference,
            "per_frame_samples": n,
            "per_frame": {"frame": idx, "shutter_s": col(self.shutter_s), "iso": col(self.iso),
                          "sensor_gain": col(self.sensor_gain),
                          "image_rotation_deg": col(rot, lambda v: round(float(v), 4)),
                          "iori_wxyz": col(self.iori_wxyz, quat),
                          "cori_wxyz": col(self.cori_wxyz, quat)},
            "settings": self.settings,
        }


def quat_angle_deg(q_wxyz: np.ndarray) -> np.ndarray:
    """(N,) rotation angle [deg] of (N, 4) quaternions (w, x, y, z), normalised first."""
    q = np.asarray(q_wxyz, float).reshape(-1, 4)
    if not len(q):
        return np.zeros(0)
    w = np.abs(q[:, 0]) / np.maximum(np.linalg.norm(q, axis=1), 1e-12)
    return np.degrees(2.0 * np.arccos(np.clip(w, 0.0, 1.0)))


# ----------------------------------------------------------------------------- reading

def has_gpmf_track(path: str | Path) -> bool:
    """True when the file has GoPro's telemetry track (handler "GoPro MET")."""
    return _probe(path)[0]


def _probe(path: str | Path) -> tuple[bool, str | None]:
    """(has a GoPro telemetry track, the container's firmware tag) in one open."""
    try:
        with av.open(str(path)) as c:
            return (any("GoPro MET" in s.metadata.get("handler_name", "") for s in c.streams.data),
                    c.metadata.get("firmware"))
    except (av.error.FFmpegError, OSError):
        return False, None


def read_gopro_metadata(path: str | Path) -> GoProMetadata | None:
    """The GoPro metadata of a video, None when it has no GoPro telemetry track.

    VideoError when the track is there but cannot be read; InputError naming the install
    command when py-gpmf-parser is missing (a GoPro file must not pass the checks unread)."""
    path = Path(path)
    gopro, firmware = _probe(path)
    if not gopro:
        return None
    if _g is None:
        raise InputError(f"GoPro video: reading its metadata needs py-gpmf-parser ({INSTALL_HINT})",
                         file=path)
    streams, imu, reference = _timed_streams(path)
    settings = _header_settings(path)

    def s(key):
        v = settings.get(key)
        return v if isinstance(v, str) and v else None

    def num(key):
        v = settings.get(key)
        return float(v) if isinstance(v, (int, float)) else None

    srot_ms = num("SROT")
    if srot_ms is None and len(streams["SROT"]):   # HERO7: SROT per frame in the telemetry
        srot_ms = float(np.median(streams["SROT"]))
    eise = s("EISE")
    return GoProMetadata(
        path=str(path), camera=s("MINF"), firmware=s("FMWR") or firmware,
        readout_s=None if srot_ms is None else srot_ms / 1000.0,
        lens_mode=s("VFOV"), fov_diag_deg=num("ZFOV"), projection=s("PRJT"),
        eis_enabled=None if eise is None else eise.upper() == "Y", eis_applied=s("EISA"),
        horizon=s("HCTL"), shutter_s=streams["SHUT"][:, 0], iso=streams["ISOE"][:, 0],
        sensor_gain=streams["ISOG"][:, 0], iori_wxyz=streams["IORI"], cori_wxyz=streams["CORI"],
        imu=imu, imu_time_reference=reference, settings=settings)


def _timed_streams(path: Path) -> tuple[dict, dict, str]:
    """({key: (N, elements) float array} of PER_FRAME_KEYS, {IMU key: ImuStream}, reference)."""
    h = _g.OpenMP4Source(str(path), _g.MOV_GPMF_TRAK_TYPE, _g.MOV_GPMF_TRAK_SUBTYPE, 0)
    if not h:
        raise VideoError("GoPro telemetry track cannot be read", file=path)
    chunks: dict[str, list] = {k: [] for k in PER_FRAME_KEYS}
    counts = {k: 0 for k in IMU_KEYS}
    stamped = False
    try:
        res = 0
        for i in range(_g.GetNumberPayloads(h)):
            size = _g.GetPayloadSize(h, i)
            res = _g.GetPayloadResource(h, res, size)
            ret, s = _g.GPMF_Init(_g.GetPayload(h, res, i, size), size)
            if ret != _g.GPMF_ERROR.GPMF_OK:
                continue
            for key in PER_FRAME_KEYS:
                chunks[key] += _find_all(s, key)
            for key in IMU_KEYS:
                counts[key] += sum(len(a) for a in _find_all(s, key, scaled=False))
            if i == 0:
                _g.GPMF_ResetState(s)
                stamped = _g.GPMF_FindNext(s, _g.Str2FourCC("STMP"),
                                           _g.GPMF_RECURSE_LEVELS_AND_TOLERANT) == _g.GPMF_ERROR.GPMF_OK
        base = _g.Str2FourCC("SHUT") if chunks["SHUT"] else 0
        imu = {}
        for key, n in counts.items():
            if n:
                rate, first, _ = _g.GetGPMFSampleRate(h, _g.Str2FourCC(key), base)
                imu[key] = ImuStream(float(rate), float(first), int(n))
    finally:
        _g.CloseSource(h)
    width = {"IORI": 4, "CORI": 4}
    streams = {k: (np.concatenate(v) if v else np.zeros((0, width.get(k, 1))))
               for k, v in chunks.items()}
    reference = ("first SHUT sample (video frame 0)" if stamped and base else
                 "MP4 track start, estimated from sample counts (no GPMF time stamps)")
    return streams, imu, reference


def _find_all(s, key: str, scaled: bool = True) -> list[np.ndarray]:
    """Every ``key`` entry of a payload as (repeat, elements) float arrays (SCAL applied; with
    ``scaled=False`` only their shapes matter: the data are zeros)."""
    out = []
    _g.GPMF_ResetState(s)
    fourcc = _g.Str2FourCC(key)
    while _g.GPMF_FindNext(s, fourcc, _g.GPMF_RECURSE_LEVELS_AND_TOLERANT) == _g.GPMF_ERROR.GPMF_OK:
        rep, el = _g.GPMF_Repeat(s), max(1, _g.GPMF_ElementsInStruct(s))
        if not rep:
            continue
        if not scaled:
            out.append(np.zeros((rep, 0)))
            continue
        ret, d = _g.GPMF_ScaledData(s, rep * el * 8, 0, rep, _g.GPMF_SampleType.DOUBLE)
        if ret == _g.GPMF_ERROR.GPMF_OK:
            out.append(np.asarray(d[: rep * el], float).reshape(rep, el))
    return out


def _udta_gpmf(path: Path) -> bytes | None:
    """The ``moov/udta/GPMF`` box's payload (the header settings), None when absent.

    Written here because neither PyAV nor the py-gpmf-parser binding exposes this box (the C
    library's own udta reader is not bound); only box headers are read, by seeking."""
    want = (b"moov", b"udta", b"GPMF")
    with open(path, "rb") as f:
        f.seek(0, 2)
        end, off, depth = f.tell(), 0, 0
        while off + 8 <= end:
            f.seek(off)
            size, typ = struct.unpack(">I4s", f.read(8))
            hdr = 8
            if size == 1:
                size, hdr = struct.unpack(">Q", f.read(8))[0], 16
            elif size == 0:
                size = end - off
            if size < hdr:
                return None   # malformed box: no header settings
            if typ == want[depth]:
                if depth == len(want) - 1:
                    return f.read(size - hdr)
                depth, end, off = depth + 1, off + size, off + hdr
                continue
            off += size
    return None


def _header_settings(path: Path) -> dict:
    """Every leaf of the header GPMF (first occurrence of a key wins): strings for c/F/U types,
    floats (lists for several values) otherwise."""
    raw = _udta_gpmf(path)
    if not raw or len(raw) < 8:
        return {}
    buf = np.frombuffer(raw[: len(raw) // 4 * 4], np.uint32)
    ret, s = _g.GPMF_Init(buf, buf.size * 4)
    if ret != _g.GPMF_ERROR.GPMF_OK:
        return {}
    out: dict = {}
    while _g.GPMF_Next(s, _g.GPMF_RECURSE_LEVELS) == _g.GPMF_ERROR.GPMF_OK:
        key, typ = _g.fourCC_to_string(_g.GPMF_Key(s)), _g.GPMF_Type(s)
        if typ == 0 or key in out or key in ("DEVC", "DVID", "DVNM", "STRM"):
            continue
        rep, el = _g.GPMF_Repeat(s), max(1, _g.GPMF_ElementsInStruct(s))
        if chr(typ) in "cFU":
            txt = bytes(_g.GPMF_RawData(s))[: _g.GPMF_StructSize(s) * rep]
            out[key] = txt.split(b"\x00")[0].decode("latin1").strip()
        elif chr(typ) != "?":
            ret, d = _g.GPMF_ScaledData(s, rep * el * 8, 0, rep, _g.GPMF_SampleType.DOUBLE)
            if ret == _g.GPMF_ERROR.GPMF_OK:
                vals = [float(v) for v in d[: rep * el]]
                out[key] = vals[0] if len(vals) == 1 else vals
    return out


# ----------------------------------------------------------------------------- checks

@dataclass(frozen=True)
class CalibrationRecording:
    """The GoPro settings of the recording a camchain was calibrated from (its sidecar)."""

    file: str                       # the sidecar
    resolution: tuple[int, int]     # (width, height) [px] of the calibration recording
    lens_mode: str | None
    fov_diag_deg: float | None
    readout_s: float | None
    camera: str | None = None


def sidecar_path_for(camchain: str | Path) -> Path:
    """calib/gopro.yaml -> calib/gopro-gopro.yaml (Kalibr's "-camchain" suffix dropped)."""
    p = Path(camchain)
    stem = p.stem[:-len("-camchain")] if p.stem.endswith("-camchain") else p.stem
    return p.with_name(stem + SIDECAR_SUFFIX)


def write_calibration_sidecar(camchain: str | Path, meta: GoProMetadata,
                              resolution: tuple[int, int]) -> Path:
    """Write the calibration recording's GoPro settings beside the camchain (a file of its own:
    Kalibr's YAML stays Kalibr's). Returns its path."""
    path = sidecar_path_for(camchain)
    d = {"source": Path(meta.path).name, "camera": meta.camera, "firmware": meta.firmware,
         "resolution": [int(resolution[0]), int(resolution[1])], "lens_mode": meta.lens_mode,
         "lens_mode_name": meta.lens_mode_name, "fov_diag_deg": meta.fov_diag_deg,
         "projection": meta.projection, "readout_s": meta.readout_s,
         "stabilised": meta.stabilised, "eis_applied": meta.eis_applied}
    with atomic_write(path) as f:
        f.write("# mocap-gt: the GoPro settings of the recording the camchain beside this file was\n"
                "# calibrated from (not a Kalibr file); `mocap-gt process` checks videos against it\n")
        yaml.safe_dump(d, f, sort_keys=False)
    return path


def summary_lines(meta: GoProMetadata) -> list[str]:
    """Human-readable lines of the settings that decide whether a calibration applies (for
    results-cam.txt and the console)."""
    def f(v, fmt):
        return "unknown" if v is None else format(v, fmt)

    mode = "unknown" if meta.lens_mode is None else f"{meta.lens_mode_name} (VFOV {meta.lens_mode})"
    stab = {True: "on", False: "off", None: "unknown"}[meta.stabilised]
    if meta.eis_applied:
        stab += f" (EISA {meta.eis_applied})"
    return [f"  camera: {meta.camera or 'unknown'}, firmware {meta.firmware or 'unknown'}",
            f"  lens mode: {mode}, diagonal field of view {f(meta.fov_diag_deg, '.2f')} deg",
            "  sensor read-out time: " + ("unknown" if meta.readout_s is None
                                          else f"{meta.readout_s * 1000:.2f} ms"),
            f"  stabilisation: {stab}"]


def read_calibration_sidecar(camchain: str | Path) -> CalibrationRecording | None:
    """The sidecar of a camchain, None when there is none. ConfigError when malformed."""
    path = sidecar_path_for(camchain)
    if not path.exists():
        return None
    try:
        d = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ConfigError(f"not valid YAML ({str(e).splitlines()[0]})", file=path) from None
    if not isinstance(d, dict):
        raise ConfigError("expected a mapping of GoPro settings", file=path)
    try:
        w, h = (int(v) for v in d["resolution"])
        fov, ro = d.get("fov_diag_deg"), d.get("readout_s")
        return CalibrationRecording(
            file=str(path), resolution=(w, h), lens_mode=d.get("lens_mode") or None,
            fov_diag_deg=None if fov is None else float(fov),
            readout_s=None if ro is None else float(ro), camera=d.get("camera"))
    except KeyError as e:
        raise ConfigError("missing key", file=path, key=e.args[0]) from None
    except (TypeError, ValueError):
        raise ConfigError("resolution must be [width, height] and fov_diag_deg / readout_s "
                          "numbers", file=path) from None


def check_footage(meta: GoProMetadata | None, video: str | Path, *, allow_stabilised: bool = False,
                  calibration: CalibrationRecording | None = None,
                  camchain: str | Path | None = None) -> list[str]:
    """Refuse footage a fixed calibration does not describe; returns warnings (one line each).

    InputError naming the video: stabilised (unless ``allow_stabilised``), SuperView/HyperView,
    a lens mode or diagonal field of view (sensor crop) other than the calibration recording's.
    ``calibration``: the camchain's sidecar (None: no GoPro calibration recording known;
    ``camchain`` names the camchain in the warning that says so)."""
    warnings: list[str] = []
    if meta is None:
        return warnings
    mode, name = meta.lens_mode, meta.lens_mode_name
    if mode in STRETCHED_MODES:
        raise InputError(f"{name} lens mode (VFOV '{mode}'): the camera stretches the image "
                         "non-radially, which no Kalibr camera model describes; record in Wide or "
                         "Linear", file=video)
    stab = meta.stabilised
    if stab and not allow_stabilised:
        rot = meta.image_rotation_deg
        what = [f"EIS {meta.eis_applied!r}" if meta.eis_applied else "EIS on"]
        if rot.size:
            what.append(f"image turned against the sensor by up to {float(rot.max()):.1f} deg (IORI)")
        raise InputError(f"stabilised footage ({', '.join(what)}): HyperSmooth rotates and crops "
                         "each frame, so no fixed calibration applies; record with HyperSmooth "
                         "(video stabilisation) Off and horizon levelling Off, or pass "
                         "--allow-stabilised to label it anyway", file=video)
    if stab:
        warnings.append("stabilised footage labelled with a fixed calibration (--allow-stabilised):"
                        " expect errors growing with the image rotation")
    elif stab is None:
        warnings.append("the file does not say whether stabilisation was on (older GoPro): make "
                        "sure it was off")
    if calibration is None:
        if camchain is not None:
            warnings.append(f"no GoPro calibration sidecar ({sidecar_path_for(camchain).name}): "
                            "lens mode and field of view not checked against the calibration")
        return warnings
    cal_name = LENS_MODES.get(calibration.lens_mode, calibration.lens_mode)
    if mode and calibration.lens_mode and mode != calibration.lens_mode:
        raise InputError(f"lens mode {name} differs from the calibration recording's ({cal_name}, "
                         f"{calibration.file}): calibrate in the lens mode you record in", file=video)
    if (meta.fov_diag_deg is not None and calibration.fov_diag_deg is not None
            and abs(meta.fov_diag_deg - calibration.fov_diag_deg) > FOV_TOLERANCE_DEG):
        raise InputError(f"diagonal field of view {meta.fov_diag_deg:.1f} deg differs from the "
                         f"calibration recording's {calibration.fov_diag_deg:.1f} deg "
                         f"({calibration.file}): another sensor crop (resolution or frame-rate "
                         "mode); calibrate with the resolution and lens settings you record in",
                         file=video)
    return warnings


def inspect_footage(video: str | Path, camchain: str | Path | None = None, *,
                    allow_stabilised: bool = False) -> tuple[GoProMetadata | None, list[str]]:
    """(metadata or None, warnings) of a video after :func:`check_footage` against the
    camchain's sidecar (when ``camchain`` has one). Raises what those raise."""
    meta = read_gopro_metadata(video)
    if meta is None:
        return None, []
    cal = read_calibration_sidecar(camchain) if camchain is not None else None
    return meta, check_footage(meta, video, allow_stabilised=allow_stabilised, calibration=cal,
                               camchain=camchain)


def readout_time(video: str | Path, camchain: str | Path | None = None) -> tuple[float | None, str]:
    """(sensor read-out time [s] of the rows top to bottom, where it came from) for rolling-
    shutter modelling: the video's own SROT, else the calibration recording's (the camchain's
    sidecar: same lens mode and crop, but the frame-rate mode may differ), else (None,
    "unknown")."""
    meta = read_gopro_metadata(video)
    if meta is not None and meta.readout_s is not None:
        return meta.readout_s, "video (GPMF SROT)"
    cal = read_calibration_sidecar(camchain) if camchain is not None else None
    if cal is not None and cal.readout_s is not None:
        return cal.readout_s, f"calibration recording ({Path(cal.file).name})"
    return None, "unknown"
