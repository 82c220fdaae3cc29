"""Options of a ``process`` run and the record of one video's outcome."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

from ..core.errors import InputError
from ..tags.detect import DetectorConfig
from .fusion import TrackerConfig
from .smooth import SmootherConfig

IMAGE_FORMATS = ("png", "jpg")
MAX_OUTPUT_SIDE = 8192   # --size: larger than any source video's side
MAX_HAMMING = 3          # the AprilTag library decodes up to 3 corrected bits


# Ranges of the stage settings a user may set (--detector/--tracker/--smoother NAME=VALUE):
# {group: {field: (lower bound, strict, upper bound or None)}}. Outside them a setting crashes
# the decoder (nthreads 0: SIGFPE in pupil-apriltags), divides by zero (max_decimate 0) or
# silently gates every frame (gate_chi2 <= 0, q_acc 0).
STAGE_LIMITS = {
    "detector": {"full_decimate": (0, True, None), "upsample_below_px": (0, False, None),
                 "decimate_px": (0, True, None), "max_decimate": (1, False, None),
                 "roi_margin": (0, False, None), "roi_min_margin_px": (0, False, None),
                 "keep_lost": (0, False, None), "quad_sigma": (0, False, None),
                 "decode_sharpening": (0, False, None), "nthreads": (1, False, 64),
                 "refine_below_px": (0, False, None), "refine_raw_below_px": (0, False, None),
                 "full_every": (1, False, None), "roi_contrast_frac": (0, False, 1),
                 "contrast_reset_every": (1, False, None), "full_default_every": (1, False, None),
                 "first_min_diff": (0, False, 255), "ecc_max_px_per_bit": (3, False, None)},
    "tracker": {"corner_sigma_px": (0, True, None), "max_reproj_px": (0, True, None),
                "decisive_chi2": (0, False, None), "max_speed": (0, True, None),
                "max_rate": (0, True, None), "history_s": (0, False, None),
                "reset_after": (1, False, None), "max_hyp_chi2": (0, False, None),
                "max_rot_std": (0, True, None), "min_view_cos": (0, False, 1)},
    "smoother": {"q_acc": (0, True, None), "q_alpha": (0, True, None), "q_tilt": (0, True, None),
                 "gate_chi2": (0, True, None), "max_gap_s": (0, True, None),
                 "rate_sigma": (0, True, None), "iterations": (1, False, None),
                 "max_rot_std": (0, True, None), "decisive_chi2": (0, False, None)},
}
# set by their own options (which win over the config field): refused as NAME=VALUE
RESERVED = {"detector": {"max_hamming": "--max-hamming"}, "tracker": {"method": "--fusion"}}


@dataclass(frozen=True)
class ProcessOptions:
    """Options of one ``process`` run (everything that changes the output is hashed).

    size: output (width, height) [px]; stride: label every stride-th frame; fusion: "joint" |
    "average"; smooth: "none" | "rts"; split: BOP split folder; image_format: "png" | "jpg";
    masks: write masks + scene_gt_info when the rig has an object model; max_hamming: accepted
    tag bit errors; mask_method: "raster" (exact mesh silhouettes) | "points" (the original
    work's projected surface samples); joint_states: path of a joint-states CSV (``frame`` or
    ``time_s`` column + one column per URDF joint, rad or m) -> masks of the whole robot (every
    URDF link, legs by forward kinematics); the pose label stays the object frame's (the base).
    allow_stabilised: label GoPro footage whose image the camera stabilised (refused otherwise).
    readout_ms: rolling-shutter read-out of the rows top to bottom [ms] (0 = global shutter;
    None = the GoPro metadata's, else the calibration sidecar's, else 0); with a read-out each
    corner is fitted at its row's time and each label is at its cube's rows' time (docs/conventions.md).
    detector / tracker / smoother: the stages' configs (``max_hamming`` and ``fusion`` above win
    over ``detector.max_hamming`` and ``tracker.method``).
    """

    size: tuple[int, int] = (640, 480)
    stride: int = 1
    fusion: str = "joint"
    smooth: str = "none"
    split: str = "train"
    image_format: str = "png"
    masks: bool = True
    max_hamming: int = 0
    mask_method: str = "raster"
    joint_states: str | None = None
    allow_stabilised: bool = False     # label stabilised GoPro footage (refused otherwise)
    readout_ms: float | None = None    # rolling-shutter read-out [ms]; None = from the GoPro metadata, else 0
    detector: DetectorConfig = field(default_factory=DetectorConfig)   # advanced detector settings
    tracker: TrackerConfig = field(default_factory=TrackerConfig)      # advanced tracker settings (method = fusion)
    smoother: SmootherConfig = field(default_factory=SmootherConfig)   # smoother settings (with --smooth rts)

    def __post_init__(self):
        w, h = self.size
        if w <= 0 or h <= 0 or w % 2 or h % 2:
            raise InputError(f"--size must be two positive even numbers WxH, got {w}x{h}")
        if max(w, h) > MAX_OUTPUT_SIDE:
            # frames, masks and the rectification maps are held per frame in memory
            raise InputError(f"--size {w}x{h} is too large (at most {MAX_OUTPUT_SIDE} px a side)")
        if self.stride < 1:
            raise InputError(f"--stride must be >= 1, got {self.stride}")
        if not 0 <= self.max_hamming <= MAX_HAMMING:
            raise InputError(f"--max-hamming must be 0..{MAX_HAMMING} corrected bits "
                             f"(the AprilTag decoder's limit), got {self.max_hamming}")
        if self.fusion not in ("joint", "average"):
            raise InputError(f"--fusion must be joint or average, got {self.fusion!r}")
        if self.smooth not in ("none", "rts"):
            raise InputError(f"--smooth must be none or rts, got {self.smooth!r}")
        if self.image_format not in IMAGE_FORMATS:
            raise InputError(f"--image-format must be png or jpg, got {self.image_format!r}")
        if self.mask_method not in ("raster", "points"):
            raise InputError(f"--mask-method must be raster or points, got {self.mask_method!r}")
        if self.readout_ms is not None and not 0 <= self.readout_ms < 1000:
            raise InputError(f"--readout-ms must be a read-out time in [0, 1000) ms, got {self.readout_ms}")
        if not self.split or "/" in self.split or self.split.startswith("."):
            raise InputError(f"--split must be a plain folder name, got {self.split!r}")
        for group, limits in STAGE_LIMITS.items():
            cfg = getattr(self, group)
            for name, (lo, strict, hi) in limits.items():
                v = getattr(cfg, name)
                if v is None:
                    continue
                if v < lo or (strict and v == lo) or (hi is not None and v > hi):
                    want = f"{'>' if strict else '>='} {lo:g}" + (f" and <= {hi:g}" if hi is not None else "")
                    raise InputError(f"--{group} {name} must be {want}, got {v:g}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["size"] = list(self.size)
        return d


@dataclass(frozen=True)
class VideoResult:
    """Outcome of one video. ``error``: the video failed (nothing or a partial scene written);
    ``damage``: decoding stopped early (the frames before are labelled)."""

    video: str
    scene: str                     # "<split>/<scene:06d>"
    frames: int = 0                # frames processed (after stride)
    labelled: int = 0
    median_tags: float = float("nan")
    median_reproj_px: float = float("nan")
    warnings: tuple[str, ...] = ()
    damage: str | None = None
    error: str | None = None
    skipped: bool = False          # finished by an earlier run with the same inputs
    seconds: float = 0.0
    fps: float = 0.0
    timing: dict | None = None     # set-up / loop / after-loop seconds, CPU ms per frame by stage

    @property
    def failed(self) -> bool:
        return self.error is not None or self.damage is not None

    def to_dict(self) -> dict:
        d = asdict(self)
        d["warnings"] = list(self.warnings)
        return d

    @staticmethod
    def from_dict(d: dict) -> "VideoResult":
        d = dict(d)
        d["warnings"] = tuple(d.get("warnings", ()))
        known = VideoResult.__dataclass_fields__
        return VideoResult(**{k: v for k, v in d.items() if k in known})
