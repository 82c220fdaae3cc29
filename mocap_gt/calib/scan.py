"""Reading a calibration recording (video file, image folder, Kalibr cam0 folder) and detecting
the target in the frames examined: key-frame seeking for long videos, a stride otherwise.
"""
from __future__ import annotations

import dataclasses
import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import av
from tqdm import tqdm

from ..core.errors import InputError, VideoError
from ..io.video import IMAGE_EXTS, VideoReader, is_video, list_images, luma, read_image
from .target_detect import TargetDetector
from .target_detect import _as_gray_u8 as obs_gray
from .views import edge_width


@dataclass(frozen=True)
class RecordingScan:
    """Detections of a whole recording. observations: one TargetObservation per examined
    frame; damage: messages about unreadable parts (None when clean)."""

    source: str
    kind: str                 # "video" | "images"
    resolution: tuple         # (w, h) [px]
    n_frames_total: int       # frames in the recording (0 if unknown)
    every: int                # stride used
    observations: tuple
    damage: str | None
    seconds: float


def _image_folder(path: Path) -> list[Path]:
    """Images of a folder; a Kalibr bagcreater layout (DIR/cam0/<ns>.png) is accepted too."""
    if not any(p.suffix.lower() in IMAGE_EXTS for p in path.iterdir()) and (path / "cam0").is_dir():
        path = path / "cam0"
    return list_images(path)


def _image_time(p: Path, index: int, fps: float = 30.0) -> float:
    """Kalibr-style nanosecond file names give the time [s]; otherwise index / fps."""
    stem = p.stem
    return int(stem) * 1e-9 if stem.isdigit() and len(stem) >= 10 else index / fps


def _count_keyframes(path, n_frames: int, probe_packets: int = 600) -> int:
    """Estimated key frames of the first video stream: key-frame packets among the first
    ``probe_packets`` packets (demuxing only, no decoding), scaled to ``n_frames``."""
    try:
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            n = k = 0
            for p in c.demux(s):
                if not p.size:
                    continue
                n += 1
                k += bool(p.is_keyframe)
                if n >= probe_packets:
                    break
    except (av.error.FFmpegError, IndexError):
        return 0
    if n == 0:
        return 0
    return k if n < probe_packets or not n_frames else int(k * n_frames / n)


#: Pixels the default video scan examines: 600 frames of 1920x1080 (a 4K recording gets 150
#: frames, the floor). A number of frames fixed by the recording, not by the clock, so the same
#: recording always gives the same calibration (docs/decisions/calib_trust.md).
AUTO_PIXELS = 600 * 1920 * 1080
MIN_AUTO_FRAMES = 150   # the default scan examines at least this many frames (when there are)


def auto_frame_count(resolution, max_auto_frames: int = 600, pixels: float = AUTO_PIXELS,
                     min_frames: int = MIN_AUTO_FRAMES) -> int:
    """Frames the default video scan examines at ``resolution`` (w, h) [px]: ``pixels`` /
    (w h), at least ``min_frames`` and at most ``max_auto_frames`` (detection time grows with
    the pixel count, so a 4K recording examines a quarter of a 1080p one's frames)."""
    w, h = resolution
    n = int(pixels // max(int(w) * int(h), 1))
    return max(1, min(int(max_auto_frames), max(int(min_frames), n)))


def coarse_to_fine(n: int) -> list[int]:
    """0..n-1 in bit-reversed (van der Corput) order: every prefix is spread evenly over the
    range, so a scan stopped by its time budget still covers the whole recording."""
    bits = max(1, (n - 1).bit_length())
    rev = [int(format(i, f"0{bits}b")[::-1], 2) for i in range(1 << bits)]
    return [r for r in rev if r < n]


def _keyframes_by_seek(path, n_target: int, fps: float, stop=None):
    """Yield (frame index, time [s], grey (H, W) uint8) of up to ``n_target`` key frames spread
    evenly over the video, by seeking to each (backward to the key frame at or before the
    target time) and decoding that one packet, in :func:`coarse_to_fine` order until ``stop()``
    says so. Duplicates (two targets, one key frame) are skipped. Frame indices are
    round(t * fps) from the stream start."""
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        s.thread_type = "SLICE"  # frame threads would delay the single frame we decode
        tb = float(s.time_base) if s.time_base else 1.0 / fps
        start = s.start_time or 0
        dur = float(s.duration * tb) if s.duration else (c.duration or 0) / 1e6
        if dur <= 0:
            return
        seen = set()
        for j in coarse_to_fine(n_target):
            if stop is not None and stop():
                return
            t = j * dur / n_target + 0.5 / fps
            c.seek(start + int(t / tb), stream=s, backward=True, any_frame=False)
            got = None
            for packet in c.demux(s):
                for fr in packet.decode():
                    got = fr
                    break
                if got is not None or not packet.size:
                    break
            if got is None or got.pts is None or got.pts in seen:
                continue
            seen.add(got.pts)
            tt = float((got.pts - start) * tb)
            yield int(round(tt * fps)), tt, luma(got).copy()


def _keyframes(path, kstep: int, fps: float, damage: list):
    """Yield (frame index, time [s], grey (H, W) uint8) of every ``kstep``-th key frame,
    decoding only those packets (key frames decode on their own). Frame indices are
    round(t * fps) from the stream start. A decode error ends the sequence (-> ``damage``)."""
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        tb = float(s.time_base) if s.time_base else 1.0 / fps
        t0 = None
        k = -1
        try:
            for packet in c.demux(s):
                if packet.size and not packet.is_keyframe:
                    continue
                if packet.size:
                    k += 1
                    if k % kstep:
                        continue
                for fr in packet.decode():
                    if fr.pts is None:
                        continue
                    if t0 is None:
                        t0 = (s.start_time or 0) * tb
                    t = fr.pts * tb - t0
                    yield int(round(t * fps)), t, luma(fr).copy()
        except av.error.FFmpegError as e:
            damage.append(f"decode error after key frame {k}: {e}")


class _Budget:
    """Optional time budget of a scan (off by default: the result would depend on how busy the
    machine is): ``over()`` once the detections are expected to overrun it;
    ``keep(i)`` thins a sequential decode (frame i examined when on the stride, doubled each
    time the frames still to come at the current stride would overrun)."""

    def __init__(self, seconds: float | None, step: int, n_total: int, min_frames: int = 150):
        self.clock = time.perf_counter
        self.t0 = self.clock()
        self.seconds = seconds
        self.step = step
        self.n_total = n_total
        self.min_frames = min_frames   # the budget never thins the scan below this many
        self.done = 0

    def over(self) -> bool:
        return (self.seconds is not None and self.done >= self.min_frames
                and self.clock() - self.t0 > self.seconds)

    def keep(self, i: int) -> bool:
        if i % self.step:
            return False
        if self.seconds is not None and self.done >= 8 and self.n_total:
            el = self.clock() - self.t0
            left = (self.n_total - i) / self.step * el / self.done
            while (el + left > self.seconds and self.step < self.n_total
                   and self.n_total / (2 * self.step) >= self.min_frames):
                self.step *= 2
                left /= 2
            if i % self.step:
                return False
        return True


def _image_frames(src: Path, every, damage):
    files = _image_folder(src)
    step = 1 if every is None else max(1, int(every))

    def frames():
        for i in range(0, len(files), step):
            try:
                img = read_image(files[i])
            except VideoError:
                damage.append(f"{files[i].name}: unreadable image skipped")
                continue
            yield i, _image_time(files[i], i), img
    return "images", len(files), step, frames


def _video_frames(src: Path, every, max_auto_frames, min_keyframes, damage, budget_s):
    """(kind, n_total, stride, frames generator, budget) of a video (see scan_recording)."""
    reader = VideoReader(src)
    n_total = reader.info.n_frames
    fps = reader.info.fps or 30.0
    max_auto_frames = auto_frame_count((reader.info.width, reader.info.height), max_auto_frames)
    n_key = _count_keyframes(src, n_total) if every is None else 0
    if every is None and n_key >= min_keyframes:
        # fast path: decode key frames only (a GoPro writes one every 0.5 s); the others
        # would cost most of the decoding time and be near-duplicates anyway
        kstep = max(1, math.ceil(n_key / max_auto_frames))
        step = max(1, round((n_total or n_key) / n_key)) * kstep
        budget = _Budget(budget_s, step, n_total)

        def frames():
            last_t = None
            n_seek = min(n_key, max_auto_frames)
            seen = set()
            try:  # seeking reads only the key frames (not the ~1 GB of a GoPro file)
                for i, t, img in _keyframes_by_seek(src, n_seek, fps, budget.over):
                    seen.add(i)
                    last_t = t if last_t is None else max(last_t, t)
                    yield i, t, img
            except av.error.FFmpegError:
                pass
            if len(seen) < 0.8 * n_seek and not budget.over():  # seeking failed: demux all
                for i, t, img in _keyframes(src, kstep, fps, damage):
                    if i not in seen:
                        last_t = t if last_t is None else max(last_t, t)
                        yield i, t, img
            msg = reader.truncation(last_t, step + 1.5)
            if msg and not budget.over():
                damage.append(msg)
        return "video (key frames)", n_total, step, frames, budget
    if every is None:
        step = max(1, math.ceil(n_total / max_auto_frames)) if n_total else 1
    else:
        step = max(1, int(every))
    budget = _Budget(budget_s if every is None else None, step, n_total)

    def frames():
        for fr in reader.frames(gray=True, stride=1 if every is None else step):
            if every is not None or budget.keep(fr.index):
                yield fr.index, fr.time_s, fr.image
        if reader.damage:
            damage.append(reader.damage)
    return "video", n_total, step, frames, budget


def scan_recording(source, target, *, every: int | None = None, max_frames: int | None = None,
                   max_auto_frames: int = 600, workers: int = 2, progress: bool = True,
                   min_tags: int | None = None, same_size: bool = True,
                   min_keyframes: int = 60, time_budget_s: float | None = None) -> RecordingScan:
    """Decode ``source`` (video file, image folder or Kalibr ``cam0`` folder) with a stride and
    detect the target in each examined frame (``workers`` threads; OpenCV releases the GIL).

    every: stride; None = 1 for image folders and, for videos, automatic: at most
    :func:`auto_frame_count` frames (``max_auto_frames`` at 1080p and below, fewer for larger
    frames), spread evenly over the recording. When the video has at least ``min_keyframes``
    key frames only key frames are decoded (coarse to fine over the recording), else every
    frame is decoded and every n-th examined. The frames examined depend on the recording
    only, never on the clock, unless ``time_budget_s`` [s] is given (an opt-in for users who
    prefer a bounded time to a reproducible result): then the key-frame scan stops and the
    stride of a sequential decode doubles when the rest would overrun, never below 150 frames.
    max_frames: stop after examining this many frames.
    A damaged/truncated video keeps the frames before the damage (reported in ``damage``).
    """
    src = Path(source)
    if not src.exists():
        raise InputError("recording not found", file=src)
    t0 = time.perf_counter()
    damage = []
    budget = None
    if src.is_dir():
        kind, n_total, step, frames = _image_frames(src, every, damage)
    elif is_video(src) or src.is_file():
        kind, n_total, step, frames, budget = _video_frames(src, every, max_auto_frames,
                                                            min_keyframes, damage, time_budget_s)
    n_expect = (n_total + step - 1) // step if n_total else None
    if max_frames is not None and n_expect is not None:
        n_expect = min(n_expect, int(max_frames))
    obs, resolution = _detect_all(frames(), target, src, workers=workers, progress=progress,
                                  min_tags=min_tags, same_size=same_size, max_frames=max_frames,
                                  n_expect=n_expect, budget=budget)
    if resolution is None:
        raise VideoError("no frame could be read" + (f" ({'; '.join(damage)})" if damage else ""),
                         file=src)
    if budget is not None and budget.step > step:
        step = budget.step
    obs.sort(key=lambda o: o.frame)
    return RecordingScan(str(src), kind, tuple(resolution), int(n_total), step, tuple(obs),
                         "; ".join(damage) if damage else None, time.perf_counter() - t0)


def _detect_all(frames, target, src, *, workers, progress, min_tags, same_size, max_frames,
                n_expect, budget):
    """([TargetObservation] of the frames, resolution or None); every usable one with its
    edge width (views.edge_width)."""
    local = threading.local()

    def detect(item):
        i, t, img = item
        if not hasattr(local, "det"):
            local.det = TargetDetector(target, min_tags=min_tags)
        obs = local.det.detect(img, frame=i, time_s=t)
        if not obs.usable:
            return obs
        w, c = edge_width(img if img.ndim == 2 else obs_gray(img), obs)
        return dataclasses.replace(obs, edge_width_px=w, contrast=c)

    obs, resolution = [], None
    bar = tqdm(total=n_expect, unit="frame", desc="detecting target", disable=not progress,
               leave=False)

    def collect(f):
        obs.append(f.result())
        bar.update(1)
        if budget is not None:
            budget.done += 1

    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        pending = []
        for k, item in enumerate(frames):
            if max_frames is not None and k >= max_frames:
                break
            shape = (item[2].shape[1], item[2].shape[0])
            if resolution is None:
                resolution = shape
            elif shape != resolution and same_size:
                raise InputError(f"frame size {shape[0]}x{shape[1]} differs from the first frame's "
                                 f"{resolution[0]}x{resolution[1]}", file=src, frame=item[0])
            pending.append(pool.submit(detect, item))
            while len(pending) > 2 * workers:
                collect(pending.pop(0))
        for f in pending:
            collect(f)
    bar.close()
    return obs, resolution
