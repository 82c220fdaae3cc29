#!/usr/bin/env python
"""Throughput and accuracy benchmark of ``mocap-gt process`` (issue 8, bench_process).

One run, one machine, one 3840x2160 video (synthetic by default: ``mocap-gt synth rig``, rendered
once into --cache and reused; or a user's with --video/--camera/--rig [--gt]):

- decode-only frames/s (PyAV threaded, grey luma plane), measured before AND after each process
  run (the machine is shared; --repeat process runs, the one of median ratio reported, all
  ratios listed): the physical limit of the job here;
- ``process`` frames/s (the real pipeline: detection, fusion, rectified 640x480 output frames,
  labels, masks when the rig has an object model), its ratio to decode-only (wall clock) and
  the CPU-time ratio (CPU ms per frame of decode-only / of process: what the ratio would be on a
  machine whose cores are all busy), and the CPU time per stage;
- a naive baseline written here: pupil-apriltags (default settings) on every full frame, one
  IPPE pose per tag, the original unweighted averaging (mean position, eigenvector quaternion
  mean); its frames/s and accuracy;
- the strong baseline (``mocap_gt.tools.baseline``, issue 14): OpenCV undistortion of the full
  frame to a pinhole with the same K, pupil-apriltags at quad_decimate 1 on it, one joint
  SQPnP + LM over all corners per frame; its frames/s and accuracy (--no-strong skips it: ~3 s
  per 4K frame);
- aprilcube (PyPI, its own venv) through benchmarks/aprilcube_baseline.py --independent on
  --aprilcube-frames frames spread over the recording (every k-th frame, re-encoded losslessly
  so that it decodes to the same pixels): frames/s, CPU s/frame, accuracy;
- accuracy per distance band (mocap_gt.synth.truth.BANDS: 1-2, 2-4, 4-6 m of the object from the
  camera) against gt.json,
  side by side for process, naive and aprilcube (and process on aprilcube's frames).

Writes JSON (--json) and prints a Markdown table with the date and machine (nproc, CPU model,
load average at start and end).

  python benchmarks/bench_process.py --cache ../bench_cache --json bench_process.json
  python benchmarks/bench_process.py --video V.mp4 --camera cam.yaml --rig rig.yaml --gt gt.json
  python benchmarks/bench_process.py --codec hevc --no-baseline --no-aprilcube   # 4K HEVC 10-bit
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
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np

from mocap_gt.core import geometry as geo
from mocap_gt.io.bop import read_scene
from mocap_gt.io.video import VideoReader
from mocap_gt.io.kalibr import load_camera
from mocap_gt.marker.options import ProcessOptions
from mocap_gt.marker.pipeline import process_video
from mocap_gt.marker.rig import load_rig
from mocap_gt.synth.truth import BANDS, GroundTruth, band_stats, frame_errors, read_gt, write_gt
from mocap_gt.tools.baseline import strong_baseline_poses

HERE = Path(__file__).resolve().parent


def machine() -> dict:
    """nproc, CPU model, load average (1, 5, 15 min), platform."""
    model = platform.processor() or "?"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"nproc": os.cpu_count(), "cpu_model": model, "platform": platform.platform(),
            "python": platform.python_version(), "loadavg": [round(v, 2) for v in os.getloadavg()]}


def decode_only(video: Path) -> dict:
    """Decoding alone (PyAV threaded): the frames' luma planes touched, not converted (for
    10-bit video process also scales its luma to 8 bits: counted against process)."""
    t0, c0 = time.perf_counter(), time.process_time()
    n = 0
    with VideoReader(video) as r:
        for _, _, fr in r.raw_frames():
            n += int(memoryview(fr.planes[0])[0] >= 0)  # touch the plane
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"frames": n, "seconds": dt, "fps": n / dt, "cpu_ms_per_frame": cpu / n * 1000}


def import_stages() -> float:
    """Import the modules process_video imports lazily (a ``mocap-gt process`` run pays this once,
    however many videos it labels); returns the seconds it took."""
    import importlib

    t0 = time.perf_counter()
    for m in ("pupil_apriltags", "scipy.spatial.transform", "trimesh", "yourdfpy", "mocap_gt.tags.detect",
              "mocap_gt.marker.fusion", "mocap_gt.marker.smooth", "mocap_gt.robot.mask", "mocap_gt.robot.model", "mocap_gt.io.bop"):
        importlib.import_module(m)
    return time.perf_counter() - t0


def run_process(video: Path, camera_file: Path, rig_file: Path, work: Path, opts: ProcessOptions) -> dict:
    """process_video as ``mocap-gt process`` runs it (the input hash is not timed: the CLI
    computes it once per video before the work)."""
    camera, rig = load_camera(camera_file), load_rig(rig_file)
    scene_dir = work / "scene"
    shutil.rmtree(scene_dir, ignore_errors=True)
    t0, c0 = time.perf_counter(), time.process_time()
    res = process_video(video, scene_dir, camera, rig, opts, camera_file=camera_file, rig_file=rig_file,
                        video_sha256="-")
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    scene = read_scene(scene_dir)
    timing = dict(res.timing or {})
    stages = dict(timing.get("cpu_ms_per_frame", {}))
    stages["decode + other"] = cpu / res.frames * 1000 - sum(stages.values())
    timing["cpu_ms_per_frame"] = stages
    return {"frames": res.frames, "labelled": res.labelled, "seconds": dt, "fps": res.frames / dt,
            "cpu_ms_per_frame": cpu / res.frames * 1000, "timing": timing,
            "poses": {i: T for i, T in scene.poses.items()}}


# pupil corner order is BL, BR, TR, TL = tag frame (-s,-s), (s,-s), (s,s), (-s,s);
# SOLVEPNP_IPPE_SQUARE requires (-s,s), (s,s), (s,-s), (-s,-s): the pupil corners [3, 2, 1, 0]
IPPE_SQUARE_ORDER = [3, 2, 1, 0]


def tag_pose_ippe(obj: np.ndarray, xy: np.ndarray) -> np.ndarray | None:
    """T_cam_tag (4, 4) [m] of one tag with SOLVEPNP_IPPE_SQUARE (the best of its two
    solutions). obj (4, 3) [m] tag-frame corners in pupil order; xy (4, 2) normalised
    undistorted image coordinates of the same corners."""
    k = IPPE_SQUARE_ORDER
    ok, rvec, tvec = cv2.solvePnP(obj[k].astype(np.float64), xy[k].astype(np.float64), np.eye(3), None,
                                  flags=cv2.SOLVEPNP_IPPE_SQUARE)
    return geo.T_from_rvec(rvec.ravel(), tvec.ravel()) if ok else None


def check_ippe_order(size: float = 0.13) -> float:
    """Project a tag with known poses, solve with tag_pose_ippe, return the largest pose error
    (translation [m] + rotation [rad]); raises when it is not ~0 (wrong corner order)."""
    rng = np.random.default_rng(0)
    s = size / 2
    obj = np.array([[-s, -s, 0.0], [s, -s, 0.0], [s, s, 0.0], [-s, s, 0.0]])
    worst = 0.0
    for _ in range(20):
        rv = rng.normal(size=3)
        rv *= np.radians(rng.uniform(5, 60)) / np.linalg.norm(rv)
        T = geo.T_from_rvec(rv, np.array([*rng.uniform(-0.5, 0.5, 2), rng.uniform(1, 6)]))
        p = geo.transform_points(T, obj)
        Te = tag_pose_ippe(obj, p[:, :2] / p[:, 2:3])
        t_err, r_err = geo.pose_error(Te, T)
        worst = max(worst, t_err + r_err)
    if worst > 1e-6:
        raise SystemExit(f"naive baseline: IPPE_SQUARE corner order wrong (pose error {worst:.3g})")
    return worst


def naive_baseline(video: Path, camera, rig) -> dict:
    """pupil on every full frame (its default settings), per-tag IPPE pose, unweighted average."""
    from mocap_gt.tags.detect import pupil_detector

    det = pupil_detector(families=rig.tag_family or "tag36h11")
    tags = {t.id: t for t in rig.tags}
    poses = {}
    t0, c0 = time.perf_counter(), time.process_time()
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
                T_cam_tag = tag_pose_ippe(tags[d.tag_id].corners_tag(), xy)
                if T_cam_tag is not None:
                    Ts.append(T_cam_tag @ geo.invert(rig.T_object_tag(d.tag_id)))
            if Ts:
                poses[fr.index] = geo.average_poses(np.array(Ts)) if len(Ts) > 1 else Ts[0]
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"frames": n, "labelled": len(poses), "seconds": dt, "fps": n / dt,
            "cpu_ms_per_frame": cpu / n * 1000, "poses": poses}


def strong_baseline(video: Path, camera, rig) -> dict:
    """The strong baseline (tools/baseline.py) on every frame: frames/s and poses."""
    t0, c0 = time.perf_counter(), time.process_time()
    with VideoReader(video) as r:
        n = r.info.n_frames
    poses = strong_baseline_poses(video, camera, rig)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    n = n or max(poses, default=0) + 1
    return {"frames": n, "labelled": len(poses), "seconds": dt, "fps": n / dt,
            "cpu_ms_per_frame": cpu / n * 1000, "poses": poses}


def subset_video(video: Path, gt: GroundTruth | None, n: int, out_dir: Path) -> tuple[Path, Path | None, list[int]]:
    """Every k-th frame of video (k = frames // n) re-encoded losslessly (H.264 qp 0, yuv420p:
    decodes to the same pixels, checked on the first frame), and gt.json of those frames
    renumbered 0..n-1. Returns (video, gt path or None, source frame index of each new frame)."""
    import av

    out_dir.mkdir(parents=True, exist_ok=True)
    with VideoReader(video) as r:
        total = r.info.n_frames or sum(1 for _ in r.raw_frames())
    k = max(1, total // n)
    keep = list(range(0, total, k))[:n]
    vid = out_dir / f"every{k}_{len(keep)}.mp4"
    if not vid.exists():
        tmp = vid.with_name(vid.name + ".part.mp4")
        with VideoReader(video) as r, av.open(str(tmp), "w") as oc:
            st = None
            for idx, t, fr in r.raw_frames(stride=k):
                if idx > keep[-1]:
                    break
                if st is None:
                    st = oc.add_stream("libx264", rate=max(1, round(r.info.fps)))
                    st.width, st.height, st.pix_fmt = fr.width, fr.height, "yuv420p"
                    st.options = {"qp": "0", "preset": "ultrafast"}
                fr.pts = None
                for pk in st.encode(fr):
                    oc.mux(pk)
            for pk in st.encode():
                oc.mux(pk)
        os.replace(tmp, vid)
    # every frame's Y, U, V planes must be the source's (lossless), else the comparison is unfair
    with VideoReader(video) as r0, VideoReader(vid) as r1:
        src = ((i, fr) for i, _, fr in r0.raw_frames(stride=k) if i <= keep[-1])
        n_ok = 0
        for (i, a), (_, _, b) in zip(src, r1.raw_frames()):
            for pa, pb in zip(a.planes, b.planes):
                wa, ha = pa.width, pa.height
                ya = np.frombuffer(pa, np.uint8).reshape(-1, pa.line_size)[:ha, :wa]
                yb = np.frombuffer(pb, np.uint8).reshape(-1, pb.line_size)[:ha, :wa]
                if not np.array_equal(ya, yb):
                    raise SystemExit(f"lossless re-encode of {video} changed frame {i}")
            n_ok += 1
    if n_ok != len(keep):
        raise SystemExit(f"re-encoded subset has {n_ok} frames, expected {len(keep)}")
    gt_path = None
    if gt is not None:
        frames = [{**gt.frames[i].data, "index": j} for j, i in enumerate(keep) if i in gt.frames]
        top = {k: v for k, v in gt.data.items() if k not in ("fps", "resolution", "tag_placement_errors", "frames")}
        gt_path = write_gt(out_dir / f"every{k}_{len(keep)}_gt.json", frames, fps=gt.fps,
                           resolution=gt.resolution, placement_errors=gt.placement_errors, **top)
    return vid, gt_path, keep


def aprilcube_run(video: Path, camera_file: Path, rig_file: Path, gt: GroundTruth | None, work: Path,
                  venv: Path | None, n_frames: int) -> dict:
    """aprilcube through benchmarks/aprilcube_baseline.py --independent (its own venv; each frame
    as a single image, fair on a synthetic sweep that jumps faster than its tracking gate) on
    n_frames frames spread over the recording. Returns {"fps", "cpu_s_per_frame", "frames",
    "labelled", "version", "source_frames", "poses" {source frame index: T_cam_object (4, 4) m}}
    or {"skipped": reason}."""
    sub, sub_gt, keep = subset_video(video, gt, n_frames, work / "aprilcube_subset")
    out = work / "aprilcube.json"
    out.unlink(missing_ok=True)
    cmd = [sys.executable, str(HERE / "aprilcube_baseline.py"), "--video", str(sub),
           "--camera", str(camera_file), "--rig", str(rig_file), "--independent",
           "--work", str(work / "aprilcube"), "--json", str(out)]
    if sub_gt is not None:
        cmd += ["--gt", str(sub_gt)]
    if venv is not None:
        cmd += ["--venv", str(venv)]
    r = subprocess.run(cmd, stdout=subprocess.DEVNULL)
    if r.returncode != 0 or not out.exists():
        return {"skipped": f"benchmarks/aprilcube_baseline.py failed (exit {r.returncode})"}
    res = json.loads(out.read_text())
    if "skipped" in res:
        return {"skipped": res["skipped"]}
    poses = {keep[int(i)]: np.asarray(T, float).reshape(4, 4) for i, T in res["poses"].items()}
    return {"fps": float(res["fps"]), "cpu_s_per_frame": res.get("cpu_s_per_frame"),
            "frames": int(res["frames"]), "labelled": len(poses),
            "version": str(res.get("aprilcube_version", "?")), "source_frames": keep, "poses": poses,
            "settings": res.get("settings"),
            "note": "frames/s of aprilcube's process_frame alone (decoding excluded), --independent"}


def accuracy(poses: dict, gt: GroundTruth, frames_subset=None) -> dict:
    """Per distance band: median translation error [mm] and [% of distance], median and max
    rotation error [deg], labelled share of frames with a tag of >= 30 px."""
    keep = None if frames_subset is None else set(int(i) for i in frames_subset)
    frames = [f for i, f in gt.frames.items() if keep is None or i in keep]
    rows = {}
    for b in band_stats(frame_errors(poses, frames), BANDS):
        row = {"frames": b.frames, "labelled": b.labelled, "frames_tag30": b.frames_tag30,
               "labelled_share_tag30": b.labelled_share_tag30}
        if b.labelled:
            row.update({"t_median_mm": b.t_median_mm, "t_median_pct": b.t_median_pct,
                        "r_median_deg": b.r_median_deg, "r_max_deg": b.r_max_deg,
                        "n_r_above_5deg": b.flips})
        rows[b.name] = row
    return rows


def hevc_copy(video: Path, cache: Path, crf: int = 18) -> Path:
    """The video re-encoded once (cached) as a GoPro writes HEVC: libx265, 10-bit 4:2:0
    (yuv420p10le), full range. The pictures are the same up to the encoder's loss, so the
    accuracy against gt.json still holds."""
    import av

    out = cache / f"{video.parent.name}_{video.stem}_hevc10_crf{crf}_v2.mkv"
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".part.mkv")
    print(f"+ re-encode {video} -> {out} (libx265 yuv420p10le full range, crf {crf})", file=sys.stderr)
    with VideoReader(video) as r, av.open(str(tmp), "w") as oc:
        rate = Fraction(r.info.fps).limit_denominator(1001)
        st = oc.add_stream("libx265", rate=rate)
        st.width, st.height, st.pix_fmt = r.info.width, r.info.height, "yuv420p10le"
        st.codec_context.color_range = 2
        st.options = {"crf": str(crf), "preset": "ultrafast", "x265-params": "log-level=error"}
        for k, _, fr in r.raw_frames():
            f10 = fr.reformat(format="yuv420p10le", dst_color_range=2)
            f10.pts, f10.time_base = k, 1 / rate   # frame k at k / fps
            for pk in st.encode(f10):
                oc.mux(pk)
        for pk in st.encode():
            oc.mux(pk)
    os.replace(tmp, out)
    return out


def synth_recording(cache: Path, resolution: str, frames: int) -> Path:
    """A `mocap-gt synth rig` recording in cache/<resolution>_<frames> (rendered once)."""
    syn = cache / f"synth_rig_{resolution}_{frames}"
    if not (syn / "gt.json").exists():
        from mocap_gt.cli import main as cli_main

        argv = ["synth", "rig", "--out", str(syn), "--resolution", resolution, "--frames", str(frames)]
        print("+ mocap-gt", " ".join(argv), file=sys.stderr)
        if cli_main(argv) != 0:
            raise SystemExit("mocap-gt synth rig failed")
    return syn


def _f(v, fmt=".2f"):
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, fmt)


def markdown(out: dict) -> str:
    m, v = out["machine"], out["video"]
    L = [f"bench_process {out['date']} -- {m['nproc']} CPUs ({m['cpu_model']}), load average "
         f"{' '.join(map(str, m['loadavg']))} at start, {' '.join(map(str, out['loadavg_end']))} at end; "
         f"{v['resolution'][0]}x{v['resolution'][1]} {v['codec']} {v.get('pix_fmt', '')} "
         f"({v.get('color_range', '?')} range), {v['frames']} frames ({v['path']})", "",
         "| method | frames/s | ratio to decode-only | CPU ms/frame | CPU-time ratio | labelled |",
         "|---|---:|---:|---:|---:|---:|"]
    d = out["decode_only"]
    rep = out.get("repeat")
    if rep and len(rep["ratios"]) > 1:
        L[0] += (f"; {len(rep['ratios'])} process runs, each between two decode-only runs, ratios "
                 f"{', '.join(f'{r:.2f}' for r in rep['ratios'])}: the run of median ratio below")
    L.append(f"| decode only, before / after | {d[0]['fps']:.1f} / {d[1]['fps']:.1f} | 1.00 | "
             f"{d[0]['cpu_ms_per_frame']:.1f} / {d[1]['cpu_ms_per_frame']:.1f} | 1.00 | - |")
    p, o = out["process"], out["options"]
    L.append(f"| process ({o['image_format']}, {o['size'][0]}x{o['size'][1]}, fusion {o['fusion']}, smooth "
             f"{o['smooth']}{', masks' if out['masks_rendered'] else ''}) | {p['fps']:.1f} | "
             f"**{out['process_ratio']:.2f}** | {p['cpu_ms_per_frame']:.1f} | {out['cpu_ratio']:.2f} | "
             f"{p['labelled']}/{p['frames']} |")
    b = out.get("baseline")
    if b:
        L.append(f"| naive baseline (pupil full frame, IPPE per tag, average) | {b['fps']:.1f} | {b['ratio']:.2f} | "
                 f"{b['cpu_ms_per_frame']:.1f} | {b['cpu_ratio']:.2f} | {b['labelled']}/{b['frames']} |")
    sb = out.get("strong")
    if sb:
        L.append(f"| strong baseline (OpenCV undistortion, pupil decimate 1, joint SQPnP + LM) | {sb['fps']:.2f} | "
                 f"{sb['ratio']:.2f} | {sb['cpu_ms_per_frame']:.0f} | {sb['cpu_ratio']:.2f} | {sb['labelled']}/{sb['frames']} |")
    c = out["aprilcube"]
    if "fps" in c:
        cpu = c.get("cpu_s_per_frame")
        L.append(f"| aprilcube {c['version']} (--independent, {c['frames']} frames spread over the video; "
                 f"decode excluded) | {c['fps']:.2f} | {c['fps'] / out['decode_only_fps']:.3f} | "
                 f"{_f(None if cpu is None else cpu * 1000, '.0f')} | - | {c['labelled']}/{c['frames']} |")
    else:
        L.append(f"| aprilcube | skipped: {c['skipped']} | | | | |")
    t = p.get("timing") or {}
    if t:
        st = t.get("cpu_ms_per_frame", {})
        imp = out.get("imports_s")
        L += ["", ("process timed after importing its stages' libraries (%.2f s, once per mocap-gt run; "
                   "--cold includes it). " % imp if imp is not None else "process timed cold (first imports included). ")
              + f"process: set-up {t.get('setup_s', 0):.2f} s, frame loop {t.get('loop_s', 0):.1f} s, after the "
              f"loop (smoothing, masks, labels) {t.get('after_loop_s', 0):.2f} s; CPU ms per frame by stage: "
              + ", ".join(f"{k} {v:.1f}" for k, v in st.items()) + "; the detection thread waited for the decoder "
              + f"{t.get('detect_thread_waited_s', {}).get('decoder', 0):.1f} s, for the writers "
              + f"{t.get('detect_thread_waited_s', {}).get('writers', 0):.1f} s"]
    if "accuracy" in out:
        L += ["", "| band | method | frames | labelled | share (tag >= 30 px) | t median [mm] | t median [% dist] | "
              "r median [deg] | r max [deg] | r > 5 deg |", "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
        acc = out["accuracy"]
        bands = list(next(iter(acc.values())).keys())
        for band in bands:
            for name, a in acc.items():
                r = a[band]
                L.append(f"| {band} | {name} | {r['frames']} | {r['labelled']} | {_f(r['labelled_share_tag30'], '.3f')} | "
                         f"{_f(r.get('t_median_mm'))} | {_f(r.get('t_median_pct'), '.3f')} | "
                         f"{_f(r.get('r_median_deg'), '.3f')} | {_f(r.get('r_max_deg'))} | "
                         f"{_f(r.get('n_r_above_5deg'), 'd')} |")
    return "\n".join(L)


def main(argv=None) -> int:
    import faulthandler

    faulthandler.enable()  # a crash in a C library (pupil) names its Python frame
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--video", type=Path, help="use this video instead of a synthetic one")
    ap.add_argument("--camera", type=Path, help="camchain of --video")
    ap.add_argument("--rig", type=Path, help="rig of --video")
    ap.add_argument("--gt", type=Path, help="gt.json of --video (accuracy; synth format)")
    ap.add_argument("--cache", type=Path, default=Path("..") / "bench_cache",
                    help="where the synthetic recording is rendered once and reused (default ../bench_cache, "
                         "outside the repository)")
    ap.add_argument("--frames", type=int, default=600,
                    help="frames of the synthetic video (default 600 = 20 s at 30 fps; a run of "
                         "process pays ~0.3 s of set-up and ~1.7 ms/frame after its frame loop per "
                         "video, which weigh more on shorter clips: 150 frames measure ~0.05 lower)")
    ap.add_argument("--resolution", default="3840x2160", help="synthetic video size (default 3840x2160)")
    ap.add_argument("--work", type=Path, help="work folder (default: a temporary one)")
    ap.add_argument("--image-format", choices=("png", "jpg"), default="png", help="process output (default png)")
    ap.add_argument("--codec", choices=("as-is", "hevc"), default="as-is",
                    help="as-is: the video as it is (the synthetic one is H.264 8-bit); hevc: re-encoded "
                         "once into --cache as a GoPro writes HEVC (libx265, 10-bit, full range) and "
                         "measured on that")
    ap.add_argument("--smooth", choices=("none", "rts"), default=ProcessOptions().smooth,
                    help=f"process --smooth (default: process's default, {ProcessOptions().smooth})")
    ap.add_argument("--no-baseline", action="store_true", help="skip the naive baseline")
    ap.add_argument("--no-strong", action="store_true", help="skip the strong baseline (~3 s per 4K frame)")
    ap.add_argument("--no-masks", action="store_true", help="process without masks (as --no-masks)")
    ap.add_argument("--aprilcube-venv", type=Path,
                    help="aprilcube's venv (default: that of benchmarks/aprilcube_baseline.py, made on first use)")
    ap.add_argument("--no-aprilcube", action="store_true", help="skip aprilcube")
    ap.add_argument("--aprilcube-frames", type=int, default=30,
                    help="aprilcube on this many frames spread over the video (default 30; ~1.6 CPU s "
                         "per 4K frame)")
    ap.add_argument("--cold", action="store_true",
                    help="time process including the first import of its stages' libraries (pupil-apriltags, "
                         "scipy, trimesh, yourdfpy: paid once per mocap-gt run, not per video)")
    ap.add_argument("--repeat", type=int, default=3,
                    help="process runs, each bracketed by decode-only runs; the run of median ratio is "
                         "reported and all ratios listed (default 3)")
    ap.add_argument("--json", type=Path, help="write the results here")
    a = ap.parse_args(argv)

    load0 = machine()
    work = a.work or Path(tempfile.mkdtemp(prefix="bench_process_"))
    work.mkdir(parents=True, exist_ok=True)
    if a.video is None:
        syn = synth_recording(a.cache, a.resolution, a.frames)
        video, camera_file, rig_file, gt_file = (syn / "video.mp4", syn / "camchain.yaml", syn / "rig.yaml",
                                                 syn / "gt.json")
    else:
        video, camera_file, rig_file, gt_file = a.video, a.camera, a.rig, a.gt
        if camera_file is None or rig_file is None:
            ap.error("--video needs --camera and --rig")
    if a.codec == "hevc":
        video = hevc_copy(Path(video), a.cache)
    gt = read_gt(gt_file) if gt_file and Path(gt_file).exists() else None
    camera = load_camera(camera_file)
    rig = load_rig(rig_file)
    with VideoReader(video) as r:
        info = r.info

    opts = ProcessOptions(image_format=a.image_format, masks=not a.no_masks, smooth=a.smooth)
    imports_s = None
    if not a.cold:
        imports_s = import_stages()
        print(f"imports of the stages (once per mocap-gt run, not timed below): {imports_s:.2f} s", file=sys.stderr)
    # decode-only and process interleaved (D P D P ... D): the machine is shared and its speed
    # drifts within minutes, so each process run is compared with the decode-only runs just
    # before and after it, and the run of median ratio is reported (all ratios are listed)
    n_runs = max(1, a.repeat)
    print("decode-only ...", file=sys.stderr)
    decs = [decode_only(video)]
    print(f"  {decs[-1]['fps']:.1f} frames/s, {decs[-1]['cpu_ms_per_frame']:.1f} CPU ms/frame", file=sys.stderr)
    runs = []
    for k in range(n_runs):
        print(f"process (run {k + 1} of {n_runs}) ...", file=sys.stderr)
        pr = run_process(video, camera_file, rig_file, work, opts)
        print(f"  {pr['fps']:.1f} frames/s, {pr['cpu_ms_per_frame']:.1f} CPU ms/frame", file=sys.stderr)
        decs.append(decode_only(video))
        print(f"decode-only again: {decs[-1]['fps']:.1f} frames/s", file=sys.stderr)
        d0, d1 = decs[-2], decs[-1]
        runs.append((pr["fps"] / ((d0["fps"] + d1["fps"]) / 2), k, pr))
    ratios = [r for r, _, _ in runs]
    _, k_med, proc = sorted(runs, key=lambda r: r[0])[(len(runs) - 1) // 2]
    dec, dec2 = decs[k_med], decs[k_med + 1]
    dec_fps = (dec["fps"] + dec2["fps"]) / 2
    dcpu = (dec["cpu_ms_per_frame"] + dec2["cpu_ms_per_frame"]) / 2
    base = None
    if not a.no_baseline:
        check_ippe_order()
        print("naive baseline ...", file=sys.stderr)
        base = naive_baseline(video, camera.scaled((info.width, info.height)), rig)
        print(f"  {base['fps']:.1f} frames/s", file=sys.stderr)
    strong = None
    if not a.no_strong:
        print("strong baseline ...", file=sys.stderr)
        strong = strong_baseline(video, camera.scaled((info.width, info.height)), rig)
        print(f"  {strong['fps']:.2f} frames/s", file=sys.stderr)
    print("aprilcube ...", file=sys.stderr)
    cube = {"skipped": "--no-aprilcube"} if a.no_aprilcube else aprilcube_run(
        video, camera_file, rig_file, gt, work, a.aprilcube_venv, a.aprilcube_frames)
    print(f"  {cube.get('fps', 0):.2f} frames/s" if "fps" in cube else f"  {cube['skipped']}", file=sys.stderr)

    out = {
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": load0, "loadavg_end": [round(v, 2) for v in os.getloadavg()],
        "video": {"path": str(video), "resolution": [info.width, info.height], "frames": dec["frames"],
                  "codec": info.codec, "pix_fmt": info.pix_fmt, "color_range": info.color_range},
        "options": opts.to_dict(), "imports_s": imports_s, "masks_rendered": bool(opts.masks and rig.object is not None),
        "decode_only": [dec, dec2], "decode_only_fps": dec_fps,
        "repeat": {"ratios": ratios, "median_run": k_med, "decode_only_fps": [d["fps"] for d in decs],
                   "process_fps": [r[2]["fps"] for r in runs]},
        "process": {k: v for k, v in proc.items() if k != "poses"},
        "process_fps": proc["fps"], "process_ratio": proc["fps"] / dec_fps,
        # CPU time of all threads per frame: what the ratio is when every core is busy
        "cpu_ratio": dcpu / proc["cpu_ms_per_frame"],
        "baseline": None if base is None else {**{k: v for k, v in base.items() if k != "poses"},
                                               "ratio": base["fps"] / dec_fps,
                                               "cpu_ratio": dcpu / base["cpu_ms_per_frame"]},
        "strong": None if strong is None else {**{k: v for k, v in strong.items() if k != "poses"},
                                               "ratio": strong["fps"] / dec_fps,
                                               "cpu_ratio": dcpu / strong["cpu_ms_per_frame"]},
        "aprilcube": {k: v for k, v in cube.items() if k != "poses"},
    }
    if gt is not None:
        acc = {"process": accuracy(proc["poses"], gt)}
        if base is not None:
            acc["naive"] = accuracy(base["poses"], gt)
        if strong is not None:
            acc["strong"] = accuracy(strong["poses"], gt)
        if "poses" in cube:
            acc["aprilcube"] = accuracy(cube["poses"], gt, cube["source_frames"])
            acc["process (aprilcube's frames)"] = accuracy(proc["poses"], gt, cube["source_frames"])
        out["accuracy"] = acc
    print()
    print(markdown(out))
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(out, indent=1) + "\n")
        print(f"\nwrote {a.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
