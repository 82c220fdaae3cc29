#!/usr/bin/env python3
"""Rolling shutter end to end: `process` with and without the read-out model against the
global-shutter twin (docs/decisions/rolling-shutter.md).

    python benchmarks/rolling_shutter.py [--presets tripod-rs,handheld-rs] [--resolution 1920x1080]
                                         [--frames 120] [--readout-ms 20] [--cache DIR] [--smooth none]

Per preset: renders (cached in --cache) the rolling-shutter recording (`mocap-gt synth rig
--preset P`) and its global-shutter twin (the same preset, seed, trajectory, exposure, noise
and coding with `--readout-ms 0`), runs `mocap-gt process` on the twin (global shutter), and
on the rolling-shutter recording twice: ignoring the rolling shutter (`--readout-ms 0`) and
modelling it (`--readout-ms R`). Prints per distance band (mocap_gt.synth.truth.BANDS) the
share labelled and the median translation [mm] / rotation [deg] errors against the truth at
the label's time (mid read-out, gt.json `T_cam_object_mid`; for the twin the frame's pose),
and the ratio of each median to the twin's (for the modelled run with a bootstrap 90 % interval:
a band of 60 frames leaves the ratio uncertain by about +-30 %). Acceptance (issue 15): the modelled run within
1.2x of the twin in every band.
"""
from __future__ import annotations

import argparse
import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np

from mocap_gt.cli import main as cli
from mocap_gt.io.bop import read_scene
from mocap_gt.synth.truth import BANDS, band_stats, frame_errors, read_gt


def _render(cache: Path, preset: str, readout_ms: float, res: str, frames: int, seed: int) -> Path:
    out = cache / f"{preset}_{res}_f{frames}_s{seed}_ro{readout_ms:g}"
    if not (out / "gt.json").exists():
        rc = cli(["synth", "rig", "--preset", preset, "--readout-ms", str(readout_ms),
                  "--resolution", res, "--frames", str(frames), "--seed", str(seed), "--out", str(out)])
        if rc:
            raise SystemExit(f"synth rig failed ({rc}) for {out}")
    return out


def _process(rec: Path, out: Path, readout_ms: float, smooth: str) -> dict:
    """T_cam_object per frame index of `mocap-gt process` on rec (out replaced)."""
    if out.exists():
        shutil.rmtree(out)
    rc = cli(["process", str(rec / "video.mp4"), "--camera", str(rec / "camchain.yaml"),
              "--rig", str(rec / "rig.yaml"), "--out", str(out), "--size", "320x180", "--no-masks",
              "--image-format", "jpg", "--smooth", smooth, "--readout-ms", str(readout_ms),
              "--no-progress"])
    if rc:
        raise SystemExit(f"process failed ({rc}) on {rec}")
    scene = read_scene(out / "train" / "000001")
    src = json.loads((out / "train" / "000001" / "scene_source.json").read_text())
    assert abs(src["rolling_shutter"]["readout_s"] - readout_ms / 1000) < 1e-12
    return scene.poses


def _truth_mid(rec: Path):
    """The truth at the label's time: each frame's mid read-out pose (the frame's pose when
    the file has none, e.g. a global shutter)."""
    gt = read_gt(rec)
    frames = {}
    for i, g in gt.frames.items():
        mid = g.data.get("T_cam_object_mid")
        frames[i] = replace(g, T_cam_object=np.asarray(mid, float).reshape(4, 4)) if mid else g
    return frames


def _stats(poses, truth):
    return {b.name: b for b in band_stats(frame_errors(poses, truth), BANDS)}


def _ratio_ci(a, b, n=2000, seed=0) -> tuple[float, float]:
    """Bootstrap 90 % interval of median(a) / median(b) (frames resampled independently)."""
    rng = np.random.default_rng(seed)
    r = [np.median(rng.choice(a, len(a))) / np.median(rng.choice(b, len(b))) for _ in range(n)]
    return float(np.percentile(r, 5)), float(np.percentile(r, 95))


def _fmt(v, ref=None, digits=2):
    if v is None:
        return "-"
    s = f"{v:.{digits}f}"
    if ref is not None and ref:
        s += f" ({v / ref:.2f}x)"
    return s


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", default="tripod-rs,handheld-rs")
    ap.add_argument("--resolution", default="1920x1080")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--readout-ms", type=float, default=20.0)
    ap.add_argument("--smooth", default="none", choices=("none", "rts"))
    ap.add_argument("--cache", type=Path, default=Path("../bench_cache/rolling_shutter"))
    a = ap.parse_args()
    a.cache.mkdir(parents=True, exist_ok=True)
    worst = 0.0
    for preset in a.presets.split(","):
        rs = _render(a.cache, preset, a.readout_ms, a.resolution, a.frames, a.seed)
        gs = _render(a.cache, preset, 0.0, a.resolution, a.frames, a.seed)
        out = a.cache / "out"
        runs = {"twin (global shutter)": (_process(gs, out / f"{gs.name}_gs", 0.0, a.smooth), _truth_mid(gs)),
                "rolling, ignored": (_process(rs, out / f"{rs.name}_ign", 0.0, a.smooth), _truth_mid(rs)),
                f"rolling, modelled ({a.readout_ms:g} ms)": (_process(rs, out / f"{rs.name}_rs", a.readout_ms,
                                                                       a.smooth), _truth_mid(rs))}
        stats = {k: _stats(p, t) for k, (p, t) in runs.items()}
        twin = stats["twin (global shutter)"]
        print(f"\n{preset} {a.resolution} {a.frames} frames, read-out {a.readout_ms:g} ms, "
              f"smooth {a.smooth}; truth at mid read-out; (ratio to the twin)")
        print(f"{'run':34s} {'band':7s} {'lab':>9s} {'t med mm':>16s} {'r med deg':>16s}")
        for name, st in stats.items():
            for band in [b.name for b in band_stats([], BANDS)]:
                b, tb = st.get(band), twin.get(band)
                if b is None or not b.frames:
                    continue
                print(f"{name:34s} {band:7s} {b.labelled:4d}/{b.frames:<4d} "
                      f"{_fmt(b.t_median_mm, tb.t_median_mm):>16s} "
                      f"{_fmt(b.r_median_deg, tb.r_median_deg, 3):>16s}")
                if name.startswith("rolling, modelled") and band != "all" and b.t_median_mm and tb.t_median_mm:
                    worst = max(worst, b.t_median_mm / tb.t_median_mm)
                    lo, hi = _ratio_ci(b.t_mm, tb.t_mm)
                    print(f"{'':34s} {'':7s} translation ratio, bootstrap 90 %: [{lo:.2f}, {hi:.2f}]")
    print(f"\nworst band ratio of the modelled run to the twin (translation median): {worst:.2f}x "
          f"(goal <= 1.2x: {'met' if worst <= 1.2 else 'NOT met'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
