"""Smooth seeded camera/target motions for the synthetic recordings.

All poses are 4x4 [m]; camera frames are OpenCV (x right, y down, z forward).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ..core.geometry import look_at, make_T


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


class Pulses:
    """Seeded sudden moves of a hand (jerks, brisk turns): events at Poisson times (``rate``
    [1/s]) over [0, duration] [s], each an amplitude vector (dims,) of length uniform in
    [lo, hi] (random direction, components scaled by ``weights``) reached within ``rise``
    [s] (smoothstep) and let go back to zero over ``decay`` [s]; ``times``: the events' times
    instead of drawn ones (a jolt of rotation with each jerk). Callable t [s] -> (dims,)."""

    def __init__(self, rng: np.random.Generator, rate: float, duration: float, dims: int,
                 lo: float, hi: float, rise: float, decay: float, weights=None, times=None):
        if times is None:
            n = int(rng.poisson(max(rate, 0.0) * max(duration, 0.0)))
            times = rng.uniform(0.0, max(duration, 1e-9), n)
        self.t0 = np.sort(np.asarray(times, float))
        n = len(self.t0)
        d = rng.normal(size=(n, dims)) * (np.ones(dims) if weights is None else np.asarray(weights, float))
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        self.amp = d * rng.uniform(lo, hi, size=(n, 1))
        self.rise, self.decay = float(rise), float(decay)
        self.dims = dims

    def __call__(self, t: float) -> np.ndarray:
        u = t - self.t0
        up = smoothstep(u / self.rise)
        down = 1.0 - smoothstep((u - self.rise) / self.decay)
        w = np.where(u < self.rise, up, down) * (u > 0)
        return (w[:, None] * self.amp).sum(0) if len(w) else np.zeros(self.dims)


@dataclass(frozen=True)
class WalkSettings:
    """A legged robot walking a loop on flat ground before a camera. The loop is an ellipse
    in the camera's ground direction: its near and far ends at distance[0] and distance[1]
    [m] from the camera's foot, half-width ``width`` [m]; one lap takes ``lap_s`` [s] at
    speed 1; gait: step frequency ``step_hz`` [Hz], body bob ``bob_m`` [m] (twice per step
    cycle), roll / pitch ``sway_deg`` [deg]."""

    distance: tuple[float, float] = (1.0, 6.0)
    width: float = 1.0
    lap_s: float = 16.0
    step_hz: float = 2.2
    bob_m: float = 0.012
    sway_deg: float = 2.0


def walking_robot(settings: WalkSettings, speed: float, ground_z: float, seed: int):
    """t [s] -> T_world_object (4, 4): the robot's base walking ``settings``' loop (world:
    ground plane z = 0, z up; the camera's foot at the origin, the loop along +x), its
    heading along its velocity, base at height ``ground_z`` [m] plus the gait's bob and
    sway. ``speed`` scales time (1: a lap in lap_s). Starts at the near end."""
    rng = np.random.default_rng(seed + 31)
    d0, d1 = (float(v) for v in settings.distance)
    c, a, b = 0.5 * (d0 + d1), 0.5 * (d1 - d0), float(settings.width)
    w = 2 * np.pi / settings.lap_s * speed
    sign = rng.choice([-1.0, 1.0])
    ph = rng.uniform(0, 2 * np.pi, 3)
    f = settings.step_hz * speed ** 0.5   # a faster robot steps a little faster, longer steps

    def T_world_object(t: float) -> np.ndarray:
        th = np.pi + w * t
        p = np.array([c + a * np.cos(th), sign * b * np.sin(th), 0.0])
        v = np.array([-a * np.sin(th), sign * b * np.cos(th)])
        yaw = np.arctan2(v[1], v[0])
        g = 2 * np.pi * f * t
        p[2] = ground_z + settings.bob_m * np.sin(2 * g + ph[0])
        sway = np.radians(settings.sway_deg)
        R = Rotation.from_euler("zyx", [yaw, 0.6 * sway * np.sin(2 * g + ph[1]),
                                        sway * np.sin(g + ph[2])]).as_matrix()
        return make_T(R, p)

    return T_world_object


@dataclass(frozen=True)
class HandheldSettings:
    """A person filming the walking robot with a hand-held camera. The person stands where
    a tripod would (the origin) and follows the robot: their position is ``follow`` times
    the robot's, ``lag_s`` [s] late, plus a wander of ``wander_m`` [m]; they hold the camera
    at ``height`` [m] (walking bob ``bob_m`` [m] at 2 Hz), aim at the cube with a wandering
    offset of ``aim_frac`` of the half field of view; hand shake ``shake_deg`` [deg] /
    ``shake_m`` [m]; jerks: about ``jerk_rate`` [1/s] sudden moves of jerk_mm [mm] within
    ``jerk_rise_s`` [s] with a rotation of jerk_deg [deg], let go over 0.4 s; brisk turns:
    ``turn_rate`` [1/s] re-aims of turn_deg [deg] within ``turn_rise_s`` [s], back over 1 s."""

    follow: float = 0.25
    lag_s: float = 0.8
    wander_m: float = 0.4
    height: float = 1.3
    bob_m: float = 0.02
    aim_frac: float = 0.25
    shake_deg: float = 0.3
    shake_m: float = 0.003
    jerk_rate: float = 0.3
    jerk_mm: tuple[float, float] = (40.0, 60.0)
    jerk_deg: tuple[float, float] = (1.0, 3.0)
    jerk_rise_s: float = 0.02
    turn_rate: float = 0.25
    turn_deg: tuple[float, float] = (10.0, 20.0)
    turn_rise_s: float = 0.25


def _jerk_times(rng, rate: float, duration: float, frame_period: float, rise: float) -> np.ndarray:
    """Jerk onsets: gaps uniform in [0.5, 1.5] / rate [s]; each rise lies within one frame
    interval (so the step between two frames is the whole jerk, as a real one looks)."""
    if rate <= 0:
        return np.zeros(0)
    t, out = rng.uniform(0.3, 1.0 / rate), []
    while t < duration:
        k = np.floor(t / frame_period)
        out.append(k * frame_period + rng.uniform(0.0, max(frame_period - rise, 0.0)))
        t += rng.uniform(0.5, 1.5) / rate
    return np.array(out)


def handheld_camera(settings: HandheldSettings, robot, aim_offset, speed: float, half_fov: float,
                    duration: float, seed: int, frame_period: float = 1.0 / 30.0):
    """t [s] -> T_world_cam (4, 4) of the person following ``robot`` (t -> T_world_object,
    world as :func:`walking_robot`), aiming at ``aim_offset`` (3,) [m] in the object frame
    (the cube). ``speed`` scales the person's and the aim's time (the same path, faster: the
    robot's speed must be the same); shake and jerks are the hand's own and do not scale.
    half_fov [rad]: half the horizontal field of view; duration [s]: span of the events;
    frame_period [s]: the video's, so that each jerk's rise falls between two frames."""
    rng = np.random.default_rng(seed + 57)
    s = settings
    n_w, n_aim = SmoothNoise(rng, 2, 0.03, 0.12), SmoothNoise(rng, 3, 0.1, 0.5)
    shake_r, shake_t = SmoothNoise(rng, 3, 2.0, 8.0), SmoothNoise(rng, 3, 2.0, 8.0)
    jerk_t = Pulses(rng, 0.0, duration, 3, s.jerk_mm[0] * 1e-3, s.jerk_mm[1] * 1e-3,
                    s.jerk_rise_s, 0.4, weights=(1.0, 1.0, 0.4),
                    times=_jerk_times(rng, s.jerk_rate, duration, frame_period, s.jerk_rise_s))
    jerk_r = Pulses(rng, 0.0, duration, 3, np.radians(s.jerk_deg[0]), np.radians(s.jerk_deg[1]),
                    s.jerk_rise_s, 0.4, times=jerk_t.t0)
    turns = Pulses(rng, s.turn_rate * speed, duration, 2, np.radians(s.turn_deg[0]),
                   np.radians(s.turn_deg[1]), s.turn_rise_s / speed, 1.0 / speed, weights=(1.0, 0.3))
    step = 2.0 * speed ** 0.5
    aim_local = np.asarray(aim_offset, float)

    def T_world_cam(t: float) -> np.ndarray:
        ts = t * speed
        T_wo = robot(t)
        aim = T_wo[:3, :3] @ aim_local + T_wo[:3, 3]
        q = s.follow * robot(t - s.lag_s / speed)[:3, 3]
        q[:2] += s.wander_m * np.tanh(n_w(ts))
        eye = np.array([q[0], q[1], s.height + s.bob_m * np.sin(2 * np.pi * step * t)])
        Tw = look_at(eye, aim)
        a, tr = n_aim(ts), turns(t)
        off = Rotation.from_rotvec([s.aim_frac * half_fov * np.tanh(a[0]) + tr[1],
                                    1.4 * s.aim_frac * half_fov * np.tanh(a[1]) + tr[0],
                                    np.radians(4.0) * a[2]]).as_matrix()
        Tw = Tw @ make_T(off, np.zeros(3))
        return jitter(Tw, np.radians(s.shake_deg) * shake_r(t) + jerk_r(t),
                      s.shake_m * shake_t(t) + jerk_t(t))

    return T_world_cam


def tripod_camera(distance, height: float, aim_height: float):
    """T_world_cam (4, 4) of a camera on a tripod at the origin, ``height`` [m] above the
    ground, aimed along +x at the middle of the robot's loop (distance (near, far) [m]) at
    ``aim_height`` [m]."""
    mid = 0.5 * (float(distance[0]) + float(distance[1]))
    return look_at([0.0, 0.0, height], [mid, 0.0, aim_height])
