"""Several robots in one video (`mocap-gt synth robots` -> `process --rig a --rig b` -> `eval`).

Robot 2 walks behind robot 1: its body is progressively hidden (mask_visib) and then its cube
(unlabelled). Each robot is also rendered alone on the same trajectory (``--solo K``), so the
two-robot labels are compared with the single-robot accuracy on the same frames. Masks are
checked against an independent renderer, trimesh's ray caster, at the labelled poses (the masks'
own correctness under occlusion; the poses' accuracy is the first test's).
"""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import trimesh

from mocap_gt.cli import main
from mocap_gt.core.geometry import pose_error
from mocap_gt.io.bop import load_json, read_scene
from mocap_gt.marker.rig import load_rig
from mocap_gt.robot.model import load_rig_model

pytestmark = [pytest.mark.e2e, pytest.mark.slow]
FRAMES = 36


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("robots")
    out = {}
    for name, extra in (("both", []), ("solo1", ["--solo", "1"]), ("solo2", ["--solo", "2"])):
        rec = root / name
        assert main(["synth", "robots", "--out", str(rec), "--frames", str(FRAMES), *extra]) == 0
        rigs = ["rig_1.yaml", "rig_2.yaml"] if name == "both" else [f"rig_{name[-1]}.yaml"]
        ds = root / f"{name}_ds"
        args = ["process", str(rec / "video.mp4"), "--camera", str(rec / "camchain.yaml"),
                "--out", str(ds), "--no-progress"]
        for r in rigs:
            args += ["--rig", str(rec / r)]
        assert main(args) == 0
        out[name] = (rec, ds)
    return out


def _errors(rec, ds, obj_id, label_obj_id):
    """{frame: (translation mm, rotation deg)} of one object's labels against the truth."""
    gt = json.loads((rec / "gt.json").read_text())
    sc = read_scene(ds / "train" / "000001")
    out = {}
    for f in gt["frames"]:
        for o in f["objects"]:
            labels = dict(sc.objects.get(f["index"], ()))
            if o["obj_id"] == obj_id and label_obj_id in labels:
                dt, dr = pose_error(labels[label_obj_id], np.array(o["T_cam_object"]).reshape(4, 4))
                out[f["index"]] = (1000.0 * dt, float(np.degrees(dr)))
    return out


def test_both_robots_labelled_with_single_robot_accuracy(runs):
    rec, ds = runs["both"]
    sc = read_scene(ds / "train" / "000001")
    assert sc.obj_ids == [1, 2]
    info = load_json(ds / "models" / "models_info.json", keys_to_int=False)
    assert set(info) == {"1", "2"}
    source = load_json(ds / "train" / "000001" / "scene_source.json", keys_to_int=False)
    assert [o["obj_id"] for o in source["objects"]] == [1, 2]
    for obj in (1, 2):
        both = _errors(rec, ds, obj, obj)
        solo = _errors(*runs[f"solo{obj}"], obj, 1)
        common = sorted(set(both) & set(solo))
        assert len(common) >= (FRAMES if obj == 1 else 15), (obj, len(both), len(solo))
        for q, slack in ((0, 0.1), (1, 0.01)):   # translation mm, rotation deg
            m_both = np.median([both[i][q] for i in common])
            m_solo = np.median([solo[i][q] for i in common])
            assert m_both <= 1.3 * m_solo + slack, (obj, q, m_both, m_solo)
    # robot 1 hides robot 2's cube at the end: unlabelled there, not mislabelled
    gt = json.loads((rec / "gt.json").read_text())
    hidden = [f["index"] for f in gt["frames"] if not f["objects"][1]["visible_tags"]]
    labelled2 = {i for i, objs in sc.objects.items() if 2 in dict(objs)}
    assert hidden and not labelled2.intersection(hidden)


def _truth_visible(cam, meshes, poses):
    """Per object the (H, W) bool visible mask: first hit of each pixel-centre ray."""
    W, H = cam.resolution
    ys, xs = np.mgrid[0:H, 0:W]
    uv = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    rays = np.concatenate([(uv - cam.K[:2, 2]) / np.diag(cam.K)[:2], np.ones((len(uv), 1))], 1)
    depth = np.full((len(meshes), H * W), np.inf)
    for k, (m, T) in enumerate(zip(meshes, poses)):
        tm = trimesh.Trimesh(m.vertices @ T[:3, :3].T + T[:3, 3], m.faces, process=False)
        hit, idx, _ = tm.ray.intersects_location(np.zeros_like(rays), rays, multiple_hits=False)
        depth[k, idx] = hit[:, 2]
    near = np.argmin(depth, axis=0)
    return [(np.isfinite(depth[k]) & (near == k)).reshape(H, W) for k in range(len(meshes))]


def test_masks_under_mutual_occlusion_match_a_ray_caster(runs):
    rec, ds = runs["both"]
    sc = read_scene(ds / "train" / "000001")
    gt = json.loads((rec / "gt.json").read_text())
    cam_K = sc.K[0]
    W, H = sc.source["output_camera"]["resolution"]

    class _Cam:
        K, resolution = cam_K, (W, H)

    meshes = [load_rig_model(load_rig(rec / f"rig_{k}.yaml")) for k in (1, 2)]
    most_hidden = 0.0
    for f in gt["frames"][::5]:
        i = f["index"]
        labels = dict(sc.objects.get(i, ()))
        if set(labels) != {1, 2}:
            continue
        truth = _truth_visible(_Cam, meshes, [labels[1], labels[2]])
        for k, obj in enumerate((1, 2)):
            entry = [o for o, _ in sc.objects[i]].index(obj)
            vis = cv2.imread(str(sc.mask_path(i, visib=True, k=entry)), cv2.IMREAD_UNCHANGED) > 0
            full = cv2.imread(str(sc.mask_path(i, k=entry)), cv2.IMREAD_UNCHANGED) > 0
            iou = np.count_nonzero(vis & truth[k]) / max(1, np.count_nonzero(vis | truth[k]))
            if truth[k].sum() >= 500:
                assert iou >= 0.98, (i, obj, iou)
            assert not np.any(vis & ~full)
            if obj == 2:
                most_hidden = max(most_hidden, 1.0 - vis.sum() / max(1, full.sum()))
        info = load_json(ds / "train" / "000001" / "scene_gt_info.json")[i]
        assert all(0.0 <= e["visib_fract"] <= 1.0 for e in info) and len(info) == 2
    assert most_hidden >= 0.2, f"set-up: robot 2 is at most {most_hidden:.0%} hidden in the checked frames"


def test_eval_reads_both_objects(runs, tmp_path):
    rec, ds = runs["both"]
    gt = json.loads((rec / "gt.json").read_text())
    sc = read_scene(ds / "train" / "000001")
    rows = ["scene_id,im_id,obj_id,score,R,t,time"]
    for f in gt["frames"]:
        for o in f["objects"]:
            if o["obj_id"] in dict(sc.objects.get(f["index"], ())):
                T = np.array(o["T_cam_object"]).reshape(4, 4)
                rows.append(f"1,{f['index']},{o['obj_id']},1.0,{' '.join(f'{v:.9f}' for v in T[:3, :3].ravel())},"
                            f"{' '.join(f'{1000 * v:.6f}' for v in T[:3, 3])},0.1")
    csv = tmp_path / "pred.csv"
    csv.write_text("\n".join(rows) + "\n")
    report = tmp_path / "report.json"
    assert main(["eval", str(ds), str(csv), "--out", str(report)]) == 0
    res = json.loads(report.read_text())["objects"]
    assert set(res) == {"1", "2"}
    for r in res.values():   # the truth as predictions: every label within 0.1 d of it
        assert r["n_predicted"] == r["n_targets"] and r["accuracy"]["0.1"] == 1.0
