"""Train/validation split: sequential 70/30 per scene, seeded random counts, target lists, blurred validation."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from mocap_gt.io import bop
from mocap_gt.tools import split
from helpers import make_two_object_scene, write_rig
from mocap_gt.cli import main
from mocap_gt.core.geometry import make_T

K = np.array([[500.0, 0, 320], [0, 500, 180], [0, 0, 1]])


def make_dataset(root, n_frames=(10, 20), unlabelled=(0, 5)):
    """Scenes 1 and 2 in DATASET/train, frames 0..n-1, the `unlabelled` ones without label."""
    for sid, n in enumerate(n_frames, start=1):
        w = bop.SceneWriter(root / "train" / f"{sid:06d}", K)
        for i in range(n):
            w.add(i, None, None if i in unlabelled else make_T(np.eye(3), [0, 0, 1.0 + i]), {})
        w.finish({})
    return root


def test_sequential(tmp_path):
    ds = make_dataset(tmp_path / "ds")
    s = split.sequential_split(split.labelled_frames(ds), 0.7)
    by = {}
    for part, targets in (("train", s.train), ("val", s.val)):
        for t in targets:
            by.setdefault((t.scene_id, part), []).append(t.im_id)
    # scene 1: 8 labelled -> round(5.6) = 6 train; scene 2: 18 labelled -> round(12.6) = 13 train
    assert by[(1, "train")] == [1, 2, 3, 4, 6, 7] and by[(1, "val")] == [8, 9]
    assert len(by[(2, "train")]) == 13 and len(by[(2, "val")]) == 5
    assert max(by[(2, "train")]) < min(by[(2, "val")])
    assert not {0, 5} & set(by[(1, "train")] + by[(1, "val")])


def test_random_counts_seeded(tmp_path):
    ds = make_dataset(tmp_path / "ds")
    f = split.labelled_frames(ds)
    a = split.random_split(f, seed=1, train_count=20, val_count=6)
    b = split.random_split(f, seed=1, train_count=20, val_count=6)
    c = split.random_split(f, seed=2, train_count=20, val_count=6)
    assert len(a.train) == 20 and len(a.val) == 6 and a == b and a != c
    assert not set(a.train) & set(a.val)
    rest = split.random_split(f, seed=1, val_count=6)
    assert len(rest.train) == 20
    with pytest.raises(Exception, match="only 26 labelled"):
        split.random_split(f, seed=1, train_count=2400, val_count=600)


@pytest.mark.e2e
def test_cli_writes_target_lists(tmp_path, capsys):
    ds = make_dataset(tmp_path / "ds")
    assert main(["split", str(ds)]) == 0
    tr = json.loads((ds / "train_targets.json").read_text())
    va = json.loads((ds / "val_targets.json").read_text())
    assert len(tr) == 19 and len(va) == 7
    assert va[0] == {"scene_id": 1, "im_id": 8, "obj_id": 1, "inst_count": 1, "split": "train"}
    assert (ds / "val.txt").read_text().splitlines()[0] == "train/000001/000008"
    assert len((ds / "train.txt").read_text().splitlines()) == 19
    out = tmp_path / "lists"
    assert main(["split", str(ds), "--protocol", "random", "--train-count", "20", "--val-count", "6",
                 "--seed", "3", "--out", str(out)]) == 0
    assert len(json.loads((out / "val_targets.json").read_text())) == 6


@pytest.mark.e2e
def test_cli_bad_inputs(tmp_path, capsys):
    ds = make_dataset(tmp_path / "ds")
    assert main(["split", str(ds), "--train-count", "5"]) == 2
    assert "--protocol random" in capsys.readouterr().err
    assert main(["split", str(ds), "--protocol", "random", "--train-count", "2400", "--val-count", "600"]) == 2
    assert "only 26 labelled" in capsys.readouterr().err
    assert main(["split", str(ds), "--train-fraction", "1.5"]) == 2
    assert main(["split", str(tmp_path / "empty")]) == 2
    assert main(["split", str(ds), "--blur-validation"]) == 2
    assert "--rig" in capsys.readouterr().err
    assert not (ds / "train_targets.json").exists()


@pytest.mark.e2e
def test_cli_blur_validation(tmp_path, capsys):
    from helpers import detect, make_scene, write_rig

    rig = write_rig(tmp_path / "rig.yaml")
    sd, _ = make_scene(tmp_path / "ds", rig, unlabelled=())
    rc = main(["split", str(tmp_path / "ds"), "--train-fraction", "0.4", "--blur-validation",
               "--rig", str(tmp_path / "rig.yaml"), "--blur-out", str(tmp_path / "vb")])
    assert rc == 0
    osd = tmp_path / "vb" / "test" / "000001"
    assert sorted(bop.read_scene(osd).K) == [2, 3, 4]          # only validation frames
    for i in (2, 3):
        assert detect(cv2.imread(str(osd / "rgb" / f"{i:06d}.png"))) == []
    assert len(detect(cv2.imread(str(sd / "rgb" / "000002.png")))) >= 2   # input untouched
    rep = json.loads((tmp_path / "vb" / "blur_report.json").read_text())
    assert rep["scenes"][0]["blurred"] == [2, 3] and rep["scenes"][0]["out_of_view"] == [4]


@pytest.mark.e2e
def test_cli_bad_margin_writes_no_target_lists(tmp_path, capsys):
    ds = make_dataset(tmp_path / "ds")
    rig = tmp_path / "rig.yaml"
    rig.write_text("cube: {edge: 0.15, tag_size: 0.13, faces: {+x: 0}}\n")
    assert main(["split", str(ds), "--blur-validation", "--rig", str(rig), "--margin=-3",
                 "--out", str(tmp_path / "lists")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--margin" in err[0]
    assert not (tmp_path / "lists").exists() and not (tmp_path / "ds_val_blurred").exists()


@pytest.mark.e2e
def test_two_objects_one_target_per_object_and_frame(tmp_path, capsys):
    """Frame 0 labels only obj 2: still a target; frames 1-3 get one entry per object, both in
    the same part. --blur-validation (one rig) is refused before any list is written."""
    rig = write_rig(tmp_path / "rig.yaml")
    make_two_object_scene(tmp_path / "ds", rig)
    ds = tmp_path / "ds"
    assert main(["split", str(ds), "--blur-validation", "--rig", str(tmp_path / "rig.yaml")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "several objects" in err
    assert not (ds / "train_targets.json").exists()
    assert main(["split", str(ds), "--train-fraction", "0.5"]) == 0
    tr = json.loads((ds / "train_targets.json").read_text())
    va = json.loads((ds / "val_targets.json").read_text())
    assert [(t["im_id"], t["obj_id"]) for t in tr] == [(0, 2), (1, 1), (1, 2)]
    assert [(t["im_id"], t["obj_id"]) for t in va] == [(2, 1), (2, 2), (3, 1), (3, 2)]
    assert (ds / "val.txt").read_text().splitlines() == ["test/000001/000002", "test/000001/000003"]
