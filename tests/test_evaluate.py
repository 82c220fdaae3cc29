"""ADD / ADD-S evaluation against hand-computed cases, and the `mocap-gt eval` CLI."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from mocap_gt.io import bop
from mocap_gt.tools import evaluate
from mocap_gt.cli import main
from mocap_gt.core.geometry import make_T

HALF = 50.0                      # box half edge [mm]
DIAM = 2 * HALF * np.sqrt(3)     # 173.205 mm


def _gt_poses():
    rng = np.random.default_rng(3)
    out = {}
    for im in range(5):
        out[im] = make_T(Rotation.from_rotvec(rng.normal(size=3)).as_matrix(),
                         [0.05 * im, -0.02, 0.8 + 0.1 * im])
    return out


def make_dataset(root):
    """One scene of 5 frames (im 4 unlabelled) and a 100 mm box model (mm)."""
    mesh = trimesh.creation.box(extents=[2 * HALF] * 3)
    (root / "models").mkdir(parents=True)
    mesh.export(root / "models" / "obj_000001.ply", encoding="ascii")
    bop.save_json(root / "models" / "models_info.json", {1: {"diameter": DIAM}})
    w = bop.SceneWriter(root / "test" / "000002", np.array([[500, 0, 320], [0, 500, 240], [0, 0, 1.0]]))
    poses = _gt_poses()
    for im, T in poses.items():
        w.add(im, None, None if im == 4 else T, {})
    w.finish({})
    return {k: v for k, v in poses.items() if k != 4}


def _row(scene, im, score, R, t_mm):
    return (f"{scene},{im},1,{score},{' '.join(f'{v:.12g}' for v in np.ravel(R))},"
            f"{' '.join(f'{v:.12g}' for v in t_mm)},-1\n")


def write_results(path, poses):
    """im 0: +10 mm in x; im 1: +6 mm (plus a worse, lower-score duplicate); im 2: rotated 180 deg
    about the model z axis (a symmetry of the box); im 3: no prediction; one prediction for an
    image without ground truth."""
    lines = ["scene_id,im_id,obj_id,score,R,t,time\n"]
    T0, T1, T2 = poses[0], poses[1], poses[2]
    lines.append(_row(2, 0, 0.9, T0[:3, :3], T0[:3, 3] * 1000 + [10, 0, 0]))
    lines.append(_row(2, 1, 0.2, T1[:3, :3], T1[:3, 3] * 1000 + [0, 300, 0]))
    lines.append(_row(2, 1, 0.8, T1[:3, :3], T1[:3, 3] * 1000 + [0, 0, 6]))
    Rz = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    lines.append(_row(2, 2, 0.5, T2[:3, :3] @ Rz, T2[:3, 3] * 1000))
    lines.append(_row(2, 4, 0.5, np.eye(3), [0, 0, 500]))
    path.write_text("".join(lines))


def test_add_hand_computed(tmp_path):
    poses = make_dataset(tmp_path / "ds")
    write_results(tmp_path / "r.csv", poses)
    pts, info = evaluate.load_model(tmp_path / "ds")
    assert info["diameter"] == pytest.approx(DIAM)
    gt = evaluate.load_targets(tmp_path / "ds")
    assert sorted(gt) == [(2, 0, 1), (2, 1, 1), (2, 2, 1), (2, 3, 1)]
    res = evaluate.evaluate(evaluate.read_results_csv(tmp_path / "r.csv"), gt, pts, DIAM)
    errs = {i: e for _, i, _, e in res.per_target}
    rot = 2 * np.hypot(HALF, HALF)   # |Rz(180) p - p| = 2 sqrt(x^2 + y^2) for every box corner
    assert errs[0] == pytest.approx(10.0) and errs[1] == pytest.approx(6.0)
    assert errs[2] == pytest.approx(rot) and errs[3] is None
    # thresholds 17.32, 8.66, 6.93, 5.20 mm
    assert res.accuracy == {0.1: 0.5, 0.05: 0.25, 0.04: 0.25, 0.03: 0.0}
    assert res.mean_error_mm == pytest.approx((10 + 6 + rot) / 3)
    assert res.n_missing == 1 and res.n_unmatched_predictions == 1


def test_adds_hand_computed(tmp_path):
    poses = make_dataset(tmp_path / "ds")
    write_results(tmp_path / "r.csv", poses)
    pts, _ = evaluate.load_model(tmp_path / "ds")
    res = evaluate.evaluate(evaluate.read_results_csv(tmp_path / "r.csv"),
                            evaluate.load_targets(tmp_path / "ds"), pts, DIAM, symmetric=True)
    errs = {i: e for _, i, _, e in res.per_target}
    assert errs[0] == pytest.approx(10.0) and errs[1] == pytest.approx(6.0) and errs[2] == pytest.approx(0.0, abs=1e-6)
    assert res.accuracy == {0.1: 0.75, 0.05: 0.5, 0.04: 0.5, 0.03: 0.25}


def test_adds_matches_brute_force():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(300, 3)) * 40
    Rg, Re = (Rotation.from_rotvec(rng.normal(size=3)).as_matrix() for _ in range(2))
    tg, te = rng.normal(size=3) * 5, rng.normal(size=3) * 5
    g, e = pts @ Rg.T + tg, pts @ Re.T + te
    brute = np.linalg.norm(g[:, None] - e[None], axis=2).min(axis=1).mean()
    assert evaluate.adds_error(Re, te, Rg, tg, pts) == pytest.approx(brute)
    assert evaluate.add_error(Re, te, Rg, tg, pts) == pytest.approx(np.linalg.norm(g - e, axis=1).mean())


def test_targets_restrict(tmp_path):
    poses = make_dataset(tmp_path / "ds")
    bop.save_json(tmp_path / "t.json", [{"scene_id": 2, "im_id": 1, "obj_id": 1, "inst_count": 1}])
    gt = evaluate.load_targets(tmp_path / "ds", targets=tmp_path / "t.json")
    assert list(gt) == [(2, 1, 1)] and np.allclose(gt[(2, 1, 1)], poses[1])


@pytest.mark.e2e
def test_cli(tmp_path, capsys):
    poses = make_dataset(tmp_path / "ds")
    write_results(tmp_path / "r.csv", poses)
    assert main(["eval", str(tmp_path / "ds"), str(tmp_path / "r.csv"), "--out", str(tmp_path / "rep.json")]) == 0
    out = capsys.readouterr().out
    assert "50.00%" in out and "no prediction: 1 (25.00%)" in out
    rep = json.loads((tmp_path / "rep.json").read_text())
    assert rep["accuracy"]["0.1"] == 0.5 and rep["missing_share"] == 0.25 and rep["metric"] == "add"
    assert main(["eval", str(tmp_path / "ds"), str(tmp_path / "r.csv"), "--symmetric"]) == 0
    assert "75.00%" in capsys.readouterr().out


@pytest.mark.e2e
@pytest.mark.parametrize("bad, msg", [
    ("scene,im\n", "header"),
    ("scene_id,im_id,obj_id,score,R,t,time\n2,0,1,0.9,1 0 0 0 1 0 0 0,0 0 1,-1\n", ":2: R needs 9"),
    ("scene_id,im_id,obj_id,score,R,t,time\n2,0,1,0.9,1 0 0 0 1 0 0 0 1,0 0 1,-1\n2,1,1,x,1 0 0 0 1 0 0 0 1,0 0 1,-1\n", ":3:"),
    ("scene_id,im_id,obj_id,score,R,t,time\n2,0,1,0.9,2 0 0 0 1 0 0 0 1,0 0 1,-1\n", "not a rotation"),
    ("scene_id,im_id,obj_id,score,R,t,time\n2,0,1,0.9,1 0 0 0 1 0 0 0 1,0 0 1\n", "7 columns"),
])
def test_cli_bad_csv(tmp_path, capsys, bad, msg):
    make_dataset(tmp_path / "ds")
    (tmp_path / "r.csv").write_text(bad)
    assert main(["eval", str(tmp_path / "ds"), str(tmp_path / "r.csv"), "--out", str(tmp_path / "o.json")]) == 2
    err = capsys.readouterr().err
    assert msg in err and err.count("\n") == 1
    assert not (tmp_path / "o.json").exists()


@pytest.mark.e2e
def test_cli_missing_model_and_bad_target(tmp_path, capsys):
    poses = make_dataset(tmp_path / "ds")
    write_results(tmp_path / "r.csv", poses)
    bop.save_json(tmp_path / "t.json", [{"scene_id": 2, "im_id": 4, "obj_id": 1}])
    assert main(["eval", str(tmp_path / "ds"), str(tmp_path / "r.csv"), "--targets", str(tmp_path / "t.json")]) == 2
    assert "no ground truth" in capsys.readouterr().err
    (tmp_path / "ds" / "models" / "obj_000001.ply").unlink()
    assert main(["eval", str(tmp_path / "ds"), str(tmp_path / "r.csv")]) == 2
    assert "object model missing" in capsys.readouterr().err


@pytest.mark.e2e
def test_cli_binary_results_and_folder_out(tmp_path, capsys):
    poses = make_dataset(tmp_path / "ds")
    png = tmp_path / "r.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(40))
    assert main(["eval", str(tmp_path / "ds"), str(png)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "r.png" in err[0] and "not a text" in err[0]
    write_results(tmp_path / "r.csv", poses)
    (tmp_path / "out").mkdir()
    assert main(["eval", str(tmp_path / "ds"), str(tmp_path / "r.csv"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is a folder" in err[0] and str(tmp_path / "out") in err[0]
    assert not list(tmp_path.glob(".*.tmp"))
