"""Export to Linemod (read back by an independent minimal reader), PVNet and COCO (RLE round trip)."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
import yaml
from scipy.spatial.transform import Rotation

from mocap_gt.io import bop
from mocap_gt.tools import export
from mocap_gt.cli import main
from mocap_gt.core.geometry import make_T, transform_points

W, H = 320, 240
K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
HALF = 0.05   # model: 100 mm box


def make_dataset(root, K2=K):
    """Scene 1 (png, frames 0-3, frame 2 unlabelled) and scene 2 (jpg, frames 0-2), with masks of a box."""
    mesh = trimesh.creation.box(extents=[100.0] * 3)
    (root / "models").mkdir(parents=True)
    mesh.export(root / "models" / "obj_000001.ply")
    bop.save_json(root / "models" / "models_info.json", {1: {"diameter": 100.0 * np.sqrt(3)}})
    rng = np.random.default_rng(5)
    corners = np.array([[x, y, z] for x in (-HALF, HALF) for y in (-HALF, HALF) for z in (-HALF, HALF)])
    poses = {}
    for sid, ext, n, Ks in ((1, "png", 4, K), (2, "jpg", 3, K2)):
        w = bop.SceneWriter(root / "train" / f"{sid:06d}", Ks, image_ext=ext)
        for im in range(n):
            T = make_T(Rotation.from_rotvec(rng.normal(size=3)).as_matrix(), [0.02 * im, -0.01, 0.6 + 0.1 * sid])
            p = transform_points(T, corners)
            uv = p[:, :2] / p[:, 2:] * Ks[0, 0] + Ks[:2, 2]
            m = np.zeros((H, W), np.uint8)
            cv2.fillConvexPoly(m, cv2.convexHull(np.round(uv).astype(np.int32)), 1)
            img = rng.integers(0, 60, (H, W, 3), dtype=np.uint8)
            img[m > 0] = (40, 180, 220)
            lab = not (sid == 1 and im == 2)
            w.add(im, img, T if lab else None, {}, mask=m > 0 if lab else None)
            if lab:
                poses[(sid, im)] = T
        w.finish({})
    return poses


def write_targets(root):
    bop.save_json(root / "train_targets.json", [{"scene_id": 1, "im_id": i, "obj_id": 1, "inst_count": 1, "split": "train"}
                                               for i in (0, 1, 3)])
    bop.save_json(root / "val_targets.json", [{"scene_id": 2, "im_id": i, "obj_id": 1, "inst_count": 1, "split": "train"}
                                             for i in (0, 1, 2)])


def read_linemod(base, object_id, train=True):
    """Minimal reader written from the format description (dataset-formats.md section 2), the way
    EfficientPose's generator reads: int() over data/ folders, stems from train.txt/test.txt, the
    mask path by replacing "rgb" with "mask" in the image path, gt/info keyed by int(stem)."""
    base = str(base)
    subdirs = sorted(int(d.name) for d in (Path(base) / "data").iterdir())
    assert object_id in subdirs
    folder = f"{base}/data/{object_id:02d}"
    stems = open(f"{folder}/{'train' if train else 'test'}.txt").read().split()
    gt = yaml.safe_load(open(f"{folder}/gt.yml"))
    info = yaml.safe_load(open(f"{folder}/info.yml"))
    models_info = yaml.safe_load(open(f"{base}/models/models_info.yml"))
    model = trimesh.load(f"{base}/models/obj_{object_id:02d}.ply", process=False)
    out = []
    for s in stems:
        img_path = f"{folder}/rgb/{s}.png"
        mask = cv2.imread(img_path.replace("rgb", "mask"))
        ys, xs = np.nonzero(mask[..., 0] == 255)
        ann = [a for a in gt[int(s)] if a["obj_id"] == object_id][0]
        out.append({"image": cv2.imread(img_path), "mask": mask,
                    "bbox": [xs.min(), ys.min(), xs.max(), ys.max()],
                    "R": np.reshape(ann["cam_R_m2c"], (3, 3)), "t_mm": np.array(ann["cam_t_m2c"]),
                    "K": np.reshape(info[int(s)]["cam_K"], (3, 3))})
    return out, models_info[object_id], np.asarray(model.vertices)


@pytest.mark.e2e
def test_linemod_independent_reader(tmp_path, capsys):
    poses = make_dataset(tmp_path / "ds")
    write_targets(tmp_path / "ds")
    out = tmp_path / "lm"
    assert main(["export", str(tmp_path / "ds"), "--format", "linemod", "--out", str(out)]) == 0
    assert "3 train + 3 test" in capsys.readouterr().out
    train, mi, verts = read_linemod(out, 1, train=True)
    test, _, _ = read_linemod(out, 1, train=False)
    assert len(train) == 3 and len(test) == 3
    assert mi["diameter"] == pytest.approx(100 * np.sqrt(3)) and mi["size_x"] == pytest.approx(100.0)
    assert np.ptp(verts, axis=0) == pytest.approx([100, 100, 100])          # mm
    for rec, key in zip(train + test, [(1, 0), (1, 1), (1, 3), (2, 0), (2, 1), (2, 2)]):
        T = poses[key]
        assert np.allclose(rec["R"], T[:3, :3]) and np.allclose(rec["t_mm"], T[:3, 3] * 1000)
        assert np.allclose(rec["K"], K)
        assert set(np.unique(rec["mask"])) == {0, 255}
        src_mask = cv2.imread(str(tmp_path / "ds" / "train" / f"{key[0]:06d}" / "mask_visib" / f"{key[1]:06d}_000000.png"), 0)
        assert np.array_equal(rec["mask"][..., 0] == 255, src_mask > 0)
        c = T[:2, 3] / T[2, 3] * K[0, 0] + K[:2, 2]                         # projected model centre
        x0, y0, x1, y1 = rec["bbox"]
        assert x0 <= c[0] <= x1 and y0 <= c[1] <= y1
        ext = "png" if key[0] == 1 else "jpg"
        src = cv2.imread(str(tmp_path / "ds" / "train" / f"{key[0]:06d}" / "rgb" / f"{key[1]:06d}.{ext}"))
        assert np.array_equal(rec["image"], src)
    m = json.loads((out / "export_map.json").read_text())["frames"]
    assert [(f["scene_id"], f["im_id"]) for f in m] == [(1, 0), (1, 1), (1, 3), (2, 0), (2, 1), (2, 2)]


@pytest.mark.e2e
def test_linemod_refuses_rgb_path(tmp_path, capsys):
    make_dataset(tmp_path / "ds")
    bad = tmp_path / "myrgbdata"
    assert main(["export", str(tmp_path / "ds"), "--format", "linemod", "--out", str(bad)]) == 2
    assert "'rgb'" in capsys.readouterr().err and not bad.exists()
    with pytest.warns(UserWarning, match="rgb"):
        assert main(["export", str(tmp_path / "ds"), "--format", "linemod", "--out", str(bad), "--allow-rgb-path"]) == 0
    assert (bad / "data" / "01" / "train.txt").read_text().split() == ["0000", "0001", "0002", "0003", "0004", "0005"]
    assert (bad / "data" / "01" / "test.txt").read_text() == ""


@pytest.mark.e2e
def test_pvnet(tmp_path):
    poses = make_dataset(tmp_path / "ds")
    out = tmp_path / "pv"
    assert main(["export", str(tmp_path / "ds"), "--format", "pvnet", "--out", str(out)]) == 0
    n = len(poses)
    assert sorted((out / "rgb").iterdir()) == sorted(out / "rgb" / f"{i}.jpg" for i in range(n))
    keys = sorted(poses)
    for i, key in enumerate(keys):
        P = np.load(out / "pose" / f"pose{i}.npy")
        assert P.shape == (3, 4) and np.allclose(P, poses[key][:3, :4])         # metres
        m = cv2.imread(str(out / "mask" / f"{i}.png"), cv2.IMREAD_UNCHANGED)
        assert m.ndim == 2 and set(np.unique(m)) == {0, 255}
        assert cv2.imread(str(out / "rgb" / f"{i}.jpg")).shape == (H, W, 3)
    assert np.allclose(np.loadtxt(out / "camera.txt"), K)
    assert float((out / "diameter.txt").read_text()) == pytest.approx(0.1 * np.sqrt(3))
    head = (out / "model.ply").read_bytes()[:40].decode()
    assert head.startswith("ply\nformat ascii")
    v = np.asarray(trimesh.load(out / "model.ply", process=False).vertices)
    assert np.ptp(v, axis=0) == pytest.approx([0.1, 0.1, 0.1])


@pytest.mark.e2e
def test_pvnet_refuses_mixed_K(tmp_path, capsys):
    K2 = K.copy()
    K2[0, 0] = 310
    make_dataset(tmp_path / "ds", K2=K2)
    assert main(["export", str(tmp_path / "ds"), "--format", "pvnet", "--out", str(tmp_path / "pv")]) == 2
    assert "camera.txt" in capsys.readouterr().err and not (tmp_path / "pv").exists()


@pytest.mark.parametrize("shape", [(5, 7), (1, 1), (13, 4)])
def test_rle_round_trip(shape):
    rng = np.random.default_rng(sum(shape))
    for m in (rng.random(shape) > 0.5, np.zeros(shape, bool), np.ones(shape, bool)):
        r = export.rle_encode(m)
        assert r["size"] == list(shape) and sum(r["counts"]) == m.size
        assert np.array_equal(export.rle_decode(r), m)
    # hand-made: column-major runs, counts start with the zeros
    m = np.array([[0, 1], [0, 1], [1, 0]], bool)     # F-order: 0 0 1 1 1 0
    assert export.rle_encode(m)["counts"] == [2, 3, 1]
    assert export.rle_encode(~m)["counts"] == [0, 2, 3, 1]


@pytest.mark.e2e
def test_coco(tmp_path):
    make_dataset(tmp_path / "ds")
    write_targets(tmp_path / "ds")
    out = tmp_path / "coco"
    assert main(["export", str(tmp_path / "ds"), "--format", "coco", "--out", str(out)]) == 0
    tr = json.loads((out / "train.json").read_text())
    va = json.loads((out / "val.json").read_text())
    assert len(tr["images"]) == 3 and len(va["annotations"]) == 3
    root = (out / tr["info"]["image_root"]).resolve()
    for a in tr["annotations"] + va["annotations"]:
        doc = tr if a in tr["annotations"] else va
        img = [i for i in doc["images"] if i["id"] == a["image_id"]][0]
        m = export.rle_decode(a["segmentation"])
        rgb = root / img["file_name"]
        src = cv2.imread(str(rgb.parent.parent / "mask_visib" / (rgb.stem + "_000000.png")), 0) > 0
        assert np.array_equal(m, src) and a["area"] == int(src.sum())
        ys, xs = np.nonzero(src)
        assert a["bbox"] == [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]
        assert a["category_id"] == 1 and a["iscrowd"] == 0


@pytest.mark.e2e
def test_bad_inputs(tmp_path, capsys):
    make_dataset(tmp_path / "ds")
    # no masks for a labelled frame -> error, nothing written
    (tmp_path / "ds" / "train" / "000002" / "mask_visib" / "000001_000000.png").unlink()
    (tmp_path / "ds" / "train" / "000002" / "mask" / "000001_000000.png").unlink()
    assert main(["export", str(tmp_path / "ds"), "--format", "linemod", "--out", str(tmp_path / "lm")]) == 2
    err = capsys.readouterr().err
    assert "no mask" in err and "frame 1" in err and err.count("\n") == 1
    assert "mocap-gt process" in err   # was `mocap-gt model masks`, a command that does not exist
    assert not (tmp_path / "lm").exists() and not list(tmp_path.glob(".lm*"))
    # existing output is kept
    (tmp_path / "pv").mkdir()
    (tmp_path / "pv" / "keep.txt").write_text("x")
    assert main(["export", str(tmp_path / "ds"), "--format", "coco", "--out", str(tmp_path / "pv")]) == 2
    assert "not empty" in capsys.readouterr().err and (tmp_path / "pv" / "keep.txt").exists()
    # missing model
    (tmp_path / "ds" / "models" / "obj_000001.ply").unlink()
    assert main(["export", str(tmp_path / "ds"), "--format", "pvnet", "--out", str(tmp_path / "x")]) == 2
    assert "model" in capsys.readouterr().err
    assert main(["export", str(tmp_path / "nope"), "--format", "coco", "--out", str(tmp_path / "y")]) == 2


@pytest.mark.e2e
def test_out_inside_or_over_the_dataset_is_refused(tmp_path, capsys):
    ds = tmp_path / "ds"
    make_dataset(ds)
    before = sorted(p.relative_to(ds) for p in ds.rglob("*"))
    for out in (ds, ds / "train", tmp_path):
        assert main(["export", str(ds), "--format", "coco", "--out", str(out), "--overwrite"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "outside the input dataset" in err[0]
    assert sorted(p.relative_to(ds) for p in ds.rglob("*")) == before


@pytest.mark.e2e
def test_targets_not_in_the_dataset_and_output_mode(tmp_path, capsys):
    import stat
    ds = tmp_path / "ds"
    make_dataset(ds)
    bop.save_json(tmp_path / "t.json", [{"scene_id": 1, "im_id": 99, "obj_id": 1}])
    assert main(["export", str(ds), "--format", "coco", "--out", str(tmp_path / "c"),
                 "--train-targets", str(tmp_path / "t.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "t.json" in err[0] and "scene 1 image 99" in err[0]
    assert not (tmp_path / "c").exists()
    assert main(["export", str(ds), "--format", "coco", "--out", str(tmp_path / "c")]) == 0
    assert stat.S_IMODE((tmp_path / "c").stat().st_mode) == 0o755


def make_two_object_dataset(root):
    """Scene 1, frames 0-3, two boxes: frame 0 labels only obj 2 (its entry k = 0), frames 1-3
    both (obj 1 at k = 0, obj 2 at k = 1). Returns {(obj_id, im_id): (T, mask)}."""
    (root / "models").mkdir(parents=True)
    for o in (1, 2):
        trimesh.creation.box(extents=[100.0] * 3).export(root / "models" / f"obj_{o:06d}.ply")
    bop.save_json(root / "models" / "models_info.json", {o: {"diameter": 100.0 * np.sqrt(3)} for o in (1, 2)})
    rng = np.random.default_rng(7)
    corners = np.array([[x, y, z] for x in (-HALF, HALF) for y in (-HALF, HALF) for z in (-HALF, HALF)])
    w = bop.SceneWriter(root / "train" / "000001", K)
    truth = {}
    for im in range(4):
        labels = []
        img = rng.integers(0, 60, (H, W, 3), dtype=np.uint8)
        for o, x in ((1, -0.12), (2, 0.12)):
            if o == 1 and im == 0:
                continue
            T = make_T(Rotation.from_rotvec(rng.normal(size=3)).as_matrix(), [x, 0.01 * im, 0.7])
            p = transform_points(T, corners)
            uv = p[:, :2] / p[:, 2:] * K[0, 0] + K[:2, 2]
            m = np.zeros((H, W), np.uint8)
            cv2.fillConvexPoly(m, cv2.convexHull(np.round(uv).astype(np.int32)), 1)
            img[m > 0] = (40, 180, 220) if o == 1 else (200, 60, 60)
            labels.append(bop.ObjectLabel(o, T, m > 0, m > 0, bop.mask_info(m > 0, (W, H))))
            truth[(o, im)] = (T, m > 0)
        w.write_image(im, img)
        w.add_objects(im, labels, {})
    w.finish({})
    return truth


@pytest.mark.e2e
def test_two_objects_linemod_pvnet_need_obj_id_and_export_its_masks(tmp_path, capsys):
    ds = tmp_path / "ds"
    truth = make_two_object_dataset(ds)
    for fmt in ("linemod", "pvnet"):
        assert main(["export", str(ds), "--format", fmt, "--out", str(tmp_path / fmt)]) == 2
        err = capsys.readouterr().err.strip()
        assert "objects 1, 2" in err and "--obj-id" in err and len(err.splitlines()) == 1
        assert not (tmp_path / fmt).exists()
    for obj in (1, 2):
        out = tmp_path / f"lm{obj}"
        assert main(["export", str(ds), "--format", "linemod", "--out", str(out), "--obj-id", str(obj)]) == 0
        frames, _, _ = read_linemod(str(out), obj)
        ims = [m["im_id"] for m in json.loads((out / "export_map.json").read_text())["frames"]]
        assert ims == ([1, 2, 3] if obj == 1 else [0, 1, 2, 3])
        for f, im in zip(frames, ims):
            T, m = truth[(obj, im)]
            assert np.array_equal(f["mask"][..., 0] > 0, m), (obj, im)   # this object's mask, not entry 0's
            assert np.allclose(f["t_mm"] / 1000.0, T[:3, 3], atol=1e-9)
        pv = tmp_path / f"pv{obj}"
        assert main(["export", str(ds), "--format", "pvnet", "--out", str(pv), "--obj-id", str(obj)]) == 0
        for n, im in enumerate(ims):
            m = cv2.imread(str(pv / "mask" / f"{n}.png"), cv2.IMREAD_GRAYSCALE) > 0
            assert np.array_equal(m, truth[(obj, im)][1])
            assert np.allclose(np.load(pv / "pose" / f"pose{n}.npy"), truth[(obj, im)][0][:3, :4])


@pytest.mark.e2e
def test_two_objects_coco_annotates_both(tmp_path):
    ds = tmp_path / "ds"
    truth = make_two_object_dataset(ds)
    assert main(["export", str(ds), "--format", "coco", "--out", str(tmp_path / "coco")]) == 0
    doc = json.loads((tmp_path / "coco" / "train.json").read_text())
    assert [c["id"] for c in doc["categories"]] == [1, 2]
    assert len(doc["images"]) == 4 and len(doc["annotations"]) == 7
    im_of = {i["id"]: i["im_id"] for i in doc["images"]}
    for a in doc["annotations"]:
        m = export.rle_decode(a["segmentation"])
        assert np.array_equal(m, truth[(a["category_id"], im_of[a["image_id"]])][1])


@pytest.mark.e2e
def test_two_objects_target_lists_select_objects(tmp_path, capsys):
    """BOP target entries name an object: a frame listed for obj 2 only exports obj 2 (was: every
    object of the frame); a target for an object the frame does not label is refused."""
    ds = tmp_path / "ds"
    make_two_object_dataset(ds)
    tr, te = ds / "tr.json", ds / "te.json"
    bop.save_json(tr, [{"scene_id": 1, "im_id": 1, "obj_id": 2, "split": "train"},
                       {"scene_id": 1, "im_id": 2, "obj_id": 1}, {"scene_id": 1, "im_id": 2, "obj_id": 2}])
    bop.save_json(te, [{"scene_id": 1, "im_id": 3, "obj_id": 1}])
    fr = export.collect_frames(ds, train_targets=tr, test_targets=te)
    assert [(f.im_id, f.obj_id, f.part) for f in fr] == [(1, 2, "train"), (2, 1, "train"), (2, 2, "train"),
                                                        (3, 1, "test")]
    bop.save_json(te, [{"scene_id": 1, "im_id": 0, "obj_id": 1}])   # frame 0 labels obj 2 only
    assert main(["export", str(ds), "--format", "coco", "--out", str(tmp_path / "c"), "--train-targets",
                 str(tr), "--test-targets", str(te)]) == 2
    err = capsys.readouterr().err.strip()
    assert "image 0 obj_id 1 is not a labelled frame" in err and len(err.splitlines()) == 1
