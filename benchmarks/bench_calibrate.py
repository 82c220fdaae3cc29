#!/usr/bin/env python
"""Benchmark: wall time of ``mocap-gt calibrate`` on a 2-minute 3840x2160 30 fps recording
(issue 3 acceptance: <= 90 s on the 2-core machine), plus the accuracy against the truth.

Usage:
  python benchmarks/bench_calibrate.py --video V.mp4 --target T.yaml [--truth camchain.yaml]
  python benchmarks/bench_calibrate.py --work DIR [--source SYNTH_DIR] [--model pinhole-radtan]

Without --video the recording is made from a synthetic calibration recording (``mocap-gt synth
calibration``; rendered into DIR/source unless --source names an existing one): exact 4K
renders cost seconds per frame, far too slow for 3600 frames, so the source has N rendered
poses (default 120) and each is held for 3600 / N frames, encoded as a GoPro does (H.264 High,
closed GOP of 15 frames = 0.5 s, 2 B-frames, crf 23) with fresh sensor noise (sigma 1.5 grey
levels) at every GOP start. Key frames therefore cost what real ones cost to decode; the
frames in between are near-static and cheap to encode (a real 2-minute GoPro file is ~1 GB,
this one ~350 MB). The calibrator's default scan seeks to key frames and decodes only those
(see mocap_gt.calib.calibrate.scan_recording), so the in-between frames are never read.

Prints one JSON line: seconds, frames, accuracy (focal error %, principal-point error px,
largest model disagreement px over the image) and whether the 90 s goal is met.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path


def build_video(source: Path, out: Path, fps: float = 30.0, seconds: float = 120.0,
                noise: float = 1.5, crf: int = 23, gop: int = 15) -> Path:
    """H.264 like a GoPro's (High profile, closed GOP of ``gop`` frames = 0.5 s, 2 B-frames)."""
    from fractions import Fraction

    import av
    import numpy as np

    from mocap_gt.io.video import VideoReader

    with VideoReader(source / "video.mp4") as r:
        frames = [f.image.copy() for f in r.frames(gray=True)]
    n_out = int(round(fps * seconds))
    hold = n_out / len(frames)
    rng = np.random.default_rng(0)
    h, w = frames[0].shape
    t0 = time.perf_counter()
    tmp = out.with_name(out.stem + ".tmp" + out.suffix)
    with av.open(str(tmp), "w") as c:
        s = c.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        s.options = {"crf": str(crf), "preset": "veryfast",
                     "x264-params": f"keyint={gop}:min-keyint={gop}:bframes=2:scenecut=0"}
        chroma = np.full((h // 2, w // 2), 128, np.uint8)
        yuv = None
        for i in range(n_out):
            if i % gop == 0 or yuv is None:  # fresh sensor noise at every GOP start
                src = frames[min(len(frames) - 1, int(i / hold))].astype(np.float32)
                g = np.clip(src + rng.normal(0, noise, src.shape).astype(np.float32), 0, 255)
                yuv = np.concatenate([g.astype(np.uint8), chroma.reshape(h // 4, w),
                                      chroma.reshape(h // 4, w)])
            for p in s.encode(av.VideoFrame.from_ndarray(yuv, format="yuv420p")):
                c.mux(p)
            if i % 300 == 0:
                print(f"  encoded {i}/{n_out} frames ({time.perf_counter() - t0:.0f} s)",
                      file=sys.stderr, flush=True)
        for p in s.encode():
            c.mux(p)
    tmp.rename(out)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--video", type=Path, help="existing recording to calibrate")
    ap.add_argument("--target", type=Path, help="target YAML (default: the synthetic one)")
    ap.add_argument("--truth", type=Path, help="true camchain for the accuracy figures")
    ap.add_argument("--work", type=Path, default=Path("bench_calibrate_work"))
    ap.add_argument("--source", type=Path, help="existing `synth calibration` folder")
    ap.add_argument("--model", default="pinhole-radtan")
    ap.add_argument("--poses", type=int, default=120, help="rendered poses (default 120)")
    ap.add_argument("--limit", type=float, default=90.0, help="goal [s] (default 90)")
    ap.add_argument("extra", nargs="*", help="extra arguments for mocap-gt calibrate (after --)")
    a = ap.parse_args(argv)

    work = a.work
    work.mkdir(parents=True, exist_ok=True)
    if a.video is None:
        src = a.source
        if src is None:
            src = work / "source"
            if not (src / "video.mp4").exists():
                from mocap_gt.synth.calibration import render_calibration_recording

                print(f"rendering {a.poses} 4K poses into {src} (slow)", file=sys.stderr)
                render_calibration_recording(src, model=a.model, resolution=(3840, 2160),
                                             frames=a.poses, fps=a.poses / 120.0, progress=True)
        video = work / "video_2min_4k30.mp4"
        if not video.exists():
            print(f"building {video}", file=sys.stderr)
            build_video(src, video)
        target = a.target or src / "target.yaml"
        truth = a.truth or src / "camchain.yaml"
    else:
        video, target, truth = a.video, a.target, a.truth
        if target is None:
            ap.error("--target is needed with --video")

    out = work / "bench_camchain.yaml"
    # a process of its own, as a user runs it (start-up and imports included in the wall time)
    cmd = [sys.executable, "-m", "mocap_gt.cli", "calibrate", str(video), "--target", str(target),
           "--model", a.model, "--out", str(out), "--no-progress", *a.extra]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    sys.stderr.write(proc.stdout + proc.stderr)
    res = {"video": str(video), "command": " ".join(cmd[2:]), "exit_code": proc.returncode,
           "seconds": round(wall, 2), "goal_seconds": a.limit, "goal_met": wall <= a.limit
           and proc.returncode == 0}
    if proc.returncode == 0 and truth and Path(truth).exists():
        from mocap_gt.calib.calibrate import model_disagreement
        from mocap_gt.io.kalibr import read_camchain

        est, tru = read_camchain(out), read_camchain(truth)
        fi, ft = est.intrinsics[-4:], tru.intrinsics[-4:]
        res.update({"focal_error_pct": [round(100 * (fi[k] / ft[k] - 1), 4) for k in (0, 1)],
                    "pp_error_px": [round(fi[k] - ft[k], 3) for k in (2, 3)],
                    "max_disagreement_px": round(model_disagreement(est, tru), 3)})
    with __import__("av").open(str(video)) as c:
        s = c.streams.video[0]
        res.update({"resolution": [s.codec_context.width, s.codec_context.height],
                    "frames": s.frames, "fps": float(s.average_rate or 0)})
    print(json.dumps(res))
    return 0 if res["goal_met"] else 1


if __name__ == "__main__":
    sys.exit(main())
