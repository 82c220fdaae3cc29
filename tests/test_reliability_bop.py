"""Issue 18, BOP fidelity: camera.json, px_count_valid, target lists of a blurred copy."""
from __future__ import annotations

import shutil

import cv2
import numpy as np

from mocap_gt.cli import main
from mocap_gt.io.bop import load_json, mask_info


def test_camera_json_as_bop_toolkit_reads_it(processed_small):
    cam = load_json(processed_small / "camera.json", keys_to_int=False)
    # bop_toolkit_lib.inout.load_cam_params: these keys, K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
    assert set(cam) == {"cx", "cy", "depth_scale", "fx", "fy", "height", "width"}
    assert (cam["width"], cam["height"]) == (160, 90)
    K = np.array([[cam["fx"], 0.0, cam["cx"]], [0.0, cam["fy"], cam["cy"]], [0.0, 0.0, 1.0]])
    sc = load_json(processed_small / "train" / "000001" / "scene_camera.json")
    for v in sc.values():
        np.testing.assert_array_equal(np.asarray(v["cam_K"]).reshape(3, 3), K)


def test_px_count_valid_counts_in_image_pixels_only():
    full = np.zeros((60, 60), bool)
    full[10:40, 5:25] = True                   # canvas pixel (0, 0) = image pixel (-10, -10)
    info = mask_info(full, (30, 40), offset=(10, 10))
    crop = full[10:50, 10:40]
    assert info["px_count_all"] == 600
    assert info["px_count_valid"] == int(crop.sum()) == 450 < info["px_count_all"]
    assert info["px_count_visib"] == 450


def test_px_count_valid_equals_mask_pixels(processed_small):
    scene = processed_small / "train" / "000001"
    info = load_json(scene / "scene_gt_info.json")
    n = 0
    for im_id, entries in info.items():
        if not entries:
            continue
        m = cv2.imread(str(scene / "mask" / f"{im_id:06d}_000000.png"), cv2.IMREAD_GRAYSCALE)
        assert entries[0]["px_count_valid"] == int((m > 0).sum()) <= entries[0]["px_count_all"]
        n += 1
    assert n > 0


def test_blurred_validation_copy_lists_only_its_frames(processed_small, synth_rig_small, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(processed_small, ds)
    assert main(["split", str(ds), "--train-fraction", "0.5", "--blur-validation",
                 "--rig", str(synth_rig_small / "rig.yaml")]) == 0
    out = tmp_path / "ds_val_blurred"
    have = {(d.parent.name, int(d.name), int(i)) for d in out.glob("*/*") if (d / "scene_camera.json").exists()
            for i in load_json(d / "scene_camera.json")}
    train = load_json(out / "train_targets.json", keys_to_int=False)
    val = load_json(out / "val_targets.json", keys_to_int=False)
    src_val = load_json(ds / "val_targets.json", keys_to_int=False)
    assert val == src_val and len(val) > 0
    for t in train + val:
        assert (t["split"], t["scene_id"], t["im_id"]) in have
    assert not train   # the training frames are not in the blurred validation copy
    assert len((out / "val.txt").read_text().splitlines()) == len(val)
    assert not (out / "manifest.json").exists()
