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


def neighbour_twist(times: list[float], poses: list, i: int, history_s: float,
                    at_s: float = 0.0) -> np.ndarray | None:
    """Twist (6,) [rad/s, m/s] in the camera frame at time ``times[i] + at_s`` from the poses
    (4, 4) [m] of frame i and its neighbours (the previous and the next frame with a pose, each
    within ``history_s`` [s] of ``times[i]``): the derivative of the polynomial through the
    logs of the evenly spaced frames i-2..i+2 that are there (:func:`_stencil_twist`), else the
    difference of the previous and next frame, else one-sided with frame i's own pose, else
    None. at_s: the time of the cube's rows from frame i's time (the pose fit holds the
    twist constant over them only; taken at frame i's time it is off by the acceleration over
    at_s: tripod-rs 4K, exact corners, 0.03-0.33 mm at the label against 0.002-0.03 mm,
    docs/decisions/rolling-shutter.md)."""
    t = times[i]
    prev = next((j for j in range(i - 1, -1, -1) if poses[j] is not None), None)
    nxt = next((j for j in range(i + 1, len(times)) if poses[j] is not None), None)
    prev = prev if prev is not None and 0 < t - times[prev] <= history_s else None
    nxt = nxt if nxt is not None and 0 < times[nxt] - t <= history_s else None
    a, b = (prev if prev is not None else i), (nxt if nxt is not None else i)
    if a == b or poses[a] is None or poses[b] is None:
        return None
    if prev is not None and nxt is not None and poses[i] is not None:
        tw = _stencil_twist(times, poses, i, prev, nxt, at_s)
        if tw is not None:
            return tw
    return geo.se3_log(poses[b] @ geo.invert(poses[a])) / (times[b] - times[a])


def _stencil_twist(times, poses, i, prev, nxt, at_s) -> np.ndarray | None:
    """d/dt at times[i] + at_s of the polynomial through X_k = Log(T_{i+k} T_i^-1), k over the
    evenly spaced frames -2..2 around i (prev / nxt at -+h; the outer pair only when both are
    there: the five-point central difference, off by ~(w h)^4 / 30 of a motion of angular
    frequency w against (w h)^2 / 6 for the +-1 frame difference: 0.5 % vs 7 % of the walking
    robot's 3 Hz sway at 30 fps, for 1.35x the poses' noise), or None when prev / nxt are
    not one frame interval h away (10 %)."""
    h = times[nxt] - times[i]
    if abs((times[i] - times[prev]) - h) > 0.1 * h:
        return None
    ks = [-1, 0, 1]
    p2, n2 = prev - 1, nxt + 1
    if (p2 >= 0 and n2 < len(times) and poses[p2] is not None and poses[n2] is not None
            and abs(times[prev] - times[p2] - h) <= 0.1 * h and abs(times[n2] - times[nxt] - h) <= 0.1 * h):
        ks = [-2, -1, 0, 1, 2]
    frame = {-2: p2, -1: prev, 0: i, 1: nxt, 2: n2}
    Ti = geo.invert(poses[i])
    X = np.array([geo.se3_log(poses[frame[k]] @ Ti) for k in ks])         # (n, 6)
    # the interpolating polynomial's derivative at x = at_s / h (nodes at the integers ks)
    V = np.vander(np.array(ks, float), len(ks), increasing=True)          # (n, n)
    x = float(at_s) / h
    d = np.array([j * x ** (j - 1) if j else 0.0 for j in range(len(ks))])
    w = np.linalg.solve(V.T, d)                                            # weights per node
    return (w @ X) / h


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
