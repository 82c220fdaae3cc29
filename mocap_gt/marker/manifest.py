"""DATASET/manifest.json: the scenes a ``process`` run finished, with the hash of their inputs."""
from __future__ import annotations

from pathlib import Path

from ..core.errors import InputError
from ..io.bop import load_json, save_json
from .options import VideoResult

MANIFEST = "manifest.json"


def scene_path(dataset: Path, scene: str) -> Path:
    return Path(dataset) / scene


class Manifest:
    """DATASET/manifest.json: finished scenes -> {video, input_hash, result}. Atomic writes."""

    def __init__(self, dataset: Path):
        self.path = Path(dataset) / MANIFEST
        self.data = {"version": 1, "scenes": {}}
        if self.path.exists():
            d = load_json(self.path, keys_to_int=False)
            if not isinstance(d, dict) or not isinstance(d.get("scenes"), dict):
                raise InputError("not a mocap-gt manifest (no 'scenes')", file=self.path)
            self.data = d

    def finished(self, scene: str, ihash: str, dataset: Path) -> dict | None:
        e = self.data["scenes"].get(scene)
        if e and e.get("input_hash") == ihash and (scene_path(dataset, scene) / "scene_gt.json").exists():
            return e
        return None

    def remove(self, scene: str):
        if self.data["scenes"].pop(scene, None) is not None:
            self.save()

    def add(self, scene: str, ihash: str, result: VideoResult):
        self.data["scenes"][scene] = {"video": result.video, "input_hash": ihash,
                                      "result": result.to_dict()}
        self.save()

    def save(self):
        save_json(self.path, self.data)
