"""Joint-space collection plan: nested sweeps of the wrist axes, axes 1-3 at a home pose.

Three nested loops, axis 4 outermost, axis 6 innermost; every range includes its stop value when
the step lands on it. Defaults are those of the original work (motor pulses).
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ..io.fileio import atomic_write

# (start, stop, step) [pulses] of axes 4, 5, 6 in the original work
DEFAULT_RANGES = ((-40_000, 40_000, 4_000), (-40_000, 60_000, 4_000), (0, 100_000, 10_000))
MAX_PLAN_ROWS = 1_000_000  # far above any real session (the default plan has 5,346 poses)


@dataclass(frozen=True)
class AxisRange:
    """Sweep of one axis [pulses]: start, stop (inclusive when reached), step > 0."""

    start: int
    stop: int
    step: int

    def values(self) -> np.ndarray:
        if self.step <= 0:
            raise InputError(f"step must be > 0, got {self.step}", key="step")
        if self.stop < self.start:
            raise InputError(f"stop {self.stop} < start {self.start}", key="stop")
        n = (self.stop - self.start) // self.step + 1
        return self.start + self.step * np.arange(n, dtype=np.int64)


def make_plan(home_pulses, ranges=DEFAULT_RANGES) -> np.ndarray:
    """Pulse targets (N, 6) int64: axes 1-3 = home_pulses[:3], axes 4/5/6 swept (4 outer, 6 inner)."""
    home = np.asarray(home_pulses, np.int64).reshape(6)
    r4, r5, r6 = (r if isinstance(r, AxisRange) else AxisRange(*map(int, r)) for r in ranges)
    counts = [(r.stop - r.start) // r.step + 1 if r.step > 0 and r.stop >= r.start else 1
              for r in (r4, r5, r6)]
    if counts[0] * counts[1] * counts[2] > MAX_PLAN_ROWS:
        raise InputError(f"the sweeps give {counts[0]} x {counts[1]} x {counts[2]} poses, more than "
                         f"{MAX_PLAN_ROWS}; use larger steps")
    v4, v5, v6 = r4.values(), r5.values(), r6.values()
    g4, g5, g6 = np.meshgrid(v4, v5, v6, indexing="ij")  # ij + C order = axis 6 varies fastest
    n = g4.size
    plan = np.tile(home, (n, 1))
    plan[:, 3], plan[:, 4], plan[:, 5] = g4.ravel(), g5.ravel(), g6.ravel()
    return plan


def write_plan(path: str | Path, plan: np.ndarray):
    """CSV with header ``step,a1..a6`` [pulses]."""
    path = Path(path)
    if path.is_dir():
        raise InputError("is a folder; give the plan CSV file", file=path)
    with atomic_write(path) as f:
        w = csv.writer(f)
        w.writerow(["step"] + [f"a{i}" for i in range(1, 7)])
        for i, row in enumerate(np.asarray(plan, np.int64)):
            w.writerow([i] + [int(v) for v in row])


def read_plan(path: str | Path) -> np.ndarray:
    """Pulse targets (N, 6) from a plan CSV written by :func:`write_plan`."""
    path = Path(path)
    if not path.exists():
        raise InputError("plan not found", file=path)
    try:
        with open(path, newline="") as f:
            text = f.read()
    except UnicodeDecodeError:
        raise InputError("not a text (CSV) file", file=path) from None
    reader = csv.DictReader(text.splitlines())
    cols = [f"a{i}" for i in range(1, 7)]
    if reader.fieldnames is None or any(c not in reader.fieldnames for c in cols):
        raise InputError("plan CSV needs columns a1..a6", file=path)
    rows = []
    for n, r in enumerate(reader):
        try:
            rows.append([int(r[c]) for c in cols])
        except (TypeError, ValueError):
            raise InputError("pulse values must be integers", file=path, line=n + 2) from None
    if not rows:
        raise InputError("plan has no rows", file=path)
    return np.asarray(rows, np.int64)


def describe_plan(plan: np.ndarray) -> str:
    """Count and per-axis ranges, one line each."""
    plan = np.asarray(plan)
    lines = [f"{len(plan)} targets"]
    for a in range(6):
        v = np.unique(plan[:, a])
        step = int(np.min(np.diff(v))) if len(v) > 1 else 0
        lines.append(f"axis {a + 1}: {int(v.min())} .. {int(v.max())} pulses, {len(v)} values"
                     + (f", step {step}" if step else ""))
    return "\n".join(lines)
