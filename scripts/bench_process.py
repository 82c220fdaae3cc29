#!/usr/bin/env python
"""Throughput and accuracy benchmark of ``mocap-gt process`` (issue 8, bench_process).

One run, one machine, one 3840x2160 video (synthetic by default: ``mocap-gt synth rig``, rendered
once into --cache and reused; or a user's with --video/--camera/--rig [--gt]):

- decode-only frames/s (PyAV threaded, grey luma plane), measured before AND after the process
  run (the machine is shared): the physical limit of the job here;
- ``process`` frames/s (the real pipeline: detection, fusion, rectified 640x480 output frames,
  labels, masks when the rig has an object model), its ratio to decode-only (wall clock) and
  the CPU-time ratio (CPU ms per frame of decode-only / of process: what the ratio would be on a
  machine whose cores are all busy), and the CPU time per stage;
- a naive baseline written here: pupil-apriltags (default settings) on every full frame, one
  IPPE pose per tag, the original unweighted averaging (mean position, eigenvector quaternion
  mean); its frames/s and accuracy;
- aprilcube (PyPI, its own venv) through scripts/aprilcube_baseline.py --independent on
  --aprilcube-frames frames spread over the recording (every k-th frame, re-encoded losslessly
  so that it decodes to the same pixels): frames/s, CPU s/frame, accuracy;
- accuracy per distance band (1-2, 2-4, 4-6 m of the object from the camera) against gt.json,
  side by side for process, naive and aprilcube (and process on aprilcube's frames).

Writes JSON (--json) and prints a Markdown table with the date and machine (nproc, CPU model,
load average at start and end).

  python scripts/bench_process.py --cache ../bench_cache --json bench_process.json
  python scripts/bench_process.py --video V.mp4 --camera cam.yaml --rig rig.yaml --gt gt.json
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np

from mocap_gt import geometry as geo
from mocap_gt.bop import read_scene
from mocap_gt.process import ProcessOptions, load_camera, load_rig_file, process_video
from mocap_gt.video import VideoReader

BANDS = [(1.0, 2.0), (2.0, 4.0), (4.0, 6.0)]


def decode_only(video: Path) -> dict:
    t0, c0 = time.perf_counter(), time.process_time()
    n = 0
    with VideoReader(video) as r:
        for fr in r.frames(gray=True):
            n += int(fr.image[0, 0] >= 0)  # touch the plane
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"frames": n, "seconds": dt, "fps": n / dt, "cpu_ms_per_frame": cpu / n * 1000}


def run_process(video: Path, camera_file: Path, rig_file: Path, work: Path, opts: ProcessOptions) -> dict:
    camera, rig = load_camera(camera_file), load_rig_file(rig_file)
    scene_dir = work / "scene"
    shutil.rmtree(scene_dir, ignore_errors=True)
    t0, c0 = time.perf_counter(), time.process_time()
    res = process_video(video, scene_dir, camera, rig, opts, camera_file=camera_file, rig_file=rig_file,
                        video_sha256="-")
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    scene = read_scene(scene_dir)
    return {"frames": res.frames, "labelled": res.labelled, "seconds": dt, "fps": res.frames / dt,
            "cpu_ms_per_frame": cpu / res.frames * 1000,
            "poses": {i: T for i, T in scene.poses.items()}}


def naive_baseline(video: Path, camera, rig) -> dict:
    """pupil on every full frame (its default settings), per-tag IPPE pose, unweighted average."""
    from mocap_gt.detect import pupil_detector

    det = pupil_detector(families=rig.tag_family or "tag36h11")
    tags = {t.id: t for t in rig.tags}
    poses = {}
    t0 = time.perf_counter()
    n = 0
    with VideoReader(video) as r:
        for fr in r.frames(gray=True):
            n += 1
            Ts = []
            for d in det.detect(np.ascontiguousarray(fr.image)):
                if d.tag_id not in tags or d.hamming > 0:
                    continue
                c = np.asarray(d.corners, float) - 0.5
                xy, ok = camera.normalize(c)
                if not ok.all():
                    continue
                tag = tags[d.tag_id]
                obj = tag.corners_tag()
                # SOLVEPNP_IPPE_SQUARE wants the corners in the order (-s, s), (s, s), (s, -s), (-s, -s)
                k = [3, 2, 1, 0]
                okp, rvec, tvec = cv2.solvePnP(obj[k].astype(np.float64), xy[k].astype(np.float64), np.eye(3),
                                               None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
                if not okp:
                    continue
                T_cam_tag = geo.T_from_rvec(rvec.ravel(), tvec.ravel())
                Ts.append(T_cam_tag @ geo.invert(rig.T_object_tag(d.tag_id)))
            if Ts:
                poses[fr.index] = geo.average_poses(np.array(Ts)) if len(Ts) > 1 else Ts[0]
    dt = time.perf_counter() - t0
    return {"frames": n, "labelled": len(poses), "seconds": dt, "fps": n / dt, "poses": poses}


def aprilcube_run(video: Path, camera_file: Path, rig_file: Path, work: Path, venv: Path | None,
                  max_frames: int) -> dict:
    """aprilcube on the first max_frames frames through scripts/aprilcube_baseline.py (its own
    venv, no Kalman filter). Returns {"fps", "frames", "labelled", "version", "poses" {i:
    T_cam_object (4, 4) m}} or {"skipped": reason}."""
    out = work / "aprilcube.json"
    cmd = [sys.executable, str(Path(__file__).resolve().parent / "aprilcube_baseline.py"), "--video", str(video),
           "--camera", str(camera_file), "--rig", str(rig_file), "--max-frames", str(max_frames), "--no-filter",
           "--work", str(work / "aprilcube"), "--json", str(out)]
    if venv is not None:
        cmd += ["--venv", str(venv)]
    r = subprocess.run(cmd, stdout=subprocess.DEVNULL)
    if r.returncode != 0 or not out.exists():
        return {"skipped": f"scripts/aprilcube_baseline.py failed (exit {r.returncode})"}
    res = json.loads(out.read_text())
    if "skipped" in res:
        return {"skipped": res["skipped"]}
    poses = {int(i): np.asarray(T, float).reshape(4, 4) for i, T in res["poses"].items()}
    return {"fps": float(res["fps"]), "frames": int(res["frames"]), "labelled": len(poses),
            "version": str(res.get("aprilcube_version", "?")), "poses": poses,
            "note": "frames/s of aprilcube's process_frame alone (decoding excluded), no Kalman filter"}


def accuracy(poses: dict, gt: dict, n_frames: int | None = None) -> dict:
    """Per distance band: median translation error [mm] and [% of distance], median and max
    rotation error [deg], labelled share of frames with a tag of >= 30 px."""
    rows = {}
    frames = {int(f["index"]): f for f in gt["frames"]
              if n_frames is None or int(f["index"]) < n_frames}
    for lo, hi in BANDS + [(0.0, 1e9)]:
        et, er, dist, n30, l30, nlab = [], [], [], 0, 0, 0
        for i, f in frames.items():
            T_true = np.asarray(f["T_cam_object"], float).reshape(4, 4)
            d = float(np.linalg.norm(T_true[:3, 3]))
            if not lo <= d < hi:
                continue
            big = any(float(v) >= 30.0 for v in f.get("visible_tags", {}).values())
            n30 += big
            T = poses.get(i)
            if T is None:
                continue
            nlab += 1
            l30 += big
            t_err, r_err = geo.pose_error(T, T_true)
            et.append(t_err)
            er.append(r_err)
            dist.append(d)
        key = "all" if hi > 1e8 else f"{lo:g}-{hi:g} m"
        if not et:
            rows[key] = {"labelled": nlab, "frames_tag30": n30}
            continue
        et, er, dist = np.array(et), np.array(er), np.array(dist)
        rows[key] = {"labelled": nlab, "frames_tag30": n30,
                     "labelled_share_tag30": (l30 / n30) if n30 else None,
                     "t_median_mm": float(np.median(et) * 1000), "t_median_pct": float(np.median(et / dist) * 100),
                     "r_median_deg": float(np.degrees(np.median(er))), "r_max_deg": float(np.degrees(er.max()))}
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--video", type=Path, help="use this video instead of a synthetic one")
    ap.add_argument("--camera", type=Path, help="camchain of --video")
    ap.add_argument("--rig", type=Path, help="rig of --video")
    ap.add_argument("--gt", type=Path, help="gt.json of --video (accuracy; synth format)")
    ap.add_argument("--frames", type=int, default=150, help="frames of the synthetic video (default 150)")
    ap.add_argument("--resolution", default="3840x2160", help="synthetic video size (default 3840x2160)")
    ap.add_argument("--work", type=Path, help="work folder (default: a temporary one)")
    ap.add_argument("--image-format", choices=("png", "jpg"), default="png")
    ap.add_argument("--no-baseline", action="store_true", help="skip the naive baseline")
    ap.add_argument("--no-masks", action="store_true", help="process without masks (as --no-masks)")
    ap.add_argument("--aprilcube-venv", type=Path,
                    help="aprilcube's venv (default: that of scripts/aprilcube_baseline.py, made on first use)")
    ap.add_argument("--no-aprilcube", action="store_true", help="skip aprilcube")
    ap.add_argument("--aprilcube-frames", type=int, default=30,
                    help="aprilcube on the first N frames only (default 30; it is slow)")
    ap.add_argument("--json", type=Path, help="write the results here")
    a = ap.parse_args(argv)

    work = a.work or Path(tempfile.mkdtemp(prefix="bench_process_"))
    work.mkdir(parents=True, exist_ok=True)
    if a.video is None:
        syn = work / "synth"
        if not (syn / "video.mp4").exists():
            cmd = [sys.executable, "-m", "mocap_gt.cli", "synth", "rig", "--out", str(syn),
                   "--resolution", a.resolution, "--frames", str(a.frames)]
            print("+", " ".join(cmd), file=sys.stderr)
            subprocess.run(cmd, check=True)
        video, camera_file, rig_file, gt_file = (syn / "video.mp4", syn / "camchain.yaml", syn / "rig.yaml",
                                                 syn / "gt.json")
    else:
        video, camera_file, rig_file, gt_file = a.video, a.camera, a.rig, a.gt
        if camera_file is None or rig_file is None:
            ap.error("--video needs --camera and --rig")
    gt = json.loads(Path(gt_file).read_text()) if gt_file and Path(gt_file).exists() else None
    camera = load_camera(camera_file)
    rig = load_rig_file(rig_file)
    with VideoReader(video) as r:
        info = r.info

    opts = ProcessOptions(image_format=a.image_format, masks=not a.no_masks)
    print("decode-only ...", file=sys.stderr)
    dec = decode_only(video)
    print(f"  {dec['fps']:.1f} frames/s, {dec['cpu_ms_per_frame']:.1f} CPU ms/frame", file=sys.stderr)
    print("process ...", file=sys.stderr)
    proc = run_process(video, camera_file, rig_file, work, opts)
    print(f"  {proc['fps']:.1f} frames/s, {proc['cpu_ms_per_frame']:.1f} CPU ms/frame", file=sys.stderr)
    dec2 = decode_only(video)  # again: the machine is shared, bracket the process run
    print(f"decode-only again: {dec2['fps']:.1f} frames/s", file=sys.stderr)
    base = None
    if not a.no_baseline:
        print("naive baseline ...", file=sys.stderr)
        base = naive_baseline(video, camera.scaled((info.width, info.height)), rig)
        print(f"  {base['fps']:.1f} frames/s", file=sys.stderr)
    print("aprilcube ...", file=sys.stderr)
    cube = {"skipped": "--no-aprilcube"} if a.no_aprilcube else aprilcube_run(
        video, camera_file, rig_file, work, a.aprilcube_venv, a.aprilcube_frames)
    print(f"  {cube.get('fps', 0):.1f} frames/s" if "fps" in cube else f"  {cube['skipped']}", file=sys.stderr)

    dec_fps = (dec["fps"] + dec2["fps"]) / 2
    out = {
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "cpus": __import__("os").cpu_count(), "processor": platform.processor()},
        "video": {"path": str(video), "resolution": [info.width, info.height], "frames": dec["frames"],
                  "codec": info.codec},
        "options": opts.to_dict(),
        "decode_only_fps": [dec["fps"], dec2["fps"]],
        "process_fps": proc["fps"], "process_ratio": proc["fps"] / dec_fps,
        # CPU time of all threads per frame: less sensitive to other load on a shared machine
        "decode_cpu_ms_per_frame": [dec["cpu_ms_per_frame"], dec2["cpu_ms_per_frame"]],
        "process_cpu_ms_per_frame": proc["cpu_ms_per_frame"],
        "cpu_ratio": (dec["cpu_ms_per_frame"] + dec2["cpu_ms_per_frame"]) / 2 / proc["cpu_ms_per_frame"],
        "process_labelled": proc["labelled"], "process_frames": proc["frames"],
        "baseline": None if base is None else {"fps": base["fps"], "labelled": base["labelled"],
                                               "ratio": base["fps"] / dec_fps},
        "aprilcube": {k: v for k, v in cube.items() if k != "poses"},
    }
    if gt is not None:
        out["accuracy"] = {"process": accuracy(proc["poses"], gt)}
        if base is not None:
            out["accuracy"]["baseline"] = accuracy(base["poses"], gt)
        if "poses" in cube:
            out["accuracy"]["aprilcube"] = accuracy(cube["poses"], gt, cube["frames"])
            out["accuracy"]["process (same frames as aprilcube)"] = accuracy(proc["poses"], gt, cube["frames"])

    print()
    print(f"bench_process {out['date']}, {out['machine']['cpus']} CPUs, {info.width}x{info.height} "
          f"{info.codec}, {dec['frames']} frames")
    print()
    print("| method | frames/s | ratio to decode-only | CPU ms/frame | labelled |")
    print("|---|---:|---:|---:|---:|")
    dcpu = (dec["cpu_ms_per_frame"] + dec2["cpu_ms_per_frame"]) / 2
    print(f"| decode only (grey) | {dec_fps:.1f} | 1.00 | {dcpu:.1f} | - |")
    print(f"| process ({opts.image_format}, {opts.size[0]}x{opts.size[1]}{', masks' if opts.masks else ''}) | "
          f"{proc['fps']:.1f} | {out['process_ratio']:.2f} (CPU-time ratio {out['cpu_ratio']:.2f}) | "
          f"{proc['cpu_ms_per_frame']:.1f} | {proc['labelled']}/{proc['frames']} |")
    if base is not None:
        print(f"| naive baseline | {base['fps']:.1f} | {out['baseline']['ratio']:.2f} | - | "
              f"{base['labelled']}/{base['frames']} |")
    if "fps" in cube:
        print(f"| aprilcube {cube['version']} (no filter, first {cube['frames']} frames) | {cube['fps']:.2f} | "
              f"{cube['fps'] / dec_fps:.2f} | - | {cube['labelled']}/{cube['frames']} |")
    else:
        print(f"| aprilcube | skipped: {cube['skipped']} | | | |")
    if gt is not None:
        print()
        print("| method | band | labelled | share (tag >= 30 px) | t median [mm] | t median [% dist] | "
              "r median [deg] | r max [deg] |")
        print("|---|---|---:|---:|---:|---:|---:|---:|")
        for name, acc in out["accuracy"].items():
            for band, r in acc.items():
                def f(k, fmt=".2f"):
                    v = r.get(k)
                    return "-" if v is None else format(v, fmt)
                print(f"| {name} | {band} | {r['labelled']} | {f('labelled_share_tag30', '.3f')} | "
                      f"{f('t_median_mm')} | {f('t_median_pct', '.3f')} | {f('r_median_deg', '.3f')} | "
                      f"{f('r_max_deg')} |")
    if a.json:
        a.json.write_text(json.dumps(out, indent=1) + "\n")
        print(f"\nwrote {a.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
