"""Arguments shared by the commands that run one task per video (``process``, ``rig calibrate``):
--jobs, --executor and the Ray options."""
from __future__ import annotations

import argparse


def add_executor_arguments(p: argparse.ArgumentParser):
    """--jobs, --executor and the Ray options: where the per-video tasks run."""
    g = p.add_argument_group("where the videos run")
    g.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="videos processed in parallel, one process each (default: 1)")
    g.add_argument("--executor", choices=("local", "processes", "ray"), default=None,
                   help="local: one video after the other in this process; processes: --jobs "
                        "worker processes on this machine (the default when --jobs > 1); ray: one "
                        "Ray task per video on a Ray cluster (pip install \"mocap-gt[ray]\"). On "
                        "a cluster of several machines the Ray workers read the inputs and write "
                        "the output themselves, so these must be on storage every node sees at "
                        "the same path (a shared filesystem, e.g. NFS); the run is refused when a "
                        "node cannot see them")
    g.add_argument("--ray-address", metavar="ADDR", default=None,
                   help="Ray cluster to join, e.g. 10.0.0.5:6379 or ray://head:10001 (default: "
                        "$RAY_ADDRESS, else a cluster started on this machine with `ray start`, "
                        "else a local Ray sized to this machine, stopped at the end)")
    g.add_argument("--ray-cpus", type=float, default=None, metavar="N",
                   help="CPUs declared per Ray task (default: 1)")
    g.add_argument("--ray-memory", type=float, default=None, metavar="GB",
                   help="memory declared per Ray task [GB] (default for process: estimated from "
                        "the video's resolution, ~0.8 GB at 3840x2160)")
    g.add_argument("--ray-max-retries", type=int, default=2, metavar="N",
                   help="a Ray task whose worker or node died is retried up to N times, then its "
                        "video is reported as failed (default: 2)")


def executor_config(args):
    """The ExecutorConfig of the parsed --executor / --jobs / --ray-* arguments."""
    from ...marker.executor import ExecutorConfig

    return ExecutorConfig(executor=args.executor, jobs=args.jobs,
                          ray_address=args.ray_address, ray_cpus=args.ray_cpus,
                          ray_memory_gb=args.ray_memory, max_retries=args.ray_max_retries)
