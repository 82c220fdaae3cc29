"""Train / validation split of a dataset's labelled frames into BOP-style target lists.

Two protocols:

* ``sequential`` (the ANYmal protocol): per scene, the labelled frames in frame order; the first
  ``train_fraction`` (default 70%) train, the rest validation, so validation is a later, unseen
  stretch of each recording (no near-duplicate neighbouring frames across the split).
* ``random`` (the robot-arm protocol, e.g. 2400 / 600): a seeded random draw over the labelled
  frames of all scenes together, by counts or by fraction.

Only labelled frames become targets (an unlabelled frame has no ground truth to train or score).
Target entries are BOP's ``{scene_id, im_id, obj_id, inst_count}`` plus ``split`` (the folder the
scene is in, since a dataset may have several split folders): one per object labelled in the
frame; frames are split whole (all objects of a frame in the same part).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ..io import bop
from ..io.fileio import atomic_write


@dataclass(frozen=True)
class Target:
    split: str        # folder of the scene, e.g. "train"
    scene_id: int
    im_id: int
    obj_ids: tuple = (bop.OBJ_ID,)   # the objects labelled in the frame (one target entry each)

    def to_dicts(self) -> list[dict]:
        """The frame's BOP target entries, one per labelled object."""
        return [{"scene_id": self.scene_id, "im_id": self.im_id, "obj_id": int(o),
                 "inst_count": 1, "split": self.split} for o in self.obj_ids]


@dataclass(frozen=True)
class Split:
    train: tuple      # Target, sorted
    val: tuple


def labelled_frames(dataset: Path, split: str | None = None) -> dict:
    """{scene folder: {im_id: (obj_id, ...)}} of the frames where any object is labelled (im_id
    sorted; the frame's labelled objects, sorted) for the scenes of a dataset. A frame is split
    as a whole: all its objects go to the same part."""
    if not Path(dataset).is_dir():
        raise InputError("dataset folder not found", file=dataset)
    scenes = bop.list_scenes(dataset, split)
    if not scenes:
        raise InputError("no scenes found" + (f" in split folder '{split}'" if split else ""), file=dataset)
    out = {}
    for sd in scenes:
        try:
            int(sd.name)
        except ValueError:
            raise InputError("scene folder name is not a number", file=sd) from None
        objects = bop.read_scene(sd).objects
        out[sd] = {im: tuple(sorted({o for o, _ in objects[im]})) for im in sorted(objects)}
    return out


def _target(sd: Path, im: int, frames: dict) -> Target:
    return Target(sd.parent.name, int(sd.name), int(im), frames[sd][im])


def sequential_split(frames: dict, train_fraction: float = 0.7) -> Split:
    """First ``train_fraction`` of each scene's labelled frames (rounded to nearest) train, rest val."""
    if not 0.0 < train_fraction < 1.0:
        raise InputError(f"train fraction must be in (0, 1), got {train_fraction}", key="--train-fraction")
    train, val = [], []
    for sd, ims in frames.items():
        ims = sorted(ims)
        n_train = int(round(train_fraction * len(ims)))
        train += [_target(sd, i, frames) for i in ims[:n_train]]
        val += [_target(sd, i, frames) for i in ims[n_train:]]
    return Split(tuple(train), tuple(val))


def random_split(frames: dict, seed: int, train_count: int | None = None, val_count: int | None = None,
                 train_fraction: float | None = None) -> Split:
    """Seeded random split over all scenes. Counts (either may be None = all the rest) or a fraction."""
    pool = [_target(sd, i, frames) for sd, ims in frames.items() for i in sorted(ims)]
    n = len(pool)
    if train_count is None and val_count is None:
        if train_fraction is None:
            train_fraction = 0.8
        if not 0.0 < train_fraction < 1.0:
            raise InputError(f"train fraction must be in (0, 1), got {train_fraction}", key="--train-fraction")
        train_count = int(round(train_fraction * n))
        val_count = n - train_count
    for name, c in (("--train-count", train_count), ("--val-count", val_count)):
        if c is not None and c < 0:
            raise InputError(f"must be >= 0, got {c}", key=name)
    if train_count is None:
        train_count = n - val_count
    if val_count is None:
        val_count = n - train_count
    if train_count + val_count > n or train_count < 0 or val_count < 0:
        raise InputError(f"{train_count} train + {val_count} validation frames requested but the dataset "
                         f"has only {n} labelled frames", key="--train-count")
    order = np.random.default_rng(seed).permutation(n)
    key = lambda t: (t.split, t.scene_id, t.im_id)
    train = sorted((pool[i] for i in order[:train_count]), key=key)
    val = sorted((pool[i] for i in order[train_count:train_count + val_count]), key=key)
    return Split(tuple(train), tuple(val))


def write_split(split: Split, out_dir: Path) -> list[Path]:
    """Write train_targets.json / val_targets.json and train.txt / val.txt (lines
    ``<split>/<scene_id:06d>/<im_id:06d>``). Each file is written atomically."""
    out_dir = Path(out_dir)
    written = []
    for name, targets in (("train", split.train), ("val", split.val)):
        p = out_dir / f"{name}_targets.json"
        bop.save_json(p, [d for t in targets for d in t.to_dicts()])
        txt = out_dir / f"{name}.txt"
        with atomic_write(txt) as f:
            f.write("".join(f"{t.split}/{t.scene_id:06d}/{t.im_id:06d}\n" for t in targets))
        written += [p, txt]
    return written


def val_frames_by_scene(split: Split, dataset: Path) -> dict:
    """{scene folder: [im_id, ...]} of the validation part."""
    out: dict = {}
    for t in split.val:
        out.setdefault(Path(dataset) / t.split / f"{t.scene_id:06d}", []).append(t.im_id)
    return out
