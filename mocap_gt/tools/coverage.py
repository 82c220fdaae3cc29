"""How the camera saw the object: viewpoints on a sphere, distances, tags per frame.

Per labelled frame the camera position in the object frame is p = -R^T t (from T_cam_object);
its direction p/|p| is a point on the unit viewing sphere and |p| the distance. Sphere coverage is
the share of 72 equal-area cells (12 azimuth x 6 bands of equal height z = sin(elevation)) holding
at least one viewpoint. Tags per frame come from scene_quality.json's ``tags`` list (the
pipeline's key; with several objects the object's own record in ``objects``); frames without
it are counted as unknown. A dataset of several objects is summarised per object (``obj_id``).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import numpy as np

from ..core.errors import InputError
from ..io import bop
from ..io.fileio import save_figure

N_AZ, N_Z = 12, 6


@dataclass(frozen=True)
class Coverage:
    """directions (N, 3) unit vectors, object frame; distances (N,) [m]; tags_per_frame: counts of
    frames by number of tags used ({n_tags: n_frames}); n_frames: all frames seen."""

    directions: np.ndarray
    distances: np.ndarray
    tags_per_frame: dict
    n_frames: int
    n_tags_unknown: int

    @property
    def cells(self) -> np.ndarray:
        """(N_Z, N_AZ) counts of viewpoints per equal-area cell."""
        d = self.directions
        az = np.mod(np.arctan2(d[:, 1], d[:, 0]), 2 * np.pi)
        ia = np.minimum((az / (2 * np.pi) * N_AZ).astype(int), N_AZ - 1)
        iz = np.minimum(((d[:, 2] + 1.0) / 2.0 * N_Z).astype(int), N_Z - 1)
        c = np.zeros((N_Z, N_AZ), int)
        np.add.at(c, (iz, ia), 1)
        return c

    def summary(self) -> dict:
        d = self.distances
        elev = np.degrees(np.arcsin(np.clip(self.directions[:, 2], -1, 1))) if len(d) else np.zeros(0)
        return {"n_frames": self.n_frames, "n_labelled": int(len(d)),
                "sphere_coverage": float((self.cells > 0).mean()) if len(d) else 0.0,
                "sphere_cells": f"{N_Z} z-bands x {N_AZ} azimuth sectors, equal area",
                "distance_m": ({"min": float(d.min()), "median": float(np.median(d)), "max": float(d.max())}
                               if len(d) else None),
                "elevation_deg": ({"min": float(elev.min()), "max": float(elev.max())} if len(d) else None),
                "tags_per_frame": {str(k): v for k, v in sorted(self.tags_per_frame.items())},
                "n_tags_unknown": self.n_tags_unknown}


def compute(dataset: Path, split: str | None = None, obj_id: int | None = None) -> Coverage:
    """Coverage of the labelled frames of a dataset (or of one split folder) for one object
    (``obj_id``; None: the dataset's only object, InputError when it labels several)."""
    dataset = Path(dataset)
    if not dataset.is_dir():
        raise InputError("dataset folder not found", file=dataset)
    scenes = [dataset] if (dataset / "scene_gt.json").exists() else bop.list_scenes(dataset, split)
    if not scenes:
        raise InputError("no scenes found" + (f" in split folder '{split}'" if split else ""), file=dataset)
    dirs, dist, tags, n, unknown = [], [], {}, 0, 0
    read = [bop.read_scene(sd) for sd in scenes]
    ids = sorted({o for sc in read for o in sc.obj_ids})
    if obj_id is None and len(ids) > 1:
        raise InputError(f"the dataset labels objects {', '.join(map(str, ids))}: choose one with --obj-id",
                         file=dataset, key="--obj-id")
    obj_id = obj_id if obj_id is not None else (ids[0] if ids else bop.OBJ_ID)
    for sc in read:
        for im in sc.im_ids:
            n += 1
            q = sc.quality.get(im)
            if isinstance(q, dict) and isinstance(q.get("objects"), list):   # several objects
                q = next((e for e in q["objects"] if isinstance(e, dict) and e.get("obj_id") == obj_id), None)
            if isinstance(q, dict) and isinstance(q.get("tags"), list):
                k = len(q["tags"])
                tags[k] = tags.get(k, 0) + 1
            else:
                unknown += 1
            T = dict(sc.objects.get(im, ())).get(obj_id)
            if T is None:
                continue
            p = -T[:3, :3].T @ T[:3, 3]
            r = float(np.linalg.norm(p))
            if r <= 0:
                continue
            dirs.append(p / r)
            dist.append(r)
    return Coverage(np.array(dirs).reshape(-1, 3), np.array(dist), tags, n, unknown)


def plot(cov: Coverage, path: Path, title: str = ""):
    """PNG with the viewing sphere (3D), the equal-area cell counts, distance and tag histograms."""
    matplotlib.use("Agg")

    fig = plt.figure(figsize=(12, 9), dpi=100)
    ax = fig.add_subplot(2, 2, 1, projection="3d")
    u, v = np.mgrid[0:2 * np.pi:25j, 0:np.pi:13j]
    ax.plot_wireframe(np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v), color="0.8", lw=0.4)
    d = cov.directions
    if len(d):
        ax.scatter(d[:, 0], d[:, 1], d[:, 2], c=cov.distances, s=6, cmap="viridis")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    ax.set_box_aspect((1, 1, 1))
    ax.set_title("camera directions in the object frame")
    ax2 = fig.add_subplot(2, 2, 2)
    im = ax2.imshow(cov.cells, origin="lower", aspect="auto", extent=(0, 360, -1, 1), cmap="magma")
    fig.colorbar(im, ax=ax2, label="frames")
    ax2.set_xlabel("azimuth [deg]")
    ax2.set_ylabel("z = sin(elevation)")
    ax2.set_title(f"equal-area cells: {100 * cov.summary()['sphere_coverage']:.0f}% seen")
    ax3 = fig.add_subplot(2, 2, 3)
    if len(cov.distances):
        ax3.hist(cov.distances, bins=30)
    ax3.set_xlabel("camera distance [m]")
    ax3.set_ylabel("frames")
    ax4 = fig.add_subplot(2, 2, 4)
    if cov.tags_per_frame:
        ks = sorted(cov.tags_per_frame)
        ax4.bar(ks, [cov.tags_per_frame[k] for k in ks])
        ax4.set_xticks(ks)
    else:
        ax4.text(0.5, 0.5, "no tag data (scene_quality.json 'tags')", ha="center", va="center",
                 transform=ax4.transAxes)
    ax4.set_xlabel("tags used per frame")
    ax4.set_ylabel("frames")
    fig.suptitle(title or f"{len(cov.distances)} labelled of {cov.n_frames} frames")
    fig.tight_layout()
    save_figure(fig, path, plt.close)
