#!/usr/bin/env python3
"""Benchmark the silhouette rasteriser: ms per 640x480 frame and IoU against ray casting.

Link sets: the ANYmal C body (base, top/bottom shell, two faces, battery, hatch; INDEX.md section 5)
and everything rigid to its base, from ../shared/realdata next to the repository (or --realdata);
falls back to the built-in toybot when that folder is absent. Random poses: uniform rotation,
1.5..4 m in front of a pinhole camera f = 500 px at 640x480 (about the GoPro 4K field of view
scaled down). IoU reference: trimesh ray casting through every pixel centre. Wall-clock
times depend on the machine's load; the CPU time per frame (process time) much less.

usage: python benchmarks/bench_masks.py [--frames 200] [--iou-frames 5] [--realdata DIR]
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from mocap_gt.core.geometry import make_T
from mocap_gt.robot.mask import MaskRenderer
from mocap_gt.robot.model import load_object_model, toybot_urdf

K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
SIZE = (640, 480)
C_BODY = ("base", "top_shell", "bottom_shell", "face_front", "face_rear", "battery", "hatch")


def raycast(model, T):
    W, H = SIZE
    mesh = trimesh.Trimesh(model.vertices, model.faces, process=False)
    Ti = np.linalg.inv(T)
    xs, ys = np.meshgrid(np.arange(W), np.arange(H))
    d = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones(xs.shape)], -1).reshape(-1, 3)
    d = d @ Ti[:3, :3].T
    return mesh.ray.intersects_any(np.ascontiguousarray(np.broadcast_to(Ti[:3, 3], d.shape)), d).reshape(H, W)


def poses(n, seed=0):
    rng = np.random.default_rng(seed)
    return [make_T(Rotation.random(random_state=seed + k).as_matrix(),
                   [rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3), rng.uniform(1.5, 4.0)]) for k in range(n)]


def bench(name, model, frames, iou_frames):
    r = MaskRenderer(model, K, SIZE)
    rp = MaskRenderer(model, K, SIZE, method="points")
    Ts = poses(frames)
    r.render(Ts[0])
    times, cpu = [], []
    for T in Ts:
        t, c = time.perf_counter(), time.process_time()
        r.render(T)
        times.append((time.perf_counter() - t) * 1000)
        cpu.append((time.process_time() - c) * 1000)
    tp = time.perf_counter()
    for T in Ts[:50]:
        rp.render(T)
    tp = (time.perf_counter() - tp) * 1000 / min(50, len(Ts))
    ious, ious_p = [], []
    for T in Ts[:iou_frames]:
        ref = raycast(model, T)
        m, p = r.render_visible(T), rp.render_visible(T)
        ious.append((m & ref).sum() / (m | ref).sum())
        ious_p.append((p & ref).sum() / (p | ref).sum())
    t = np.array(times)
    print(f"{name}: {len(model.faces)} faces | raster {np.median(t):.2f} ms median, {t.mean():.2f} mean, "
          f"{np.percentile(t, 95):.2f} p95, {t.max():.2f} max over {frames} frames "
          f"(CPU time {np.sum(cpu) / len(cpu):.2f} ms/frame) | "
          f"IoU vs ray casting min {min(ious):.4f} mean {np.mean(ious):.4f} | "
          f"points method IoU min {min(ious_p):.4f} mean {np.mean(ious_p):.4f}, {tp:.2f} ms")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=200, help="timed frames per link set (default 200)")
    ap.add_argument("--iou-frames", type=int, default=5, help="frames compared with ray casting (default 5)")
    ap.add_argument("--realdata", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "realdata",
                    help="folder holding anymal_c_simple_description (default ../shared/realdata)")
    args = ap.parse_args()
    urdf = args.realdata / "anymal_c_simple_description" / "urdf" / "anymal.urdf"
    sets = [("toybot all links", toybot_urdf(), "all")]
    if urdf.exists():
        sets = [("ANYmal C body set", urdf, C_BODY), ("ANYmal C rigid to base", urdf, "rigid")] + sets
    else:
        print(f"{urdf} not found: toybot only")
    if hasattr(os, "getloadavg"):
        print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs (wall times grow with it)")
    for name, u, links in sets:
        bench(name, load_object_model(u, "base", links), args.frames, args.iou_frames)


if __name__ == "__main__":
    main()
