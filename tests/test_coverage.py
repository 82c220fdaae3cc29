"""Coverage plots: viewpoints on the sphere, distance and tags-per-frame histograms."""
from __future__ import annotations

import json

import numpy as np
import pytest

from mocap_gt.io import bop
from mocap_gt.tools import coverage
from helpers import make_two_object_scene, write_rig
from mocap_gt.cli import main
from mocap_gt.core.geometry import invert, make_T

K = np.array([[500.0, 0, 320], [0, 500, 180], [0, 0, 1]])


def look_at(c):
    """T_cam_object of a camera at c (object frame) looking at the object origin."""
    z = -c / np.linalg.norm(c)
    x = np.cross([0.3, 0.1, 1.0], z)
    x /= np.linalg.norm(x)
    R_obj_cam = np.stack([x, np.cross(z, x), z], axis=1)
    return invert(make_T(R_obj_cam, c))


def make_dataset(root, hemisphere=False, quality=True):
    """Cameras on a Fibonacci sphere of radius 1..3 m; every 10th frame unlabelled."""
    n = 400
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    if hemisphere:
        z = np.abs(z)
    phi = np.pi * (1 + 5 ** 0.5) * i
    dirs = np.c_[np.sqrt(1 - z ** 2) * np.cos(phi), np.sqrt(1 - z ** 2) * np.sin(phi), z]
    w = bop.SceneWriter(root / "train" / "000001", K)
    for k in range(n):
        r = 1.0 + 2.0 * k / (n - 1)
        lab = k % 10 != 9
        w.add(k, None, look_at(dirs[k] * r) if lab else None, {"tags": list(range(k % 3 + 1)) if lab else []}
              if quality else {})
    w.finish({})
    return dirs, n


def test_directions_and_distances(tmp_path):
    dirs, n = make_dataset(tmp_path / "ds")
    cov = coverage.compute(tmp_path / "ds")
    lab = [k for k in range(n) if k % 10 != 9]
    assert np.allclose(cov.directions, dirs[lab], atol=1e-9)
    assert np.allclose(cov.distances, 1 + 2 * np.array(lab) / (n - 1))
    s = cov.summary()
    assert s["sphere_coverage"] == 1.0 and s["n_labelled"] == 360 and s["n_frames"] == 400
    expect = {"0": 40}
    for k in lab:
        expect[str(k % 3 + 1)] = expect.get(str(k % 3 + 1), 0) + 1
    assert s["tags_per_frame"] == expect


def test_hemisphere_coverage_half(tmp_path):
    make_dataset(tmp_path / "ds", hemisphere=True)
    s = coverage.compute(tmp_path / "ds").summary()
    assert s["sphere_coverage"] == pytest.approx(0.5)
    assert s["elevation_deg"]["min"] >= 0


@pytest.mark.e2e
def test_cli(tmp_path, capsys):
    make_dataset(tmp_path / "ds", quality=False)
    assert main(["coverage", str(tmp_path / "ds"), "--out", str(tmp_path / "cov")]) == 0
    assert (tmp_path / "cov" / "coverage.png").stat().st_size > 10000
    s = json.loads((tmp_path / "cov" / "coverage.json").read_text())
    assert s["n_tags_unknown"] == 400 and s["tags_per_frame"] == {}
    assert "sphere coverage 100%" in capsys.readouterr().out


@pytest.mark.e2e
def test_cli_bad_inputs(tmp_path, capsys):
    assert main(["coverage", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 2
    assert "not found" in capsys.readouterr().err
    w = bop.SceneWriter(tmp_path / "ds" / "train" / "000001", K)
    w.add(0, None, None, {})
    w.finish({})
    assert main(["coverage", str(tmp_path / "ds"), "--out", str(tmp_path / "o")]) == 2
    assert "no labelled frames" in capsys.readouterr().err and not (tmp_path / "o").exists()


@pytest.mark.e2e
def test_cli_malformed_scene_camera_is_one_line(tmp_path, capsys):
    make_dataset(tmp_path / "ds")
    sd = bop.list_scenes(tmp_path / "ds")[0]
    cam = json.loads((sd / "scene_camera.json").read_text())
    first = next(iter(cam))
    cam[first]["cam_K"] = [1.0, 2.0]
    (sd / "scene_camera.json").write_text(json.dumps(cam))
    assert main(["coverage", str(tmp_path / "ds"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "scene_camera.json" in err[0] and f"{first}.cam_K" in err[0]
    assert not (tmp_path / "o").exists()


def test_cli_two_object_dataset_per_object(tmp_path, capsys):
    """Several objects: one per run (--obj-id), refused without it (was: obj 1 only, silently)."""
    rig = write_rig(tmp_path / "rig.yaml")
    make_two_object_scene(tmp_path / "ds", rig)
    assert main(["coverage", str(tmp_path / "ds"), "--out", str(tmp_path / "cov")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "objects 1, 2" in err and "--obj-id" in err
    for obj, n in ((1, 3), (2, 4)):
        assert main(["coverage", str(tmp_path / "ds"), "--out", str(tmp_path / f"cov{obj}"), "--obj-id", str(obj)]) == 0
        s = json.loads((tmp_path / f"cov{obj}" / "coverage.json").read_text())
        assert s["n_labelled"] == n and s["n_frames"] == 4
    cov = coverage.compute(tmp_path / "ds", obj_id=2)
    assert np.allclose(sorted(cov.distances), [np.hypot(0.3, 1.5 + 0.1 * i) for i in range(4)])
