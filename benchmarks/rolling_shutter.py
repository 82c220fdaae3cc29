#!/usr/bin/env python3
"""Rolling shutter end to end: `process` with and without the read-out model against the
global-shutter twin (docs/decisions/rolling-shutter.md).

    python benchmarks/rolling_shutter.py [--recordings SPEC] [--resolution 3840x2160]
                                         [--readout-ms 20] [--cache DIR] [--smooth none] [--markdown F]

SPEC: comma-separated recordings ``PRESET[@EXPOSURE]:SEEDS:FRAMES`` (SEEDS joined by ``+``;
FRAMES one number or one per seed, joined by ``+``), e.g. the acceptance set (issue 15, ACCEPTANCE
below): a walking robot before a tripod camera and brisk hand-held motion, each
at 1/120 s and 1/1000 s (daylight-rs is the brisk path at 1/1000 s). Per recording and seed:
renders (cached in --cache) the rolling-shutter recording (`mocap-gt synth rig --preset P`) and
its global-shutter twin (the same preset, seed, trajectory, exposure, noise and coding with
`--readout-ms 0`), runs `mocap-gt process` on the twin (global shutter) and on the
rolling-shutter recording twice: ignoring the rolling shutter (`--readout-ms 0`, compared with
the truth at mid read-out, the fairest single time for it) and modelling it (`--readout-ms R`,
compared with the truth at each label's own time, scene_quality.json `label_time_s`, from
gt.json's truth over the read-out, `synth.truth.pose_at`). Prints the camera's speeds (p95)
per clip and, per distance band (mocap_gt.synth.truth.BANDS) over the seeds pooled, the
labelled share and the median translation [mm] / rotation [deg] errors with the ratio to the
twin's median and its bootstrap 90 % interval (frames resampled). Acceptance (issue 15): the
modelled run within 1.2x of the twin in every band.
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
from mocap_gt.synth.truth import BANDS, band_name, band_stats, frame_errors, read_gt, truth_at

# the tripod's robot starts each clip at the near end: seeds 1-3 add 1-2 m frames (60 frames each)
ACCEPTANCE = ("tripod-rs:0+1+2+3:300+60+60+60,tripod-rs@1/1000:0+1+2+3:300+60+60+60,"
              "brisk-rs:1+9+6:120,daylight-rs:1+9+6:120")
RUNS = ("twin (global shutter)", "rolling, ignored", "rolling, modelled")


def _parse(spec: str) -> list[tuple[str, str | None, list[int], list[int]]]:
    """[(preset, exposure or None, seeds, frames per seed)] of SPEC (see the module doc)."""
    out = []
    for item in spec.split(","):
        parts = item.strip().split(":")
        if len(parts) != 3:
            raise SystemExit(f"--recordings: '{item}' is not PRESET[@EXPOSURE]:SEEDS:FRAMES")
        preset, _, exposure = parts[0].partition("@")
        seeds, frames = [int(s) for s in parts[1].split("+")], [int(f) for f in parts[2].split("+")]
        if len(frames) not in (1, len(seeds)):
            raise SystemExit(f"--recordings: '{item}': one FRAMES or one per seed")
        out.append((preset, exposure or None, seeds, frames * len(seeds) if len(frames) == 1 else frames))
    return out


def _render(cache: Path, preset: str, exposure: str | None, readout_ms: float, res: str, frames: int,
            seed: int) -> Path:
    tag = f"_x{exposure.replace('1/', '').replace('/', '-')}" if exposure else ""
    out = cache / f"{preset}_{res}_f{frames}_s{seed}_ro{readout_ms:g}{tag}"
    if not (out / "gt.json").exists():
        rc = cli(["synth", "rig", "--preset", preset, "--readout-ms", str(readout_ms), "--resolution", res,
                  "--frames", str(frames), "--seed", str(seed), "--out", str(out)]
                 + (["--exposure", exposure] if exposure else []))
        if rc:
            raise SystemExit(f"synth rig failed ({rc}) for {out}")
    return out


def _process(rec: Path, out: Path, readout_ms: float, smooth: str) -> tuple[dict, dict]:
    """(T_cam_object per frame index, label_time_s per frame index) of `mocap-gt process` on rec."""
    if out.exists():
        shutil.rmtree(out)
    rc = cli(["process", str(rec / "video.mp4"), "--camera", str(rec / "camchain.yaml"),
              "--rig", str(rec / "rig.yaml"), "--out", str(out), "--size", "320x180", "--no-masks",
              "--image-format", "jpg", "--smooth", smooth, "--readout-ms", str(readout_ms),
              "--no-progress"])
    if rc:
        raise SystemExit(f"process failed ({rc}) on {rec}")
    sd = out / "train" / "000001"
    src = json.loads((sd / "scene_source.json").read_text())
    assert abs(src["rolling_shutter"]["readout_s"] - readout_ms / 1000) < 1e-12
    q = json.loads((sd / "scene_quality.json").read_text())
    return read_scene(sd).poses, {int(k): v["label_time_s"] for k, v in q.items()}


def _truth_mid(gt):
    """The truth at each frame's mid read-out (the frame's pose when the file has none)."""
    out = {}
    for i, g in gt.frames.items():
        mid = g.data.get("T_cam_object_mid")
        out[i] = replace(g, T_cam_object=np.asarray(mid, float).reshape(4, 4)) if mid else g
    return out


def _errors(cache, preset, exposure, seed, frames, a) -> tuple[dict, dict]:
    """({run: [FrameError]}, camera speeds p95) of one clip."""
    rs = _render(cache, preset, exposure, a.readout_ms, a.resolution, frames, seed)
    gs = _render(cache, preset, exposure, 0.0, a.resolution, frames, seed)
    out = cache / "out"
    gt_rs, gt_gs = read_gt(rs), read_gt(gs)
    twin, _ = _process(gs, out / f"{gs.name}_gs", 0.0, a.smooth)
    ign, _ = _process(rs, out / f"{rs.name}_ign", 0.0, a.smooth)
    mod, times = _process(rs, out / f"{rs.name}_rs", a.readout_ms, a.smooth)
    errs = {RUNS[0]: frame_errors(twin, gt_gs), RUNS[1]: frame_errors(ign, _truth_mid(gt_rs)),
            RUNS[2]: frame_errors(mod, truth_at(gt_rs, {i: times.get(i, gt_rs.frames[i].time_s)
                                                        for i in gt_rs.frames}))}
    sp = gt_rs.data["speeds"]["camera"]
    return errs, {"m_per_s": sp["m_per_s"]["p95"], "deg_per_s": sp["deg_per_s"]["p95"]}


def _ratio_ci(a, b, n=2000, seed=0) -> tuple[float, float]:
    """Bootstrap 90 % interval of median(a) / median(b) (frames resampled independently)."""
    rng = np.random.default_rng(seed)
    r = [np.median(rng.choice(a, len(a))) / np.median(rng.choice(b, len(b))) for _ in range(n)]
    return float(np.percentile(r, 5)), float(np.percentile(r, 95))


def _cell(b, tb, digits, values) -> str:
    v, ref = getattr(b, values[0]), getattr(tb, values[0])
    if v is None:
        return "-"
    s = f"{v:.{digits}f}"
    if b is not tb and ref:
        lo, hi = _ratio_ci(getattr(b, values[1]), getattr(tb, values[1]))
        s += f" ({v / ref:.2f}x [{lo:.2f}, {hi:.2f}])"
    return s


def _report(name, errs, md: list, worst: dict) -> None:
    stats = {k: {b.name: b for b in band_stats(v, BANDS, include_all=False)} for k, v in errs.items()}
    twin = stats[RUNS[0]]
    print(f"{'run':24s} {'band':7s} {'labelled':>9s}  translation median mm (ratio [90 %])  rotation median deg")
    for band in [band_name(*b) for b in BANDS]:
        for run in RUNS:
            b, tb = stats[run][band], twin[band]
            if not b.frames or not tb.labelled:
                continue
            t = _cell(b, tb, 2, ("t_median_mm", "t_mm"))
            r = _cell(b, tb, 3, ("r_median_deg", "r_deg"))
            print(f"{run:24s} {band:7s} {b.labelled:4d}/{b.frames:<4d}  {t:34s}  {r}")
            md.append(f"| {name} | {band} | {run} | {b.labelled}/{b.frames} | {t} | {r} |")
            if run == RUNS[2] and b.t_median_mm and tb.t_median_mm:
                worst[f"{name} {band}"] = b.t_median_mm / tb.t_median_mm


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--recordings", default=ACCEPTANCE, help="PRESET[@EXPOSURE]:SEEDS:FRAMES,... (module doc)")
    ap.add_argument("--resolution", default="3840x2160")
    ap.add_argument("--readout-ms", type=float, default=20.0)
    ap.add_argument("--smooth", default="none", choices=("none", "rts"))
    ap.add_argument("--cache", type=Path, default=Path("../bench_cache/rolling_shutter"))
    ap.add_argument("--markdown", type=Path, help="also write the table as Markdown rows here")
    a = ap.parse_args()
    a.cache.mkdir(parents=True, exist_ok=True)
    md = ["| recording | band | run | labelled | translation mm (ratio to twin [90 %]) | rotation deg (ratio) |",
          "|---|---|---|---|---|---|"]
    worst: dict[str, float] = {}
    for preset, exposure, seeds, frames in _parse(a.recordings):
        name = preset + (f" @{exposure} s" if exposure else "")
        pooled: dict[str, list] = {r: [] for r in RUNS}
        print(f"\n{name}: {a.resolution}, seeds {'+'.join(map(str, seeds))} x {'+'.join(map(str, frames))} "
              f"frames, read-out {a.readout_ms:g} ms, smooth {a.smooth}")
        for seed, n in zip(seeds, frames):
            errs, sp = _errors(a.cache, preset, exposure, seed, n, a)
            print(f"  seed {seed} ({n} frames): camera p95 {sp['m_per_s']:.2f} m/s, {sp['deg_per_s']:.0f} deg/s")
            for r in RUNS:
                pooled[r] += errs[r]
        _report(name, pooled, md, worst)
    bad = {k: v for k, v in worst.items() if v > 1.2}
    print(f"\nworst band ratio of the modelled run to the twin (translation median): "
          f"{max(worst.values(), default=float('nan')):.2f}x; goal <= 1.2x in every band: "
          + ("met" if worst and not bad else "NOT met (" + ", ".join(f"{k} {v:.2f}x" for k, v in bad.items()) + ")"))
    if a.markdown:
        a.markdown.write_text("\n".join(md) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
