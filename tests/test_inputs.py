"""process with several rigs: bad --rig combinations are one line, exit 2, nothing created."""
from __future__ import annotations

import shutil

import pytest

from mocap_gt.cli import main
from mocap_gt.marker.inputs import rig_paths
from mocap_gt.marker.rig import load_rig, save_rig
from mocap_gt.synth.multi import renumbered_rig


@pytest.fixture
def rigs(synth_rig_small, tmp_path):
    """(recording, rig a, rig b with other tag ids, rig c sharing tag ids with a)."""
    a = synth_rig_small / "rig.yaml"
    b, c = tmp_path / "b.yaml", tmp_path / "c.yaml"
    save_rig(renumbered_rig(load_rig(a), 20), b)
    shutil.copy(a, c)
    return synth_rig_small, a, b, c


def _process(rec, out, *rig_args):
    return main(["process", str(rec / "video.mp4"), "--camera", str(rec / "camchain.yaml"), "--out", str(out),
                 "--no-progress", *rig_args])


@pytest.mark.e2e
def test_bad_rig_combinations(rigs, tmp_path, capsys):
    rec, a, b, c = rigs
    (tmp_path / "empty").mkdir()
    rec_folder = tmp_path / "rec_folder"        # as `synth robots` writes it: rigs beside camchain.yaml
    rec_folder.mkdir()
    shutil.copy(a, rec_folder / "rig_1.yaml")
    shutil.copy(b, rec_folder / "rig_2.yaml")
    shutil.copy(rec / "camchain.yaml", rec_folder / "camchain.yaml")
    js = tmp_path / "js.csv"
    js.write_text("frame,LF_HFE\n0,0.0\n")
    cases = [
        (["--rig", str(a), "--rig", str(a)], "rig file given twice"),
        (["--rig", str(a), "--rig", str(tmp_path / ".." / tmp_path.name / "c.yaml")], "tag id 0 is also on the rig"),
        (["--rig", str(tmp_path / "empty")], "no rig files"),
        (["--rig", str(rec_folder)], "a Kalibr camchain (cam0), not a rig"),
        (["--rig", str(a), "--rig", str(b), "--joint-states", str(js)], "give one --rig with it"),
        (["--rig", str(a), "--rig", str(tmp_path / "missing.yaml")], "missing.yaml"),
    ]
    for n, (args, msg) in enumerate(cases):
        out = tmp_path / f"ds{n}"
        assert _process(rec, out, *args) == 2, args
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and msg in err, (args, err)
        assert "Traceback" not in err and not out.exists()


def test_rig_folder_sorted_by_name(tmp_path):
    for name in ("b.yaml", "a.yml", "notes.txt"):
        (tmp_path / name).write_text("x: 1\n")
    assert [p.name for p in rig_paths(tmp_path)] == ["a.yml", "b.yaml"]
