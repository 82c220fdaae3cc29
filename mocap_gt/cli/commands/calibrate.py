"""Kalibr-compatible intrinsic calibration from a recording of a calibration target.

RECORDING is a video file (MP4/MOV/..., any resolution, H.264/HEVC), a folder of images, or a
Kalibr-style folder of nanosecond-named images (DIR/ or DIR/cam0/). The target is a Kalibr
target YAML (aprilgrid tag36h11 with 2-bit border, or checkerboard). Writes the camchain YAML
(--out) exactly as Kalibr does, <out>-results-cam.txt next to it, and with --report DIR the PNG
plots + report.json. Units: pixels (OpenCV convention: integer = pixel centre), metres.

Exit codes: 0 ok; 2 bad input (missing file, bad target YAML, unreadable video) -- also when
the video is damaged part-way: the frames before the damage are used, the results written and
the damage reported; 3 calibration impossible (no target, too few views).

Views: blurred ones (tag-edge width; target motion x --exposure) are dropped, the rest picked
by how much each lowers the projection uncertainty over the image. After Kalibr's lines,
results-cam.txt says how far the calibration can be trusted: the 1-sigma projection uncertainty
over the image (and mrcal's variant at a working distance), the image regions the target never
covered, two calibrations from disjoint halves of the views and how far they disagree, and a
verdict (not good enough for millimetre labels when the 95th percentile exceeds 0.1 px, with the
regions and tilts to record); --report adds uncertainty.png and the maps in report.json.

A GoPro video's settings (lens mode, field of view, sensor read-out time, resolution) are written
to <out>-gopro.yaml beside the camchain and listed in results-cam.txt; `mocap-gt process`
refuses videos recorded in another lens mode or sensor crop. Stabilised (HyperSmooth) and
SuperView/HyperView recordings are refused.

Example:
  mocap-gt calibrate gopro.mp4 --target calib/targets/aprilgrid_6x6_83mm.yaml \\
      --model pinhole-radtan --out calib/gopro.yaml --report calib/gopro_report
"""
from __future__ import annotations

import contextlib
from pathlib import Path

import argparse
import sys


def _seconds(text: str) -> float:
    """'0.008' or '1/120' -> seconds (argparse type)."""
    try:
        num, _, den = text.partition("/")
        v = float(num) / float(den) if den else float(num)
    except (ValueError, ZeroDivisionError):
        raise argparse.ArgumentTypeError(f"expected seconds such as 0.0083 or 1/120, got '{text}'") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got '{text}'")
    return v


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", help="video file, image folder or Kalibr image folder")
    p.add_argument("--target", required=True, help="Kalibr target YAML (aprilgrid or checkerboard)")
    p.add_argument("--model", default="pinhole-radtan",
                   choices=["pinhole-radtan", "pinhole-equi", "ds", "eucm", "pinhole-radtan8"],
                   help="camera model, Kalibr's names (default: pinhole-radtan); pinhole-radtan8 "
                        "= OpenCV's 8-coefficient rational model, an extension written as "
                        "distortion_model radtan8 that Kalibr itself does NOT read; use it for "
                        "lenses with strong higher-order radial distortion (on the LifeCam "
                        "webcam set pinhole-radtan is 1.2 %% off in focal length, radtan8 0.1 %%)")
    p.add_argument("--out", required=True, help="camchain YAML to write (Kalibr format)")
    p.add_argument("--report", metavar="DIR", help="write PNG plots and report.json into DIR")
    p.add_argument("--every", type=int, default=None, metavar="N",
                   help="examine every N-th frame (default: 1 for image folders; for videos the "
                        "stride that examines at most --auto-frames frames)")
    p.add_argument("--auto-frames", type=int, default=600, metavar="N",
                   help="at most N frames examined by the default video scan, spread evenly "
                        "(default: 600; frames larger than 1920x1080 get proportionally fewer, at "
                        "least 150: a 4K video 150); videos with >= 60 key frames are scanned by "
                        "decoding key frames only. The frames examined depend only on the "
                        "recording, so the same recording always gives the same calibration")
    p.add_argument("--time-budget", type=float, default=0.0, metavar="S",
                   help="opt-in: stop the default video scan early when S seconds would be "
                        "exceeded (never below 150 frames); the result then depends on how busy "
                        "the machine is (default: 0 = off)")
    p.add_argument("--exposure", type=_seconds, default=None, metavar="S",
                   help="shutter time [s], e.g. 1/120, when known: each view's motion blur is "
                        "then also measured from the target's motion between examined frames "
                        "(default: a GoPro video's per-frame shutter time from its metadata)")
    p.add_argument("--max-blur", type=float, default=None, metavar="PX",
                   help="views blurred by more than PX pixels are not used (default: 2 up to "
                        "1920 px wide, proportionally more for wider frames, 4 at 4K; 0 = keep "
                        "all); less blurred views count less in the view selection")
    p.add_argument("--view-selection", choices=["information", "spread"], default="information",
                   help="information (default): views picked one at a time by how much they "
                        "lower the projection uncertainty over the image; spread: the older "
                        "farthest-point selection on where the board lies in the image")
    p.add_argument("--max-frames", type=int, default=None, metavar="N",
                   help="stop after examining N frames (default: all)")
    p.add_argument("--max-views", type=int, default=60,
                   help="well-spread views kept for the refinement (default: 60)")
    p.add_argument("--min-views", type=int, default=5,
                   help="fewer usable views is an error (default: 5)")
    p.add_argument("--outlier-sigma", type=float, default=4.0,
                   help="remove corners with |error| > this many sigma per axis [px/px], as "
                        "Kalibr (default: 4; 0 = keep all)")
    p.add_argument("--min-views-outlier", type=int, default=20, metavar="N",
                   help="apply the outlier rule only with more than N views, as Kalibr's option "
                        "of the same name (default: 20; 0 = always)")
    p.add_argument("--working-distance", type=float, default=None, metavar="M",
                   help="distance [m] of the mrcal-style uncertainty map (default: the median "
                        "distance of the target in the used views)")
    p.add_argument("--workers", type=int, default=2, help="detection threads (default: 2)")
    p.add_argument("--rostopic", default="/cam0/image_raw",
                   help="rostopic written into the camchain (default: /cam0/image_raw)")
    p.add_argument("--allow-stabilised", action="store_true",
                   help="calibrate from GoPro footage recorded with HyperSmooth / electronic "
                        "stabilisation (refused by default: each frame is rotated and cropped)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


@contextlib.contextmanager
def _naming(path: Path, written: Path | None):
    """A write error (full disk, read-only folder) as one line naming the output being written
    and what was already written before it."""
    from ...core.errors import ProcessingError

    try:
        yield
    except OSError as e:
        done = f"; {written} was written" if written is not None else ""
        raise ProcessingError(f"cannot write ({e.strerror or e}){done}", file=e.filename or path) from None


def run(args) -> int:
    from ...calib.calibrate import CalibrationOptions, calibrate_recording
    from ...calib.report import results_path_for, summary_lines, write_report, write_results_txt
    from ...calib.uncertainty import assess
    from ...core.errors import InputError, VideoError
    from ...io.kalibr import read_target, write_camchain

    for name in ("every", "max_frames", "max_views", "min_views", "workers", "auto_frames"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise InputError(f"--{name.replace('_', '-')} must be >= 1, got {v}")
    if args.min_views_outlier < 0:
        raise InputError(f"--min-views-outlier must be >= 0, got {args.min_views_outlier}")
    if args.time_budget < 0 or (args.max_blur is not None and args.max_blur < 0):
        raise InputError("--time-budget and --max-blur must be >= 0")
    if args.working_distance is not None and not args.working_distance > 0:
        raise InputError(f"--working-distance must be > 0 [m], got {args.working_distance}")
    target = read_target(args.target)
    gopro = _gopro_recording(args.recording, args.allow_stabilised)
    opts = CalibrationOptions(model=args.model, max_views=args.max_views,
                              min_views=args.min_views, outlier_sigma=args.outlier_sigma,
                              min_views_outlier=args.min_views_outlier,
                              selection=args.view_selection,
                              exposure_s=args.exposure or _gopro_exposure(gopro),
                              max_blur_px=args.max_blur)
    res = calibrate_recording(args.recording, target, opts, every=args.every,
                              max_frames=args.max_frames, workers=args.workers,
                              progress=not args.no_progress and sys.stderr.isatty(),
                              max_auto_frames=args.auto_frames,
                              time_budget_s=args.time_budget or None)
    trust = assess(res, distance=args.working_distance)
    with _naming(Path(args.out), None):
        out = write_camchain(args.out, res.camera, rostopics=[args.rostopic])
    with _naming(results_path_for(out), out):
        txt = write_results_txt(results_path_for(out), res, target, args.rostopic, trust)
    with _naming(Path(str(out)), out):
        sidecar = _write_gopro_sidecar(out, txt, gopro, res.camera.resolution)
    for line in summary_lines(res, trust):
        print(line)
    print(f"wrote {out} and {txt}" + (f" and {sidecar}" if sidecar else ""))
    if args.report:
        with _naming(Path(args.report), out):
            files = write_report(args.report, res, target, trust)
        print(f"wrote report: {len(files)} files in {args.report}")
    damage = res.stats.get("damage")
    if damage:
        err = VideoError(f"recording damaged ({damage}); calibrated from the "
                         f"{res.stats['n_frames_examined']} frames read before it",
                         file=args.recording)
        print(f"mocap-gt calibrate: warning: {err}", file=sys.stderr)
        return err.exit_code
    return 0


def _gopro_recording(recording, allow_stabilised: bool):
    """GoProMetadata of a GoPro video recording (None otherwise), after refusing stabilised
    (unless allowed) and SuperView/HyperView footage; warnings go to stderr."""
    from pathlib import Path

    from ...io.gopro import check_footage, read_gopro_metadata

    if not Path(recording).is_file():
        return None
    meta = read_gopro_metadata(recording)
    for w in check_footage(meta, recording, allow_stabilised=allow_stabilised):
        print(f"mocap-gt calibrate: warning: {recording}: {w}", file=sys.stderr)
    return meta


def _gopro_exposure(meta) -> float | None:
    """Median shutter time [s] of a GoPro recording's per-frame SHUT samples (None without)."""
    import numpy as np

    sh = None if meta is None else np.asarray(meta.shutter_s, float)
    if sh is None or not len(sh) or not np.isfinite(sh).any():
        return None
    v = float(np.nanmedian(sh))
    return v if v > 0 else None


def _write_gopro_sidecar(camchain, results_txt, meta, resolution):
    """<out>-gopro.yaml + lines in results-cam.txt for a GoPro recording; otherwise remove a
    sidecar left by an earlier calibration to the same --out (it would describe another one)."""
    from ...io.gopro import sidecar_path_for, summary_lines, write_calibration_sidecar

    if meta is None:
        sidecar_path_for(camchain).unlink(missing_ok=True)
        return None
    path = write_calibration_sidecar(camchain, meta, resolution)
    with open(results_txt, "a") as f:
        f.write(f"\nGoPro recording (mocap-gt, from the video's metadata; also in {path.name}):\n"
                + "\n".join(summary_lines(meta)) + "\n")
    return path
