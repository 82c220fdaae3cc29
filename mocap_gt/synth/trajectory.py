"""Smooth seeded camera/target motions for the synthetic recordings.

All poses are 4x4 [m]; camera frames are OpenCV (x right, y down, z forward).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ..core.geometry import make_T


class SmoothNoise:
    """A smooth random signal of ``dims`` channels, each a sum of ``terms`` sinusoids with
    random frequencies in [f_min, f_max] [Hz] and phases, scaled to unit RMS (values mostly
    in [-2, 2]). Callable on a time t [s] -> (dims,)."""

    def __init__(self, rng: np.random.Generator, dims: int, f_min: float, f_max: float,
                 terms: int = 5):
        self.f = rng.uniform(f_min, f_max, size=(dims, terms))
        self.phase = rng.uniform(0, 2 * np.pi, size=(dims, terms))
        self.amp = rng.uniform(0.5, 1.0, size=(dims, terms))
        self.amp /= np.sqrt(0.5 * (self.amp ** 2).sum(1, keepdims=True))

    def __call__(self, t: float) -> np.ndarray:
        return (self.amp * np.sin(2 * np.pi * self.f * t + self.phase)).sum(1)




def smoothstep(u):
    """Ease-in/out of u in [0, 1] (zero velocity at both ends)."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


class KeyframePath:
    """Poses through keyframes: eased (smoothstep) position and slerped rotation between
    consecutive keyframes, so the motion pauses at each keyframe like a hand-held sweep.

    times: (K,) increasing [s]; poses: (K, 4, 4). Callable on t [s] -> (4, 4).
    """

    def __init__(self, times, poses):
        self.times = np.asarray(times, float)
        self.poses = np.asarray(poses, float)
        self.slerps = [Slerp([0.0, 1.0], Rotation.from_matrix(self.poses[k:k + 2, :3, :3]))
                       for k in range(len(self.times) - 1)]

    def __call__(self, t: float) -> np.ndarray:
        k = int(np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2))
        t0, t1 = self.times[k], self.times[k + 1]
        u = float(smoothstep((t - t0) / (t1 - t0)))
        R = self.slerps[k]([u]).as_matrix()[0]
        p = (1 - u) * self.poses[k, :3, 3] + u * self.poses[k + 1, :3, 3]
        return make_T(R, p)


def jitter(T: np.ndarray, rot_rad: np.ndarray, trans_m: np.ndarray) -> np.ndarray:
    """T (4, 4) followed by a small motion (rotation vector rot_rad (3,), translation (3,))
    in its own frame (a hand's shake of a held camera)."""
    return T @ make_T(Rotation.from_rotvec(rot_rad).as_matrix(), trans_m)
