"""mocap_gt.marker.executor_ray / `mocap-gt process --executor ray`: runs on a local Ray (2 CPUs,
started once for the module) compared file for file with local and --jobs runs."""
from __future__ import annotations

import os
import signal
import shutil
import threading
import time
from pathlib import Path

import av
import pytest

ray = pytest.importorskip("ray", reason='Ray is not installed (pip install "mocap-gt[ray]")')

from mocap_gt.cli import main  # noqa: E402
from mocap_gt.core.errors import InputError  # noqa: E402
from mocap_gt.io.bop import load_json  # noqa: E402
from mocap_gt.io.kalibr import read_camchain  # noqa: E402
from mocap_gt.marker import executor_ray  # noqa: E402
from mocap_gt.marker.executor import ExecutorConfig, make_executor  # noqa: E402
from mocap_gt.marker.rig import load_rig  # noqa: E402
from mocap_gt.marker.rigcal import detect_in_videos  # noqa: E402

pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray for the module (the executor joins it and leaves it running)."""
    ctx = ray.init(num_cpus=2, include_dashboard=False, logging_level="warning",
                   object_store_memory=200 * 1024 ** 2)
    yield ctx
    ray.shutdown()


def _args(rec: Path, inp, out: Path, *extra):
    return ["process", str(inp), "--camera", str(rec / "camchain.yaml"), "--rig", str(rec / "rig.yaml"),
            "--out", str(out), "--no-progress", *extra]


def _clip(src: Path, dst: Path, start: int, n: int):
    """Frames start..start+n-1 of ``src`` re-encoded (H.264): videos that differ from each other."""
    with av.open(str(src)) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)][start:start + n]
    with av.open(str(dst), "w") as o:
        s = o.add_stream("libx264", rate=30)
        s.height, s.width = frames[0].shape[:2]
        s.pix_fmt = "yuv420p"
        for f in frames:
            for pkt in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                o.mux(pkt)
        for pkt in s.encode():
            o.mux(pkt)


@pytest.fixture(scope="module")
def videos(synth_rig_small, tmp_path_factory):
    """Three different clips of the small recording (scene k must come from video k)."""
    d = tmp_path_factory.mktemp("ray_vids")
    for k, (start, n) in enumerate([(0, 20), (4, 14), (8, 12)]):
        _clip(synth_rig_small / "video.mp4", d / f"clip{k}.mp4", start, n)
    return d


@pytest.fixture(scope="module")
def reference(synth_rig_small, videos, tmp_path_factory):
    """The local (in-process) run of the clips."""
    out = tmp_path_factory.mktemp("ray_ref") / "ds"
    assert main(_args(synth_rig_small, videos, out, "--executor", "local")) == 0
    return out


_TIMINGS = ("seconds", "fps", "timing")


def _dataset(ds: Path) -> dict:
    """Every file of a dataset (relative path -> bytes; the manifest without run times)."""
    files = {}
    for p in sorted(ds.rglob("*")):
        if p.is_file():
            files[str(p.relative_to(ds))] = p.read_bytes()
    man = load_json(ds / "manifest.json", keys_to_int=False)
    for e in man["scenes"].values():
        for k in _TIMINGS:
            e["result"].pop(k, None)
    files["manifest.json"] = man
    return files


def _assert_same(a: Path, b: Path):
    da, db = _dataset(a), _dataset(b)
    assert sorted(da) == sorted(db)
    for name in da:
        assert da[name] == db[name], name


def test_ray_dataset_identical_to_local(local_ray, synth_rig_small, videos, reference, tmp_path):
    out = tmp_path / "ds"
    assert main(_args(synth_rig_small, videos, out, "--executor", "ray")) == 0
    _assert_same(reference, out)
    assert not list(out.rglob(".tmp-*")) and not list(out.rglob(".mocap-gt-probe-*"))
    # a rerun finds every scene finished in the manifest and submits nothing
    assert main(_args(synth_rig_small, videos, out, "--executor", "ray")) == 0
    _assert_same(reference, out)


class _Killer(threading.Thread):
    """SIGKILLs the worker process writing a scene (its pid ends the temporary folder's name)
    as soon as that folder holds frames; ``times`` kills, each of a new worker."""

    def __init__(self, split: Path, times: int = 1):
        super().__init__(daemon=True)
        self.split, self.times = split, times
        self.killed: list[tuple[str, int]] = []
        self.stop = threading.Event()

    def run(self):
        while not self.stop.is_set() and len(self.killed) < self.times:
            for tmp in self.split.glob(".tmp-*") if self.split.exists() else []:
                pid = int(tmp.name.rsplit("-", 1)[1])
                if (pid == os.getpid() or any(p == pid for _, p in self.killed)
                        or not list(tmp.glob("rgb/*.png"))):
                    continue
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    continue
                self.killed.append((tmp.name, pid))
                break
            time.sleep(0.005)


def test_killed_worker_is_retried_and_dataset_identical(local_ray, synth_rig_small, videos,
                                                        reference, tmp_path):
    out = tmp_path / "ds"
    killer = _Killer(out / "train")
    killer.start()
    try:
        rc = main(_args(synth_rig_small, videos, out, "--executor", "ray"))
    finally:
        killer.stop.set()
        killer.join()
    assert killer.killed, "no worker was killed mid-scene"
    assert rc == 0
    _assert_same(reference, out)   # the retried scene too, and the dead attempt's folder is gone
    assert not list(out.rglob(".tmp-*"))


def test_worker_dying_on_every_attempt_fails_that_video_alone(local_ray, synth_rig_small, videos,
                                                              reference, tmp_path, capsys):
    out = tmp_path / "ds"
    killer = _Killer(out / "train", times=1)
    killer.start()
    try:
        rc = main(_args(synth_rig_small, videos, out, "--executor", "ray", "--ray-max-retries", "0"))
    finally:
        killer.stop.set()
        killer.join()
    cap = capsys.readouterr()
    assert len(killer.killed) == 1
    assert rc == 4 and "Traceback" not in cap.err
    lost = killer.killed[0][0].split("-")[1]          # the scene id of the killed attempt
    assert f"train/{lost}" in cap.err and "worker died" in cap.err
    man = load_json(out / "manifest.json", keys_to_int=False)
    assert f"train/{lost}" not in man["scenes"] and not (out / "train" / lost).exists()
    assert not list(out.rglob(".tmp-*"))
    ref = _dataset(reference)
    for scene in ("000001", "000002", "000003"):
        if scene == lost:
            continue
        assert f"train/{scene}" in man["scenes"]
        for name, data in ref.items():
            if name.startswith(f"train/{scene}/"):
                assert (out / name).read_bytes() == data, name


def test_corrupt_video_fails_alone_as_with_jobs(local_ray, synth_rig_small, tmp_path, capsys):
    vids = tmp_path / "vids"
    vids.mkdir()
    src = synth_rig_small / "video.mp4"
    shutil.copy(src, vids / "a_good.mp4")
    data = src.read_bytes()
    (vids / "b_truncated.mp4").write_bytes(data[: int(len(data) * 0.6)])
    (vids / "c_garbage.mp4").write_bytes(b"\x00not a video" * 100)
    _clip(src, vids / "d_good.mp4", 3, 15)
    jobs, on_ray = tmp_path / "jobs", tmp_path / "ray"
    assert main(_args(synth_rig_small, vids, jobs, "--jobs", "2")) == 4
    out_jobs = capsys.readouterr().out
    assert main(_args(synth_rig_small, vids, on_ray, "--executor", "ray")) == 4
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err
    assert cap.err.strip().splitlines()[-1].startswith("mocap-gt process: error:")
    _assert_same(jobs, on_ray)
    # the same per-video outcomes in the summary table (frames/s aside: the table has none)
    assert cap.out == out_jobs
    assert (on_ray / "train" / "000001" / "scene_gt.json").exists()
    assert (on_ray / "train" / "000004" / "scene_gt.json").exists()
    assert not (on_ray / "train" / "000003").exists()


def _square(item, report):
    """A task: reports a start and ``item`` frames one by one, returns item squared."""
    report("start", item)
    for _ in range(item):
        report("frames", 1)
    return item * item


def test_map_results_and_progress_reach_the_driver(local_ray):
    import sys

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])   # workers cannot import tests/
    items = {f"k{n}": n for n in (3, 12, 25)}
    seen: dict = {}
    with make_executor(ExecutorConfig(executor="ray")) as ex:
        out = dict(ex.map(_square, items, lambda key, kind, n: seen.setdefault(key, []).append((kind, n))))
    assert out == {k: n * n for k, n in items.items()}
    for k, n in items.items():
        assert seen[k][0] == ("start", n)
        assert sum(m for kind, m in seen[k][1:] if kind == "frames") == n


def _timed(item, report):
    """A task sending 100 progress messages over ~1 s: returns its (start, end) time [s]."""
    t0 = time.time()
    for _ in range(100):
        time.sleep(0.01)
        report("start", 100)   # not batched: each one a message
    return t0, time.time()


def test_progress_never_lets_more_tasks_run_than_cpus(local_ray):
    """Progress is sent without waiting: a task blocked in ray.get would lend its CPU and Ray
    would start a third task on the 2 CPUs."""
    import sys

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    with make_executor(ExecutorConfig(executor="ray")) as ex:
        spans = [v for _, v in ex.map(_timed, {k: k for k in range(6)})]
    # every task's own mid-point: how many tasks ran then
    most = max(sum(a <= (s + e) / 2 <= b for a, b in spans) for s, e in spans)
    assert most <= 2, f"{most} tasks ran at once on 2 CPUs"


def test_shared_storage_probe(local_ray, tmp_path):
    # forced on the one-node cluster: a probe task sees the driver's folder and the inputs
    (tmp_path / "in.txt").write_text("x")
    executor_ray.check_shared_storage(tmp_path / "out", [tmp_path / "in.txt"], force=True)
    assert not list((tmp_path / "out").iterdir())   # the marker file is removed
    with pytest.raises(InputError, match="missing.mp4: not found.*shared filesystem"):
        executor_ray.check_shared_storage(tmp_path / "out", [tmp_path / "missing.mp4"], force=True)
    # what a node whose output folder is another machine's would report
    assert "not on shared storage" in executor_ray.probe_paths(str(tmp_path / "nope"), "t", [])[0]


def test_rig_calibrate_detection_pass_on_ray(local_ray, synth_rig_small, videos):
    cam = read_camchain(synth_rig_small / "camchain.yaml")
    rig = load_rig(synth_rig_small / "rig.yaml")
    vids = sorted(videos.glob("*.mp4"))
    here = detect_in_videos(vids, cam, rig)
    with make_executor(ExecutorConfig(executor="ray")) as ex:
        there = detect_in_videos(vids, cam, rig, executor=ex)
    assert len(here) == len(there) == 20 + 14 + 12    # every frame, in video order
    for a, b in zip(here, there):
        assert [d.tag_id for d in a] == [d.tag_id for d in b]
        for da, db in zip(a, b):
            assert (da.corners_px == db.corners_px).all()
