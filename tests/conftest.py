"""Shared fixtures: small synthetic recordings made once per test session with the real CLI.

``synth_rig_small``: ``mocap-gt synth rig --resolution 640x360 --frames 20`` -> a folder with
video.mp4, camchain.yaml, rig.yaml, gt.json (see docs/architecture.md). Read-only: copy what a
test wants to modify.
"""
from __future__ import annotations

from pathlib import Path

import pytest

from mocap_gt.cli import main


def _synth_rig(out: Path, *extra: str) -> Path:
    rc = main(["synth", "rig", "--out", str(out), *extra])
    assert rc == 0, f"mocap-gt synth rig failed with exit code {rc}"
    for name in ("video.mp4", "camchain.yaml", "rig.yaml", "gt.json"):
        assert (out / name).exists(), f"synth rig did not write {name}"
    return out


@pytest.fixture(scope="session")
def synth_rig_small(tmp_path_factory) -> Path:
    """A 640x360, 20-frame tag-cube recording, object 0.7-1.3 m from the camera (read-only)."""
    return _synth_rig(tmp_path_factory.mktemp("synth_rig_small") / "rec",
                      "--resolution", "640x360", "--frames", "20", "--distance", "0.7,1.3")


@pytest.fixture(scope="session")
def processed_small(synth_rig_small, tmp_path_factory) -> Path:
    """A dataset of ``synth_rig_small`` at 160x90, every 4th frame (read-only)."""
    out = tmp_path_factory.mktemp("processed_small") / "ds"
    rc = main(["process", str(synth_rig_small / "video.mp4"), "--camera", str(synth_rig_small / "camchain.yaml"),
               "--rig", str(synth_rig_small / "rig.yaml"), "--out", str(out), "--no-progress",
               "--size", "160x90", "--stride", "4"])
    assert rc == 0
    return out
