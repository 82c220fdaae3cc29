"""Batches of videos: one scene per video, checked inputs, a manifest for resume, worker processes.

Faults: a scene is written into a temporary folder and renamed into place when complete;
``DATASET/manifest.json`` (atomic writes) lists finished scenes with the hash of their inputs
(video sha256, camera and rig file contents, options), so a rerun skips them and a killed run
leaves nothing half-done marked finished. A damaged video keeps the frames before the damage
and is reported as failed.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import queue
import shutil
import threading
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from ..core.errors import InputError, MocapGtError, VideoError
from ..io.bop import install_scene, load_json, save_json
from ..io.kalibr import load_camera
from ..io.video import VideoReader, sha256_file
from ..robot.model import load_rig_model, write_bop_models
from ..io.gopro import inspect_footage
from .inputs import camera_for_video, input_hash, list_videos
from .masks import check_joint_states
from .options import ProcessOptions, VideoResult
from .pipeline import process_video
from .rig import load_rig

MANIFEST = "manifest.json"


@dataclass(frozen=True)
class _Task:
    video: str
    scene: str          # "<split>/<scene:06d>"
    dataset: str
    camera_file: str
    rig_file: str
    options: ProcessOptions
    sha256: str
    input_hash: str


def _scene_path(dataset: Path, scene: str) -> Path:
    return Path(dataset) / scene


def _tmp_dir(dataset: Path, scene: str) -> Path:
    split, sid = scene.split("/")
    return Path(dataset) / split / f".tmp-{sid}-{os.getpid()}"


def _run_task(task: _Task, on_frames=None, on_start=None) -> VideoResult:
    """Process one video into a temporary folder and move it into place; errors -> result."""
    dataset = Path(task.dataset)
    tmp = _tmp_dir(dataset, task.scene)
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        camera = load_camera(Path(task.camera_file))
        rig = load_rig(Path(task.rig_file))
        res = process_video(Path(task.video), tmp, camera, rig, task.options,
                            camera_file=Path(task.camera_file), rig_file=Path(task.rig_file),
                            video_sha256=task.sha256, scene=task.scene,
                            on_frames=on_frames, on_start=on_start)
    except MocapGtError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        return VideoResult(video=task.video, scene=task.scene, error=str(e))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    install_scene(tmp, _scene_path(dataset, task.scene))
    return res


# progress from worker processes: (kind, task index, n) on a multiprocessing queue
_progress_q = None


def _init_worker(q):
    global _progress_q
    _progress_q = q


def _run_task_in_worker(i: int, task: _Task) -> dict:
    q = _progress_q
    pending = [0]

    def on_frames(n):
        pending[0] += n
        if pending[0] >= 10 and q is not None:
            q.put(("frames", i, pending[0]))
            pending[0] = 0

    def on_start(n):
        if q is not None:
            q.put(("start", i, n))

    res = _run_task(task, on_frames, on_start)
    if q is not None and pending[0]:
        q.put(("frames", i, pending[0]))
    return res.to_dict()


class Manifest:
    """DATASET/manifest.json: finished scenes -> {video, input_hash, result}. Atomic writes."""

    def __init__(self, dataset: Path):
        self.path = Path(dataset) / MANIFEST
        self.data = {"version": 1, "scenes": {}}
        if self.path.exists():
            d = load_json(self.path, keys_to_int=False)
            if not isinstance(d, dict) or not isinstance(d.get("scenes"), dict):
                raise InputError("not a mocap-gt manifest (no 'scenes')", file=self.path)
            self.data = d

    def finished(self, scene: str, ihash: str, dataset: Path) -> dict | None:
        e = self.data["scenes"].get(scene)
        if e and e.get("input_hash") == ihash and (_scene_path(dataset, scene) / "scene_gt.json").exists():
            return e
        return None

    def remove(self, scene: str):
        if self.data["scenes"].pop(scene, None) is not None:
            self.save()

    def add(self, scene: str, ihash: str, result: VideoResult):
        self.data["scenes"][scene] = {"video": result.video, "input_hash": ihash,
                                      "result": result.to_dict()}
        self.save()

    def save(self):
        save_json(self.path, self.data)


class _Progress:
    """Per-video and overall tqdm bars (stderr; frames/s and ETA)."""

    def __init__(self, enabled: bool, total: int):
        self.tqdm = tqdm
        self.enabled = enabled
        self.overall = tqdm(total=total or None, desc="all videos", unit="frame",
                            position=0, disable=not enabled, dynamic_ncols=True)
        self.bars: dict[int, object] = {}

    def start(self, i: int, name: str, n: int):
        self.bars[i] = self.tqdm(total=n or None, desc=name, unit="frame", leave=False,
                                 position=1 + len(self.bars) % 8, disable=not self.enabled,
                                 dynamic_ncols=True)

    def frames(self, i: int, n: int):
        if i in self.bars:
            self.bars[i].update(n)
        self.overall.update(n)

    def end(self, i: int):
        bar = self.bars.pop(i, None)
        if bar is not None:
            bar.close()

    def close(self):
        for i in list(self.bars):
            self.end(i)
        self.overall.close()


def process_videos(input_path: Path, camera_file: Path, rig_file: Path, dataset: Path,
                   options: ProcessOptions = ProcessOptions(), *, jobs: int = 1,
                   progress: bool = True, log: Callable[[str], None] | None = None) -> list[VideoResult]:
    """Label every video of ``input_path`` into ``dataset`` (one scene per video).

    Checks all inputs before any work starts: InputError for a missing input/camera/rig, a bad
    rig, a video whose aspect ratio differs from the calibration, or GoPro footage the
    calibration does not apply to (``io.gopro.check_footage``: stabilised, SuperView/HyperView,
    another lens mode or sensor crop than the calibration recording's). Videos that cannot be
    decoded (or only partly) are reported in their VideoResult; the caller decides the exit code
    (``any(r.failed for r in results)``). Scenes finished by an earlier run with the same inputs
    are skipped (``skipped=True``).
    """
    videos = list_videos(input_path)
    camera_file, rig_file, dataset = Path(camera_file), Path(rig_file), Path(dataset)
    camera = load_camera(camera_file)
    rig = load_rig(rig_file)
    if jobs < 1:
        raise InputError(f"--jobs must be >= 1, got {jobs}")
    if dataset.exists() and not dataset.is_dir():
        raise InputError("output exists and is not a folder", file=dataset)
    js = None
    if options.joint_states:
        if len(videos) != 1:
            raise InputError("--joint-states holds one recording's joints: give one video as INPUT",
                             file=options.joint_states)
        if not options.masks:
            raise InputError("--joint-states only changes the masks: it cannot be used with --no-masks",
                             file=options.joint_states)
        _, js = check_joint_states(rig, Path(options.joint_states))

    # every video's resolution (and GoPro settings) against the calibration, before any work
    sizes: dict[int, int] = {}
    open_errors: dict[int, str] = {}
    for i, v in enumerate(videos):
        try:
            with VideoReader(v) as r:
                inspect_footage(v, camera_file, allow_stabilised=options.allow_stabilised)
                camera_for_video(camera, (r.info.width, r.info.height), v)
                sizes[i] = -(-r.info.n_frames // options.stride) if r.info.n_frames else 0
                if js is not None and js.key == "frame":
                    for k in range(0, r.info.n_frames, options.stride):
                        js(frame=k)   # InputError naming the CSV and the first frame without a row
        except VideoError as e:
            open_errors[i] = str(e)
    dataset.mkdir(parents=True, exist_ok=True)
    split_dir = dataset / options.split
    split_dir.mkdir(exist_ok=True)
    for p in list(split_dir.glob(".tmp-*")) + list(split_dir.glob(".old-*")):
        shutil.rmtree(p, ignore_errors=True)  # leftovers of a killed run
    manifest = Manifest(dataset)
    _write_models_once(rig, dataset, options, log)

    results: dict[int, VideoResult] = {}
    tasks: dict[int, _Task] = {}
    for i, v in enumerate(videos):
        scene = f"{options.split}/{i + 1:06d}"
        if i in open_errors:
            manifest.remove(scene)
            results[i] = VideoResult(video=str(v), scene=scene, error=open_errors[i])
            continue
        sha = sha256_file(v)
        ih = input_hash(sha, camera_file, rig_file, options)
        done = manifest.finished(scene, ih, dataset)
        if done is not None:
            r = VideoResult.from_dict(done["result"])
            results[i] = replace(r, skipped=True)
            continue
        manifest.remove(scene)  # about to be replaced: not finished any more
        tasks[i] = _Task(str(v), scene, str(dataset), str(camera_file), str(rig_file),
                         options, sha, ih)

    prog = _Progress(progress, sum(sizes.get(i, 0) for i in tasks))
    try:
        if jobs == 1 or len(tasks) <= 1:
            for i, task in tasks.items():
                name = Path(task.video).name
                res = _run_task(task, on_frames=lambda n, i=i: prog.frames(i, n),
                                on_start=lambda n, i=i, name=name: prog.start(i, name, n))
                prog.end(i)
                results[i] = res
                if res.error is None:
                    manifest.add(task.scene, task.input_hash, res)
                if log:
                    log(_one_line(res))
        else:
            _run_parallel(tasks, jobs, prog, results, manifest, log)
    finally:
        prog.close()
    return [results[i] for i in range(len(videos))]


def _run_parallel(tasks, jobs, prog, results, manifest, log):
    ctx = mp.get_context("spawn")  # no fork of a process with decoder/writer threads
    with ctx.Manager() as mgr:
        q = mgr.Queue()
        stop = threading.Event()

        def pump():
            while not stop.is_set() or not q.empty():
                try:
                    kind, i, n = q.get(timeout=0.1)
                except queue.Empty:
                    continue
                if kind == "start":
                    prog.start(i, Path(tasks[i].video).name, n)
                else:
                    prog.frames(i, n)

        th = threading.Thread(target=pump, daemon=True)
        th.start()
        try:
            with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_init_worker,
                                     initargs=(q,)) as ex:
                futs = {ex.submit(_run_task_in_worker, i, t): i for i, t in tasks.items()}
                for f in as_completed(futs):
                    i = futs[f]
                    res = VideoResult.from_dict(f.result())
                    prog.end(i)
                    results[i] = res
                    if res.error is None:
                        manifest.add(tasks[i].scene, tasks[i].input_hash, res)
                    if log:
                        log(_one_line(res))
        finally:
            stop.set()
            th.join()


def _write_models_once(rig, dataset: Path, options: ProcessOptions, log):
    """DATASET/models/obj_000001.ply + models_info.json from the rig's object (once)."""
    if not options.masks or getattr(rig, "object", None) is None:
        return
    models = dataset / "models"
    if (models / "models_info.json").exists():
        return
    # each file is replaced atomically and models_info.json is written last
    write_bop_models(dataset, load_rig_model(rig))


def _one_line(r: VideoResult) -> str:
    if r.error:
        return f"{r.scene}: {Path(r.video).name}: FAILED: {r.error}"
    s = f"{r.scene}: {Path(r.video).name}: {r.labelled}/{r.frames} frames labelled"
    if r.fps:
        s += f", {r.fps:.1f} frames/s"
    if r.damage:
        s += f"; DAMAGED: {r.damage}"
    return s


def summary_table(results: list[VideoResult]) -> str:
    """Markdown table: per video frames, labelled, median tags/frame, median reprojection, warnings."""
    rows = ["| scene | video | frames | labelled | median tags | median reproj [px] | warnings |",
            "|---|---|---:|---:|---:|---:|---|"]

    def f(x, fmt):
        return "-" if x is None or not np.isfinite(x) else format(x, fmt)

    for r in results:
        warn = list(r.warnings)
        if r.error:
            warn = [f"FAILED: {r.error}"] + warn
        if r.skipped:
            warn = ["skipped (finished earlier)"] + warn
        pct = f" ({100.0 * r.labelled / r.frames:.0f}%)" if r.frames else ""
        rows.append(f"| {r.scene} | {Path(r.video).name} | {r.frames} | {r.labelled}{pct} | "
                    f"{f(r.median_tags, '.1f')} | {f(r.median_reproj_px, '.2f')} | "
                    f"{'; '.join(warn) or '-'} |")
    return "\n".join(rows)
