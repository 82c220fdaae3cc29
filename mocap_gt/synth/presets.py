"""Named synthetic recordings of the hand-held GoPro envelope (``mocap-gt synth rig --preset``).

Each preset is a frozen set of settings from which the CLI flags take their defaults (an
explicit flag wins). "legacy" is what ``mocap-gt synth rig`` renders without a preset (the
demo and the older tests depend on it bit for bit). The envelope presets are made harder than
the real footage they stand for (faster motion, jerks, sharpening on the noise); measured
speeds and blur: docs/decisions/synth-envelope.md.
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace

from ..core.errors import InputError


@dataclass(frozen=True)
class RigPreset:
    """Settings of a synthetic rig recording."""

    name: str = "legacy"
    summary: str = "camera circling the standing object, 1/240 s, global shutter (no preset)"
    motion: str = "orbit"          # orbit | tripod (robot walks, camera still) | handheld (a person follows)
    speed: float = 1.0             # time scale of the walk and the person (1 = normal)
    exposure: str = "1/240"        # shutter [s] per frame, or auto-outdoor (0.6-1 ms) / auto-indoor (>= 1/60 s)
    readout_ms: float = 0.0        # rolling-shutter read-out, top to bottom [ms]; 0 = global shutter
    blur: str = "warp"             # motion blur: warp (one render warped, fast) | exact (re-rendered sub-frames)
    noise: float = 1.5             # read-noise sigma [grey levels]; shot noise = noise / 6 per sqrt(level)
    sharpen: float = 0.0           # unsharp-mask amount after the noise (GoPro sharpening); 0 = off
    codec: str = "h264"            # h264 | hevc
    bit_depth: int = 8             # 8 | 10 (10: hevc only)
    full_range: bool = False       # full-range YUV (GoPro) instead of limited (TV) range
    crf: int = 18                  # encoder quality, lower = better

    def with_(self, **kw) -> "RigPreset":
        return replace(self, **kw)


_GOPRO = RigPreset(name="", summary="", motion="handheld", exposure="1/120", blur="exact",
                   noise=2.0, sharpen=0.5, full_range=True)

PRESETS: dict[str, RigPreset] = {p.name: p for p in (
    RigPreset(),
    _GOPRO.with_(name="tripod", motion="tripod",
                 summary="robot walking a loop before a still camera, 1/120 s (4K cube blur 1.7 px median, 7 px p95)"),
    _GOPRO.with_(name="handheld", summary="a person following the walking robot, jerks and turns, 1/120 s (blur 8 / 20 px)"),
    _GOPRO.with_(name="handheld-brisk", speed=1.8,
                 summary="the handheld path 1.8x faster (camera >= 1 m/s, >= 125 deg/s at p95), 1/120 s"),
    _GOPRO.with_(name="indoor", exposure="auto-indoor", noise=3.0,
                 summary="handheld under indoor light: auto exposure 1/60 s and longer, more noise"),
    _GOPRO.with_(name="daylight-rs", speed=1.8, exposure="1/1000", readout_ms=20.0,
                 summary="brisk handheld in daylight: 1/1000 s, 20 ms rolling-shutter read-out"),
    _GOPRO.with_(name="handheld-rs", readout_ms=20.0,
                 summary="handheld, 1/120 s, 20 ms rolling-shutter read-out"),
    _GOPRO.with_(name="brisk-rs", speed=1.8, readout_ms=20.0,
                 summary="brisk handheld, 1/120 s, 20 ms rolling-shutter read-out"),
    _GOPRO.with_(name="tripod-rs", motion="tripod", readout_ms=20.0,
                 summary="tripod, robot walking, 1/120 s, 20 ms rolling-shutter read-out"),
    _GOPRO.with_(name="hevc10", codec="hevc", bit_depth=10,
                 summary="handheld, 1/120 s, HEVC 10-bit full range"),
)}

ENVELOPE = tuple(n for n in PRESETS if n != "legacy")
FIELDS = tuple(f.name for f in fields(RigPreset) if f.name not in ("name", "summary"))


def get_preset(name: str | None) -> RigPreset:
    if name is None:
        return PRESETS["legacy"]
    if name not in PRESETS:
        raise InputError(f"unknown preset '{name}' (expected one of {', '.join(PRESETS)})")
    return PRESETS[name]


def preset_table() -> str:
    """One line per preset for ``--help``."""
    return "\n".join(f"  {p.name:15s} {p.summary}" for p in PRESETS.values())


def recording_kwargs(p: RigPreset) -> dict:
    """Keyword arguments of :func:`mocap_gt.synth.rig.render_rig_recording` for the settings
    ``p``: sensor, exposure, codec, motion, speed."""
    # lazy: the CLI imports this module for --help; the renderer would slow every command
    from .envelope import CodecConfig, ExposureSchedule
    from .frames import SensorConfig

    if p.noise < 0 or p.sharpen < 0 or p.readout_ms < 0 or not p.speed > 0:
        raise InputError("noise, sharpen and readout_ms must be >= 0 and speed > 0")
    if p.blur not in ("warp", "exact"):
        raise InputError(f"blur must be warp or exact, got {p.blur!r}")
    exposure = ExposureSchedule.parse(p.exposure)
    sensor = SensorConfig(exposure_s=exposure.seconds, read_noise=p.noise, shot_noise=p.noise / 6.0,
                          readout_s=p.readout_ms * 1e-3, blur_mode=p.blur, sharpen_amount=p.sharpen)
    return {"sensor": sensor, "exposure": exposure, "motion": p.motion, "speed": p.speed,
            "codec": CodecConfig(p.codec, p.bit_depth, p.full_range, p.crf,
                                 legacy=p.name == "legacy" and p.bit_depth == 8 and not p.full_range)}


def clean_twin_kwargs(p: RigPreset) -> dict:
    """:func:`recording_kwargs` of the clean twin: the same seed, motion, noise and coding;
    sharp (exposure 0), global shutter, no sharpening."""
    from .envelope import ExposureSchedule  # lazy: see recording_kwargs

    kw = recording_kwargs(p)
    kw["sensor"] = replace(kw["sensor"], exposure_s=0.0, readout_s=0.0, sharpen_amount=0.0,
                           blur_mode="warp")
    kw["exposure"] = ExposureSchedule("fixed", 0.0)
    return kw
