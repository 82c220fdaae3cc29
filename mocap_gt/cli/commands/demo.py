"""Run the whole product on built-in synthetic recordings.

calibration recording -> calibrate -> two robot recordings -> process -> rig calibrate ->
split --blur-validation -> verify-laser -> eval on perturbed predictions -> export -> coverage,
then a table of the figures and a Markdown summary with the plots (DIR/summary.md).
Sizes are chosen to finish in a few minutes on a 2-core machine (see --quick / --full).
"""
from __future__ import annotations


def add_arguments(p):
    p.add_argument("--out", default="demo_out", help="output folder (default: ./demo_out)")
    p.add_argument("--resolution", default="1920x1080",
                   help="recording resolution WxH [px] (default 1920x1080; the benchmarks use 3840x2160)")
    p.add_argument("--frames", type=int, default=150, help="frames per robot recording (default 150)")
    p.add_argument("--seed", type=int, default=1, help="random seed of the synthetic world (default 1)")
    p.add_argument("--keep", action="store_true", help="do not empty --out first (every stage still runs and overwrites its own files)")


def run(args) -> int:
    from ..demo import run_demo
    return run_demo(args)
