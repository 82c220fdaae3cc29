"""Driver interface for a robot controller and a camera, and the collection loop.

A real controller plugs in by implementing :class:`ArmDriver` (e.g. over Yaskawa's High Speed
Ethernet Server / MotoPlus, a ROS action, or a vendor SDK) and a camera by :class:`CameraTrigger`.
The loop :func:`collect` only talks to these two interfaces:

    for every plan row: driver.move_to(pulses) -> driver.wait_until_arrived(timeout_s)
                        -> T_base_ee = driver.read_pose() -> image = camera.trigger()
                        -> images/<im_id:06d>.png + a row of poses.csv

A real driver for ``mocap-gt arm collect --driver MODULE:FACTORY`` is a module with a function
``FACTORY(options: str) -> (ArmDriver, CameraTrigger)`` (``options`` is ``--driver-options``, e.g.
a host address); the command calls ``driver.close()`` at the end. Implementation notes:
``move_to`` must not block; ``wait_until_arrived`` should return only when the controller reports
"in position" and the arm is still (vibration blurs images and shifts poses), so also use
``--settle``; ``read_pose`` must return the pose of the same tool frame for every target (the
controller's flange or TCP, consistently), converted to metres (see
:func:`mocap_gt.arm.robot.euler_matrix` for the controller's Rx/Ry/Rz).

``poses.csv`` is a pose log in the format of :func:`mocap_gt.arm.robot.read_pose_log`
(x, y, z [mm], rx, ry, rz [deg], default z-y-x Euler convention, plus the commanded and the read
pulses), so ``mocap-gt arm label`` reads it directly.
"""
from __future__ import annotations

import abc
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ..core.errors import ProcessingError
from .robot import PoseLogWriter


class ArmDriver(abc.ABC):
    """A 6-axis arm controller. All poses are T_base_ee (4, 4) [m] of the controller's tool frame."""

    @abc.abstractmethod
    def move_to(self, pulses: np.ndarray) -> None:
        """Start a joint move to a target (6,) [motor pulses, axes 1..6]; returns at once."""

    @abc.abstractmethod
    def wait_until_arrived(self, timeout_s: float) -> bool:
        """Block until the arm is in position and still (True) or the timeout [s] passed (False)."""

    @abc.abstractmethod
    def read_pulses(self) -> np.ndarray:
        """Current joint feedback (6,) [pulses]."""

    @abc.abstractmethod
    def read_pose(self) -> np.ndarray:
        """Current Cartesian pose of the tool in the robot base, T_base_ee (4, 4) [m]."""

    def close(self) -> None:
        """Release the connection (servo off is the caller's business)."""


class CameraTrigger(abc.ABC):
    """A camera taking one still on request."""

    @abc.abstractmethod
    def trigger(self) -> np.ndarray:
        """Expose one frame now and return it, (H, W, 3) uint8 BGR or (H, W) uint8."""


@dataclass(frozen=True)
class CollectionResult:
    out_dir: Path
    pose_log: Path
    n_captured: int
    skipped: tuple[int, ...]  # plan steps where the arm did not arrive


def collect(driver: ArmDriver, camera: CameraTrigger, plan: np.ndarray, out_dir: str | Path, *,
            timeout_s: float = 30.0, settle_s: float = 0.0, progress: bool = True,
            max_skipped: int | None = None) -> CollectionResult:
    """Visit every pulse target of ``plan`` (N, 6), capture and record; see the module docstring.

    Steps where the arm does not arrive within ``timeout_s`` are skipped (and reported); more than
    ``max_skipped`` of them (default: all) raise ProcessingError. ``settle_s``: wait after arrival.
    Images go to out_dir/images/, the log to out_dir/poses.csv.partial, row by row, renamed to
    out_dir/poses.csv when the loop ends (an interrupted run keeps its rows in the .partial file).
    """
    out_dir = Path(out_dir)
    img_dir = out_dir / "images"
    img_dir.mkdir(parents=True, exist_ok=True)
    plan = np.asarray(plan, np.int64).reshape(-1, 6)
    log = out_dir / "poses.csv"
    writer = PoseLogWriter(log, images=True, pulses=True)
    ids, skipped = [], []
    done = False
    try:
        for step, target in enumerate(tqdm(plan, desc="collect", unit="pose", disable=not progress)):
            driver.move_to(target)
            if not driver.wait_until_arrived(timeout_s):
                skipped.append(step)
                if max_skipped is not None and len(skipped) > max_skipped:
                    raise ProcessingError(f"arm did not arrive at {len(skipped)} targets (last: step {step})")
                continue
            if settle_s > 0:
                time.sleep(settle_s)
            T = np.asarray(driver.read_pose(), float)
            pulses = np.asarray(driver.read_pulses())
            img = camera.trigger()
            name = f"{step:06d}.png"
            if not cv2.imwrite(str(img_dir / name), img):
                raise ProcessingError("cannot write image", frame=step)
            writer.write(step, T, name, pulses)
            ids.append(step)
        done = True
    finally:
        # an interrupted loop keeps its rows in poses.csv.partial
        writer.close(complete=done and bool(ids))
    if not ids:
        raise ProcessingError("no pose was captured")
    return CollectionResult(out_dir, log, len(ids), tuple(skipped))
