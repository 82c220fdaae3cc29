"""core/rectify.py: FrameRectifier's plane-by-plane path for 10-bit and full-range 4:2:0 frames
gives the output of the established 8-bit limited-range path for the same pictures."""
from __future__ import annotations

import av
import cv2
import numpy as np
import pytest

from mocap_gt.core.camera import output_camera, pinhole_camera
from mocap_gt.core.rectify import FrameRectifier

from test_video import _picture, _to_limited, encode_planes


def _decoded(path):
    with av.open(str(path)) as c:
        return next(iter(c.decode(video=0)))


@pytest.mark.parametrize("size", [(80, 52), (32, 20)])
def test_10bit_and_full_range_frames_rectify_like_8bit_limited(tmp_path, size):
    full = _picture(96, 64, seed=3)
    lim = _to_limited(full)
    frames = {
        "8 limited": encode_planes(tmp_path / "l8.mkv", lim, "yuv420p", 1, n=1),
        "8 full": encode_planes(tmp_path / "f8.mkv", full, "yuvj420p", 2, n=1),
        "10 limited": encode_planes(tmp_path / "l10.mkv", [a.astype(np.uint16) * 4 for a in lim],
                                    "yuv420p10le", 1, n=1),
        "10 full": encode_planes(tmp_path / "f10.mkv",
                                 [np.rint(full[0] * (1023 / 255)).astype(np.uint16),
                                  *(a.astype(np.uint16) * 4 for a in full[1:])], "yuv420p10le", 2, n=1),
    }
    cam = pinhole_camera(80.0, 80.0, 47.5, 31.5, (96, 64))
    rect = FrameRectifier(cam, output_camera(cam, size))
    assert rect.halve == (size == (32, 20))
    out = {k: rect(_decoded(p)) for k, p in frames.items()}
    ref = out["8 limited"].astype(int)
    assert ref.std() > 20
    for k, img in out.items():
        d = np.abs(img.astype(int) - ref)
        assert img.shape == (size[1], size[0], 3) and d.mean() < 0.6 and d.max() <= 4, (k, d.mean(), d.max())
    # an independent reference: FFmpeg's own (range-aware) BGR conversion of the 10-bit full frame
    fr = _decoded(frames["10 full"])
    sws = rect.rect.rectify(fr.to_ndarray(format="bgr24")).astype(int)
    g = cv2.cvtColor(out["10 full"], cv2.COLOR_BGR2GRAY).astype(int) - cv2.cvtColor(
        sws.astype(np.uint8), cv2.COLOR_BGR2GRAY)
    assert abs(g.mean()) < 2.5
