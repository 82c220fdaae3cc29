#!/usr/bin/env python
"""Accuracy acceptance on the envelope recordings (issue 14): ``mocap-gt process`` against the
strong baseline, side by side on the same frames, in one run.

For each envelope recording (rendered with ``mocap-gt synth rig`` at --resolution, --frames
frames, once, into --cache; reused while the render arguments are the same):

- ``mocap-gt process`` with its default options (``process_video``, ProcessOptions());
- the strong baseline (``mocap_gt.tools.baseline``: OpenCV full-frame undistortion, pupil at
  quad_decimate 1, one joint SQPnP + LM per frame) on the same decoded frames;
- per distance band (``synth.truth.BANDS``: 1-2, 2-4, 4-6 m): median translation [mm] /
  rotation [deg] of each, the ratio baseline / process of the median translation (the target
  is >= 1.5), the labelled share of the frames with a tag >= 30 px, frames > 5 deg, and the
  mean signed range error (||t_est|| - ||t_true||) as % of the distance (target |.| <= 0.02 %);
- the wall-clock frames/s of process and of decode-only before and after it (their ratio;
  the target is >= 0.6).

Exit code 0 always (it measures; the verdict per target is printed). The frame counts are in
the output.

  python benchmarks/accuracy_envelope.py --cache ../accuracy_cache --json accuracy.json
  python benchmarks/accuracy_envelope.py --cache C --recordings tripod,tripod-clean --frames 90
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from mocap_gt.cli import main as cli_main
from mocap_gt.io.bop import read_scene
from mocap_gt.io.kalibr import load_camera
from mocap_gt.io.video import VideoReader
from mocap_gt.marker.options import ProcessOptions
from mocap_gt.marker.pipeline import process_video
from mocap_gt.marker.rig import load_rig
from mocap_gt.synth.truth import BANDS, band_stats, frame_errors, read_gt
from mocap_gt.tools import baseline as baseline_mod
from mocap_gt.tags.detect import DetectorConfig
from mocap_gt.tools.baseline import strong_baseline_poses

# name -> (what it is, `mocap-gt synth rig` arguments besides --out/--frames/--resolution).
# The presets are synth-envelope's (``mocap-gt synth rig --help``); "<name>-clean" is the clean
# twin rendered with it (--twin: same seed and trajectory, sharp, global shutter, no sharpening).
ENVELOPE = {
    "tripod": ("robot walking a loop before a still camera, 1/120 s", ["--preset", "tripod", "--twin"]),
    "handheld": ("a person following the walking robot, jerks and turns, 1/120 s",
                 ["--preset", "handheld", "--twin"]),
    "handheld-brisk": ("the handheld path 1.8x faster, 1/120 s", ["--preset", "handheld-brisk", "--twin"]),
    "indoor": ("handheld, auto exposure 1/60 s and longer, more noise", ["--preset", "indoor", "--twin"]),
    # the legacy orbit (camera circling the standing object) at a fixed exposure
    "orbit120": ("camera circling the standing object, 1/120 s", ["--seed", "0", "--exposure", str(1 / 120)]),
    "orbit0": ("clean twin of orbit120 (same seed, exposure 0)", ["--seed", "0", "--exposure", "0"]),
}
CLEAN = "-clean"
TARGET_RATIO = 1.5
TARGET_RANGE_PCT = 0.02
TARGET_SHARE = 0.99
TARGET_SPEED = 0.6


def ensure_recording(cache: Path, name: str, frames: int, resolution: str) -> Path:
    """The recording folder, rendered when absent or rendered with other arguments ("X-clean":
    the twin folder of X, rendered with it)."""
    base = name[:-len(CLEAN)] if name.endswith(CLEAN) else name
    args = ENVELOPE[base][1] + ["--frames", str(frames), "--resolution", resolution]
    out = cache / f"{base}_{resolution}_{frames}"
    stamp = out / "render_args.json"
    if not (stamp.exists() and json.loads(stamp.read_text()) == args and (out / "gt.json").exists()):
        shutil.rmtree(out, ignore_errors=True)
        shutil.rmtree(Path(f"{out}_clean"), ignore_errors=True)
        print(f"rendering {base}: mocap-gt synth rig {' '.join(args)} (slow at 4K)", flush=True)
        t0 = time.perf_counter()
        rc = cli_main(["synth", "rig", "--out", str(out), *args])
        if rc != 0:
            raise SystemExit(f"mocap-gt synth rig failed for {base} (exit {rc})")
        stamp.write_text(json.dumps(args))
        print(f"  rendered in {time.perf_counter() - t0:.0f} s", flush=True)
    return Path(f"{out}_clean") if name.endswith(CLEAN) else out


def decode_only_fps(video: Path) -> float:
    t0, n = time.perf_counter(), 0
    with VideoReader(video) as r:
        for fr in r.frames(gray=True):
            n += int(fr.image[0, 0] >= 0)
    return n / (time.perf_counter() - t0)


def detector_variant(spec: str, gt) -> DetectorConfig:
    """DetectorConfig from "k=v,k=v" (True/False/None/numbers); exposure_frac=gt: the
    recording's median exposure x frame rate (what the file's metadata gives)."""
    kw = {}
    for item in filter(None, spec.split(",")):
        k, v = item.split("=")
        if k == "exposure_frac" and v == "gt":
            exp = [f.data.get("exposure_s") for f in gt.frames.values() if f.data.get("exposure_s") is not None]
            kw[k] = float(np.median(exp) * gt.fps) if exp else None
        else:
            kw[k] = {"True": True, "False": False, "None": None}.get(v, None if v == "None" else v)
            if isinstance(kw[k], str):
                kw[k] = float(v)
    return replace(DetectorConfig(), **kw)


def run_process(rec: Path, work: Path, detector: DetectorConfig | None = None) -> tuple[dict, float]:
    """({frame: T_cam_object}, frames/s) of process_video with the default options (and
    ``detector`` settings when given)."""
    camera, rig = load_camera(rec / "camchain.yaml"), load_rig(rec / "rig.yaml")
    scene = work / "scene"
    shutil.rmtree(scene, ignore_errors=True)
    t0 = time.perf_counter()
    opts = ProcessOptions() if detector is None else ProcessOptions(detector=detector)
    res = process_video(rec / "video.mp4", scene, camera, rig, opts,
                        camera_file=rec / "camchain.yaml", rig_file=rec / "rig.yaml", video_sha256="-")
    fps = res.frames / (time.perf_counter() - t0)
    poses = dict(read_scene(scene).poses)
    shutil.rmtree(scene, ignore_errors=True)
    return poses, fps


def baseline_cached(rec: Path) -> dict:
    """Strong-baseline poses of a recording, cached beside it (keyed by the video's size and
    mtime and the baseline module's source: quad_decimate 1 on a 4K frame costs seconds)."""
    src = Path(baseline_mod.__file__).read_bytes()
    st = (rec / "video.mp4").stat()
    key = hashlib.sha256(src + f"{st.st_size}:{st.st_mtime_ns}".encode()).hexdigest()
    cache = rec / "strong_baseline.json"
    if cache.exists():
        d = json.loads(cache.read_text())
        if d.get("key") == key:
            return {int(k): np.asarray(v, float).reshape(4, 4) for k, v in d["poses"].items()}
    camera, rig = load_camera(rec / "camchain.yaml"), load_rig(rec / "rig.yaml")
    t0 = time.perf_counter()
    poses = strong_baseline_poses(rec / "video.mp4", camera, rig)
    print(f"  strong baseline: {time.perf_counter() - t0:.0f} s", flush=True)
    cache.write_text(json.dumps({"key": key, "poses": {str(k): T.ravel().tolist() for k, T in poses.items()}}))
    return poses


def band_rows(poses: dict, gt) -> dict:
    out = {}
    for b in band_stats(frame_errors(poses, gt), BANDS, include_all=True):
        rng = (float(np.mean(b.range_mm / (b.distance_m * 1e3)) * 100) if len(b.range_mm) else None)
        out[b.name] = {"frames": b.frames, "labelled": b.labelled, "frames_tag30": b.frames_tag30,
                       "labelled_tag30": b.labelled_tag30, "share_tag30": b.labelled_share_tag30,
                       "t_mm": b.t_median_mm, "r_deg": b.r_median_deg, "flips": b.flips,
                       "range_pct": rng}
    return out


def fmt(v, spec):
    return "-" if v is None else format(v, spec)


def print_table(name: str, desc: str, proc: dict, base: dict, speed: dict, variant: dict | None = None,
                spec: str = ""):
    print(f"\n### {name}: {desc}")
    print(f"process {speed['process_fps']:.2f} frames/s, decode-only {speed['decode_fps']:.2f} "
          f"(ratio {speed['ratio']:.2f}, target >= {TARGET_SPEED})")
    print("| band | frames (tag>=30px) | process t mm / r deg | baseline t mm / r deg | ratio t | "
          "labelled tag>=30 px process / baseline | >5 deg p / b | mean range % p / b |")
    print("|---|---|---|---|---|---|---|---|")
    for band in proc:
        p, b = proc[band], base[band]
        ratio = (b["t_mm"] / p["t_mm"]) if p["t_mm"] and b["t_mm"] else None
        print(f"| {band} | {p['frames']} ({p['frames_tag30']}) | {fmt(p['t_mm'], '.2f')} / {fmt(p['r_deg'], '.3f')} | "
              f"{fmt(b['t_mm'], '.2f')} / {fmt(b['r_deg'], '.3f')} | {fmt(ratio, '.2f')} | "
              f"{fmt(p['share_tag30'], '.1%')} / {fmt(b['share_tag30'], '.1%')} | {p['flips']} / {b['flips']} | "
              f"{fmt(p['range_pct'], '+.3f')} / {fmt(b['range_pct'], '+.3f')} |")
    if variant:
        print(f"\nprocess --detector {spec}: "
              + "; ".join(f"{band} {fmt(v['t_mm'], '.2f')} mm / {fmt(v['r_deg'], '.3f')} deg, ratio "
                          f"{fmt(base[band]['t_mm'] / v['t_mm'] if v['t_mm'] and base[band]['t_mm'] else None, '.2f')}, "
                          f"range {fmt(v['range_pct'], '+.3f')} %, labelled {fmt(v['share_tag30'], '.1%')}, "
                          f">5 deg {v['flips']}" for band, v in variant.items()))


def verdicts(results: dict) -> list[str]:
    out = []
    for name, r in results.items():
        for band in (f"{lo:g}-{hi:g} m" for lo, hi in BANDS):
            p, b = r["process"][band], r["baseline"][band]
            if not p["labelled"] or not b["labelled"]:
                out.append(f"{name} {band}: no labelled frames (process {p['labelled']}, baseline {b['labelled']})")
                continue
            ratio = b["t_mm"] / p["t_mm"]
            out.append(f"{name} {band}: t ratio {ratio:.2f} ({'met' if ratio >= TARGET_RATIO else 'NOT met'}), "
                       f"rotation {p['r_deg']:.3f} vs {b['r_deg']:.3f} deg "
                       f"({'met' if p['r_deg'] <= b['r_deg'] else 'NOT met'}), range {p['range_pct']:+.4f} % "
                       f"({'met' if abs(p['range_pct']) <= TARGET_RANGE_PCT else 'NOT met'})")
        a = r["process"]["all"]
        share = a["share_tag30"]
        out.append(f"{name}: labelled {fmt(share, '.1%')} of {a['frames_tag30']} frames with a tag >= 30 px "
                   f"({'met' if share is not None and share >= TARGET_SHARE else 'NOT met'}), {a['flips']} frames > 5 deg "
                   f"({'met' if a['flips'] == 0 else 'NOT met'}), speed ratio {r['speed']['ratio']:.2f} "
                   f"({'met' if r['speed']['ratio'] >= TARGET_SPEED else 'NOT met'})")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", type=Path, required=True, help="folder of the rendered recordings (reused)")
    ap.add_argument("--recordings", default=",".join(n + s for n in ENVELOPE if not n.startswith("orbit") for s in ("", CLEAN)),
                    help=f"comma-separated names: {list(ENVELOPE)}, each also with {CLEAN} (its clean twin, "
                         "where the preset renders one); default: every preset and its twin")
    ap.add_argument("--frames", type=int, default=150, help="frames per recording (default: 150)")
    ap.add_argument("--resolution", default="3840x2160", help="WxH (default: 3840x2160)")
    ap.add_argument("--variant", default="", help="also process with these DetectorConfig settings, "
                    "k=v,k=v (exposure_frac=gt: the recording's exposure x fps, as metadata gives it)")
    ap.add_argument("--json", type=Path, help="write the figures here")
    a = ap.parse_args(argv)
    names = [n.strip() for n in a.recordings.split(",") if n.strip()]
    bad = [n for n in names if n not in ENVELOPE and not (n.endswith(CLEAN) and n[:-len(CLEAN)] in ENVELOPE)]
    if bad:
        ap.error(f"unknown recording(s) {bad}; known: {list(ENVELOPE)}")
    a.cache.mkdir(parents=True, exist_ok=True)
    results = {}
    print(f"accuracy_envelope: {a.resolution}, {a.frames} frames per recording, nproc {os.cpu_count()}, "
          f"load {os.getloadavg()[0]:.1f}", flush=True)
    for name in names:
        rec = ensure_recording(a.cache, name, a.frames, a.resolution)
        gt = read_gt(rec)
        d0 = decode_only_fps(rec / "video.mp4")
        poses, pfps = run_process(rec, a.cache / "work")
        d1 = decode_only_fps(rec / "video.mp4")
        base = baseline_cached(rec)
        variant = None
        if a.variant:
            vposes, _ = run_process(rec, a.cache / "work", detector_variant(a.variant, gt))
            variant = band_rows(vposes, gt)
        speed = {"process_fps": pfps, "decode_fps": float(np.mean([d0, d1])), "ratio": pfps / float(np.mean([d0, d1]))}
        stem = name[:-len(CLEAN)] if name.endswith(CLEAN) else name
        desc = ENVELOPE[stem][0] + (" -- clean twin (sharp, global shutter)" if name != stem else "")
        results[name] = {"description": desc, "render_args": ENVELOPE[stem][1],
                         "frames": len(gt.frames), "process": band_rows(poses, gt),
                         "baseline": band_rows(base, gt), "speed": speed,
                         "variant": None if variant is None else {"detector": a.variant, "bands": variant}}
        print_table(name, desc, results[name]["process"], results[name]["baseline"], speed, variant, a.variant)
    print("\n## verdicts (issue 14 targets)")
    for line in verdicts(results):
        print("- " + line)
    if a.json:
        a.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
