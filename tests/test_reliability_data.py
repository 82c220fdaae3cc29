"""Issue 18, users' data: nothing outside the project's own temp/scene names is deleted, stale
or damaged output is redone, one run at a time per dataset, no worker outlives its run."""
from __future__ import annotations

import errno
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from mocap_gt.cli import main
from mocap_gt.io.bop import load_json
from mocap_gt.marker.inputs import input_hash
from mocap_gt.marker.lock import LOCK_NAME, DatasetLock
from mocap_gt.marker.options import ProcessOptions
from mocap_gt.robot.model import toybot_urdf

REPO = Path(__file__).resolve().parents[1]
FAST = ("--size", "160x90", "--stride", "4")


def _process(rec: Path, inp, out: Path, *extra, rig=None):
    return main(["process", str(inp), "--camera", str(rec / "camchain.yaml"), "--rig", str(rig or rec / "rig.yaml"),
                 "--out", str(out), "--no-progress", *FAST, *extra])


def _cmd(rec: Path, inp, out: Path, *extra):
    return [sys.executable, "-m", "mocap_gt.cli", "process", str(inp), "--camera", str(rec / "camchain.yaml"),
            "--rig", str(rec / "rig.yaml"), "--out", str(out), "--no-progress", *extra]


def _env():
    return dict(os.environ, PYTHONPATH=str(REPO))


def _videos(rec: Path, folder: Path, n: int) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        shutil.copy(rec / "video.mp4", folder / f"v{k}.mp4")
    return folder


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _err_line(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err.strip().splitlines()[-1]


def _files(d: Path) -> dict:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


# ------------------------------------------------------------------ never delete a user's file

def test_scene_folder_with_user_file_is_refused_not_replaced(synth_rig_small, processed_small, tmp_path, capsys):
    # no manifest: a user's folder that looks like a dataset scene
    out = tmp_path / "out"
    (out / "train" / "000001").mkdir(parents=True)
    mine = out / "train" / "000001" / "my_notes.txt"
    mine.write_text("mine")
    assert _process(synth_rig_small, synth_rig_small / "video.mp4", out) == 2
    assert "my_notes.txt" in _err_line(capsys)
    assert mine.read_text() == "mine" and sorted(p.name for p in out.rglob("*")) == ["000001", "my_notes.txt", "train"]
    # a finished dataset: a user's file added to a scene that is about to be redone
    ds = tmp_path / "ds"
    shutil.copytree(processed_small, ds)
    extra = ds / "train" / "000001" / "rgb" / "keep.png"
    extra.write_bytes(b"user")
    assert _process(synth_rig_small, synth_rig_small / "video.mp4", ds, "--fusion", "average") == 2
    line = _err_line(capsys)
    assert "keep.png" in line and "000001" in line
    assert extra.read_bytes() == b"user"


def test_non_empty_folder_that_is_not_a_dataset_is_refused(synth_rig_small, tmp_path, capsys):
    out = tmp_path / "home"
    out.mkdir()
    (out / "thesis.tex").write_text("x")
    assert _process(synth_rig_small, synth_rig_small / "video.mp4", out) == 2
    assert "not a mocap-gt dataset" in _err_line(capsys)
    assert sorted(p.name for p in out.iterdir()) == ["thesis.tex"]


def test_startup_cleanup_removes_only_dead_runs_temp_folders(synth_rig_small, processed_small, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(processed_small, ds)
    train = ds / "train"
    host = socket.gethostname()
    dead, live = _dead_pid(), os.getppid()
    keep = [train / ".tmp-keep", train / f".tmp-000001-{host}-{live}", train / ".tmp-000001-notapid"]
    gone = [train / f".tmp-000001-{host}-{dead}", train / f".old-000002-{dead}"]
    for d in keep + gone:
        d.mkdir()
        (d / "f.txt").write_text("x")
    assert _process(synth_rig_small, synth_rig_small / "video.mp4", ds) == 0
    assert all((d / "f.txt").exists() for d in keep)
    assert not any(d.exists() for d in gone)


def test_export_staging_leftovers_removed_on_rerun(processed_small, tmp_path):
    out = tmp_path / "lm"
    dead = _dead_pid()
    leftover = tmp_path / f".lm.tmp-{dead}-abc123"
    (leftover / "data").mkdir(parents=True)
    (leftover / "data" / "big.bin").write_bytes(b"0" * 1000)
    user = tmp_path / ".lm.tmp-mine"
    user.mkdir()
    assert main(["export", str(processed_small), "--format", "linemod", "--out", str(out)]) == 0
    assert not leftover.exists() and user.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".lm.tmp-") and p != user]


def test_export_full_disk_names_the_output(processed_small, tmp_path, monkeypatch, capsys):
    import mocap_gt.tools.export as ex

    src = processed_small / "models" / "obj_000001.ply"

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(src))

    monkeypatch.setattr(ex.shutil, "copy2", full)
    monkeypatch.setattr(ex.shutil, "copyfile", full)
    monkeypatch.setattr(ex, "write_png", full)
    out = tmp_path / "lm"
    assert main(["export", str(processed_small), "--format", "linemod", "--out", str(out)]) != 0
    line = _err_line(capsys)
    assert str(out) in line and "No space left" in line and str(src) not in line
    assert not out.exists() and not list(tmp_path.glob(".lm.tmp*"))


def test_calibrate_full_disk_names_the_output(synth_rig_small, tmp_path, monkeypatch, capsys):
    from types import SimpleNamespace

    import mocap_gt.calib.calibrate as cc
    import mocap_gt.calib.report as rep
    from mocap_gt.io.kalibr import read_camchain

    cam = read_camchain(synth_rig_small / "camchain.yaml")
    import mocap_gt.calib.uncertainty as unc

    monkeypatch.setattr(cc, "calibrate_recording", lambda *a, **k: SimpleNamespace(camera=cam, stats={}))
    monkeypatch.setattr(unc, "assess", lambda *a, **k: None)   # no views to assess in the fake result

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(rep, "write_results_txt", full)
    target = tmp_path / "target.yaml"
    target.write_text("target_type: aprilgrid\ntagCols: 6\ntagRows: 6\ntagSize: 0.088\ntagSpacing: 0.3\n")
    out = tmp_path / "cam.yaml"
    rc = main(["calibrate", str(synth_rig_small / "video.mp4"), "--target", str(target), "--out", str(out)])
    line = _err_line(capsys)
    assert rc != 0 and "No space left" in line
    assert "results-cam" in line or "cam-results" in line or ".txt" in line   # the file being written
    assert f"{out} was written" in line


# ------------------------------------------------------------------ inputs checked before the output exists

@pytest.mark.parametrize("bad", ["missing_urdf", "bad_link"])
def test_errors_found_late_leave_no_output(synth_rig_small, tmp_path, capsys, bad):
    rig = yaml.safe_load((synth_rig_small / "rig.yaml").read_text())
    if bad == "missing_urdf":
        rig["object"]["urdf"] = str(tmp_path / "nope.urdf")
    else:
        rig["object"]["links"] = ["base", "no_such_link"]
    rp = tmp_path / "rig.yaml"
    rp.write_text(yaml.safe_dump(rig))
    out = tmp_path / "out"
    assert _process(synth_rig_small, synth_rig_small / "video.mp4", out, rig=rp) == 2
    _err_line(capsys)
    assert not out.exists()


# ------------------------------------------------------------------ resume: damaged scenes, URDF/mesh changes

def test_damaged_finished_scene_is_redone(synth_rig_small, processed_small, tmp_path, capsys):
    ds = tmp_path / "ds"
    shutil.copytree(processed_small, ds)
    scene = ds / "train" / "000001"
    ref = _files(scene)
    man = load_json(ds / "manifest.json", keys_to_int=False)["scenes"]["train/000001"]
    assert man["files"] == len(ref) and len(man["checksum"]) == 64
    # 1. a frame deleted
    next(iter(sorted((scene / "rgb").iterdir()))).unlink()
    assert _process(synth_rig_small, synth_rig_small / "video.mp4", ds) == 0
    assert "redone" in capsys.readouterr().err
    assert _files(scene) == ref
    # 2. scene_gt.json truncated (same file count)
    gt = scene / "scene_gt.json"
    gt.write_bytes(gt.read_bytes()[:50])
    assert _process(synth_rig_small, synth_rig_small / "video.mp4", ds) == 0
    assert "redone" in capsys.readouterr().err
    assert _files(scene) == ref
    # 3. intact: skipped
    mtime = gt.stat().st_mtime_ns
    assert _process(synth_rig_small, synth_rig_small / "video.mp4", ds) == 0
    assert gt.stat().st_mtime_ns == mtime


def _toy_rig(rec: Path, tmp_path: Path) -> tuple[Path, Path]:
    pkg = tmp_path / "toybot"
    shutil.copytree(toybot_urdf().parents[1], pkg)
    rig = yaml.safe_load((rec / "rig.yaml").read_text())
    rig["object"]["urdf"] = str(pkg / "urdf" / "toybot.urdf")
    rp = tmp_path / "rig_toy.yaml"
    rp.write_text(yaml.safe_dump(rig))
    return rp, pkg


def test_urdf_and_mesh_edits_redo_scenes_and_models(synth_rig_small, tmp_path):
    rp, pkg = _toy_rig(synth_rig_small, tmp_path)
    ds = tmp_path / "ds"
    assert _process(synth_rig_small, synth_rig_small / "video.mp4", ds, rig=rp) == 0
    info = lambda: load_json(ds / "models" / "models_info.json", keys_to_int=False)["1"]["diameter"]  # noqa: E731
    mask_bytes = lambda: _files(ds / "train" / "000001" / "mask")  # noqa: E731
    d0, m0 = info(), mask_bytes()
    # a mesh edit: the battery twice as large -> new models/, scene redone (masks change)
    urdf = pkg / "urdf" / "toybot.urdf"
    urdf.write_text(urdf.read_text().replace('scale="0.001 0.001   0.001"', 'scale="0.003 0.003 0.003"'))
    assert _process(synth_rig_small, synth_rig_small / "video.mp4", ds, rig=rp) == 0
    d1 = info()
    assert d1 != pytest.approx(d0) and mask_bytes() != m0
    # the mesh file itself edited (URDF unchanged): the input hash covers every mesh
    stl = pkg / "meshes" / "base.stl"
    import trimesh
    m = trimesh.load(stl)
    m.apply_scale(1.5)
    m.export(stl)
    assert _process(synth_rig_small, synth_rig_small / "video.mp4", ds, rig=rp) == 0
    assert info() != pytest.approx(d1)


def test_input_hash_covers_model_files(tmp_path):
    v = "0" * 64
    cam, rig, mesh = (tmp_path / n for n in ("c.yaml", "r.yaml", "m.stl"))
    for p in (cam, rig, mesh):
        p.write_text(p.name)
    h0 = input_hash(v, cam, rig, ProcessOptions())
    h1 = input_hash(v, cam, rig, ProcessOptions(), [mesh])
    mesh.write_text("changed")
    assert len({h0, h1, input_hash(v, cam, rig, ProcessOptions(), [mesh])}) == 3


def test_camchain_and_rig_parsed_once_per_run(synth_rig_small, tmp_path, monkeypatch):
    import mocap_gt.io.fileio as fileio

    calls = []
    real = fileio.load_yaml

    def counting(path, *a, **k):
        calls.append(Path(path).name)
        return real(path, *a, **k)

    for mod in ("mocap_gt.io.kalibr", "mocap_gt.marker.rig"):
        monkeypatch.setattr(sys.modules[mod], "load_yaml", counting)
    vids = _videos(synth_rig_small, tmp_path / "v", 3)
    assert _process(synth_rig_small, vids, tmp_path / "ds") == 0
    assert calls.count("camchain.yaml") == 1 and calls.count("rig.yaml") == 1


# ------------------------------------------------------------------ one run per dataset

def test_lock_refuses_a_second_run_and_takes_over_a_stale_lock(synth_rig_small, processed_small, tmp_path, capsys):
    ds = tmp_path / "ds"
    shutil.copytree(processed_small, ds)
    with DatasetLock(ds):
        assert (ds / LOCK_NAME).read_text().split()[0] == str(os.getpid())
        assert _process(synth_rig_small, synth_rig_small / "video.mp4", ds) == 2
        assert f"in use by process {os.getpid()}" in _err_line(capsys)
    assert not (ds / LOCK_NAME).exists()
    (ds / LOCK_NAME).write_text(f"{_dead_pid()}\n")   # a run killed with -9 left its lock
    assert _process(synth_rig_small, synth_rig_small / "video.mp4", ds) == 0
    assert not (ds / LOCK_NAME).exists()


def test_two_concurrent_runs_one_refused_other_intact(synth_rig_small, tmp_path):
    vids = _videos(synth_rig_small, tmp_path / "v", 8)
    ds = tmp_path / "ds"
    first = subprocess.Popen(_cmd(synth_rig_small, vids, ds), env=_env(),   # 8 videos, full size: ~20 s
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while not (ds / LOCK_NAME).exists() and time.time() - t0 < 60:
        time.sleep(0.01)
    second = subprocess.run(_cmd(synth_rig_small, vids, ds, *FAST), env=_env(), capture_output=True,
                            text=True, timeout=120)
    assert first.wait(timeout=600) == 0, first.stderr.read()
    # refused while the first held the lock (its pid in the message), not after it ended
    assert second.returncode == 2 and f"in use by process {first.pid}" in second.stderr, second.stderr
    assert len(second.stderr.strip().splitlines()) == 1
    man = load_json(ds / "manifest.json", keys_to_int=False)
    assert sorted(man["scenes"]) == [f"train/{k:06d}" for k in range(1, 9)]


# ------------------------------------------------------------------ workers and signals

def _children(pid: int) -> set[int]:
    """Every descendant of ``pid`` (from /proc)."""
    kids: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(d.name))
    out, stack = set(), [pid]
    while stack:
        for c in kids.get(stack.pop(), []):
            out.add(c)
            stack.append(c)
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def _start_parallel(rec, tmp_path, n=3):
    vids = _videos(rec, tmp_path / "v", n)
    ds = tmp_path / "ds"
    p = subprocess.Popen(_cmd(rec, vids, ds, "--jobs", "2"), env=_env(), stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    t0 = time.time()   # wait until both workers write frames
    while time.time() - t0 < 120 and p.poll() is None:
        if len(list((ds / "train").glob(".tmp-*/rgb/*.png"))) >= 2 and len(_children(p.pid)) >= 2:
            break
        time.sleep(0.02)
    assert p.poll() is None, "the run ended before the workers started"
    return p, ds


@pytest.mark.slow
def test_sigkill_of_parent_leaves_no_worker_and_no_unlisted_scene(synth_rig_small, tmp_path):
    p, ds = _start_parallel(synth_rig_small, tmp_path)
    kids = _children(p.pid)
    p.send_signal(signal.SIGKILL)
    p.wait()
    t0 = time.time()
    while any(_alive(k) for k in kids) and time.time() - t0 < 10:
        time.sleep(0.05)
    survivors = [k for k in kids if _alive(k)]
    for k in survivors:
        os.kill(k, signal.SIGKILL)
    assert not survivors, f"{len(survivors)} processes outlived their parent"
    time.sleep(0.5)
    man = load_json(ds / "manifest.json", keys_to_int=False)["scenes"] if (ds / "manifest.json").exists() else {}
    listed = set(man)
    on_disk = {f"train/{d.name}" for d in (ds / "train").iterdir() if d.name.isdigit()}
    assert on_disk <= listed, f"scenes without a manifest entry: {on_disk - listed}"
    # the rerun finishes every scene
    assert main(["process", str(tmp_path / "v"), "--camera", str(synth_rig_small / "camchain.yaml"), "--rig",
                 str(synth_rig_small / "rig.yaml"), "--out", str(ds), "--no-progress"]) == 0


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupt_with_jobs_2_no_traceback_no_survivors(synth_rig_small, tmp_path, sig):
    p, ds = _start_parallel(synth_rig_small, tmp_path)
    kids = _children(p.pid)
    if sig == signal.SIGINT:
        os.killpg(p.pid, sig)   # Ctrl-C: the terminal signals the whole process group
    else:
        p.send_signal(sig)
    rc = p.wait(timeout=60)
    err = p.stderr.read()
    assert rc == 130 and "Traceback" not in err and "interrupted" in err, err
    t0 = time.time()
    while any(_alive(k) for k in kids) and time.time() - t0 < 10:
        time.sleep(0.05)
    assert not [k for k in kids if _alive(k)]
    assert not list((ds / "train").glob(".tmp-*")) and not (ds / LOCK_NAME).exists()


@pytest.mark.slow
def test_sigkill_during_export_leftover_removed_by_rerun(synth_rig_small, tmp_path):
    ds = tmp_path / "ds"
    assert main(["process", str(synth_rig_small / "video.mp4"), "--camera", str(synth_rig_small / "camchain.yaml"),
                 "--rig", str(synth_rig_small / "rig.yaml"), "--out", str(ds), "--no-progress"]) == 0
    out = tmp_path / "lm"
    cmd = [sys.executable, "-m", "mocap_gt.cli", "export", str(ds), "--format", "linemod", "--out", str(out)]
    for _ in range(5):   # kill it while its staging folder fills (retried if it finished first)
        p = subprocess.Popen(cmd, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        killed = False
        while p.poll() is None:
            if [q for q in tmp_path.glob(".lm.tmp-*") if any(f.is_file() for f in q.rglob("*"))]:
                p.send_signal(signal.SIGKILL)
                killed = True
                break
            time.sleep(0.002)
        p.wait()
        if killed:
            break
        shutil.rmtree(out, ignore_errors=True)
    assert killed, "export finished each time before it could be killed"
    left = list(tmp_path.glob(".lm.tmp-*"))
    assert left and not out.exists()
    assert main(["export", str(ds), "--format", "linemod", "--out", str(out)]) == 0
    assert not list(tmp_path.glob(".lm.tmp-*")) and out.is_dir()
