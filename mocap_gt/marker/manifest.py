"""The bookkeeping of a ``process`` dataset folder: which scenes are finished, what may be deleted.

``DATASET/manifest.json`` lists the finished scenes with the hash of their inputs and a
fingerprint of their files (count + a cheap checksum: every file's name and size, the full
content of the scene's JSON files), so a rerun skips a scene only when its inputs are unchanged
AND its files are still the ones written (deleted frames or a truncated ``scene_gt.json`` are
redone). Nothing outside the names this project writes is ever deleted: a scene folder holding
other files is refused, not replaced; the leftovers removed at start-up are the temporary
folders ``.tmp-<scene>-<pid>`` / ``.old-<scene>-<pid>`` of processes that are gone.
"""
from __future__ import annotations

import hashlib
import os
import re
import shutil
import socket
from pathlib import Path

from ..core.errors import InputError, show_path
from ..io.bop import load_json, save_json
from ..io.fileio import pid_alive
from .lock import LOCK_NAME
from .options import VideoResult

MANIFEST = "manifest.json"
SCENE_JSON = ("scene_camera.json", "scene_gt.json", "scene_gt_info.json", "scene_quality.json",
              "scene_source.json")
_SCENE_SUBDIRS = {"rgb": re.compile(r"^\d{6}\.(png|jpg)$"),
                  "mask": re.compile(r"^\d{6}_\d{6}\.png$"),
                  "mask_visib": re.compile(r"^\d{6}_\d{6}\.png$")}
_SCENE_NAME = re.compile(r"^\d{6}$")
# tmp_dir (.tmp-<scene>-<host>-<pid>) and install_scene (.old-<scene>-<pid>) names
_LEFTOVER = re.compile(r"^\.(tmp|old)-(\d{6})-(?:([A-Za-z0-9_.]+)-)?(\d+)$")
_HOST = re.sub(r"[^A-Za-z0-9_.]", "_", socket.gethostname())
_DATASET_FILES = {MANIFEST, LOCK_NAME, "camera.json", "models"}
_ATOMIC_TMP = re.compile(r"^\..+\.tmp$")                   # fileio.atomic_write leftovers


def scene_path(dataset: Path, scene: str) -> Path:
    return Path(dataset) / scene


def tmp_dir(dataset: Path, scene: str, pid: int | None = None) -> Path:
    """The temporary folder a scene is written into before it is renamed into place:
    ``.tmp-<scene id>-<host>-<pid>`` (unique across the nodes of a cluster)."""
    split, sid = scene.split("/")
    return Path(dataset) / split / f".tmp-{sid}-{_HOST}-{os.getpid() if pid is None else pid}"


def remove_tmp_dirs(dataset: Path, scene: str):
    """Every temporary folder of ``scene`` (left by an attempt whose worker died); only names
    of the ``tmp_dir`` pattern."""
    split, sid = scene.split("/")
    d = Path(dataset) / split
    if d.is_dir():
        for p in d.glob(f".tmp-{sid}-*"):
            m = _LEFTOVER.match(p.name)
            if m and m.group(1) == "tmp" and p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)


def foreign_entries(scene_dir: Path, limit: int = 3) -> list[Path]:
    """Up to ``limit`` entries of a scene folder that this project does not write (a user's
    files): such a folder must never be replaced."""
    out: list[Path] = []
    for p in sorted(Path(scene_dir).iterdir()):
        pat = _SCENE_SUBDIRS.get(p.name)
        if p.name in SCENE_JSON and p.is_file() and not p.is_symlink():
            continue
        if _ATOMIC_TMP.match(p.name) and p.is_file():
            continue
        if pat is not None and p.is_dir() and not p.is_symlink():
            out += [q for q in sorted(p.iterdir())
                    if not (pat.match(q.name) and q.is_file() and not q.is_symlink())][:limit]
        else:
            out.append(p)
        if len(out) >= limit:
            break
    return out[:limit]


def scene_fingerprint(scene_dir: Path) -> dict:
    """{"files": count, "checksum": sha256 hex} of a scene folder: every file's relative path and
    size, plus the full content of the scene JSON files (small; images by size only, so the
    check stays cheap for thousands of frames)."""
    scene_dir = Path(scene_dir)
    h = hashlib.sha256(b"mocap-gt scene v1\n")
    n = 0
    for root, dirs, files in os.walk(scene_dir):
        dirs.sort()
        for name in sorted(files):
            p = Path(root) / name
            rel = p.relative_to(scene_dir).as_posix()
            try:
                size = p.stat().st_size
            except OSError:
                size = -1
            h.update(f"{rel}\0{size}\n".encode())
            n += 1
    for name in SCENE_JSON:
        p = scene_dir / name
        if p.is_file():
            with open(p, "rb") as f:
                while b := f.read(1 << 20):
                    h.update(b)
    return {"files": n, "checksum": h.hexdigest()}


def clean_leftovers(split_dir: Path) -> list[Path]:
    """Remove the temporary scene folders of processes that are gone (a killed run); only
    names of the form ``.tmp-NNNNNN-HOST-PID`` / ``.old-NNNNNN-PID`` whose PID is not alive
    (call with the dataset lock held)."""
    removed = []
    if not Path(split_dir).is_dir():
        return removed
    for p in Path(split_dir).iterdir():
        m = _LEFTOVER.match(p.name)
        if m is None or not p.is_dir() or p.is_symlink():
            continue
        host, pid = m.group(3), int(m.group(4))
        # under the dataset lock a folder of another host is a dead run's (no pid check there)
        if (host in (None, _HOST)) and (pid == os.getpid() or pid_alive(pid)):
            continue
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p)
    return removed


def check_output_folder(dataset: Path):
    """InputError unless ``dataset`` is absent, empty, or a mocap-gt dataset (has a manifest, or
    holds only what ``process`` writes): a run never writes into, or cleans up in, a user's
    folder."""
    dataset = Path(dataset)
    if not dataset.exists():
        return
    if not dataset.is_dir():
        raise InputError("output exists and is not a folder", file=dataset)
    if (dataset / MANIFEST).is_file():
        return
    for p in sorted(dataset.iterdir()):
        if p.name in _DATASET_FILES or _ATOMIC_TMP.match(p.name):
            continue
        if p.is_dir() and not p.is_symlink():
            for q in sorted(p.iterdir()):
                if _LEFTOVER.match(q.name):
                    continue
                if _SCENE_NAME.match(q.name) and q.is_dir() and not q.is_symlink():
                    foreign = foreign_entries(q, 1)
                    if not foreign:
                        continue
                    q = foreign[0]
                raise _not_a_dataset(dataset, q)
            continue
        raise _not_a_dataset(dataset, p)


def _not_a_dataset(dataset: Path, example: Path) -> InputError:
    return InputError(f"output folder is not empty and not a mocap-gt dataset (no {MANIFEST}; e.g. "
                      f"{show_path(example.relative_to(dataset))}): nothing is written or deleted "
                      "there; choose a new or empty folder", file=dataset, key="--out")


class Manifest:
    """DATASET/manifest.json: finished scenes -> {video, input_hash, files, checksum, result};
    ``models_sha256``: the object model of DATASET/models. Atomic writes."""

    def __init__(self, dataset: Path):
        self.dataset = Path(dataset)
        self.path = self.dataset / MANIFEST
        self.data = {"version": 1, "scenes": {}}
        if self.path.exists():
            d = load_json(self.path, keys_to_int=False)
            if not isinstance(d, dict) or not isinstance(d.get("scenes"), dict):
                raise InputError("not a mocap-gt manifest (no 'scenes')", file=self.path)
            self.data = d

    def status(self, scene: str, ihash: str) -> tuple[dict | None, str | None]:
        """(entry, None) when the scene is finished with these inputs and its files are intact;
        (None, why) when it must be (re)done: why is None for a new scene or changed inputs, a
        message when the files on disk are not the ones written."""
        e = self.data["scenes"].get(scene)
        if not isinstance(e, dict) or e.get("input_hash") != ihash:
            return None, None
        d = scene_path(self.dataset, scene)
        if not (d / "scene_gt.json").is_file():
            return None, "finished earlier but its files are gone: redone"
        fp = scene_fingerprint(d)
        if "checksum" not in e:
            return None, "finished by an older version without a file checksum: redone"
        if fp["files"] != e.get("files") or fp["checksum"] != e["checksum"]:
            return None, (f"files changed since it was finished ({fp['files']} files, "
                          f"{e.get('files')} written): redone")
        return e, None

    def finished(self, scene: str, ihash: str, dataset: Path | None = None) -> dict | None:
        return self.status(scene, ihash)[0]

    def has(self, scene: str) -> bool:
        return scene in self.data["scenes"]

    def remove(self, scene: str):
        if self.data["scenes"].pop(scene, None) is not None:
            self.save()

    def add(self, scene: str, ihash: str, result: VideoResult):
        fp = scene_fingerprint(scene_path(self.dataset, scene))
        self.data["scenes"][scene] = {"video": result.video, "input_hash": ihash, **fp,
                                      "result": result.to_dict()}
        self.save()

    @property
    def models_sha256(self) -> str | None:
        return self.data.get("models_sha256")

    def set_models(self, sha: str):
        self.data["models_sha256"] = sha
        self.save()

    def save(self):
        save_json(self.path, self.data)
