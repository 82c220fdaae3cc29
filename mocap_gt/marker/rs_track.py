"""Rolling-shutter helpers of the track refit (``PoseTracker.refine_rolling_shutter``): the
camera-frame twist of a frame from its neighbours' poses, and the per-frame refit of the cube's
velocity across the image where its rows' shear shows it. Free functions over plain lists so
that the tracker (fusion.py) stays readable; the method itself lives there.
"""
from __future__ import annotations

import numpy as np

from ..core import geometry as geo
from ..core import pnp

RS_SHEAR_NOISE = 10.0  # fit a frame's velocity when its prior's shear over the rows >= this x corner noise


def neighbour_twist(times: list[float], poses: list, i: int, history_s: float) -> np.ndarray | None:
    """Twist (6,) [rad/s, m/s] in the camera frame at frame i from the poses (4, 4) [m] of its
    neighbours (the previous and the next frame with a pose, each within ``history_s`` [s] of
    ``times[i]``): central difference, else one-sided with frame i's own pose, else None."""
    t = times[i]
    prev = next((j for j in range(i - 1, -1, -1) if poses[j] is not None), None)
    nxt = next((j for j in range(i + 1, len(times)) if poses[j] is not None), None)
    prev = prev if prev is not None and 0 < t - times[prev] <= history_s else None
    nxt = nxt if nxt is not None and 0 < times[nxt] - t <= history_s else None
    a, b = (prev if prev is not None else i), (nxt if nxt is not None else i)
    if a == b or poses[a] is None or poses[b] is None:
        return None
    return geo.se3_log(poses[b] @ geo.invert(poses[a])) / (times[b] - times[a])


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
        shear = float(np.linalg.norm(sigma_v)) * float(np.ptp(dt)) / max(poses[i][2, 3], 1e-3)
        if shear < RS_SHEAR_NOISE * sigma:
            continue
        poses[i], twists[i] = pnp.refine_rs_velocity(poses[i], obj, norm, dt, twists[i], sigma, sigma_v)
