"""Driver interface for a robot controller and a camera, and the collection loop.

A real controller plugs in by implementing :class:`ArmDriver` (e.g. over Yaskawa's High Speed
Ethernet Server / MotoPlus, a ROS action, or a vendor SDK) and a camera by :class:`CameraTrigger`.
The loop :func:`collect` only talks to these two interfaces:

    for every plan row: driver.move_to(pulses) -> driver.wait_until_arrived(timeout_s)
                        -> T_base_ee = driver.read_pose() -> image = camera.trigger()
                        -> images/<im_id:06d>.png + a row of poses.csv

``poses.csv`` is a pose log in the format of :func:`mocap_gt.arm.robot.read_pose_log`
(x, y, z [mm], rx, ry, rz [deg], default z-y-x Euler convention, plus the commanded and the read
pulses), so ``mocap-gt arm label`` reads it directly.
"""
from __future__ import annotations

import abc
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import ProcessingError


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
    Images go to out_dir/images/, the log to out_dir/poses.csv (written when the loop ends).
    """
    import time

    from tqdm import tqdm

    from .robot import write_pose_log
    out_dir = Path(out_dir)
    img_dir = out_dir / "images"
    img_dir.mkdir(parents=True, exist_ok=True)
    plan = np.asarray(plan, np.int64).reshape(-1, 6)
    ids, names, Ts, fb, skipped = [], [], [], [], []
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
        ids.append(step)
        names.append(name)
        Ts.append(T)
        fb.append(pulses)
    if not Ts:
        raise ProcessingError("no pose was captured")
    log = out_dir / "poses.csv"
    write_pose_log(log, np.asarray(Ts), im_ids=ids, images=names, pulses=np.asarray(fb))
    return CollectionResult(out_dir, log, len(ids), tuple(skipped))
