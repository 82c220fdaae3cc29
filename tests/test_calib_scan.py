"""calib.scan: which frames the default scan examines depends on the recording, not the clock."""
from __future__ import annotations

import itertools
import time

import av
import numpy as np
import pytest

from mocap_gt.calib.scan import AUTO_PIXELS, auto_frame_count, scan_recording
from mocap_gt.io.kalibr import AprilGridTarget


def test_auto_frame_count_follows_the_pixel_count():
    assert auto_frame_count((1920, 1080)) == 600
    assert auto_frame_count((1280, 720)) == 600              # capped by max_auto_frames
    assert auto_frame_count((3840, 2160)) == 150             # a quarter of the 1080p pixels
    assert auto_frame_count((7680, 4320)) == 150             # never below the floor
    assert auto_frame_count((2704, 1520)) == AUTO_PIXELS // (2704 * 1520)
    assert auto_frame_count((3840, 2160), max_auto_frames=40) == 40   # the user's cap wins


def _video(path, n=640, keyint=250, size=(160, 96)):
    """A short H.264 video of flat grey frames (the scan examines frames with or without a
    target, so no rendering is needed)."""
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = size[0], size[1], "yuv420p"
        s.options = {"crf": "30", "x264-params": f"keyint={keyint}:min-keyint={keyint}:scenecut=0"}
        for i in range(n):
            img = np.full((size[1], size[0], 3), 40 + i % 150, np.uint8)
            for p in s.encode(av.VideoFrame.from_ndarray(img, format="bgr24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return path


def _frames(video, **kw):
    tgt = AprilGridTarget(6, 6, 0.02, 0.3)
    return [o.frame for o in scan_recording(video, tgt, progress=False, workers=1, **kw).observations]


@pytest.mark.parametrize("keyint,min_keyframes", [(250, 60), (2, 10)])  # sequential / key frames
def test_frames_examined_do_not_depend_on_the_clock(tmp_path, monkeypatch, keyint, min_keyframes):
    video = _video(tmp_path / "v.mp4", keyint=keyint)
    kw = dict(max_auto_frames=320, min_keyframes=min_keyframes)
    calm = _frames(video, **kw)
    assert len(calm) == 320 and calm == sorted(set(calm))   # more than the old 150-frame floor
    assert calm[0] <= 2 and calm[-1] >= 630                  # spread over the whole recording
    # a machine so busy that every clock reading is 100 s after the last
    ticks = itertools.count()
    monkeypatch.setattr(time, "perf_counter", lambda: 100.0 * next(ticks))
    assert _frames(video, **kw) == calm
    assert next(ticks) > 1                                   # the scan did read that clock
