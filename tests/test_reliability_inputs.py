"""Issue 18, bad inputs: each attack on a small synthetic input gives one line naming the file
(and key), a non-zero exit, never a traceback, a hang or a silently wrong result."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import av
import numpy as np
import pytest
import yaml

from mocap_gt.cli import main
from mocap_gt.core.errors import ConfigError, InputError, show_path
from mocap_gt.io.fileio import YAML_MAX_BYTES, load_yaml
from mocap_gt.io.kalibr import read_camchain
from mocap_gt.marker.options import ProcessOptions
from mocap_gt.marker.rig import load_rig
from mocap_gt.robot.model import JointStates, load_object_model, toybot_urdf

TOY_PKG = toybot_urdf().parents[1]


def _bomb(levels: int = 9, width: int = 10) -> str:
    """A "billion laughs" YAML: width**levels values from ~600 bytes."""
    lines = ["a0: &a0 [" + ", ".join(["lol"] * width) + "]"]
    for i in range(1, levels):
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * width) + "]")
    return "\n".join(lines) + "\n"


def _one_error_line(capsys, rc: int, *must: str) -> str:
    err = capsys.readouterr().err.strip()
    assert rc != 0
    assert "Traceback" not in err
    last = err.splitlines()[-1]
    for m in must:
        assert m in last, (m, last)
    return last


def _process(rec: Path, out: Path, *extra, camera=None, rig=None, video=None):
    return main(["process", str(video or rec / "video.mp4"), "--camera", str(camera or rec / "camchain.yaml"),
                 "--rig", str(rig or rec / "rig.yaml"), "--out", str(out), "--no-progress", *extra])


# ------------------------------------------------------------------ YAML: bombs, size, speed

@pytest.mark.parametrize("which", ["camera", "rig"])
def test_alias_bomb_refused_in_one_line_without_expansion(synth_rig_small, tmp_path, capsys, which):
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text(_bomb())
    assert bomb.stat().st_size < 700
    t0 = time.perf_counter()
    rc = _process(synth_rig_small, tmp_path / "ds", **{which: bomb})
    dt = time.perf_counter() - t0
    line = _one_error_line(capsys, rc, "bomb.yaml", "aliases")
    assert rc == 2 and len(line) < 300 and "lol" not in line   # no expanded value printed
    assert dt < 30   # was a MemoryError after 133 s (refused before anything is built)
    assert not (tmp_path / "ds").exists()


def test_recursive_alias_and_yaml_cap(tmp_path):
    p = tmp_path / "rec.yaml"
    p.write_text("a: &a [1, *a]\n")
    with pytest.raises(ConfigError, match="aliases"):
        load_yaml(p)
    big = tmp_path / "big.yaml"
    big.write_text("x: [" + ", ".join(["1.0"] * (YAML_MAX_BYTES // 5 + 10)) + "]\n")
    assert big.stat().st_size > YAML_MAX_BYTES
    with pytest.raises(InputError, match="larger than"):
        read_camchain(big)
    # a few aliases (legitimate anchors) still load
    ok = tmp_path / "ok.yaml"
    ok.write_text("p: &p [1.0, 2.0]\nq: *p\n")
    assert load_yaml(ok) == {"p": [1.0, 2.0], "q": [1.0, 2.0]}
    # python tags stay refused
    evil = tmp_path / "evil.yaml"
    evil.write_text("!!python/object/apply:os.system ['true']\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_yaml(evil)


def test_yaml_uses_libyaml():
    from mocap_gt.io import fileio
    if not yaml.__with_libyaml__:
        pytest.skip("PyYAML built without libyaml")
    assert fileio._yaml_loader() is yaml.CSafeLoader


# ------------------------------------------------------------------ files that are not files

def test_fifo_video_and_camchain_refused_without_hanging(synth_rig_small, tmp_path):
    fifo = tmp_path / "f.mp4"
    os.mkfifo(fifo)
    cam_fifo = tmp_path / "cam.yaml"
    os.mkfifo(cam_fifo)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    for video, cam in ((fifo, synth_rig_small / "camchain.yaml"), (synth_rig_small / "video.mp4", cam_fifo)):
        cmd = [sys.executable, "-m", "mocap_gt.cli", "process", str(video), "--camera", str(cam),
               "--rig", str(synth_rig_small / "rig.yaml"), "--out", str(tmp_path / "ds"), "--no-progress"]
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
        assert p.returncode == 2, p.stderr
        assert "FIFO" in p.stderr and "Traceback" not in p.stderr
        assert len(p.stderr.strip().splitlines()) == 1


def test_audio_only_mp4_named_clearly(synth_rig_small, tmp_path, capsys):
    a = tmp_path / "audio.mp4"
    with av.open(str(a), "w") as c:
        s = c.add_stream("aac", rate=16000)
        for k in range(5):
            fr = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
            fr.sample_rate = 16000
            fr.pts = k * 1024
            for pkt in s.encode(fr):
                c.mux(pkt)
        for pkt in s.encode(None):
            c.mux(pkt)
    rc = _process(synth_rig_small, tmp_path / "ds", video=a)
    line = _one_error_line(capsys, rc, "audio.mp4", "no video stream")
    assert "tuple index" not in line


# ------------------------------------------------------------------ numbers

def test_camchain_focal_tiny_or_huge_refused(synth_rig_small, tmp_path, capsys):
    d = yaml.safe_load((synth_rig_small / "camchain.yaml").read_text())
    for f in (1e-300, 1e300):
        d["cam0"]["intrinsics"][0] = f
        p = tmp_path / "cam.yaml"
        p.write_text(yaml.safe_dump(d))
        rc = _process(synth_rig_small, tmp_path / "ds", camera=p)
        _one_error_line(capsys, rc, "cam.yaml", "cam0.intrinsics", "focal length")
    d["cam0"]["intrinsics"][0] = float("nan")
    p.write_text(yaml.safe_dump(d))
    _one_error_line(capsys, _process(synth_rig_small, tmp_path / "ds", camera=p), "cam.yaml", "cam0.intrinsics")
    assert not (tmp_path / "ds").exists()


@pytest.mark.parametrize("args, words", [
    (("--size", "40000x40000"), ("--size", "too large")),
    (("--max-hamming", "-5"), ("--max-hamming",)),
    (("--max-hamming", "9"), ("--max-hamming",)),
])
def test_process_option_bounds(synth_rig_small, tmp_path, capsys, args, words):
    rc = _process(synth_rig_small, tmp_path / "ds", *args)
    assert rc == 2
    _one_error_line(capsys, rc, *words)
    assert not (tmp_path / "ds").exists()


def test_options_accept_the_useful_range():
    ProcessOptions(size=(3840, 2160), max_hamming=3)
    with pytest.raises(InputError):
        ProcessOptions(size=(8194, 480))


def test_preview_fps_nan_and_laser_offset_nan(processed_small, tmp_path, capsys, synth_rig_small):
    scene = processed_small / "train" / "000001"
    for fps in ("nan", "inf", "-1"):
        rc = main(["preview", str(scene), "--out", str(tmp_path / "p.mp4"), "--fps", fps])
        _one_error_line(capsys, rc, "--fps")
    assert not (tmp_path / "p.mp4").exists()
    csv = tmp_path / "laser.csv"
    csv.write_text("frame,distance_m,target\n0,1.0,cube_center\n")
    with pytest.raises(SystemExit) as e:
        main(["verify-laser", str(scene), str(csv), "--rig", str(synth_rig_small / "rig.yaml"),
              "--laser-offset", "nan,0,0"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--laser-offset" in err and "finite" in err and "Traceback" not in err


# ------------------------------------------------------------------ CSVs

def test_joint_states_csv_checks(tmp_path):
    p = tmp_path / "js.csv"
    p.write_bytes("\ufefftime_s,LF_HAA\n0.0,0.1\n0.1,0.2\n".encode("utf-8"))   # spreadsheet BOM
    js = JointStates(p)
    assert js.key == "time_s" and js.joints == ("LF_HAA",)
    cases = {"time_s,LF_HAA,LF_HAA\n0.0,0.1,0.2\n": ("js.csv:1", "more than once"),
             "time_s,LF_HAA\n0.0,0.1\nnan,0.2\n": ("js.csv:3", "non-finite"),
             "time_s,LF_HAA\n0.0,0.1\n0.1,nan\n": ("js.csv:3", "LF_HAA"),
             "time_s,LF_HAA\n0.2,0.1\n0.1,0.2\n": ("js.csv:3", "decreasing"),
             "frame,LF_HAA\n0,0.1\n0,0.2\n": ("js.csv:3", "duplicate")}
    for text, words in cases.items():
        p.write_text(text)
        with pytest.raises(InputError) as e:
            JointStates(p)
        for w in words:
            assert w in str(e.value), (text, str(e.value))


def test_laser_and_results_csv_bom_and_duplicate_columns(tmp_path):
    from mocap_gt.tools.evaluate import read_results_csv
    p = tmp_path / "r.csv"
    row = "1,0,1,1.0,1 0 0 0 1 0 0 0 1,0 0 500,-1\n"
    p.write_bytes(("\ufeffscene_id,im_id,obj_id,score,R,t,time\n" + row).encode())
    assert len(read_results_csv(p)) == 1
    p.write_text("scene_id,im_id,obj_id,score,R,t,t\n" + row)
    with pytest.raises(InputError, match="more than once"):
        read_results_csv(p)


# ------------------------------------------------------------------ rigs

def _rig_text(tags: str, extra: str = "") -> str:
    return f"tag_family: tag36h11\ncube_edge: 0.15\ntags:\n{tags}{extra}"


def test_rig_tag_size_against_cube_edge_and_family_ids(tmp_path):
    p = tmp_path / "rig.yaml"
    p.write_text(_rig_text("  - {id: 0, size: 1.0e+9, x: 0.075, qw: 1.0}\n"))
    with pytest.raises(ConfigError, match=r"tags\[0\].size.*cube edge"):
        load_rig(p)
    p.write_text(_rig_text("  - {id: 0, size: 0.13}\n  - {id: 587, size: 0.13}\n"))
    with pytest.raises(ConfigError, match=r"tags\[1\].id.*not in tag36h11"):
        load_rig(p)
    p.write_text("cube:\n  edge: 0.15\n  tag_size: 0.13\n  faces: {+x: 0, -x: 9999}\n")
    with pytest.raises(ConfigError, match="not in tag36h11"):
        load_rig(p)
    p.write_text("tags:\n  - {id: 0, size: 1000.0}\n")   # no cube edge: still a unit mistake
    with pytest.raises(ConfigError, match="larger than any printed tag"):
        load_rig(p)
    p.write_text(_rig_text("  - {id: 0, size: 0.13}\n"))
    assert load_rig(p).tag(0).size == 0.13


# ------------------------------------------------------------------ URDF and meshes

def _toy_copy(tmp_path: Path) -> Path:
    pkg = tmp_path / "toybot"
    shutil.copytree(TOY_PKG, pkg)
    return pkg / "urdf" / "toybot.urdf"


@pytest.mark.parametrize("old, new, words", [
    ('<origin xyz="0 0 0.10" rpy="0 0 0"/>', '<origin xyz="nan 0 inf" rpy="0 0 0"/>', ("joint base_top_shell.origin", "finite")),
    ('<origin xyz="0.02 0 0.025" rpy="0 0 0"/>', '<origin xyz="0.02 nan 0.025" rpy="0 0 0"/>', ("top_shell.visual.origin",)),
    ('base.stl" scale="1 1 1"', 'base.stl" scale="0 0 0"', ("base.visual.mesh.scale", "non-zero")),
])
def test_urdf_nan_origin_and_zero_scale_refused(tmp_path, old, new, words):
    urdf = _toy_copy(tmp_path)
    text = urdf.read_text()
    assert old in text
    urdf.write_text(text.replace(old, new, 1))
    with pytest.raises(ConfigError) as e:
        load_object_model(urdf, "base")
    for w in words:
        assert w in str(e.value)


@pytest.mark.parametrize("kind", ["text", "symlink_to_garbage", "fifo"])
def test_non_mesh_stl_refused(tmp_path, kind):
    urdf = _toy_copy(tmp_path)
    mesh = urdf.parents[1] / "meshes" / "base.stl"
    mesh.unlink()
    if kind == "text":
        mesh.write_text("this is not a mesh\n")
    elif kind == "symlink_to_garbage":
        garbage = tmp_path / "garbage.bin"
        garbage.write_bytes(np.random.default_rng(0).bytes(3000))
        mesh.symlink_to(garbage)
    else:
        os.mkfifo(mesh)
    with pytest.raises(InputError) as e:
        load_object_model(urdf, "base")
    assert "base.stl" in str(e.value) and "link 'base'" in str(e.value)


# ------------------------------------------------------------------ names on the terminal

def test_names_with_newlines_and_escape_codes_are_escaped(synth_rig_small, tmp_path, capsys):
    bad = tmp_path / "evil\n\x1b[31mname.yaml"
    bad.write_text("cam0: [1, 2]\n")
    rc = _process(synth_rig_small, tmp_path / "ds", camera=bad)
    err = capsys.readouterr().err
    assert rc == 2 and "\x1b" not in err and err.count("\n") == 1
    assert "\\x1b[31m" in err and "evil\\n" in err
    assert show_path("plain/name.yaml") == "plain/name.yaml"


def test_degenerate_model_never_reaches_models_info(tmp_path):
    from mocap_gt.robot.model import ObjectModel, write_bop_models
    flat = ObjectModel(np.zeros((3, 3)), np.array([[0, 1, 2]]), "flat", ("base",))
    nan = ObjectModel(np.array([[0.0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), np.array([[0, 1, 2]]), "nan", ("base",))
    for m in (flat, nan):
        with pytest.raises(InputError, match="diameter 0|non-finite"):
            write_bop_models(tmp_path / "ds", m)
    assert not list((tmp_path / "ds" / "models").glob("*"))
