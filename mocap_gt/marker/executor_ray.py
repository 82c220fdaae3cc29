"""The Ray executor (``--executor ray``): one Ray task per item, submitted from the driver.

Imported only when chosen (the optional extra ``pip install "mocap-gt[ray]"``). Without an
address it joins the cluster named by ``RAY_ADDRESS`` or started on this machine by
``ray start``, else starts a local Ray sized to the machine (and stops it at the end). Each
task declares its CPUs and memory (:class:`~.executor_base.TaskResources`); a task whose worker or
node dies is retried by Ray up to ``max_retries`` times, then reported as
:class:`~.executor_base.TaskLost`. Progress comes back through a small actor (:class:`_Inbox`) that
the tasks send to without waiting and the driver drains while it waits for results. (Not
``ray.util.queue.Queue``: its ``put`` waits for the actor, and a task blocked in ``ray.get``
lends its CPU to the scheduler, so more tasks than CPUs would run at once.)

Workers read the inputs and write into the output folder themselves, so on a cluster of several
machines those paths must be on storage every node sees (a shared filesystem):
:func:`check_shared_storage` runs a probe task on every node that is not the driver's and
refuses the run when a node cannot see them (or runs another mocap-gt version).
"""
from __future__ import annotations

import logging
import os
import socket
import uuid
from pathlib import Path

import ray
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from .. import __version__
from ..core.errors import InputError
from .executor_base import BatchedReport, Executor, ExecutorConfig, TaskLost, TaskResources

_POLL_S = 0.2          # how often the driver drains the progress inbox while it waits [s]
_PROBE_TIMEOUT_S = 300  # a node that cannot start a probe worker in this time is an error


@ray.remote(num_cpus=0)
class _Inbox:
    """Progress messages of every task, drained by the driver."""

    def __init__(self):
        self.msgs: list = []

    def put(self, msg):
        self.msgs.append(msg)

    def drain(self) -> list:
        out, self.msgs = self.msgs, []
        return out


@ray.remote
def _run_remote(fn, key, item, inbox):
    last = []

    def send(msg):   # fire and forget: a task never blocks on its progress
        last[:] = [inbox.put.remote((key, *msg))]

    report = BatchedReport(send)
    res = fn(item, report)
    report.flush()
    if last:   # calls from one caller run in order: the last one done = all delivered
        try:
            ray.get(last[0])
        except ray.exceptions.RayError:
            pass   # progress is best effort; it never fails the task
    return res


def probe_paths(marker: str, token: str, paths: list[str]) -> list[str]:
    """On one node: what is wrong with the shared paths (empty: nothing). ``marker`` is a file
    the driver wrote into the output folder holding ``token`` (None: no output folder);
    ``paths`` must exist."""
    problems = []
    try:
        seen = Path(marker).read_text() if marker else token
    except OSError:
        seen = None
    if seen != token:
        problems.append(f"{Path(marker).parent}: the output folder is not the driver's (not on "
                        "shared storage)")
    problems += [f"{p}: not found" for p in paths if not os.path.exists(p)]
    return problems


@ray.remote(num_cpus=0)
def _probe_remote(marker, token, paths):
    return socket.gethostname(), __version__, probe_paths(marker, token, paths)


def _cluster_nodes() -> list[dict]:
    return [n for n in ray.nodes() if n.get("Alive") and n.get("Resources", {}).get("CPU", 0) > 0]


def check_shared_storage(out_dir: Path | None, paths=(), *, force: bool = False):
    """InputError unless every CPU node of the cluster sees ``out_dir`` (the driver's folder,
    by a marker file written here; None: not checked) and ``paths``, and runs this mocap-gt
    version. Nodes are probed when some node is not the driver's (always with ``force``)."""
    nodes = _cluster_nodes()
    try:
        here = ray.get_runtime_context().get_node_id()
    except Exception:  # noqa: BLE001 - a Ray Client driver is on no node
        here = None
    if not force and all(n["NodeID"] == here for n in nodes):
        return
    token = uuid.uuid4().hex
    marker = None
    if out_dir is not None:
        out_dir = Path(out_dir).absolute()
        out_dir.mkdir(parents=True, exist_ok=True)
        marker = out_dir / f".mocap-gt-probe-{token}"
        marker.write_text(token)
    try:
        refs = [_probe_remote.options(scheduling_strategy=NodeAffinitySchedulingStrategy(
                    n["NodeID"], soft=False)).remote(marker and str(marker), token, [str(Path(p).absolute()) for p in paths])
                for n in nodes]
        try:
            answers = ray.get(refs, timeout=_PROBE_TIMEOUT_S)
        except ray.exceptions.GetTimeoutError:
            raise InputError(f"a Ray node did not run a probe task within {_PROBE_TIMEOUT_S} s") from None
    finally:
        if marker is not None:
            marker.unlink(missing_ok=True)
    for n, (host, version, problems) in zip(nodes, answers):
        where = f"Ray node {host} ({n.get('NodeManagerAddress')})"
        if version != __version__:
            raise InputError(f"{where} runs mocap-gt {version}, the driver {__version__}: install "
                             "the same version on every node")
        if problems:
            raise InputError(f"{where}: {problems[0]} -- with several machines the inputs and "
                             "the output must be on storage every node sees (a shared filesystem)")


def _lost_reason(e: Exception) -> str:
    kind = type(e).__name__
    first = str(e).strip().splitlines()[0] if str(e).strip() else ""
    return f"{kind}: {first}" if first else kind


class RayExecutor(Executor):
    """Tasks on a Ray cluster (see the module docstring)."""

    name = "ray"

    def __init__(self, cfg: ExecutorConfig, out_dir=None, inputs: tuple = ()):
        self.cfg = cfg
        self._owns = not ray.is_initialized()
        if self._owns:
            try:
                ray.init(address=cfg.ray_address, include_dashboard=False,
                         logging_level=logging.WARNING)
            except (ConnectionError, ValueError, RuntimeError) as e:
                where = cfg.ray_address or os.environ.get("RAY_ADDRESS") or "a local Ray"
                raise InputError(f"cannot start or join {where}: {e}") from None
        self._pending: dict = {}
        try:
            check_shared_storage(out_dir, inputs)
        except BaseException:
            self.close()
            raise

    def _declared(self, r: TaskResources | None) -> TaskResources:
        """A task's resources: --ray-cpus / --ray-memory when given win over the estimate."""
        r = r or TaskResources()
        cpus = self.cfg.ray_cpus if self.cfg.ray_cpus is not None else r.cpus
        mem = int(self.cfg.ray_memory_gb * 1e9) if self.cfg.ray_memory_gb is not None else r.memory
        return TaskResources(cpus, mem)

    def _check_fits(self, r: TaskResources):
        nodes = _cluster_nodes()
        cpus = max((n["Resources"].get("CPU", 0) for n in nodes), default=0)
        mem = max((n["Resources"].get("memory", 0) for n in nodes), default=0)
        if r.cpus > cpus:
            raise InputError(f"--ray-cpus {r.cpus:g}: no Ray node has that many CPUs (largest: {cpus:g})")
        if r.memory and r.memory > mem:
            raise InputError(f"a task needs {r.memory / 1e9:.1f} GB of memory, no Ray node has that "
                             f"much (largest: {mem / 1e9:.1f} GB): set --ray-memory")

    def map(self, fn, items, on_progress=None, resources=None):
        resources = {k: self._declared((resources or {}).get(k)) for k in items}
        for r in set(resources.values()):
            self._check_fits(r)
        inbox = _Inbox.remote()
        try:
            for key, item in items.items():
                r = resources[key]
                opts = {"num_cpus": r.cpus, "max_retries": self.cfg.max_retries,
                        "retry_exceptions": False}
                if r.memory:
                    opts["memory"] = int(r.memory)
                self._pending[_run_remote.options(**opts).remote(fn, key, item, inbox)] = key
            while self._pending:
                done, _ = ray.wait(list(self._pending), num_returns=len(self._pending),
                                   timeout=_POLL_S)
                self._drain(inbox, on_progress)
                for ref in done:
                    key = self._pending.pop(ref)
                    yield key, self._result(ref)
            self._drain(inbox, on_progress)
        finally:
            self._cancel()
            try:
                ray.kill(inbox)
            except Exception:  # noqa: BLE001 - already gone with the cluster
                pass

    @staticmethod
    def _result(ref):
        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as e:   # raised by fn itself: a bug, re-raised
            raise e.as_instanceof_cause() from None
        except ray.exceptions.RayError as e:       # worker/node died on every attempt
            return TaskLost(_lost_reason(e))

    @staticmethod
    def _drain(inbox, on_progress):
        try:
            msgs = ray.get(inbox.drain.remote())
        except ray.exceptions.RayError:   # progress is best effort
            return
        for key, kind, n in msgs:
            if on_progress is not None:
                on_progress(key, kind, n)

    def _cancel(self):
        for ref in list(self._pending):
            try:
                ray.cancel(ref, force=True)
            except Exception:  # noqa: BLE001 - already finished or its worker gone
                pass
        self._pending.clear()

    def close(self):
        self._cancel()
        if self._owns and ray.is_initialized():
            ray.shutdown()
            self._owns = False

