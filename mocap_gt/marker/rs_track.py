"""Rolling-shutter helpers of the track refit (``PoseTracker.refine_rolling_shutter``): the
camera-frame twist of a frame from its neighbours' poses, and the per-frame refit of the cube's
velocity across the image where its rows' shear shows it. Free functions over plain lists so
that the tracker (fusion.py) stays readable; the method itself lives there.
"""
from __future__ import annotations

import numpy as np

from ..core import geometry as geo
from ..core import pnp

# a refit has 8 unknowns (pose, 2 velocities): one tag's 4 corners (8 numbers) fit them exactly
# and hand the corners' noise to the pose (tripod-rs 4K, 1-2 m single-tag frames: 0.5-1 mm moves;
# docs/decisions/rolling-shutter.md); two tags over-determine it
RS_REFIT_MIN_CORNERS = 8
RS_SHEAR_NOISE = 10.0  # fit a frame's velocity when its prior's shear over the rows >= this x corner noise


def neighbour_twist(times: list[float], poses: list, i: int, history_s: float) -> np.ndarray | None:
    """Twist (6,) [rad/s, m/s] in the camera frame at frame i from the poses (4, 4) [m] of its
    neighbours (the previous and the next frame with a pose, each within ``history_s`` [s] of
    ``times[i]``): the five-point central difference when the two frames on each side are
    evenly spaced (:func:`_five_point`), else the central difference, else one-sided with
    frame i's own pose, else None."""
    t = times[i]
    prev = next((j for j in range(i - 1, -1, -1) if poses[j] is not None), None)
    nxt = next((j for j in range(i + 1, len(times)) if poses[j] is not None), None)
    prev = prev if prev is not None and 0 < t - times[prev] <= history_s else None
    nxt = nxt if nxt is not None and 0 < times[nxt] - t <= history_s else None
    a, b = (prev if prev is not None else i), (nxt if nxt is not None else i)
    if a == b or poses[a] is None or poses[b] is None:
        return None
    if prev is not None and nxt is not None:
        five = _five_point(times, poses, i, prev, nxt)
        if five is not None:
            return five
    return geo.se3_log(poses[b] @ geo.invert(poses[a])) / (times[b] - times[a])


def _five_point(times, poses, i, prev, nxt) -> np.ndarray | None:
    """(8 L1 - L2) / (12 h), L_k = Log(T(+k) T(-k)^-1), with frames prev / nxt at -+h and the
    frames at -+2h, or None when those are missing or unevenly spaced (> 10 % of h). The
    central difference is off by ~(w h)^2 / 6 of a motion of angular frequency w: 7 % of the
    walking robot's 3 Hz sway at 30 fps (tripod-rs 4K, single-tag frames: 40 mm/s across the
    image, docs/decisions/rolling-shutter.md); this one by ~(w h)^4 / 30 (0.5 %), for 1.35x the
    noise of the poses."""
    h = times[nxt] - times[i]
    if abs((times[i] - times[prev]) - h) > 0.1 * h or prev < 1 or nxt + 1 >= len(times):
        return None
    p2, n2 = prev - 1, nxt + 1
    if (poses[p2] is None or poses[n2] is None or abs(times[prev] - times[p2] - h) > 0.1 * h
            or abs(times[n2] - times[nxt] - h) > 0.1 * h):
        return None
    L1 = geo.se3_log(poses[nxt] @ geo.invert(poses[prev]))
    L2 = geo.se3_log(poses[n2] @ geo.invert(poses[p2]))
    return (8.0 * L1 - L2) / (12.0 * h)


def refit_velocity(poses: list, twists: list, corners: list) -> None:
    """Poses (4, 4) [m] and twists (6,) (lists, changed in place) refitted with the cube's
    velocity across the image free (``pnp.refine_rs_velocity``) where its rows span enough
    read-out time to show it: the track's central differences average the motion over +-1
    frame and miss the hand's shake and jerks within it. ``corners[i]``: frame i's
    (obj (N, 3) [m, cube frame], norm (N, 2) [normalised image], dt (N,) [s from mid read-out])
    or None. Prior: the track's own spread of that velocity's change from one frame to the next
    (robust sigma per axis [m/s]); corner noise: the track's median RMS residual. A frame is
    refitted only when the shear that prior allows over its corners' rows is at least
    ``RS_SHEAR_NOISE`` x the corner noise (else the fit would chase the corners' noise;
    measured: docs/decisions/rolling-shutter.md)."""
    idx = [i for i in range(len(poses)) if twists[i] is not None and corners[i] is not None]
    vel = {i: np.cross(twists[i][:3], poses[i][:3, 3]) + twists[i][3:] for i in idx}
    dv = np.array([vel[i + 1][:2] - vel[i][:2] for i in idx if i + 1 in vel])
    if len(dv) < 5:
        return
    sigma_v = np.maximum(1.4826 * np.median(np.abs(dv - np.median(dv, 0)), 0), 1e-3)
    rms = [np.sqrt(pnp.rs_rss(poses[i], *corners[i], twists[i]) / len(corners[i][0])) for i in idx]
    sigma = max(float(np.median(rms)), 1e-9)     # [normalised units]
    for i in idx:
        obj, norm, dt = corners[i]
        if len(obj) < RS_REFIT_MIN_CORNERS:
            continue
        shear = float(np.linalg.norm(sigma_v)) * float(np.ptp(dt)) / max(poses[i][2, 3], 1e-3)
        if shear < RS_SHEAR_NOISE * sigma:
            continue
        poses[i], twists[i] = pnp.refine_rs_velocity(poses[i], obj, norm, dt, twists[i], sigma, sigma_v)
