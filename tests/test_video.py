"""video.py: VideoWriter refuses output paths it cannot write with one VideoError naming the file."""
from __future__ import annotations

import numpy as np
import pytest

from mocap_gt.core.errors import VideoError
from mocap_gt.io.video import VideoReader, VideoWriter


def test_writer_round_trip(tmp_path):
    with VideoWriter(tmp_path / "v.mp4", 10.0, (64, 48)) as w:
        for i in range(3):
            w.write(np.full((48, 64, 3), 40 * i, np.uint8))
    assert VideoReader(tmp_path / "v.mp4").info.n_frames == 3


@pytest.mark.parametrize("name, msg", [("", "is a folder"), ("v.txt", "cannot create video")])
def test_writer_bad_path(tmp_path, name, msg):
    with pytest.raises(VideoError, match=msg) as e:
        VideoWriter(tmp_path / name if name else tmp_path, 10.0, (64, 48))
    assert e.value.file == str(tmp_path / name if name else tmp_path)


def _mkv(path, n=60):
    with VideoWriter(path, 30.0, (64, 48)) as w:
        for i in range(n):
            w.write(np.full((48, 64, 3), (4 * i) % 255, np.uint8))
    return path


def test_complete_mkv_is_not_damaged(tmp_path):
    r = VideoReader(_mkv(tmp_path / "v.mkv"))
    assert len(list(r.frames())) == 60
    assert r.damage is None


def test_truncated_mkv_is_reported_by_its_header_duration(tmp_path):
    """MKV states no frame count, only a duration: a cut-off file is found through it."""
    p = _mkv(tmp_path / "v.mkv")
    data = p.read_bytes()
    cut = tmp_path / "cut.mkv"
    cut.write_bytes(data[: len(data) // 2])
    r = VideoReader(cut)
    n = len(list(r.frames()))
    if r.info.n_frames or not r.duration_s():
        pytest.skip("this FFmpeg build reports a frame count or no duration for MKV")
    assert 0 < n < 60
    assert r.damage and "truncated" in r.damage
