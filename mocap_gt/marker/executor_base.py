"""The executors' shared types (no Ray needed): what a task is, what it needs, what a lost one
returns, the base class, the batched progress report of a worker, and ``ExecutorConfig``.
:mod:`.executor` holds the local and process executors and ``make_executor``;
:mod:`.executor_ray` the Ray one, which imports this module and not :mod:`.executor` (that
imports it lazily: no cycle)."""
from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from typing import Any, Callable, Iterator

from ..core.errors import InputError

EXECUTORS = ("local", "processes", "ray")

OnProgress = Callable[[Any, str, int], None]   # (task key, kind, n) in the driver


@dataclass(frozen=True)
class TaskLost:
    """The outcome of a task that never finished: its worker (or node) died on every attempt."""

    reason: str


@dataclass(frozen=True)
class TaskResources:
    """What one task needs of a node (declared to Ray; the other executors ignore it)."""

    cpus: float = 1.0            # CPU cores
    memory: int | None = None    # bytes of RAM (None: not declared)


class Executor:
    """Runs tasks; a context manager (``close`` releases workers / the cluster connection)."""

    name = ""

    def map(self, fn: Callable, items: dict, on_progress: OnProgress | None = None,
            resources: dict | None = None) -> Iterator[tuple[Any, Any]]:
        """Run ``fn(item, report)`` for every ``items[key]``; yield ``(key, result)`` as each
        finishes. resources: key -> TaskResources (default: one CPU, memory undeclared)."""
        raise NotImplementedError

    def close(self):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class BatchedReport:
    """``report(kind, n)`` for a worker: frames summed and sent every ``every`` frames through
    ``send((kind, n))`` (one message per frame would swamp the channel); ``flush()`` at the end."""

    def __init__(self, send: Callable[[tuple], None], every: int = 10):
        self.send, self.every, self.pending = send, every, 0

    def __call__(self, kind: str, n: int):
        if kind != "frames":
            self.flush()
            self.send((kind, n))
            return
        self.pending += n
        if self.pending >= self.every:
            self.flush()

    def flush(self):
        if self.pending:
            self.send(("frames", self.pending))
            self.pending = 0


@dataclass(frozen=True)
class ExecutorConfig:
    """How ``process`` / ``rig calibrate`` run their per-video tasks (checked when made)."""

    executor: str | None = None    # "local" | "processes" | "ray"; None: processes if jobs > 1
    jobs: int = 1                  # worker processes of "processes"
    ray_address: str | None = None  # Ray cluster to join (None: RAY_ADDRESS, else a local Ray)
    ray_cpus: float | None = None  # CPUs declared per Ray task (None: 1)
    ray_memory_gb: float | None = None  # RAM declared per Ray task [GB] (None: estimated)
    max_retries: int = 2           # Ray: attempts after a worker died (then the task is lost)

    def __post_init__(self):
        if self.executor is not None and self.executor not in EXECUTORS:
            raise InputError(f"--executor must be one of {', '.join(EXECUTORS)}, got {self.executor!r}")
        if self.jobs < 1:
            raise InputError(f"--jobs must be >= 1, got {self.jobs}")
        ray_opts = (self.ray_address, self.ray_cpus, self.ray_memory_gb)
        if self.name != "ray":
            if ray_opts != (None, None, None):
                raise InputError("--ray-address / --ray-cpus / --ray-memory need --executor ray")
            return
        if self.jobs != 1:
            raise InputError("--jobs is for --executor processes: Ray runs as many tasks at once "
                             "as the cluster's CPUs allow (--ray-cpus per task)")
        if self.ray_cpus is not None and not self.ray_cpus > 0:
            raise InputError(f"--ray-cpus must be > 0, got {self.ray_cpus}")
        if self.ray_memory_gb is not None and not self.ray_memory_gb > 0:
            raise InputError(f"--ray-memory must be > 0, got {self.ray_memory_gb}")
        if self.max_retries < 0:
            raise InputError(f"--max-retries must be >= 0, got {self.max_retries}")
        if importlib.util.find_spec("ray") is None:
            raise InputError(_NO_RAY)

    @property
    def name(self) -> str:
        """The executor that runs: ``executor``, or by default processes when jobs > 1."""
        if self.executor is None:
            return "processes" if self.jobs > 1 else "local"
        return self.executor


_NO_RAY = '--executor ray needs Ray, which is not installed: pip install "mocap-gt[ray]"'
