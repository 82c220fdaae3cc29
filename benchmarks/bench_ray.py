#!/usr/bin/env python
"""Ray with 2 workers against ``--jobs 2`` on the same videos (issue 19, bench_ray).

One run, one machine: N synthetic recordings (``mocap-gt synth rig``, different seeds, rendered
once into --cache) are labelled by ``process_videos`` with the ``processes`` executor (2 worker
processes) and with the ``ray`` executor on a local Ray of 2 CPUs, alternately --repeat times
(the machine is shared: the ratio of each pair is reported, and their median). Measured:

- throughput [frames/s] of each executor (wall clock of the whole batch, worker start-up
  included, Ray's own start-up not: it is reported separately, and the first run's ratio with
  it included) and the ratio Ray / --jobs. Ray keeps its workers between batches of one
  session, --jobs spawns new ones per batch;
- batch overhead [s] of each: wall time minus the summed task times / 2 workers (start-up of
  the worker processes, scheduling, progress and result traffic);
- Ray's per-task round trip [s]: a trivial task submitted and fetched (median of 50, warm
  workers), and the same for a trivial task in a warm ProcessPoolExecutor;
- the datasets of the two executors compared file for file (manifest timings aside).

  python benchmarks/bench_ray.py --cache ../bench_cache/bench_ray --json bench_ray.json
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np
import ray

from mocap_gt.cli import main as cli
from mocap_gt.io.bop import load_json
from mocap_gt.marker.batch import process_videos
from mocap_gt.marker.executor import ExecutorConfig
from mocap_gt.marker.options import ProcessOptions


def _recordings(cache: Path, n: int, resolution: str, frames: int) -> Path:
    """N recordings of different seeds as DIR/vids/rec<k>.mp4 (+ camchain and rig of rec 0)."""
    vids = cache / f"vids_{resolution}_{frames}_{n}"
    for k in range(n):
        rec = cache / f"rec{k}_{resolution}_{frames}"
        if not (rec / "video.mp4").exists():
            assert cli(["synth", "rig", "--out", str(rec), "--resolution", resolution,
                        "--frames", str(frames), "--seed", str(k)]) == 0
        vids.mkdir(parents=True, exist_ok=True)
        if not (vids / f"rec{k}.mp4").exists():
            shutil.copy(rec / "video.mp4", vids / f"rec{k}.mp4")
    return vids


def _trivial(item, report=None):
    return item


def _round_trip_ray(n: int = 50) -> float:
    f = ray.remote(num_cpus=1)(_trivial)
    ray.get([f.remote(i) for i in range(4)])   # warm workers
    ts = []
    for i in range(n):
        t = time.perf_counter()
        ray.get(f.remote(i))
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def _round_trip_pool(n: int = 50) -> float:
    import multiprocessing as mp

    with ProcessPoolExecutor(2, mp_context=mp.get_context("spawn")) as ex:
        list(ex.map(_trivial, range(4)))
        ts = []
        for i in range(n):
            t = time.perf_counter()
            ex.submit(_trivial, i).result()
            ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def _run(vids: Path, rec0: Path, out: Path, cfg: ExecutorConfig) -> dict:
    if out.exists():
        shutil.rmtree(out)
    t = time.perf_counter()
    res = process_videos(vids, rec0 / "camchain.yaml", rec0 / "rig.yaml", out, ProcessOptions(),
                         executor=cfg, progress=False)
    wall = time.perf_counter() - t
    assert not any(r.failed for r in res), [r.error for r in res]
    frames = sum(r.frames for r in res)
    task_s = sum(r.seconds for r in res)
    return {"wall_s": wall, "frames": frames, "fps": frames / wall, "task_s": task_s,
            "overhead_s": wall - task_s / 2}


def _differences(a: Path, b: Path) -> tuple[list, list]:
    """(files that differ in bytes, those of them that are PNGs with identical pixels)."""
    fa, fb = _files(a), _files(b)
    diff = sorted(k for k in set(fa) | set(fb) if fa.get(k) != fb.get(k))
    same_px = []
    for k in diff:
        if k.endswith(".png") and k in fa and k in fb:
            ia = cv2.imdecode(np.frombuffer(fa[k], np.uint8), cv2.IMREAD_UNCHANGED)
            ib = cv2.imdecode(np.frombuffer(fb[k], np.uint8), cv2.IMREAD_UNCHANGED)
            if ia is not None and ib is not None and np.array_equal(ia, ib):
                same_px.append(k)
    return diff, same_px


def _worker_env(_item=None, _report=None):
    return os.environ.get("OMP_NUM_THREADS")


def _files(ds: Path) -> dict:
    out = {str(p.relative_to(ds)): p.read_bytes() for p in sorted(ds.rglob("*"))
           if p.is_file() and p.name != "manifest.json"}
    man = load_json(ds / "manifest.json", keys_to_int=False)
    for e in man["scenes"].values():
        for k in ("seconds", "fps", "timing"):
            e["result"].pop(k, None)
    out["manifest.json"] = man
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "bench_ray")
    ap.add_argument("--videos", type=int, default=4)
    ap.add_argument("--resolution", default="1280x720")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--omp1", action="store_true",
                    help="OMP_NUM_THREADS=1 for both executors (Ray sets it in its workers "
                         "by default, spawned --jobs workers inherit the shell's)")
    a = ap.parse_args(argv)
    if a.omp1:
        os.environ["OMP_NUM_THREADS"] = "1"
    a.cache.mkdir(parents=True, exist_ok=True)
    vids = _recordings(a.cache, a.videos, a.resolution, a.frames)
    rec0 = a.cache / f"rec0_{a.resolution}_{a.frames}"
    load0 = os.getloadavg()

    t = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, logging_level="warning")
    ray_start_s = time.perf_counter() - t
    runs = {"processes": [], "ray": []}
    cfgs = {"processes": ExecutorConfig(executor="processes", jobs=2),
            "ray": ExecutorConfig(executor="ray")}
    for _ in range(a.repeat):
        for name in ("processes", "ray"):
            runs[name].append(_run(vids, rec0, a.cache / f"out_{name}", cfgs[name]))
    diff, same_px = _differences(a.cache / "out_processes", a.cache / "out_ray")
    same = not diff
    omp_ray = ray.get(ray.remote(num_cpus=1)(_worker_env).remote())
    with ProcessPoolExecutor(1) as ex:
        omp_jobs = ex.submit(_worker_env).result()
    rt_ray = _round_trip_ray()
    ray.shutdown()
    rt_pool = _round_trip_pool()

    ratios = [r["fps"] / p["fps"] for p, r in zip(runs["processes"], runs["ray"])]
    # a one-off batch on this machine pays Ray's start-up too: first runs, start-up included
    p1, r1 = runs["processes"][0], runs["ray"][0]
    ratio_cold = (p1["wall_s"]) / (r1["wall_s"] + ray_start_s)
    report = {
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": {"nproc": os.cpu_count(), "cpu": platform.processor() or platform.machine(),
                    "load_start": load0, "load_end": os.getloadavg()},
        "ray_version": ray.__version__, "videos": a.videos, "resolution": a.resolution,
        "frames_per_video": a.frames, "runs": runs, "fps_ratio_ray_over_jobs": ratios,
        "fps_ratio_median": statistics.median(ratios), "ray_start_s": ray_start_s,
        "fps_ratio_first_run_with_ray_start": ratio_cold,
        "round_trip_s": {"ray": rt_ray, "process_pool": rt_pool},
        "datasets_identical": same, "differing_files": diff, "differing_pngs_same_pixels": same_px,
        "omp_num_threads": {"ray_worker": omp_ray, "jobs_worker": omp_jobs},
    }
    print(f"# bench_ray {report['date']} nproc={report['machine']['nproc']} "
          f"load {load0[0]:.1f} -> {report['machine']['load_end'][0]:.1f}")
    print(f"{a.videos} videos {a.resolution} x {a.frames} frames, Ray {ray.__version__}\n")
    print("| run | --jobs 2 [frames/s] | ray 2 CPUs [frames/s] | ratio ray/jobs | "
          "overhead jobs [s] | overhead ray [s] |")
    print("|---|---:|---:|---:|---:|---:|")
    for k, (p, r) in enumerate(zip(runs["processes"], runs["ray"])):
        print(f"| {k + 1} | {p['fps']:.2f} | {r['fps']:.2f} | {ratios[k]:.3f} | "
              f"{p['overhead_s']:.2f} | {r['overhead_s']:.2f} |")
    print(f"\nmedian ratio ray/jobs: {report['fps_ratio_median']:.3f}; Ray start-up: {ray_start_s:.1f} s; "
          f"first run with Ray's start-up included: ratio {ratio_cold:.3f}")
    print(f"trivial task round trip: ray {rt_ray * 1e3:.2f} ms, process pool {rt_pool * 1e3:.2f} ms")
    print(f"OMP_NUM_THREADS in the workers: ray {omp_ray}, --jobs {omp_jobs}")
    print(f"datasets identical file for file (timings aside): {same}"
          + (f" -- {len(diff)} differ: {diff[:4]}; PNGs among them with identical pixels: "
             f"{len(same_px)}" if diff else ""))
    if a.json:
        a.json.write_text(json.dumps(report, indent=1))
    return 0 if len(same_px) == len([k for k in diff if k != "manifest.json"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
