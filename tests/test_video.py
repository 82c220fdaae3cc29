"""video.py: VideoWriter refuses output paths it cannot write with one VideoError naming the file."""
from __future__ import annotations

import numpy as np
import pytest

from mocap_gt.errors import VideoError
from mocap_gt.video import VideoReader, VideoWriter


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
