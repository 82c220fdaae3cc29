"""Thread plumbing of the per-video pipeline: a decoder thread feeding a bounded queue, and
writer threads that rectify and encode output frames (cv2, PyAV/FFmpeg and the PNG encoder
release the GIL, so on 2 cores decoding, detection and encoding overlap)."""
from __future__ import annotations

import queue
import threading
import time

from ..io.video import VideoReader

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
    against 9.2 ms and 293 kB for cv2.imwrite at zlib level 1, see ``benchmarks/bench_png.py``),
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
