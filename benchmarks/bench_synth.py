"""Measure the synthetic renderer's speed: seconds per frame (render + blur + noise + H.264).

    python benchmarks/bench_synth.py [--resolution 3840x2160] [--frames 10] [--kind rig|calibration]

The one-off set-up (ray cache of the lens, background panorama, noise field) is reported
separately; "per frame" is the steady-state cost of one output frame.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--resolution", default="3840x2160")
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--kind", choices=("rig", "calibration"), default="rig")
    p.add_argument("--model", default="pinhole-radtan")
    a = p.parse_args()
    w, h = (int(v) for v in a.resolution.split("x"))

    from mocap_gt.synth import render as R
    from mocap_gt.synth.calibration import render_calibration_recording
    from mocap_gt.synth.rig import render_rig_recording

    cam = R.gopro_camera(a.model, (w, h))
    t0 = time.perf_counter()
    R.FrameSynth(cam, 0)        # warms the per-camera ray cache (kept by lru_cache)
    setup = time.perf_counter() - t0
    c0 = time.process_time()
    R.FrameSynth(cam, 0)        # what the recording's own set-up costs (panorama, noise field)
    setup_cpu = time.process_time() - c0
    with tempfile.TemporaryDirectory() as tmp:
        fn = render_rig_recording if a.kind == "rig" else render_calibration_recording
        t0, c0 = time.perf_counter(), time.process_time()
        rec = fn(Path(tmp) / "rec", model=a.model, resolution=(w, h), frames=a.frames, progress=False)
        total, cpu = time.perf_counter() - t0, time.process_time() - c0
    # CPU seconds (all threads) are robust to other processes sharing the machine
    print(f"{a.kind} {w}x{h} {a.model}: set-up {setup:.2f} s (ray cache, panorama, noise); "
          f"{rec.seconds_per_frame:.3f} s wall per frame, "
          f"{(cpu - setup_cpu) / a.frames:.3f} CPU-s per frame over {a.frames} frames "
          f"(call total {total:.1f} s); machine load {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
