"""Batches of videos: one scene per video, checked inputs, a manifest for resume, worker processes.

Faults: a scene is written into a temporary folder and renamed into place when complete;
``DATASET/manifest.json`` (atomic writes, see ``manifest.py``) lists finished scenes with the
hash of their inputs (video sha256, camera, rig, URDF and mesh file contents, options) and a
fingerprint of their files, so a rerun skips them and a killed run leaves nothing half-done
marked finished. One run at a time per dataset (``lock.py``). Workers ignore Ctrl-C (the parent
stops them), exit when their parent is gone, and are terminated on SIGTERM/Ctrl-C of the run. A
damaged video keeps the frames before the damage and is reported as failed.
"""
from __future__ import annotations

import contextlib
import hashlib
import multiprocessing as mp
import os
import queue
import shutil
import signal
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from ..core.errors import InputError, MocapGtError, VideoError, show_path
from ..io.bop import install_scene, load_json, write_camera_json
from ..io.kalibr import load_camera
from ..io.video import VideoReader, sha256_file
from ..robot.model import rig_articulated_model, write_bop_models
from .inputs import camera_for_video, input_hash, list_videos
from .lock import DatasetLock
from .manifest import (Manifest, check_output_folder, clean_leftovers, foreign_entries, scene_path,
                       tmp_dir)
from .masks import check_joint_states
from .options import ProcessOptions, VideoResult
from .pipeline import process_video
from .rig import load_rig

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
    camera: object = None   # the Camera and Rig parsed once per run (not per video)
    rig: object = None


def _run_task(task: _Task, on_frames=None, on_start=None) -> VideoResult:
    """Process one video into a temporary folder and move it into place; errors -> result."""
    dataset = Path(task.dataset)
    tmp = tmp_dir(dataset, task.scene)
    if tmp.exists():
        shutil.rmtree(tmp)   # our own pid's name
    try:
        camera = task.camera if task.camera is not None else load_camera(Path(task.camera_file))
        rig = task.rig if task.rig is not None else load_rig(Path(task.rig_file))
        res = process_video(Path(task.video), tmp, camera, rig, task.options,
                            camera_file=Path(task.camera_file), rig_file=Path(task.rig_file),
                            video_sha256=task.sha256, scene=task.scene,
                            on_frames=on_frames, on_start=on_start)
    except MocapGtError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        return VideoResult(video=task.video, scene=task.scene, error=str(e))
    except OSError as e:   # e.g. a full disk: name the output, not the input
        shutil.rmtree(tmp, ignore_errors=True)
        return VideoResult(video=task.video, scene=task.scene,
                           error=f"cannot write {show_path(e.filename or tmp)}: {e.strerror or e}")
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if not _parent_alive():
        shutil.rmtree(tmp, ignore_errors=True)   # orphaned worker: the run is gone
        os._exit(3)
    install_scene(tmp, scene_path(dataset, task.scene))
    return res


# progress from worker processes: (kind, task index, n) on a multiprocessing queue
_progress_q = None
_parent_pid: int | None = None


def _parent_alive() -> bool:
    return _parent_pid is None or os.getppid() == _parent_pid


def _watch_parent():
    """Worker thread: exit as soon as the parent process is gone (kill -9 of the run), so no
    worker finishes a scene into a dataset whose run has ended."""
    while True:
        time.sleep(0.25)
        if not _parent_alive():
            os._exit(3)


def _init_worker(q, parent_pid: int):
    global _progress_q, _parent_pid
    # Ctrl-C reaches the whole process group: the parent stops the workers (no traceback here)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _progress_q, _parent_pid = q, parent_pid
    threading.Thread(target=_watch_parent, daemon=True, name="mocap-gt-parent-watch").start()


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


def _check_inputs(input_path, camera_file, rig_file, dataset, options, jobs):
    """Everything that can be checked before anything is created: (videos, camera, rig,
    model files for the hash, object model or None, video sizes, open errors)."""
    videos = list_videos(input_path)
    camera = load_camera(camera_file)
    rig = load_rig(rig_file)
    if jobs < 1:
        raise InputError(f"--jobs must be >= 1, got {jobs}")
    check_output_folder(dataset)
    js = model = None
    model_files: tuple = ()
    if options.joint_states:
        if len(videos) != 1:
            raise InputError("--joint-states holds one recording's joints: give one video as INPUT",
                             file=options.joint_states)
        if not options.masks:
            raise InputError("--joint-states only changes the masks: it cannot be used with --no-masks",
                             file=options.joint_states)
        art, js = check_joint_states(rig, Path(options.joint_states))
        model_files = art.files
    if options.masks and getattr(rig, "object", None) is not None:
        art = rig_articulated_model(rig)   # missing URDF, bad link: before the output exists
        model = art.model()
        model_files = tuple(dict.fromkeys(model_files + art.files))

    # every video's resolution against the calibration, before any work
    sizes: dict[int, int] = {}
    open_errors: dict[int, str] = {}
    for i, v in enumerate(videos):
        try:
            with VideoReader(v) as r:
                camera_for_video(camera, (r.info.width, r.info.height), v)
                sizes[i] = -(-r.info.n_frames // options.stride) if r.info.n_frames else 0
                if js is not None and js.key == "frame":
                    for k in range(0, r.info.n_frames, options.stride):
                        js(frame=k)   # InputError naming the CSV and the first frame without a row
        except VideoError as e:
            open_errors[i] = str(e)
    return videos, camera, rig, model_files, model, sizes, open_errors


def _plan(videos, open_errors, camera, rig, camera_file, rig_file, dataset, options, manifest,
          model_files, log):
    """(results of skipped/unopenable videos, tasks to run). InputError, before any work, when
    a scene folder to be written holds files this project did not write."""
    results: dict[int, VideoResult] = {}
    tasks: dict[int, _Task] = {}
    for i, v in enumerate(videos):
        scene = f"{options.split}/{i + 1:06d}"
        if i in open_errors:
            results[i] = VideoResult(video=str(v), scene=scene, error=open_errors[i])
            continue
        sha = sha256_file(v)
        ih = input_hash(sha, camera_file, rig_file, options, model_files)
        done, why = manifest.status(scene, ih)
        if done is not None:
            results[i] = replace(VideoResult.from_dict(done["result"]), skipped=True)
            continue
        if why and log:
            log(f"{scene}: {show_path(Path(v).name)}: {why}")
        d = scene_path(dataset, scene)
        if d.exists():
            foreign = foreign_entries(d) if d.is_dir() else [d]
            if foreign:
                raise InputError(f"scene folder holds files mocap-gt did not write (e.g. "
                                 f"{show_path(foreign[0].relative_to(dataset))}); it would be replaced: move "
                                 "them away or choose another --out", file=d)
        tasks[i] = _Task(str(v), scene, str(dataset), str(camera_file), str(rig_file),
                         options, sha, ih, camera, rig)
    return results, tasks


def process_videos(input_path: Path, camera_file: Path, rig_file: Path, dataset: Path,
                   options: ProcessOptions = ProcessOptions(), *, jobs: int = 1,
                   progress: bool = True, log: Callable[[str], None] | None = None) -> list[VideoResult]:
    """Label every video of ``input_path`` into ``dataset`` (one scene per video).

    Checks all inputs before anything is created: InputError for a missing input/camera/rig, a
    bad rig or URDF, a video whose aspect ratio differs from the calibration, an output folder
    that is neither empty nor a mocap-gt dataset, a scene folder holding a user's files, or a
    dataset another run is writing (``DATASET/.mocap-gt.lock``). Videos that cannot be decoded
    (or only partly) are reported in their VideoResult; the caller decides the exit code
    (``any(r.failed for r in results)``). Scenes finished by an earlier run with the same inputs
    and intact files are skipped (``skipped=True``).
    """
    camera_file, rig_file, dataset = Path(camera_file), Path(rig_file), Path(dataset)
    videos, camera, rig, model_files, model, sizes, open_errors = _check_inputs(
        input_path, camera_file, rig_file, dataset, options, jobs)
    created = not dataset.exists()
    dataset.mkdir(parents=True, exist_ok=True)
    try:
        with DatasetLock(dataset), _sigterm_as_interrupt():
            split_dir = dataset / options.split
            clean_leftovers(split_dir)   # temp folders of a killed run
            manifest = Manifest(dataset)
            results, tasks = _plan(videos, open_errors, camera, rig, camera_file, rig_file,
                                   dataset, options, manifest, model_files, log)
            split_dir.mkdir(exist_ok=True)
            for i in list(results) + list(tasks):
                if not results.get(i, VideoResult("", "")).skipped:
                    manifest.remove(f"{options.split}/{i + 1:06d}")  # not finished any more
            _write_models(model, dataset, manifest)
            _run_all(tasks, jobs, sizes, progress, results, manifest, log)
            _write_camera_json(dataset, results, options)
    except InputError:
        if created:
            _remove_empty(dataset, options.split)
        raise
    finally:
        clean_leftovers(dataset / options.split)   # workers stopped by an interrupt
    return [results[i] for i in range(len(videos))]


def _remove_empty(dataset: Path, split: str):
    """Remove the folders this run created when they are still empty (rmdir: never a file)."""
    for d in (dataset / split, dataset):
        with contextlib.suppress(OSError):
            os.rmdir(d)


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM (kill, a job scheduler) ends the run like Ctrl-C: workers stopped, temp folders
    removed. Only in the main thread (signal handlers cannot be set elsewhere)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _run_all(tasks, jobs, sizes, progress, results, manifest, log):
    prog = _Progress(progress, sum(sizes.get(i, 0) for i in tasks))
    try:
        if jobs == 1 or len(tasks) <= 1:
            for i, task in tasks.items():
                name = show_path(Path(task.video).name)
                res = _run_task(task, on_frames=lambda n, i=i: prog.frames(i, n),
                                on_start=lambda n, i=i, name=name: prog.start(i, name, n))
                prog.end(i)
                _finish(i, task, res, results, manifest, log)
        else:
            _run_parallel(tasks, jobs, prog, results, manifest, log)
    finally:
        prog.close()


def _finish(i, task, res, results, manifest, log):
    results[i] = res
    if res.error is None:
        manifest.add(task.scene, task.input_hash, res)
    if log:
        log(_one_line(res))


def _stop_pool(ex: ProcessPoolExecutor):
    """Stop a pool now (interrupt/termination of the run): pending tasks cancelled, running
    workers terminated (the executor would otherwise wait for their scenes)."""
    procs = list((getattr(ex, "_processes", None) or {}).values())
    ex.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(5)


def _run_parallel(tasks, jobs, prog, results, manifest, log):
    ctx = mp.get_context("spawn")  # no fork of a process with decoder/writer threads
    q = ctx.Queue()   # not a Manager: no server process that could outlive the run
    stop = threading.Event()

    def pump():
        while not stop.is_set():
            try:
                kind, i, n = q.get(timeout=0.1)
            except queue.Empty:
                continue
            except (EOFError, OSError):
                return
            if kind == "start":
                prog.start(i, show_path(Path(tasks[i].video).name), n)
            else:
                prog.frames(i, n)

    th = threading.Thread(target=pump, daemon=True)
    th.start()
    ex = ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_init_worker,
                             initargs=(q, os.getpid()))
    try:
        futs = {ex.submit(_run_task_in_worker, i, t): i for i, t in tasks.items()}
        for f in as_completed(futs):
            i = futs[f]
            res = VideoResult.from_dict(f.result())
            prog.end(i)
            _finish(i, tasks[i], res, results, manifest, log)
    except BaseException:
        _stop_pool(ex)
        raise
    else:
        ex.shutdown(wait=True)
    finally:
        stop.set()
        th.join()
        q.close()
        q.cancel_join_thread()


def _write_models(model, dataset: Path, manifest: Manifest):
    """DATASET/models/obj_000001.ply + models_info.json from the rig's object, rewritten when
    the model (rig, URDF, meshes) differs from the one written (its sha256 in the manifest)."""
    if model is None:
        return
    h = hashlib.sha256(np.ascontiguousarray(model.vertices, np.float64).tobytes())
    h.update(np.ascontiguousarray(model.faces, np.int64).tobytes())
    sha = h.hexdigest()
    if manifest.models_sha256 == sha and (dataset / "models" / "models_info.json").exists():
        return
    # each file is replaced atomically and models_info.json is written last
    write_bop_models(dataset, model)
    manifest.set_models(sha)


def _write_camera_json(dataset: Path, results: dict, options: ProcessOptions):
    """DATASET/camera.json (bop_toolkit's get_camera_params) from the first scene written."""
    for i in sorted(results):
        r = results[i]
        p = scene_path(dataset, r.scene) / "scene_camera.json"
        if r.error is None and p.is_file():
            cams = load_json(p)
            if cams:
                K = np.asarray(cams[min(cams)]["cam_K"], float).reshape(3, 3)
                write_camera_json(dataset, K, options.size)
            return


def _one_line(r: VideoResult) -> str:
    if r.error:
        return f"{r.scene}: {show_path(Path(r.video).name)}: FAILED: {r.error}"
    s = f"{r.scene}: {show_path(Path(r.video).name)}: {r.labelled}/{r.frames} frames labelled"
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
        rows.append(f"| {r.scene} | {show_path(Path(r.video).name)} | {r.frames} | {r.labelled}{pct} | "
                    f"{f(r.median_tags, '.1f')} | {f(r.median_reproj_px, '.2f')} | "
                    f"{'; '.join(warn) or '-'} |")
    return "\n".join(rows)
