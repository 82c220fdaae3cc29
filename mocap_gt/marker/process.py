"""The marker labeller pipeline: videos -> tag detections -> fused object pose -> BOP scenes.

``process_videos`` labels one video or a folder of videos (sorted by name; video k becomes
scene k, numbered from 1) into ``DATASET/<split>/<scene:06d>`` (layout: ``bop.py``).
``process_video`` does one video.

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
time per stage (``scripts/bench_process.py`` prints them).

After the track: ambiguous frames are resolved backwards (``fusion.resolve_backward``),
optionally smoothed (``--smooth rts``), and the labels are written: poses in the output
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

import hashlib
import json
import os
import queue
import shutil
import threading
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np

from .. import __version__
from ..io.bop import install_scene
from ..core.errors import InputError, MocapGtError, ProcessingError, VideoError
from ..io.gopro import inspect_footage
from ..io.video import VIDEO_EXTS, VideoReader, is_video, luma, sha256_file

MANIFEST = "manifest.json"
IMAGE_FORMATS = ("png", "jpg")


@dataclass(frozen=True)
class ProcessOptions:
    """Options of one ``process`` run (everything that changes the output is hashed).

    size: output (width, height) [px]; stride: label every stride-th frame; fusion: "joint" |
    "average"; smooth: "none" | "rts"; split: BOP split folder; image_format: "png" | "jpg";
    masks: write masks + scene_gt_info when the rig has an object model; max_hamming: accepted
    tag bit errors; mask_method: "raster" (exact mesh silhouettes) | "points" (the original
    work's projected surface samples); joint_states: path of a joint-states CSV (``frame`` or
    ``time_s`` column + one column per URDF joint, rad or m) -> masks of the whole robot (every
    URDF link, legs by forward kinematics); the pose label stays the object frame's (the base).
    allow_stabilised: label GoPro footage whose image the camera stabilised (refused otherwise).
    """

    size: tuple[int, int] = (640, 480)
    stride: int = 1
    fusion: str = "joint"
    smooth: str = "none"
    split: str = "train"
    image_format: str = "png"
    masks: bool = True
    max_hamming: int = 0
    mask_method: str = "raster"
    joint_states: str | None = None
    allow_stabilised: bool = False

    def __post_init__(self):
        w, h = self.size
        if w <= 0 or h <= 0 or w % 2 or h % 2:
            raise InputError(f"--size must be two positive even numbers WxH, got {w}x{h}")
        if self.stride < 1:
            raise InputError(f"--stride must be >= 1, got {self.stride}")
        if self.fusion not in ("joint", "average"):
            raise InputError(f"--fusion must be joint or average, got {self.fusion!r}")
        if self.smooth not in ("none", "rts"):
            raise InputError(f"--smooth must be none or rts, got {self.smooth!r}")
        if self.image_format not in IMAGE_FORMATS:
            raise InputError(f"--image-format must be png or jpg, got {self.image_format!r}")
        if self.mask_method not in ("raster", "points"):
            raise InputError(f"--mask-method must be raster or points, got {self.mask_method!r}")
        if not self.split or "/" in self.split or self.split.startswith("."):
            raise InputError(f"--split must be a plain folder name, got {self.split!r}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["size"] = list(self.size)
        return d


@dataclass(frozen=True)
class VideoResult:
    """Outcome of one video. ``error``: the video failed (nothing or a partial scene written);
    ``damage``: decoding stopped early (the frames before are labelled)."""

    video: str
    scene: str                     # "<split>/<scene:06d>"
    frames: int = 0                # frames processed (after stride)
    labelled: int = 0
    median_tags: float = float("nan")
    median_reproj_px: float = float("nan")
    warnings: tuple[str, ...] = ()
    damage: str | None = None
    error: str | None = None
    skipped: bool = False          # finished by an earlier run with the same inputs
    seconds: float = 0.0
    fps: float = 0.0
    timing: dict | None = None     # set-up / loop / after-loop seconds, CPU ms per frame by stage

    @property
    def failed(self) -> bool:
        return self.error is not None or self.damage is not None

    def to_dict(self) -> dict:
        d = asdict(self)
        d["warnings"] = list(self.warnings)
        return d

    @staticmethod
    def from_dict(d: dict) -> "VideoResult":
        d = dict(d)
        d["warnings"] = tuple(d.get("warnings", ()))
        known = VideoResult.__dataclass_fields__
        return VideoResult(**{k: v for k, v in d.items() if k in known})


# ----------------------------------------------------------------------------- inputs

def list_videos(input_path: Path) -> list[Path]:
    """One video, or the videos of a folder sorted by name. InputError when there are none."""
    p = Path(input_path)
    if not p.exists():
        raise InputError("input not found", file=p)
    if p.is_dir():
        vids = sorted(q for q in p.iterdir() if q.is_file() and is_video(q))
        if not vids:
            raise InputError(f"no videos ({', '.join(sorted(VIDEO_EXTS))}) in folder", file=p)
        return vids
    if not is_video(p):
        raise InputError(f"not a video file (expected {', '.join(sorted(VIDEO_EXTS))})", file=p)
    return [p]


def load_camera(path: Path):
    """cam0 of a Kalibr camchain YAML; InputError when the file is missing or malformed."""
    from ..io import kalibr

    path = Path(path)
    if not path.exists():
        raise InputError("camera file not found", file=path)
    return kalibr.read_camchain(path)


def load_rig_file(path: Path):
    """The rig; ConfigError also for unknown keys (rig.py only warns about them): a mistyped key
    such as ``mout:`` would otherwise label every frame with a wrong object pose."""
    import warnings

    from ..core.errors import ConfigError
    from .rig import load_rig

    path = Path(path)
    if not path.exists():
        raise InputError("rig file not found", file=path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rig = load_rig(path)
    unknown = [str(w.message) for w in caught if "unknown key" in str(w.message)]
    if unknown:
        keys = [m.split("'")[1] for m in unknown if m.count("'") >= 2]
        raise ConfigError(f"unknown key{'s' if len(keys) > 1 else ''} "
                          f"{', '.join(repr(k) for k in keys) or unknown[0]} (a typo would change "
                          "the labels; remove or fix it)", file=path)
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return rig


def camera_for_video(camera, video_size: tuple[int, int], video: Path):
    """The camera at the video's resolution (scaled when calibrated at another resolution of the
    same aspect ratio; ``Camera.scaled`` returns the camera itself at its own resolution);
    InputError naming the video otherwise."""
    try:
        return camera.scaled(tuple(video_size))
    except InputError as e:
        raise InputError(e.message, file=video) from None


def input_hash(video_sha256: str, camera_path: Path, rig_path: Path, options: ProcessOptions) -> str:
    """sha256 over everything that determines a scene's content."""
    h = hashlib.sha256()
    h.update(b"mocap-gt process v1\n")
    h.update(video_sha256.encode() + b"\n")
    h.update(sha256_file(Path(camera_path)).encode() + b"\n")
    h.update(sha256_file(Path(rig_path)).encode() + b"\n")
    d = options.to_dict()
    # options added later are hashed only when set, so manifests of earlier runs stay valid;
    # the joint-states CSV by its content (a different CSV at the same path reprocesses)
    if d.pop("mask_method") != "raster":
        d["mask_method"] = options.mask_method
    if d.pop("joint_states") is not None:
        d["joint_states_sha256"] = sha256_file(Path(options.joint_states))
    if d.pop("allow_stabilised"):
        d["allow_stabilised"] = True
    h.update(json.dumps(d, sort_keys=True).encode())
    return h.hexdigest()


# ----------------------------------------------------------------------------- output frames

class FrameRectifier:
    """Output frames in the output pinhole camera from decoded PyAV frames, tables built once.

    For 8-bit limited-range yuv420p frames the three planes are remapped at output size, then
    converted to BGR with OpenCV's BT.601 I420 conversion (FFmpeg's default for untagged video);
    the output carries 4:2:0 chroma like any JPEG or H.264 frame. When the output samples the
    source more than ``halve_above`` times more coarsely (4K -> 640x480 is about 4x), the luma
    plane is first halved (2x2 mean, cheap and exact) so that bilinear sampling aliases less; the
    halved luma has the chroma planes' grid. Other pixel formats are converted to full-resolution
    BGR first and remapped (slower).
    """

    def __init__(self, src_camera, out_camera, *, halve_above: float = 2.5):
        import cv2

        from ..core.camera import Rectifier

        self.rect = Rectifier(src_camera, out_camera)
        w, h = out_camera.resolution
        self.size = (w, h)
        mx, my = self.rect.map_x, self.rect.map_y
        ratio = src_camera.K[0, 0] / out_camera.K[0, 0]
        self.halve = bool(ratio > halve_above)
        # a 4:2:0 chroma (or halved luma) sample j sits at luma coordinate 2 j + 0.5
        hx, hy = (mx - 0.5) / 2.0, (my - 0.5) / 2.0
        # only the part of the source the output sees is halved (a 4:3 output of a 16:9 frame
        # sees about 70 % of it): the block (x0, y0)-(x1, y1) of the halved grid, 2 px margin
        W2, H2 = src_camera.resolution[0] // 2, src_camera.resolution[1] // 2
        self._crop = (0, 0, W2, H2)
        if self.halve:
            v = self.rect.valid_mask
            if v.any():
                self._crop = (max(0, int(np.floor(hx[v].min())) - 2), max(0, int(np.floor(hy[v].min())) - 2),
                              min(W2, int(np.ceil(hx[v].max())) + 3), min(H2, int(np.ceil(hy[v].max())) + 3))
        x0, y0 = self._crop[:2]
        # fixed-point tables (1/32 px) are about twice as fast in cv2.remap as float ones
        self._y = cv2.convertMaps(hx - x0 if self.halve else mx, hy - y0 if self.halve else my,
                                  cv2.CV_16SC2)
        # chroma tables: the luma tables averaged over 2x2 output pixels; invalid source pixels
        # (-1e6) stay far outside after averaging and get the border colour
        cx = cv2.resize(hx, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        cy = cv2.resize(hy, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        self._c = cv2.convertMaps(cx, cy, cv2.CV_16SC2)

    def __call__(self, frame, rgb: bool = False) -> np.ndarray:
        """frame: av.VideoFrame at the source resolution -> BGR (``rgb``: RGB) uint8 (h, w, 3)
        at output size."""
        import cv2

        fmt = frame.format.name
        if fmt == "yuv420p" and getattr(frame, "color_range", 0) != 2:  # 2 = full (JPEG) range
            W, H = frame.width, frame.height
            cw, ch = (W + 1) // 2, (H + 1) // 2
            planes = []
            for i, (pw, ph) in enumerate(((W, H), (cw, ch), (cw, ch))):
                p = frame.planes[i]
                planes.append(np.frombuffer(p, np.uint8).reshape(-1, p.line_size)[:ph, :pw])
            y = planes[0]
            if self.halve:
                # exact 2x bilinear downscale = mean of each 2x2 block, of the part in view
                x0, y0, x1, y1 = self._crop
                y = cv2.resize(y[2 * y0: 2 * y1, 2 * x0: 2 * x1], (x1 - x0, y1 - y0),
                               interpolation=cv2.INTER_LINEAR)
            w, h = self.size
            y = cv2.remap(y, *self._y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=16)
            u = cv2.remap(planes[1], *self._c, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=128)
            v = cv2.remap(planes[2], *self._c, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=128)
            i420 = np.concatenate([y, u.reshape(-1, w), v.reshape(-1, w)])
            return cv2.cvtColor(i420, cv2.COLOR_YUV2RGB_I420 if rgb else cv2.COLOR_YUV2BGR_I420)
        return self.rect.rectify(frame.to_ndarray(format="rgb24" if rgb else "bgr24"))


# ----------------------------------------------------------------------------- one video

_END = object()


class _Decoder(threading.Thread):
    """Decodes into a bounded queue so decoding overlaps detection."""

    def __init__(self, reader: VideoReader, stride: int, maxsize: int = 6):
        super().__init__(daemon=True, name="mocap-gt-decode")
        self.reader, self.stride = reader, stride
        self.q: queue.Queue = queue.Queue(maxsize)
        self.error: BaseException | None = None
        self.stop = threading.Event()

    def run(self):
        try:
            for item in self.reader.raw_frames(stride=self.stride):
                if self.stop.is_set():
                    break
                self.q.put(item)
        except BaseException as e:  # noqa: BLE001 - handed to the consumer thread
            self.error = e
        finally:
            self.q.put(_END)


def _stop_decoder(dec):
    """Stop a _Decoder thread (None: not started) and wait for it."""
    if dec is None:
        return
    dec.stop.set()
    while dec.is_alive():  # drain so the decoder can see the stop flag
        try:
            dec.q.get(timeout=0.1)
        except queue.Empty:
            pass


class _Writers:
    """Rectify and encode output frames in ``n`` threads from one bounded queue (cv2.remap and
    the PNG/JPG encoders release the GIL, so on 2 cores encoding overlaps detection).

    PNG: :func:`mocap_gt.io.png.write_png` (ISA-L deflate; 2.3 ms and 220 kB per 640x480 frame
    against 9.2 ms and 293 kB for cv2.imwrite at zlib level 1, see ``scripts/bench_png.py``),
    lossless. JPG: ``SceneWriter.write_image`` (OpenCV, quality 95).
    ``cpu_s``: thread CPU time [s] spent rectifying and encoding (summed over the threads).
    """

    def __init__(self, scene, rectifier_future, n: int = 2, maxsize: int = 8):
        """rectifier_future: a Future of the FrameRectifier (each thread waits for it at its
        first frame)."""
        self.scene, self._rectifier = scene, rectifier_future
        self.q: queue.Queue = queue.Queue(maxsize)
        self.error: BaseException | None = None
        self.cpu_s = {"rectify": 0.0, "encode": 0.0}
        self._lock = threading.Lock()
        self.threads = [threading.Thread(target=self._run, daemon=True, name=f"mocap-gt-write-{k}")
                        for k in range(max(1, int(n)))]

    def start(self):
        for t in self.threads:
            t.start()

    def put(self, item):
        self.q.put(item)

    def close(self):
        """Finish the queued frames and stop the threads."""
        for _ in self.threads:
            self.q.put(_END)
        for t in self.threads:
            t.join()

    def _run(self):
        tt = time.thread_time
        cpu = {"rectify": 0.0, "encode": 0.0}
        # PNG rows are RGB: the rectifier converts to RGB directly (saves the encoder's channel
        # swap, ~1 ms per 640x480 frame); OpenCV's JPEG encoder takes BGR
        rgb = self.scene.image_ext == "png"
        rectify = None
        try:
            while True:
                item = self.q.get()
                if item is _END:
                    return
                if self.error is not None:
                    continue
                try:
                    im_id, frame = item
                    c0 = tt()
                    if rectify is None:
                        rectify = self._rectifier.result()   # raises the build's error
                    img = rectify(frame, rgb=rgb)
                    del frame, item  # release the decoder's 4K buffer early
                    c1 = tt()
                    self.scene.write_image(im_id, img, bgr=not rgb)   # rgb/ made by SceneWriter
                    cpu["rectify"] += c1 - c0
                    cpu["encode"] += tt() - c1
                except BaseException as e:  # noqa: BLE001 - reported by the consumer
                    self.error = e
        finally:
            with self._lock:
                for k, v in cpu.items():
                    self.cpu_s[k] += v


def _quality(est, smoothed: bool) -> dict:
    rms = float(est.reproj_rms_px)
    return {"tags": [int(t) for t in est.tags_used],
            "reproj_rms_px": rms if np.isfinite(rms) else None,
            "ambiguous": bool(est.ambiguous),
            "smoothed": bool(smoothed),
            "gate": str(est.gate),
            "labelled": est.T_cam_object is not None,
            "time_s": float(est.time_s)}


class _JointStateMasks:
    """Whole-robot masks: a MaskRenderer of every URDF link, rendered with the vertices of each
    frame's joint configuration. The configuration is looked up by the frame's source-video index
    when the CSV has a ``frame`` column, else by its timestamp (``time_s``, interpolated).
    Forward kinematics (yourdfpy's scene graph) is not thread-safe: one lock around it."""

    def __init__(self, art, joint_states, renderer):
        self.art, self.js, self.renderer = art, joint_states, renderer
        self._lock = threading.Lock()

    def vertices(self, frame: int, time_s: float) -> np.ndarray:
        """(N, 3) [m, object frame] vertices of the robot at one frame."""
        if self.js.key == "frame":
            cfg = self.js(frame=frame)
            cfg.pop("time_s", None)   # a time column beside the frame column is not a joint
        else:
            cfg = self.js(time_s=time_s, frame=frame)
        with self._lock:
            return self.art.vertices(cfg)

    def render(self, T_cam_obj, vertices):
        return self.renderer.render(T_cam_obj, vertices=vertices)


def check_joint_states(rig, path: Path, js=None):
    """(ArticulatedModel of every link, JointStates) after checking the CSV against the rig's
    URDF: InputError for a missing/malformed CSV, no object model, or joint columns that are not
    URDF joints (naming the file and the columns). js: the CSV already loaded (JointStates)."""
    from ..robot.model import load_joint_states, rig_articulated_model

    path = Path(path)
    if js is None:
        js = load_joint_states(path)
    if getattr(rig, "object", None) is None:
        raise InputError("--joint-states needs a rig with an 'object' (URDF) section", file=path)
    art = rig_articulated_model(rig, links="all")
    unknown = [j for j in js.joints if j not in art.joint_names and not (js.key == "frame" and j == "time_s")]
    if unknown:
        raise InputError(f"unknown joint column(s) {', '.join(unknown)} (URDF joints: "
                         f"{', '.join(art.joint_names)})", file=path, line=1)
    return art, js


def _mask_tools(rig, out_camera, options: ProcessOptions, joint_states=None):
    """(renderer, message): a MaskRenderer (or _JointStateMasks) for the rig's object, or None
    and why not. joint_states: the loaded ``options.joint_states`` CSV (JointStates)."""
    if not options.masks:
        return None, None
    if getattr(rig, "object", None) is None:
        return None, None
    try:
        from ..robot.mask import MaskRenderer
        from ..robot.model import load_rig_model
    except ImportError as e:
        return None, f"masks skipped: {e}"
    K, size = out_camera.K, tuple(out_camera.resolution)
    if options.joint_states:
        art, js = check_joint_states(rig, Path(options.joint_states), joint_states)
        return _JointStateMasks(art, js, MaskRenderer(art.model(), K, size, method=options.mask_method)), None
    model = load_rig_model(rig)
    return MaskRenderer(model, K, size, method=options.mask_method), None


def _render_mask(renderer, T_cam_obj, size, vertices=None):
    """(mask (H, W) bool in the image, scene_gt_info dict) from the renderer's output.
    vertices: (N, 3) [m, object frame] of the frame's joint configuration (_JointStateMasks)."""
    from ..io.bop import mask_info

    canvas, (ox, oy) = renderer.render(T_cam_obj, vertices)  # full silhouette, truncated parts too
    full = _as_bool(canvas)
    w, h = size
    m = full[oy:oy + h, ox:ox + w]
    return m, mask_info(full, size, (ox, oy), mask_visib=m)


def _as_bool(a) -> np.ndarray:
    """a > 0, without a copy when a is already bool."""
    a = np.asarray(a)
    return a if a.dtype == bool else a > 0


def process_video(video: Path, scene_dir: Path, camera, rig, options: ProcessOptions, *,
                  camera_file: Path | None = None, rig_file: Path | None = None,
                  video_sha256: str | None = None, scene: str = "",
                  on_frames: Callable[[int], None] | None = None,
                  on_start: Callable[[int], None] | None = None,
                  writer_threads: int = 2) -> VideoResult:
    """Label one video into ``scene_dir`` (written in place: the caller gives a temporary folder).

    camera: ``Camera`` (scaled to the video's resolution here when needed); rig: ``Rig``.
    on_start(n_expected_frames) and on_frames(n_new) report progress. writer_threads: threads
    that rectify and encode the output frames.
    The result's ``timing`` holds wall seconds of set-up / frame loop / labels after the loop
    and the thread CPU time per stage [ms per frame] (decoding: the rest of the process's), and
    ``cpu_s``: the process CPU seconds (all threads) of set-up / frame loop / after the loop.
    Returns the VideoResult (damage recorded, not raised). Raises MocapGtError on bad input.
    """
    from ..io.bop import SceneWriter
    from ..core.camera import output_camera
    from ..tags.detect import TagDetector
    from .fusion import PoseTracker, resolve_backward

    t0, p0 = time.perf_counter(), time.process_time()
    video = Path(video)
    reader = VideoReader(video)
    from concurrent.futures import ThreadPoolExecutor

    pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="mocap-gt-masks")
    dec = None
    try:
        info = reader.info
        cam = camera_for_video(camera, (info.width, info.height), video)
        out_cam = output_camera(cam, options.size)
        writer = SceneWriter(Path(scene_dir), out_cam.K, image_ext=options.image_format)
        # decoding starts now, the mask renderer (0.5 s: mesh loading) is built in the
        # background (it is needed after the frame loop), the rest while the first frames decode
        dec = _Decoder(reader, options.stride)
        dec.start()
        js = None   # the joint-states CSV, read once: for the masks and the per-frame check
        if options.joint_states and options.masks:
            from ..robot.model import load_joint_states

            js = load_joint_states(Path(options.joint_states))
        masks_future = pool.submit(_mask_tools, rig, out_cam, options, js)
        # the rectification tables (~70 ms) are built beside the detector set-up; the writer
        # threads wait for them at their first frame
        rect_future = pool.submit(FrameRectifier, cam, out_cam)
        # GoPro metadata + the checks that the calibration applies (InputError before the loop)
        gopro_future = pool.submit(inspect_footage, video, camera_file,
                                   allow_stabilised=options.allow_stabilised)
        detector = TagDetector(cam, rig, max_hamming=options.max_hamming)
        tracker = PoseTracker(cam, rig, method=options.fusion)
        gopro, gopro_warnings = gopro_future.result()
        # time-indexed joint states: checked per frame in the loop (fail early); frame-indexed
        # ones were checked against every frame before any work
        js_time = js if js is not None and js.key == "time_s" else None
    except BaseException:
        _stop_decoder(dec)
        pool.shutdown(wait=True, cancel_futures=True)
        reader.close()
        raise
    t_setup, p_setup = time.perf_counter(), time.process_time()
    if on_start:
        on_start(-(-info.n_frames // options.stride) if info.n_frames else 0)

    wr = _Writers(writer, rect_future, n=writer_threads)
    wr.start()
    estimates = []
    tt = time.thread_time
    cpu = {"detect": 0.0, "track": 0.0}
    wait = {"decoder": 0.0, "writers": 0.0}   # wall seconds the detection thread waited
    pc = time.perf_counter
    ok = False
    try:
        while True:
            w0 = pc()
            item = dec.q.get()
            w1 = pc()
            if item is _END:
                break
            idx, t, frame = item
            if js_time is not None:
                js_time(time_s=t, frame=idx)   # InputError: no joint states at this time
            wr.put((idx, frame))
            wait["decoder"] += w1 - w0
            wait["writers"] += pc() - w1
            c0 = tt()
            dets = detector.detect(luma(frame))
            del frame, item
            c1 = tt()
            estimates.append(tracker.update(idx, t, dets))
            cpu["detect"] += c1 - c0
            cpu["track"] += tt() - c1
            if on_frames:
                on_frames(1)
            if wr.error is not None:
                break
            if masks_future.done() and masks_future.exception() is not None:
                break  # e.g. a bad object model: raised below, before more work
        ok = True
    finally:
        _stop_decoder(dec)
        wr.close()
        reader.close()
        if not ok:
            pool.shutdown(wait=True, cancel_futures=True)
    with pool:  # shut down on every way out
        renderer, mask_msg = masks_future.result()
        if dec.error is not None:
            raise dec.error
        if rect_future.exception() is not None:
            raise rect_future.exception()
        if wr.error is not None:
            raise ProcessingError(f"cannot write output frame ({wr.error})", file=scene_dir)
        warnings: list[str] = ([mask_msg] if mask_msg else []) + gopro_warnings
        cpu.update(wr.cpu_s)
        t_loop, p_loop = time.perf_counter(), time.process_time()

        estimates = resolve_backward(estimates)
        if options.smooth == "rts":
            from .smooth import smooth_track

            estimates = smooth_track(estimates)

        size = tuple(out_cam.resolution)
        n_tags, rms = [], []
        # masks rendered in 2 threads (cv2.fillPoly releases the GIL), labels added in order
        # each thread also adds its frame's labels and writes its mask PNGs (cv2.imwrite releases
        # the GIL): SceneWriter.add only sets its dicts' entries of that frame (one key per
        # frame), and the label files are written sorted by frame on finish
        def one_frame(est):
            T = est.T_cam_object
            mask = inf = None
            if renderer is not None and T is not None:
                V = renderer.vertices(est.frame, est.time_s) if isinstance(renderer, _JointStateMasks) else None
                mask, inf = _render_mask(renderer, T, size, V)
            smoothed = bool(getattr(est, "smoothed", False))
            writer.add(est.frame, None, T, _quality(est, smoothed), mask=mask, info=inf)

        done = pool.map(one_frame, estimates)
        for est, _ in zip(estimates, done):   # in order; re-raises a thread's error
            if est.T_cam_object is not None:
                n_tags.append(len(est.tags_used))
                if np.isfinite(est.reproj_rms_px):
                    rms.append(float(est.reproj_rms_px))
    labelled = sum(e.T_cam_object is not None for e in estimates)
    if reader.damage:
        warnings.append(f"damaged video: {reader.damage}")
    if estimates and not labelled:
        warnings.append("no frame labelled")
    source = {
        "path": str(video.resolve()), "name": video.name, "size": video.stat().st_size,
        "sha256": video_sha256 or sha256_file(video), "fps": info.fps,
        "resolution": [info.width, info.height], "codec": info.codec,
        "frames_decoded": len(estimates), "damage": reader.damage,
        "timestamps": {str(e.frame): float(e.time_s) for e in estimates},
        "camera_file": str(camera_file) if camera_file else None,
        "camera_file_sha256": sha256_file(camera_file) if camera_file else None,
        "rig_file": str(rig_file) if rig_file else None,
        "rig_file_sha256": sha256_file(rig_file) if rig_file else None,
        "camera": {"model": cam.model, "intrinsics": list(cam.intrinsics),
                   "distortion": list(cam.distortion), "resolution": list(cam.resolution)},
        "output_camera": {"K": [float(v) for v in np.asarray(out_cam.K).reshape(-1)],
                          "resolution": list(size)},
        "options": options.to_dict(), "mocap_gt_version": __version__,
        "gopro": gopro.to_json([e.frame for e in estimates]) if gopro is not None else None,
    }
    if options.joint_states:
        js_path = Path(options.joint_states)
        source["joint_states"] = {"file": str(js_path.resolve()), "sha256": sha256_file(js_path),
                                  "indexed_by": renderer.js.key if isinstance(renderer, _JointStateMasks)
                                  else None, "links": "all"}
    writer.finish(source)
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


# ----------------------------------------------------------------------------- batches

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
        rig = load_rig_file(Path(task.rig_file))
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
        from ..io.bop import load_json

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
        from ..io.bop import save_json

        save_json(self.path, self.data)


class _Progress:
    """Per-video and overall tqdm bars (stderr; frames/s and ETA)."""

    def __init__(self, enabled: bool, total: int):
        from tqdm import tqdm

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
    rig = load_rig_file(rig_file)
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

    # every video's resolution against the calibration, before any work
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
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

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
    try:
        from ..robot.model import load_rig_model, write_bop_models
    except ImportError as e:
        if log:
            log(f"BOP models not written: {e}")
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
