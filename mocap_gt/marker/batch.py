"""Batches of videos: one scene per video, checked inputs, a manifest for resume, an executor
(this process, worker processes, or Ray tasks: ``executor.py``) running one task per video.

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
import os
import shutil
import signal
import threading
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from ..core.errors import InputError, MocapGtError, VideoError, show_path
from ..io.bop import install_scene, load_json, write_camera_json
from ..io.gopro import inspect_footage
from ..io.kalibr import load_camera
from ..io.video import VideoReader, sha256_file
from ..robot.model import rig_articulated_model, write_bop_models
from .executor import (ExecutorConfig, LocalExecutor, TaskLost, TaskResources, make_executor,
                       parent_alive)
from .inputs import camera_for_video, check_disjoint_tags, input_hash, list_videos, rig_paths
from .lock import DatasetLock
from .manifest import (
    Manifest,
    check_output_folder,
    clean_leftovers,
    foreign_entries,
    remove_tmp_dirs,
    scene_path,
    tmp_dir,
)
from .masks import check_joint_states
from .options import ProcessOptions, VideoResult
from .pipeline import process_video
from .rig import load_rig

# per-task memory declared to Ray (measured peak RSS, see docs/decisions/executors.md)
_BASE_MEMORY = 500e6        # bytes
_FRAMES_IN_FLIGHT = 12      # full-resolution BGR frames

@dataclass(frozen=True)
class _Task:
    video: str
    scene: str          # "<split>/<scene:06d>"
    dataset: str
    camera_file: str
    rig_file: tuple     # the rig files (str), obj_id k+1 = rig k
    options: ProcessOptions
    sha256: str
    input_hash: str
    camera: object = None   # the Camera and Rigs parsed once per run (not per video)
    rig: object = None      # tuple of Rig


def _run_task(task: _Task, on_frames=None, on_start=None) -> VideoResult:
    """Process one video into a temporary folder and move it into place; errors -> result."""
    dataset = Path(task.dataset)
    tmp = tmp_dir(dataset, task.scene)
    # the driver hands a scene to one task at a time: any temporary folder of it is a
    # dead earlier attempt's (a worker killed, then retried)
    remove_tmp_dirs(dataset, task.scene)
    try:
        camera = task.camera if task.camera is not None else load_camera(Path(task.camera_file))
        rig_files = [Path(f) for f in task.rig_file]
        rigs = list(task.rig) if task.rig is not None else [load_rig(f) for f in rig_files]
        res = process_video(Path(task.video), tmp, camera, rigs if len(rigs) > 1 else rigs[0], task.options,
                            camera_file=Path(task.camera_file),
                            rig_file=rig_files if len(rig_files) > 1 else rig_files[0],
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
    if not parent_alive():
        shutil.rmtree(tmp, ignore_errors=True)   # orphaned worker: its run is gone
        os._exit(3)
    install_scene(tmp, scene_path(dataset, task.scene))
    return res


def _video_task(task: _Task, report) -> VideoResult:
    """The executor task of one video (``report(kind, n)``: see :mod:`.executor`)."""
    return _run_task(task, on_frames=lambda n: report("frames", n),
                     on_start=lambda n: report("start", n))


def _memory_estimate(width: int, height: int) -> int:
    """RAM one video's task needs [bytes]: a base plus the full-resolution frames in flight
    (decoder and writer queues, detection, rectification); declared to Ray."""
    return int(_BASE_MEMORY + _FRAMES_IN_FLIGHT * width * height * 3)


class _Progress:
    """Per-video and overall tqdm bars (stderr; frames/s and ETA)."""

    def __init__(self, enabled: bool, total: int):
        self.tqdm = tqdm
        self.enabled = enabled
        self.overall = tqdm(total=total or None, desc="all videos", unit="frame",
                            position=0, disable=not enabled, dynamic_ncols=True)
        self.bars: dict[int, object] = {}

    def start(self, i: int, name: str, n: int):
        if i in self.bars:   # a retried task starts again: its earlier frames do not count
            self.overall.update(-self.bars[i].n)
            self.end(i)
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


def _check_inputs(input_path, camera_file, rig_files, dataset, options):
    """Everything that can be checked before anything is created: (videos, camera, rigs,
    model files for the hash, object models (None: no model) per rig, video sizes, task
    memory, open errors). rig_files: one per object, their tag ids distinct."""
    videos = list_videos(input_path)
    camera = load_camera(camera_file)
    rigs = [load_rig(f) for f in rig_files]
    check_disjoint_tags(rigs, rig_files)
    rig = rigs[0]
    check_output_folder(dataset)
    js = None
    model_files: tuple = ()
    if options.joint_states and len(rigs) > 1:
        raise InputError("--joint-states holds one robot's joints: give one --rig with it",
                         file=options.joint_states)
    if options.joint_states:
        if len(videos) != 1:
            raise InputError("--joint-states holds one recording's joints: give one video as INPUT",
                             file=options.joint_states)
        if not options.masks:
            raise InputError("--joint-states only changes the masks: it cannot be used with --no-masks",
                             file=options.joint_states)
        art, js = check_joint_states(rig, Path(options.joint_states))
        model_files = art.files
    models = []
    for r in rigs:
        model = None
        if options.masks and getattr(r, "object", None) is not None:
            art = rig_articulated_model(r)   # missing URDF, bad link: before the output exists
            model = art.model()
            model_files = tuple(dict.fromkeys(model_files + art.files))
        models.append(model)
    if any(m is None for m in models) and any(m is not None for m in models):
        # the visible masks need every object's surface (mutual occlusion), and BOP's
        # scene_gt_info needs an entry per object: a mix would silently lose both
        k = next(k for k, m in enumerate(models) if m is None)
        raise InputError("this rig has no 'object' section (no model for masks) while another rig "
                         "has one: give every rig its object model, or pass --no-masks", file=rig_files[k])

    # every video's resolution (and GoPro settings) against the calibration, before any work
    sizes: dict[int, int] = {}
    memory: dict[int, int] = {}
    open_errors: dict[int, str] = {}
    for i, v in enumerate(videos):
        try:
            with VideoReader(v) as r:
                inspect_footage(v, camera_file, allow_stabilised=options.allow_stabilised)
                camera_for_video(camera, (r.info.width, r.info.height), v)
                sizes[i] = -(-r.info.n_frames // options.stride) if r.info.n_frames else 0
                memory[i] = _memory_estimate(r.info.width, r.info.height)
                if js is not None and js.key == "frame":
                    for k in range(0, r.info.n_frames, options.stride):
                        js(frame=k)   # InputError naming the CSV and the first frame without a row
        except VideoError as e:
            open_errors[i] = str(e)
    return videos, camera, rigs, model_files, models, sizes, memory, open_errors


def _plan(videos, open_errors, camera, rigs, camera_file, rig_files, dataset, options, manifest,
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
        ih = input_hash(sha, camera_file, rig_files if len(rig_files) > 1 else rig_files[0], options,
                        model_files)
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
        tasks[i] = _Task(str(v), scene, str(dataset), str(camera_file), tuple(str(f) for f in rig_files),
                         options, sha, ih, camera, tuple(rigs))
    return results, tasks


def process_videos(input_path: Path, camera_file: Path, rig_file, dataset: Path,
                   options: ProcessOptions = ProcessOptions(), *, jobs: int = 1,
                   executor: ExecutorConfig | None = None, progress: bool = True,
                   log: Callable[[str], None] | None = None) -> list[VideoResult]:
    """Label every video of ``input_path`` into ``dataset`` (one scene per video).

    executor: where the videos run (default ``ExecutorConfig(jobs=jobs)``: in this process, or
    in ``jobs`` worker processes; or Ray tasks). The workers write the scenes; this process
    (the driver) alone writes ``manifest.json``, ``models/`` and ``camera.json``.

    Checks all inputs before anything is created: InputError for a missing input/camera/rig, a
    bad rig or URDF, a video whose aspect ratio differs from the calibration, GoPro footage the
    calibration does not apply to (``io.gopro.check_footage``: stabilised, SuperView/HyperView,
    another lens mode or sensor crop than the calibration recording's), an output folder
    that is neither empty nor a mocap-gt dataset, a scene folder holding a user's files, or a
    dataset another run is writing (``DATASET/.mocap-gt.lock``). Videos that cannot be decoded
    (or only partly) are reported in their VideoResult; the caller decides the exit code
    (``any(r.failed for r in results)``). Scenes finished by an earlier run with the same inputs
    and intact files are skipped (``skipped=True``). rig_file: one rig YAML, a list of them or a
    folder of them: several objects, obj_id k+1 = rig k, tag ids distinct (``inputs.rig_paths``).
    """
    camera_file, dataset = Path(camera_file), Path(dataset)
    rig_files = rig_paths(rig_file)
    cfg = executor if executor is not None else ExecutorConfig(jobs=jobs)  # checked when made
    videos, camera, rigs, model_files, models, sizes, memory, open_errors = _check_inputs(
        input_path, camera_file, rig_files, dataset, options)
    created = not dataset.exists()
    dataset.mkdir(parents=True, exist_ok=True)
    try:
        with DatasetLock(dataset), _sigterm_as_interrupt():
            split_dir = dataset / options.split
            clean_leftovers(split_dir)   # temp folders of a killed run
            manifest = Manifest(dataset)
            results, tasks = _plan(videos, open_errors, camera, rigs, camera_file, rig_files,
                                   dataset, options, manifest, model_files, log)
            split_dir.mkdir(exist_ok=True)
            for i in list(results) + list(tasks):
                if not results.get(i, VideoResult("", "")).skipped:
                    manifest.remove(f"{options.split}/{i + 1:06d}")  # not finished any more
            _write_models(models, dataset, manifest)
            _run_all(cfg, tasks, sizes, memory, progress, results, manifest, log,
                     (dataset, camera_file, rig_files, options, model_files))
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


def _run_all(cfg, tasks, sizes, memory, progress, results, manifest, log, where):
    """Run the tasks on the executor of ``cfg``; each finished scene recorded as it ends."""
    dataset = where[0]
    prog = _Progress(progress, sum(sizes.get(i, 0) for i in tasks))

    def on_progress(i, kind, n):
        if kind == "start":
            prog.start(i, show_path(Path(tasks[i].video).name), n)
        else:
            prog.frames(i, n)

    resources = {i: TaskResources(memory=memory.get(i)) for i in tasks}
    try:
        with _executor_for(cfg, tasks, *where) as ex, \
                contextlib.closing(ex.map(_video_task, tasks, on_progress, resources)) as done:
            for i, res in done:
                if isinstance(res, TaskLost):
                    remove_tmp_dirs(dataset, tasks[i].scene)
                    res = VideoResult(video=tasks[i].video, scene=tasks[i].scene,
                                      error=f"its worker died on each of {1 + cfg.max_retries} "
                                            f"attempts ({res.reason})")
                prog.end(i)
                results[i] = res
                if res.error is None:
                    manifest.add(tasks[i].scene, tasks[i].input_hash, res)
                if log:
                    log(_one_line(res))
    finally:
        prog.close()


def _executor_for(cfg: ExecutorConfig, tasks: dict, dataset: Path, camera_file: Path,
                  rig_files: list, options: ProcessOptions, model_files: tuple = ()):
    """The executor of ``cfg`` for these tasks: nothing to do or one video without Ray runs here.
    The inputs every Ray node must see: camera, rig, URDF and meshes, videos, joint states."""
    if not tasks or (cfg.name != "ray" and len(tasks) == 1):
        return LocalExecutor()
    inputs = [camera_file, *rig_files, *model_files] + [Path(t.video) for t in tasks.values()]
    if options.joint_states:
        inputs.append(Path(options.joint_states))
    return make_executor(cfg, dataset, tuple(inputs))


def _write_models(models: list, dataset: Path, manifest: Manifest):
    """DATASET/models/obj_<k+1>.ply + models_info.json from each rig's object (None: none),
    rewritten when a model (rig, URDF, meshes) differs from the ones written (their sha256 in
    the manifest). One model: the sha256 of that model alone (as in earlier manifests)."""
    if all(m is None for m in models):
        return
    h = hashlib.sha256()
    for k, model in enumerate(models):
        if model is None:
            continue
        if k:   # more objects: their ids enter the hash too
            h.update(f"obj {k + 1}\n".encode())
        h.update(np.ascontiguousarray(model.vertices, np.float64).tobytes())
        h.update(np.ascontiguousarray(model.faces, np.int64).tobytes())
    sha = h.hexdigest()
    if manifest.models_sha256 == sha and (dataset / "models" / "models_info.json").exists():
        return
    # each file is replaced atomically and models_info.json is written last
    for k, model in enumerate(models):
        if model is not None:
            write_bop_models(dataset, model, obj_id=k + 1)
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
