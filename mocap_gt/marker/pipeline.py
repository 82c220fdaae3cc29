"""The marker labeller pipeline: videos -> tag detections -> fused object pose -> BOP scenes.

``process_video`` labels one video into a scene folder (layout: ``io/bop.py``); batches,
the manifest and resume are in ``batch.py``.

Per frame (three stages overlapping in threads; cv2, pupil-apriltags and FFmpeg release the GIL):

1. a decode thread reads the video with PyAV's threaded decoder into a bounded queue;
2. the calling thread detects tags on the full-resolution luma plane (no colour conversion, no
   copy) and updates the pose tracker;
3. two writer threads build the output frames -- rectified into the output pinhole camera at
   ``size`` -- and encode them to PNG (zlib level 1, "up" filter) or JPG. For yuv420p video only
   the output's pixels are resampled, straight from the Y, U, V planes (a full-resolution BGR
   conversion of a 4K frame costs about as much as decoding it), then converted to BGR at output
   size.

Set-up overlaps decoding: the decoder starts first, the mask renderer (mesh loading) is built in
the background. ``VideoResult.timing`` records set-up / loop / after-loop seconds and the CPU
time per stage (``benchmarks/bench_process.py`` prints them).

After the track: with a rolling-shutter read-out (``--readout-ms``, else the GoPro metadata's)
the track is refitted with each corner at its row's time (``PoseTracker.refine_rolling_shutter``:
poses at mid read-out); ambiguous frames are resolved backwards (``fusion.resolve_backward``),
optionally smoothed (``--smooth rts``), each pose moved to the time its cube's rows were read
(``passes.to_label_time``), and the labels are written: poses in the output
camera (identical to the source camera's: identity rotation), its cam_K, masks and
scene_gt_info when the rig has an object model, a per-frame quality file, and
``scene_source.json``.
Masks: the rig's object links rasterised (``--mask-method points``: the original point
projection); with ``--joint-states`` every URDF link at the frame's joint configuration (CSV row
of the source-video frame index, else interpolated at the frame's timestamp), the pose label
staying the object frame's. The CSV is checked against the URDF (and, when frame-indexed,
against every frame to be processed) before any work; its sha256 enters the input hash.

Faults: a scene is written into a temporary folder and renamed into place when complete;
``DATASET/manifest.json`` (atomic writes) lists finished scenes with the hash of their inputs
(video sha256, camera and rig file contents, options), so a rerun skips them and a killed run
leaves nothing half-done marked finished. A damaged video keeps the frames before the damage
and is reported as failed.
"""
from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .. import __version__
from ..core.camera import output_camera
from ..core.errors import ProcessingError
from ..core.rectify import FrameRectifier
from ..io.bop import ObjectLabel, SceneWriter, mask_info
from ..io.gopro import GoProMetadata, inspect_footage, read_calibration_sidecar
from ..io.video import VideoReader, luma, sha256_file
from ..robot.model import load_joint_states
from ..tags.detect import TagDetector
from .fusion import PoseTracker
from .inputs import camera_for_video
from ..robot.mask import visible_masks
from .masks import _as_bool, _JointStateMasks, _mask_tools
from .options import ProcessOptions, VideoResult
from .passes import resolve_backward, to_label_time
from .smooth import smooth_track
from .stream import _END, _Decoder, _stop_decoder, _Writers


def _quality(est, smoothed: bool, readout_s: float = 0.0) -> dict:
    rms = float(est.reproj_rms_px)
    return {"tags": [int(t) for t in est.tags_used],
            "reproj_rms_px": rms if np.isfinite(rms) else None,
            "ambiguous": bool(est.ambiguous),
            "smoothed": bool(smoothed),
            "gate": str(est.gate),
            "labelled": est.T_cam_object is not None,
            "time_s": float(est.time_s),
            # the pose's time: the cube's rows' mean time (mid read-out + label_dt_s; time_s at 0 read-out)
            "label_time_s": float(est.time_s) + readout_s / 2.0 + float(getattr(est, "label_dt_s", 0.0))}


@dataclass
class _Run:
    """What one video's frame loop and label writing need (built by :func:`_set_up`)."""

    info: object              # VideoInfo
    cam: object               # Camera at the video's resolution
    out_cam: object           # output pinhole Camera
    writer: SceneWriter
    dec: _Decoder
    masks_futures: list       # per object: Future of (renderer | None, message | None)
    rect_future: Future       # FrameRectifier
    detectors: list           # per object (rig): TagDetector (its own region of interest)
    trackers: list            # per object: PoseTracker
    js_time: object           # time-indexed JointStates checked per frame, or None
    gopro: GoProMetadata | None   # the video's GoPro metadata (None: not a GoPro file)
    gopro_warnings: list      # what the GoPro checks warn about (one line each)
    readout_s: float          # rolling-shutter read-out [s] the trackers model (0: global shutter)
    readout_source: str       # where it came from


def _set_up(video: Path, reader: VideoReader, scene_dir: Path, camera, rigs: list, options: ProcessOptions,
            pool: ThreadPoolExecutor, camera_file=None) -> _Run:
    """Start decoding and build the per-video tools. Decoding starts first; the mask renderer
    (0.5 s: mesh loading, needed after the loop), the rectification tables (~70 ms, the
    writer threads wait for them at their first frame) and the GoPro metadata (its checks
    against ``camera_file``'s sidecar raise InputError here) are built in ``pool`` beside the
    detector set-up. On an error the decoder is stopped before re-raising."""
    dec = None
    try:
        info = reader.info
        cam = camera_for_video(camera, (info.width, info.height), video)
        out_cam = output_camera(cam, options.size)
        writer = SceneWriter(Path(scene_dir), out_cam.K, image_ext=options.image_format)
        dec = _Decoder(reader, options.stride)
        dec.start()
        js = None   # the joint-states CSV, read once: for the masks and the per-frame check
        if options.joint_states and options.masks:
            js = load_joint_states(Path(options.joint_states))
        masks_futures = [pool.submit(_mask_tools, rig, out_cam, options, js) for rig in rigs]
        rect_future = pool.submit(FrameRectifier, cam, out_cam)
        gopro_future = pool.submit(inspect_footage, video, camera_file,
                                   allow_stabilised=options.allow_stabilised)
        gopro, gopro_warnings = gopro_future.result()
        readout_s, readout_source = _readout(options, gopro, camera_file)
        # the detector aligns each tag as read row by row (tags.refine.rolling_displacement)
        detectors = [TagDetector(cam, rig, options.detector, max_hamming=options.max_hamming,
                                 readout_frac=readout_s * float(info.fps or 0.0)) for rig in rigs]
        trackers = [PoseTracker(cam, rig, method=options.fusion, config=options.tracker,
                                readout_s=readout_s) for rig in rigs]
        # time-indexed joint states: checked per frame in the loop (fail early); frame-indexed
        # ones were checked against every frame before any work
        js_time = js if js is not None and js.key == "time_s" else None
    except BaseException:
        _stop_decoder(dec)
        raise
    return _Run(info, cam, out_cam, writer, dec, masks_futures, rect_future, detectors, trackers, js_time,
                gopro, gopro_warnings, readout_s, readout_source)


def _readout(options: ProcessOptions, gopro: GoProMetadata | None, camera_file) -> tuple[float, str]:
    """(rolling-shutter read-out [s], its source): ``--readout-ms``, else a GoPro file's SROT,
    else its calibration recording's (the camchain's sidecar), else 0 (global shutter)."""
    if options.readout_ms is not None:
        return options.readout_ms / 1000.0, "--readout-ms"
    if gopro is not None and gopro.readout_s is not None:
        return float(gopro.readout_s), "video (GPMF SROT)"
    cal = read_calibration_sidecar(camera_file) if gopro is not None and camera_file else None
    if cal is not None and cal.readout_s is not None:
        return float(cal.readout_s), f"calibration recording ({Path(cal.file).name})"
    return 0.0, "none (global shutter)"


def _frame_loop(run: _Run, wr: _Writers, on_frames) -> tuple[list, dict, dict]:
    """Detect and track every decoded frame (frames handed to the writers on the way).
    Returns (estimates per object (one list per rig), detect/track thread CPU seconds, seconds
    waited for decoder/writers). Stops early when a writer failed or the mask set-up raised
    (reported by the caller)."""
    estimates = [[] for _ in run.trackers]
    tt, pc = time.thread_time, time.perf_counter
    cpu = {"detect": 0.0, "track": 0.0}
    wait = {"decoder": 0.0, "writers": 0.0}   # wall seconds the detection thread waited
    while True:
        w0 = pc()
        item = run.dec.q.get()
        w1 = pc()
        if item is _END:
            break
        idx, t, frame = item
        if run.js_time is not None:
            run.js_time(time_s=t, frame=idx)   # InputError: no joint states at this time
        wr.put((idx, frame))
        wait["decoder"] += w1 - w0
        wait["writers"] += pc() - w1
        gray = luma(frame)
        del frame, item
        for detector, tracker, est in zip(run.detectors, run.trackers, estimates):
            c0 = tt()
            # the tracker's predicted pose: the detector searches wherever the rig can be
            dets = detector.detect(gray, T_cam_cube_pred=tracker.predict(t))
            c1 = tt()
            est.append(tracker.update(idx, t, dets))
            cpu["detect"] += c1 - c0
            cpu["track"] += tt() - c1
        if on_frames:
            on_frames(1)
        if wr.error is not None:
            break
        if any(f.done() and f.exception() is not None for f in run.masks_futures):
            break  # e.g. a bad object model: raised by the caller, before more work
    return estimates, cpu, wait


def _frame_quality(ests: list, obj_ids: list, readout_s: float = 0.0) -> dict:
    """The quality record of a frame: the first object's fields, and with several objects
    ``objects``: each one's record with its obj_id."""
    q = _quality(ests[0], bool(getattr(ests[0], "smoothed", False)), readout_s)
    if len(ests) > 1:
        q["objects"] = [{"obj_id": o, **_quality(e, bool(getattr(e, "smoothed", False)), readout_s)}
                        for o, e in zip(obj_ids, ests)]
    return q


def _frame_labels(ests: list, renderers: list, size) -> list[ObjectLabel]:
    """The frame's labelled objects with their masks: full silhouettes per object, and with
    several objects their visible parts from the mutual occlusion (``visible_masks``)."""
    full, labs = [], []
    for k, (est, renderer) in enumerate(zip(ests, renderers)):
        T = est.T_cam_object
        if T is None:
            continue
        if renderer is None:
            labs.append(ObjectLabel(k + 1, T))
            continue
        V = renderer.vertices(est.frame, est.time_s) if isinstance(renderer, _JointStateMasks) else None
        canvas, (ox, oy) = renderer.render(T, V)
        full.append((k, renderer, T, canvas, (ox, oy)))
        labs.append(None)
    if full:
        W, H = size
        crops = [c[oy:oy + H, ox:ox + W] for _, _, _, c, (ox, oy) in full]
        vis = (visible_masks(crops, [(lambda pix, r=r, T=T: r.depth_at(T, pix)) for _, r, T, _, _ in full])
               if len(full) > 1 else [None])   # one object: its whole silhouette is visible
        it = iter(zip(full, crops, vis))
        labs = [lab if lab is not None else _masked_label(*next(it), size) for lab in labs]
    return labs


def _masked_label(item, crop, vis, size) -> ObjectLabel:
    k, _, T, canvas, offset = item
    return ObjectLabel(k + 1, T, crop, vis, mask_info(_as_bool(canvas), size, offset, mask_visib=vis))


def _write_labels(run: _Run, estimates: list, renderers: list, pool: ThreadPoolExecutor) -> tuple[list, list]:
    """Masks and labels of every frame into the SceneWriter. estimates: per object its list.
    Masks are rendered in the pool's threads (cv2.fillPoly releases the GIL); each thread adds
    its frame's labels and writes its mask PNGs (SceneWriter.add_objects only sets that frame's
    entries; label files are written sorted on finish). Returns (tags per labelled object-frame,
    finite reprojection RMS [px] per labelled object-frame)."""
    size = tuple(run.out_cam.resolution)
    obj_ids = list(range(1, len(estimates) + 1))
    frames = list(zip(*estimates))

    def one_frame(ests):
        run.writer.add_objects(ests[0].frame, _frame_labels(list(ests), renderers, size),
                               _frame_quality(list(ests), obj_ids, run.readout_s))

    n_tags, rms = [], []
    for ests, _ in zip(frames, pool.map(one_frame, frames)):   # in order; re-raises errors
        for est in ests:
            if est.T_cam_object is not None:
                n_tags.append(len(est.tags_used))
                if np.isfinite(est.reproj_rms_px):
                    rms.append(float(est.reproj_rms_px))
    return n_tags, rms


def _scene_source(video: Path, run: _Run, estimates: list, reader: VideoReader, renderer,
                  options: ProcessOptions, camera_file, rig_files, video_sha256) -> dict:
    """scene_source.json: the video (path, size, sha256, fps, timestamps), the input files and
    their hashes, the cameras, the options and, for a GoPro file, its metadata (``gopro``:
    settings and per-frame shutter / ISO / image rotation, ``GoProMetadata.to_json``)."""
    info, cam, out_cam = run.info, run.cam, run.out_cam
    source = {
        "path": str(video.resolve()), "name": video.name, "size": video.stat().st_size,
        "sha256": video_sha256 or sha256_file(video), "fps": info.fps,
        "resolution": [info.width, info.height], "codec": info.codec,
        "pix_fmt": info.pix_fmt, "color_range": info.color_range,
        "frames_decoded": len(estimates), "damage": reader.damage,
        "timestamps": {str(e.frame): float(e.time_s) for e in estimates},
        "camera_file": str(camera_file) if camera_file else None,
        "camera_file_sha256": sha256_file(camera_file) if camera_file else None,
        "rig_file": str(rig_files[0]) if rig_files else None,
        "rig_file_sha256": sha256_file(rig_files[0]) if rig_files else None,
        "camera": {"model": cam.model, "intrinsics": list(cam.intrinsics),
                   "distortion": list(cam.distortion), "resolution": list(cam.resolution)},
        "output_camera": {"K": [float(v) for v in np.asarray(out_cam.K).reshape(-1)],
                          "resolution": list(out_cam.resolution)},
        "options": options.to_dict(), "mocap_gt_version": __version__,
        "gopro": run.gopro.to_json([e.frame for e in estimates]) if run.gopro is not None else None,
        "rolling_shutter": {"readout_s": run.readout_s, "source": run.readout_source,
                            "label_time": "the time the cube's rows were read: the mean row time of "
                                          "the corners fitted (scene_quality.json label_time_s per "
                                          "frame; docs/conventions.md, Time of a frame)"},
    }
    if rig_files and len(rig_files) > 1:   # several objects: obj_id k+1 = rig k
        source["objects"] = [{"obj_id": k + 1, "rig_file": str(f), "rig_file_sha256": sha256_file(f)}
                             for k, f in enumerate(rig_files)]
    if options.joint_states:
        js_path = Path(options.joint_states)
        source["joint_states"] = {"file": str(js_path.resolve()), "sha256": sha256_file(js_path),
                                  "indexed_by": renderer.js.key if isinstance(renderer, _JointStateMasks)
                                  else None, "links": "all"}
    return source


def process_video(video: Path, scene_dir: Path, camera, rig, options: ProcessOptions, *,
                  camera_file: Path | None = None, rig_file=None,
                  video_sha256: str | None = None, scene: str = "",
                  on_frames: Callable[[int], None] | None = None,
                  on_start: Callable[[int], None] | None = None,
                  writer_threads: int = 2) -> VideoResult:
    """Label one video into ``scene_dir`` (written in place: the caller gives a temporary folder).

    camera: ``Camera`` (scaled to the video's resolution here when needed); rig: a ``Rig``, or
    a list of rigs (several objects, obj_id k+1 = rig k; their tag ids disjoint); rig_file: its
    path or the list of paths (recorded in scene_source.json).
    on_start(n_expected_frames) and on_frames(n_new) report progress. writer_threads: threads
    that rectify and encode the output frames.
    The result's ``timing`` holds wall seconds of set-up / frame loop / labels after the loop
    and the thread CPU time per stage [ms per frame] (decoding: the rest of the process's), and
    ``cpu_s``: the process CPU seconds (all threads) of set-up / frame loop / after the loop.
    Returns the VideoResult (damage recorded, not raised). Raises MocapGtError on bad input.
    """
    t0, p0 = time.perf_counter(), time.process_time()
    video = Path(video)
    reader = VideoReader(video)
    rigs = list(rig) if isinstance(rig, (list, tuple)) else [rig]
    rig_files = ([Path(f) for f in rig_file] if isinstance(rig_file, (list, tuple))
                 else [Path(rig_file)] if rig_file else [])
    pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="mocap-gt-masks")
    try:
        run = _set_up(video, reader, scene_dir, camera, rigs, options, pool, camera_file)
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        reader.close()
        raise
    t_setup, p_setup = time.perf_counter(), time.process_time()
    info = run.info
    if on_start:
        on_start(-(-info.n_frames // options.stride) if info.n_frames else 0)

    wr = _Writers(run.writer, run.rect_future, n=writer_threads)
    wr.start()
    ok = False
    try:
        estimates, cpu, wait = _frame_loop(run, wr, on_frames)
        ok = True
    finally:
        _stop_decoder(run.dec)
        wr.close()
        reader.close()
        if not ok:
            pool.shutdown(wait=True, cancel_futures=True)
    with pool:  # shut down on every way out
        tools = [f.result() for f in run.masks_futures]
        renderers = [r for r, _ in tools]
        renderer = renderers[0]
        mask_msg = next((m for _, m in tools if m), None)
        if run.dec.error is not None:
            raise run.dec.error
        if run.rect_future.exception() is not None:
            raise run.rect_future.exception()
        if wr.error is not None:
            raise ProcessingError(f"cannot write output frame ({wr.error})", file=scene_dir)
        warnings: list[str] = ([mask_msg] if mask_msg else []) + run.gopro_warnings
        cpu.update(wr.cpu_s)
        t_loop, p_loop = time.perf_counter(), time.process_time()

        # rolling shutter: the track refitted with each corner at its row's time (no-op at 0)
        estimates = [tr.refine_rolling_shutter(est) for tr, est in zip(run.trackers, estimates)]
        # the user's settings also for the whole-track passes (defaults: the passes' own)
        estimates = [resolve_backward(est, max_gap_s=options.smoother.max_gap_s,
                                      max_rot_std=options.tracker.max_rot_std, smoother=options.smoother)
                     for est in estimates]
        if options.smooth == "rts":
            estimates = [smooth_track(est, options.smoother) for est in estimates]
        # rolling shutter: each label at its cube's rows' time (no-op at 0 read-out)
        estimates = [to_label_time(est) for est in estimates]
        n_tags, rms = _write_labels(run, estimates, renderers, pool)
    per_object = [sum(e.T_cam_object is not None for e in est) for est in estimates]
    if len(estimates) > 1:
        warnings.append("labelled per object: " + ", ".join(
            f"obj {k + 1} {n}/{len(estimates[k])}" for k, n in enumerate(per_object)))
    estimates, all_estimates = estimates[0], estimates
    labelled = sum(any(e.T_cam_object is not None for e in ests) for ests in zip(*all_estimates))
    if reader.damage:
        warnings.append(f"damaged video: {reader.damage}")
    if estimates and not labelled:
        warnings.append("no frame labelled")
    run.writer.finish(_scene_source(video, run, estimates, reader, renderer, options,
                                    camera_file, rig_files, video_sha256))
    dt = time.perf_counter() - t0
    n = max(1, len(estimates))
    timing = {"setup_s": t_setup - t0, "loop_s": t_loop - t_setup, "after_loop_s": time.perf_counter() - t_loop,
              "cpu_ms_per_frame": {k: 1000.0 * v / n for k, v in cpu.items()},
              "detect_thread_waited_s": wait,
              # process CPU seconds (all threads) of the three phases
              "cpu_s": {"setup": p_setup - p0, "loop": p_loop - p_setup,
                        "after_loop": time.process_time() - p_loop}}
    return VideoResult(
        video=str(video), scene=scene, frames=len(estimates), labelled=int(labelled),
        median_tags=float(np.median(n_tags)) if n_tags else float("nan"),
        median_reproj_px=float(np.median(rms)) if rms else float("nan"),
        warnings=tuple(warnings), damage=reader.damage, seconds=dt,
        fps=len(estimates) / dt if dt > 0 else 0.0, timing=timing)
