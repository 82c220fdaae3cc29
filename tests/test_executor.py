"""mocap_gt.marker.executor: the executors' contract (no Ray needed) and the config checks."""
from __future__ import annotations

import importlib.util

import pytest

from mocap_gt.cli import main
from mocap_gt.core.errors import InputError
from mocap_gt.marker.executor import (BatchedReport, ExecutorConfig, LocalExecutor,
                                      ProcessExecutor, make_executor)


def _square(item, report):
    """A task: reports a start and item frames one by one, returns item squared."""
    report("start", item)
    for _ in range(item):
        report("frames", 1)
    return item * item


@pytest.mark.parametrize("executor", [LocalExecutor(), ProcessExecutor(2)], ids=["local", "processes"])
def test_map_yields_every_key_with_its_result_and_progress(executor):
    items = {f"k{n}": n for n in (3, 12, 25)}
    seen: dict = {}

    def on_progress(key, kind, n):
        seen.setdefault(key, []).append((kind, n))

    with executor as ex:
        out = dict(ex.map(_square, items, on_progress))
    assert out == {k: n * n for k, n in items.items()}
    for k, n in items.items():
        assert seen[k][0] == ("start", n)
        assert sum(m for kind, m in seen[k][1:] if kind == "frames") == n


def test_batched_report_sums_frames():
    sent = []
    r = BatchedReport(sent.append, every=10)
    r("start", 25)
    for _ in range(25):
        r("frames", 1)
    r.flush()
    assert sent == [("start", 25), ("frames", 10), ("frames", 10), ("frames", 5)]


def test_config_checks():
    assert ExecutorConfig().name == "local" and ExecutorConfig(jobs=3).name == "processes"
    assert isinstance(make_executor(ExecutorConfig()), LocalExecutor)
    with pytest.raises(InputError, match="--jobs must be >= 1"):
        ExecutorConfig(jobs=0)
    with pytest.raises(InputError, match="need --executor ray"):
        ExecutorConfig(jobs=2, ray_address="10.0.0.5:6379")
    with pytest.raises(InputError, match="--executor must be one of"):
        ExecutorConfig(executor="dask")


def test_missing_ray_is_one_line_naming_the_extra(monkeypatch, synth_rig_small, tmp_path, capsys):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ray" else real(name, *a))
    rec = synth_rig_small
    rc = main(["process", str(rec / "video.mp4"), "--camera", str(rec / "camchain.yaml"), "--rig",
               str(rec / "rig.yaml"), "--out", str(tmp_path / "ds"), "--executor", "ray"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert 'pip install "mocap-gt[ray]"' in err
    assert not (tmp_path / "ds").exists()   # refused before any work
