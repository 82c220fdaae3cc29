#!/usr/bin/env python
"""Where the detector searches: rig tags used by ``process`` against a full-frame search (issue 16).

Renders (once, into --cache) hand-held 640x480 recordings of a flat 4x3 board (0.0955 m tags,
0.12 m pitch, like the issue's real recording) filmed from 0.5-1.0 m with the aim wandering
beyond the board -- tags enter and leave the view -- and hand jerks of 32-45 mm/frame, plus, with
--cube4k, a 4K ``mocap-gt synth rig`` recording of the cube. Per recording, side by side in
one run:

- full: plain pupil-apriltags (tag36h11, quad_decimate 1, refine_edges 1, hamming 0) on every
  whole frame: the rig tags a careful user's search finds (the reference);
- last-tags: the detector's previous region (the last frame's tags plus a margin), no discovery;
- rig-region: the region covers every rig tag facing the camera at the tracker's predicted pose;
- rig-region+discover: the default (plus the budgeted discovery search);
- process: ``process_video`` itself (default detector, no masks, 640x480 PNG output), tags read
  from scene_quality.json; its frames/s against decode-only frames/s measured just before and
  after it (the machine is shared), and the CPU-time ratio (decode-only CPU ms/frame over
  process's, all threads: the wall ratio on a machine whose cores are busy). On the 4K cube
  also with the old region ("process, old region"), and the reference there is gt.json's
  visible tags of >= 20 px instead of a full-frame search.

For each: the share of the (frame, tag) pairs found by the full search that the tracker used
(``tags_used``), the detection thread's CPU ms/frame, and for process the frames/s.

  python benchmarks/board_search.py --cache ../bench_cache/board
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from mocap_gt.core.camera import pinhole_camera
from mocap_gt.io.kalibr import read_camchain
from mocap_gt.io.video import VideoReader
from mocap_gt.marker.fusion import PoseTracker
from mocap_gt.marker.passes import resolve_backward
from mocap_gt.marker.rig import Rig, board_tags, load_rig, save_rig
from mocap_gt.tags.detect import TagDetector, pupil_detector

JERKS = [(0.8, 0.032, 3), (2.0, 0.04, 3), (3.3, 0.045, 2), (4.2, 0.035, 4)]
VARIANTS = {"last-tags": dict(rig_region=False, discover_every=0),
            "rig-region": dict(discover_every=0),
            "rig-region+discover": {}}


def board_recording(cache: Path, seed: int, frames: int) -> Path:
    out = cache / f"board_640_s{seed}_{frames}"
    if not (out / "gt.json").exists():
        from mocap_gt.synth.rig import render_rig_recording   # only to render

        rig = Rig(None, "tag36h11", board_tags(3, 4, 0.0955, 0.12), np.eye(4))
        cache.mkdir(parents=True, exist_ok=True)
        save_rig(rig, cache / "board.yaml")
        cam = pinhole_camera(600.0, 600.0, 319.5, 239.5, (640, 480))
        render_rig_recording(out, rig=cache / "board.yaml", camera=cam, frames=frames,
                             distance=(0.5, 1.0), seed=seed, jerks=JERKS, progress=False)
    return out


def full_search(video: Path, rig, stride: int = 1) -> dict[int, set[int]]:
    """Rig tags plain pupil-apriltags finds on every stride-th whole frame."""
    det = pupil_detector(families="tag36h11", quad_decimate=1.0, refine_edges=1)
    out = {}
    with VideoReader(video) as vr:
        for fr in vr.frames(gray=True, stride=stride):
            out[fr.index] = {int(d.tag_id) for d in det.detect(fr.image)
                             if d.tag_id in rig.ids and d.hamming == 0}
    return out


def loop(video: Path, cam, rig, **config) -> tuple[dict[int, set[int]], float]:
    """The pipeline's detect -> track loop: tags used per frame, detection CPU ms/frame."""
    det = TagDetector(cam, rig, **config)
    tr = PoseTracker(cam, rig)
    ests, cpu = [], 0.0
    with VideoReader(video) as vr:
        for fr in vr.frames(gray=True):
            c0 = time.thread_time()
            dets = det.detect(fr.image, T_cam_cube_pred=tr.predict(fr.time_s))
            cpu += time.thread_time() - c0
            ests.append(tr.update(fr.index, fr.time_s, dets))
    ests = resolve_backward(ests)
    return {e.frame: set(e.tags_used) for e in ests}, 1e3 * cpu / max(1, len(ests))


def process(rec: Path, cam, rig, **detector) -> tuple[dict[int, set[int]], float, float, float]:
    """process_video (no masks): (tags per frame, detection CPU ms/frame, frames/s, process CPU
    ms/frame of all threads)."""
    from mocap_gt.marker.options import ProcessOptions
    from mocap_gt.marker.pipeline import process_video
    from mocap_gt.tags.detect import DetectorConfig

    with tempfile.TemporaryDirectory() as tmp:
        res = process_video(rec / "video.mp4", Path(tmp) / "scene", cam, rig,
                            ProcessOptions(masks=False, detector=DetectorConfig(**detector)))
        q = json.loads((Path(tmp) / "scene" / "scene_quality.json").read_text())
    cpu = 1e3 * sum(res.timing["cpu_s"].values()) / max(1, res.frames)
    return ({int(k): set(v["tags"]) for k, v in q.items()}, res.timing["cpu_ms_per_frame"]["detect"],
            res.fps, cpu)


def gt_reference(rec: Path, min_px: float) -> dict[int, set[int]]:
    """Tags visible in gt.json with a pixel size >= min_px, per frame (a synthetic recording's
    reference without a full-frame search)."""
    gt = json.loads((rec / "gt.json").read_text())
    return {int(f["index"]): {int(k) for k, v in f["visible_tags"].items() if v >= min_px}
            for f in gt["frames"]}


def decode_fps(video: Path) -> tuple[float, float]:
    """(frames/s, CPU ms/frame) of decoding alone (grey luma plane, PyAV threaded)."""
    t0, c0, n = time.perf_counter(), time.process_time(), 0
    with VideoReader(video) as vr:
        for _ in vr.frames(gray=True):
            n += 1
    return n / (time.perf_counter() - t0), 1e3 * (time.process_time() - c0) / max(n, 1)


def share(used: dict, ref: dict) -> tuple[int, int]:
    return sum(len(used.get(k, set()) & v) for k, v in ref.items()), sum(len(v) for v in ref.values())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", type=Path, required=True, help="folder of the rendered recordings")
    ap.add_argument("--seeds", default="1,2", help="board recording seeds (default 1,2)")
    ap.add_argument("--frames", type=int, default=150, help="frames per board recording (default 150)")
    ap.add_argument("--cube4k", type=Path, default=None, help="also a `mocap-gt synth rig` 4K folder")
    ap.add_argument("--cube-ref-stride", type=int, default=10,
                    help="full-frame reference search on every N-th 4K cube frame (default 10)")
    ap.add_argument("--repeat", type=int, default=2, help="process runs per variant on the 4K cube (default 2)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    recs = [board_recording(args.cache, int(s), args.frames) for s in args.seeds.split(",") if s]
    if args.cube4k:
        recs.append(args.cube4k)
    out = {}
    for rec in recs:
        cam, rig = read_camchain(rec / "camchain.yaml"), load_rig(rec / "rig.yaml")
        with VideoReader(rec / "video.mp4") as vr:
            cam = cam.scaled((vr.info.width, vr.info.height))
        cube = rec == args.cube4k
        # the 4K cube: the full-frame search on every --cube-ref-stride-th frame only (seconds
        # per 4K frame at quad_decimate 1), and gt.json's visible tags of >= 20 px
        ref = full_search(rec / "video.mp4", rig, args.cube_ref_stride if cube else 1)
        refs = {"full-frame search": ref}
        if cube:
            refs["gt.json visible >= 20 px"] = gt_reference(rec, 20.0)
        row = {}
        for what, r in refs.items():
            print(f"\n{rec.name}: {what}: {share(r, r)[1]} rig tags in {len(r)} frames")
        print(f"{'variant':>22} {'used':>6} {'share':>7} {'detect CPU ms/frame':>20}")
        for name, cfg in VARIANTS.items():
            if cube and name == "rig-region":
                continue
            used, ms = loop(rec / "video.mp4", cam, rig, **cfg)
            k, n = share(used, ref)
            name = name if name not in row else name + " (again)"
            row[name] = {"used": k, "found_full": n, "share": k / max(n, 1), "detect_cpu_ms": ms}
            extra = ""
            if cube:
                kg, ng = share(used, refs["gt.json visible >= 20 px"])
                row[name]["gt_share"] = kg / max(ng, 1)
                extra = f"   (of gt.json's visible: {kg}/{ng} = {kg / max(ng, 1):.1%})"
            print(f"{name:>22} {k:>6} {k / max(n, 1):>7.1%} {ms:>20.1f}{extra}")
        runs = [("process, old region", VARIANTS["last-tags"]), ("process", {})] * (args.repeat if cube else 1)
        for name, cfg in runs:
            if not cube and name != "process":
                continue
            dec0 = decode_fps(rec / "video.mp4")
            used, ms, fps, cpu = process(rec, cam, rig, **cfg)
            dec1 = decode_fps(rec / "video.mp4")
            dec, dec_cpu = 0.5 * (dec0[0] + dec1[0]), 0.5 * (dec0[1] + dec1[1])
            k, n = share(used, ref)
            name = name if name not in row else name + " (again)"
            row[name] = {"used": k, "found_full": n, "share": k / max(n, 1), "detect_cpu_ms": ms, "fps": fps,
                         "decode_only_fps": [dec0[0], dec1[0]], "ratio_to_decode": fps / dec,
                         "process_cpu_ms": cpu, "decode_cpu_ms": dec_cpu, "cpu_ratio": dec_cpu / cpu}
            print(f"{name:>22} {k:>6} {k / max(n, 1):>7.1%} {ms:>20.1f}   ({fps:.1f} frames/s; decode "
                  f"only {dec0[0]:.1f} before, {dec1[0]:.1f} after: ratio {fps / dec:.2f}; CPU "
                  f"{cpu:.0f} ms/frame against decoding's {dec_cpu:.0f}: ratio {dec_cpu / cpu:.2f})")
        out[rec.name] = row
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
