"""Where the tasks of a batch run: in this process (``local``), in worker processes on this
machine (``processes``, ``--jobs N``) or on a Ray cluster (``ray``, :mod:`.executor_ray`, the
optional extra ``pip install "mocap-gt[ray]"``, imported only when chosen).

A task is ``fn(item, report) -> result``: ``fn`` a module-level function (pickled by name),
``item`` and the result picklable, ``report(kind, n)`` its progress: ``("start", expected
frames)`` once per attempt, then ``("frames", n_new)``. :meth:`Executor.map` runs the tasks and
yields ``(key, result)`` in the driver in completion order, so the driver alone does the
bookkeeping (manifest, log). A task whose worker died more often than the executor retries
yields ``(key, TaskLost(reason))``; an exception raised by ``fn`` itself is re-raised in the
driver (domain errors belong in the result).
"""
from __future__ import annotations

import contextlib
import importlib.util
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any, Callable, Iterator

from ..core.errors import InputError

NO_RAY = '--executor ray needs Ray, which is not installed: pip install "mocap-gt[ray]"'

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


class LocalExecutor(Executor):
    """Every task in this process, one after the other."""

    name = "local"

    def map(self, fn, items, on_progress=None, resources=None):
        for key, item in items.items():
            yield key, fn(item, _reporter(key, on_progress))


def _reporter(key, on_progress: OnProgress | None) -> Callable[[str, int], None]:
    if on_progress is None:
        return lambda kind, n: None
    return lambda kind, n: on_progress(key, kind, n)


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


# progress from worker processes: (key, kind, n) on a multiprocessing queue
_progress_q = None
_parent_pid: int | None = None


def parent_alive() -> bool:
    """False in a worker process whose parent (the run) is gone; True elsewhere."""
    return _parent_pid is None or os.getppid() == _parent_pid


def _watch_parent():
    """Worker thread: exit as soon as the parent process is gone (kill -9 of the run), so no
    worker finishes a scene into a dataset whose run has ended."""
    while True:
        time.sleep(0.25)
        if not parent_alive():
            os._exit(3)


def _init_worker(q, parent_pid: int | None = None):
    global _progress_q, _parent_pid
    # Ctrl-C reaches the whole process group: the driver stops the workers (no traceback here)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _progress_q, _parent_pid = q, parent_pid
    if parent_pid is not None:
        threading.Thread(target=_watch_parent, daemon=True, name="mocap-gt-parent-watch").start()


def _call_in_worker(fn, key, item):
    q = _progress_q
    report = BatchedReport(lambda msg: q.put((key, *msg)) if q is not None else None)
    res = fn(item, report)
    report.flush()
    return res


def _stop_pool(ex: ProcessPoolExecutor):
    """Stop a pool now (Ctrl-C, SIGTERM of the run, an error in the driver): pending tasks
    cancelled, running workers terminated (the pool would otherwise wait for their scenes)."""
    procs = list((getattr(ex, "_processes", None) or {}).values())
    ex.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(5)


class ProcessExecutor(Executor):
    """Tasks in ``jobs`` worker processes of this machine (spawned: no fork of a process with
    decoder/writer threads); progress through a queue pumped by a driver thread (not a
    Manager: no server process that could outlive the run). Workers ignore Ctrl-C, exit when
    the driver is gone and are terminated when the driver stops early."""

    name = "processes"

    def __init__(self, jobs: int):
        if jobs < 1:
            raise InputError(f"--jobs must be >= 1, got {jobs}")
        self.jobs = jobs

    def map(self, fn, items, on_progress=None, resources=None):
        ctx = mp.get_context("spawn")
        q = ctx.Queue()
        stop = threading.Event()

        def pump():
            while not stop.is_set() or not q.empty():
                try:
                    key, kind, n = q.get(timeout=0.1)
                except queue.Empty:
                    continue
                except (EOFError, OSError, ValueError):
                    return
                if on_progress is not None:
                    on_progress(key, kind, n)

        th = threading.Thread(target=pump, daemon=True)
        th.start()
        ex = ProcessPoolExecutor(max_workers=self.jobs, mp_context=ctx, initializer=_init_worker,
                                 initargs=(q, os.getpid()))
        try:
            futs = {ex.submit(_call_in_worker, fn, key, item): key for key, item in items.items()}
            for f in as_completed(futs):
                yield futs[f], f.result()
        except BaseException:   # GeneratorExit included: the driver stopped consuming
            _stop_pool(ex)
            raise
        else:
            ex.shutdown(wait=True)
        finally:
            stop.set()
            th.join()
            q.close()
            q.cancel_join_thread()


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
            raise InputError(NO_RAY)

    @property
    def name(self) -> str:
        """The executor that runs: ``executor``, or by default processes when jobs > 1."""
        if self.executor is None:
            return "processes" if self.jobs > 1 else "local"
        return self.executor
