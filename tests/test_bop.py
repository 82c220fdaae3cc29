"""bop.py readers: malformed per-frame files name the file and the im_id/key; written files are 0644."""
from __future__ import annotations

import json
import stat

import numpy as np
import pytest

from mocap_gt.io import bop
from mocap_gt.core.errors import InputError

K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])


def make_scene(root):
    w = bop.SceneWriter(root, K)
    for im in range(3):
        T = np.eye(4)
        T[2, 3] = 1.0 + im
        w.add(im, np.zeros((240, 320, 3), np.uint8), T if im != 1 else None, {})
    w.finish({})
    return root


def test_read_scene_round_trip(tmp_path):
    sc = bop.read_scene(make_scene(tmp_path / "s"))
    assert sc.im_ids == [0, 1, 2] and sorted(sc.poses) == [0, 2]
    assert np.allclose(sc.poses[2][:3, 3], [0, 0, 3.0]) and np.allclose(sc.K[0], K)


@pytest.mark.parametrize("name, edit, where", [
    ("scene_gt.json", lambda d: d["2"][0].pop("cam_t_m2c"), "key '2.cam_t_m2c'"),
    ("scene_gt.json", lambda d: d["2"][0].__setitem__("cam_R_m2c", "abc"), "key '2.cam_R_m2c'"),
    ("scene_gt.json", lambda d: d["2"][0].__setitem__("cam_t_m2c", [1, 2]), "key '2.cam_t_m2c'"),
    ("scene_gt.json", lambda d: d.__setitem__("2", {"a": 1}), "key '2'"),
    ("scene_camera.json", lambda d: d["0"].pop("cam_K"), "key '0.cam_K'"),
    ("scene_camera.json", lambda d: d["1"].__setitem__("cam_K", [1, None, 3]), "key '1.cam_K'"),
])
def test_malformed_entries_name_file_and_key(tmp_path, name, edit, where):
    sd = make_scene(tmp_path / "s")
    p = sd / name
    d = json.loads(p.read_text())
    edit(d)
    p.write_text(json.dumps(d))
    with pytest.raises(InputError) as e:
        bop.read_scene(sd)
    assert e.value.file == str(p) and where in str(e.value)


def test_load_json_binary_and_folder(tmp_path):
    p = tmp_path / "x.json"
    p.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(40))
    with pytest.raises(InputError, match="not a text"):
        bop.load_json(p)
    with pytest.raises(InputError, match="cannot read"):
        bop.load_json(tmp_path)


def test_save_json_mode_and_folder_target(tmp_path):
    p = tmp_path / "a.json"
    bop.save_json(p, {1: [2]})
    assert stat.S_IMODE(p.stat().st_mode) == 0o644 and bop.load_json(p) == {1: [2]}
    (tmp_path / "dir.json").mkdir()
    with pytest.raises(InputError, match="is a folder"):
        bop.save_json(tmp_path / "dir.json", {})
    assert [q.name for q in tmp_path.iterdir() if q.name.startswith(".")] == []
