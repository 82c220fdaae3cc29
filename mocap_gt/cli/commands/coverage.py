"""Plots of how the camera saw the object.

Writes OUT/coverage.png (camera directions on the viewing sphere in the object frame, the share
of 72 equal-area sphere cells seen, histograms of camera distance [m] and of tags used per frame
from scene_quality.json) and OUT/coverage.json (the numbers). DATASET may also be one scene folder.
A dataset of several objects: one object per run, --obj-id N.
"""
from __future__ import annotations

from pathlib import Path


def add_arguments(p):
    p.add_argument("dataset", type=Path, help="BOP dataset folder or scene folder")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--split", default=None, help="only scenes of this split folder (default: all)")
    p.add_argument("--obj-id", type=int, default=None,
                   help="the object to summarise (needed when the dataset labels several)")


def run(args) -> int:
    from ...io import bop
    from ...tools import coverage
    from ...core.errors import InputError

    cov = coverage.compute(args.dataset, args.split, args.obj_id)
    if not len(cov.distances):
        raise InputError("no labelled frames: nothing to plot", file=args.dataset)
    s = cov.summary()
    coverage.plot(cov, args.out / "coverage.png", title=f"{args.dataset.name}: {s['n_labelled']} labelled "
                                                        f"of {s['n_frames']} frames")
    bop.save_json(args.out / "coverage.json", s, int_keys_sorted=False)
    d = s["distance_m"]
    print(f"{s['n_labelled']} labelled of {s['n_frames']} frames; sphere coverage {100 * s['sphere_coverage']:.0f}%; "
          f"distance {d['min']:.2f}..{d['max']:.2f} m (median {d['median']:.2f}); "
          f"tags per frame {s['tags_per_frame'] or 'unknown'} -> {args.out}")
    return 0
