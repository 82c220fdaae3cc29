"""One run at a time per dataset: ``DATASET/.mocap-gt.lock`` holds the pid of the run writing it.

Two runs into one dataset would delete each other's temporary scenes and interleave manifest
writes; the second one is refused with the holder's pid. A lock left by a run that died (kill -9,
power loss) is stale and taken over: on POSIX the lock is an ``flock`` on the file, which the
kernel releases when its holder dies, so a stale lock is detected without trusting the pid (pids
are reused); elsewhere the pid written in the file is checked for a live process.
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path

from ..core.errors import InputError
from ..io.fileio import pid_alive

try:
    import fcntl
except ImportError:  # Windows
    fcntl = None

LOCK_NAME = ".mocap-gt.lock"


def _read_pid(path: Path) -> int | None:
    try:
        return int(path.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


class DatasetLock:
    """Context manager holding ``DATASET/.mocap-gt.lock``; InputError when another live run holds it."""

    def __init__(self, dataset: Path, command: str = "process"):
        self.path = Path(dataset) / LOCK_NAME
        self.command = command
        self._fd: int | None = None

    def _busy(self, pid: int | None) -> InputError:
        who = f"process {pid}" if pid else "another process"
        return InputError(f"dataset is in use by {who} (a {self.command} run on the same folder); "
                          f"wait for it to finish, or delete {LOCK_NAME} if that process is gone",
                          file=self.path.parent)

    def acquire(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if fcntl is not None:
            while True:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:
                    os.close(fd)
                    raise self._busy(_read_pid(self.path)) from None
                try:   # the holder may have unlinked the file between our open and flock
                    if os.stat(self.path).st_ino == os.fstat(fd).st_ino:
                        break
                except FileNotFoundError:
                    pass
                os.close(fd)
        else:
            while True:
                try:
                    fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
                    break
                except FileExistsError:
                    pid = _read_pid(self.path)
                    if pid is not None and pid_alive(pid):
                        raise self._busy(pid) from None
                    with contextlib.suppress(FileNotFoundError):
                        os.unlink(self.path)   # stale: its holder is gone
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd
        return self

    def release(self):
        if self._fd is None:
            return
        with contextlib.suppress(OSError):
            os.unlink(self.path)   # before unlocking: a waiting run never sees our pid
        with contextlib.suppress(OSError):
            os.close(self._fd)     # releases the flock
        self._fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()
