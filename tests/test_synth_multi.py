"""`mocap-gt synth robots`: bad input is one line, exit 2, nothing written (rendering and
labelling are tests/test_process_multi.py)."""
from __future__ import annotations

import pytest

from mocap_gt.cli import main


@pytest.mark.parametrize("args, msg", [
    (["--robots", "9"], "robots must be 1..4"),
    (["--id-offset", "3"], "share tag ids"),          # toybot cube ids 0-4: cubes 0-4 and 3-7
    (["--robots", "3", "--id-offset", "300"], "leaves the tag36h11 family"),
    (["--solo", "3"], "solo must name one of the 2 robots"),
])
def test_bad_input_is_a_one_line_error(tmp_path, capsys, args, msg):
    out = tmp_path / "rec"
    assert main(["synth", "robots", "--out", str(out), "--frames", "2", "--resolution", "320x180", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and msg in err, err
    assert not (out / "video.mp4").exists()
