"""Fixed-interval smoothing of a pose track on SE(3), with ambiguity resolution and outlier gating.

Input: the ``PoseEstimate`` list of one video from ``fusion.PoseTracker`` (time order). Output:
the same frames; labelled ones replaced by smoothed poses, outliers unlabelled (gate
``"outlier"``), frames without tags left unlabelled (no pose is ever invented for them).

1. Tracks. Frames with a pose or pose hypotheses are split into tracks at gaps longer than
   ``max_gap_s``. A track none of whose frames decides the two-fold ambiguity on its own (see
   ``decisive_chi2``) is left unlabelled (gate "ambiguous"): choosing its branch would be luck.
2. Hypothesis choice (Viterbi). A frame may carry several local minima of its reprojection error
   (``PoseEstimate.hypotheses``, the planar two-fold ambiguity). Along a track the sequence of
   minima with the least total cost is chosen: emission = the minimum's chi^2 excess over the
   frame's best, transition = (rotation change / allowed change)^2 with the allowed change from
   ``rate_sigma`` [rad/s] x dt plus both poses' rotation uncertainty. The true branch fits the
   corners better on average and is continuous with the frames where several faces decide, so
   the evidence of the whole track (forwards and backwards) decides each frame.
3. Rauch-Tung-Striebel smoother. State x = [dphi (3), omega (3), p (3), v (3)]: rotation error
   dphi [rad] about a nominal rotation R_bar_k (R = exp(dphi) R_bar_k, camera frame, the
   convention of the fusion covariances), angular velocity omega [rad/s] (camera frame),
   position p [m] of the cube origin, velocity v [m/s]. White-noise acceleration model
   (``q_acc`` [m^2/s^3], ``q_alpha`` [rad^2/s^3]); the rotation is propagated in the tangent
   space of the nominal trajectory: dphi_{k+1} = dphi_k + omega dt - log(R_bar_{k+1} R_bar_k^T)
   (first order in the small dphi; relinearised ``iterations`` times about the smoothed track).
   Measurements: each frame's pose with its covariance ``PoseEstimate.cov``.
   Line-of-sight frame (``q_tilt``). A hand-held camera shakes and pans: that rotates the
   object in the camera frame quickly, but it turns the line of sight to the object (the
   direction of the cube origin, measured far better than the rotation) with it. So the rotation
   is smoothed as R' = A_k^T R_k with A_k the shortest-arc rotation from the camera's z axis to
   the measured line of sight of frame k (a per-frame change of coordinates, undone after
   smoothing): pan and tilt of the camera drop out of R', which then changes slowly about the
   two axes across the line of sight (``q_tilt``) and only the roll about it keeps ``q_alpha``.
   These across-axes are exactly the poorly determined ones of a small far face, so its frames
   borrow more from the track without following the camera's shake less (measured on 4K synth
   recordings, 4-6 m band: median rotation 0.32 -> 0.26 deg (seed 1), 0.20 -> 0.15 deg (seed 0)).
   The outlier test below keeps ``q_alpha`` about all axes (measured: with ``q_tilt`` there, an
   uncalibrated rig with placement errors lost 17 % more frames at 1-2 m as "outliers", where
   the pose steps when the visible tag set changes); ``q_tilt`` shapes only the final passes.
   Outliers (fixed-interval, not only forwards): after a pass, measurements whose squared
   Mahalanobis distance from the track smoothed without them (leave-one-out) exceeds
   ``gate_chi2`` (6 dof) are dropped and the track is smoothed again, until the set is stable;
   dropped frames are unlabelled (gate "outlier"); frames whose smoothed rotation is still too
   uncertain (``max_rot_std``) too (gate "uncertain").
   Maneuvers (a hand jerk). The white-noise acceleration model expects a hand-held camera to
   move smoothly; a jerk (30-60 mm/frame for a few frames) is far outside it, so the frames of
   the jerk -- each well fitted by its own corners -- fail the gate as if they were wrong.
   Every rejected frame whose own reprojection RMS is within ``maneuver_reproj`` x the track's
   median (or ``maneuver_reproj_px``) is therefore tested again under a maneuver model: the process noise of the steps into
   and out of it is raised by ``maneuver_q_scale`` (an IMM-like second model, switched on only
   where the first fails), and the rejection is redone from scratch; what still fails is an
   outlier. The factor is bounded on purpose: a wrong decode (the pose jumps by a tag pitch) or
   a planar flip (tens of degrees) jumps away and back within a frame, far more than a hand
   does (docs/decisions/smoother.md: jerks pass, decodes and flips fail at 100; at 1000 the
   wrong decodes pass). (The filter equations are written out because no installed library
   smooths on SO(3) x R^3 with per-step tangent-space inputs.)
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from ..core import geometry as geo
from .track import PoseEstimate, rot_std


def _candidates(e: PoseEstimate) -> list[tuple[np.ndarray, float, np.ndarray]]:
    """[(T_cam_cube, dchi2, cov)] of a frame; the tracker's choice first."""
    if e.hypotheses:
        return [(h.T_cam_cube, h.dchi2, h.cov) for h in e.hypotheses]
    if e.T_cam_cube is not None:
        cov = e.cov if e.cov is not None else np.diag([1e-4] * 3 + [1e-4] * 3)
        return [(e.T_cam_cube, 0.0, cov)]
    return []


def _usable(e: PoseEstimate) -> bool:
    return e.T_cam_cube is not None or (bool(e.hypotheses) and e.gate in ("ok", "ambiguous", "jump", "uncertain"))


def _anchored(estimates: list[PoseEstimate], decisive_chi2: float) -> bool:
    """Whether a track has a frame that decides the ambiguity on its own: labelled by the tracker
    (decisive, or chosen by a motion prediction that goes back to a decisive frame), a single
    minimum, or a best minimum better than the next by ``decisive_chi2``."""
    for e in estimates:
        if e.T_cam_cube is not None:
            return True
        d = sorted(c[1] for c in _candidates(e))
        if len(d) == 1 or (len(d) > 1 and d[1] - d[0] > decisive_chi2):
            return True
    return False


def track_indices(estimates: list[PoseEstimate], max_gap_s: float = 0.5,
                  choose_hypotheses: bool = True) -> list[list[int]]:
    """Indices of the frames ``smooth_track`` uses, split into tracks at gaps > max_gap_s [s]."""
    idx = [i for i, e in enumerate(estimates)
           if (_usable(e) if choose_hypotheses else e.T_cam_cube is not None)]
    tracks: list[list[int]] = []
    for i in idx:
        if tracks and estimates[i].time_s - estimates[tracks[-1][-1]].time_s <= max_gap_s:
            tracks[-1].append(i)
        else:
            tracks.append([i])
    return tracks


def _viterbi(cands: list[list], times: np.ndarray, rate_sigma: float) -> list[int]:
    """Index of the chosen candidate per frame (min emission + transition cost)."""
    n = len(cands)
    cost = [np.array([c[1] for c in cands[0]], float)]
    back = []
    for k in range(1, n):
        dt = max(times[k] - times[k - 1], 1e-3)
        prev, cur = cands[k - 1], cands[k]
        trans = np.empty((len(prev), len(cur)))
        for i, a in enumerate(prev):
            for j, b in enumerate(cur):
                ang = geo.rotation_angle(a[0][:3, :3].T @ b[0][:3, :3])
                var = (rate_sigma * dt) ** 2 + np.trace(a[2][:3, :3]) + np.trace(b[2][:3, :3])
                trans[i, j] = ang ** 2 / var
        tot = cost[-1][:, None] + trans
        back.append(np.argmin(tot, axis=0))
        cost.append(tot.min(axis=0) + np.array([c[1] for c in cur], float))
    idx = [int(np.argmin(cost[-1]))]
    for b in reversed(back):
        idx.append(int(b[idx[-1]]))
    return idx[::-1]


def _los_frames(p: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations A_k taking the camera's z axis to the line of sight p_k / |p_k| by
    the shortest arc (p (n, 3) [m] in the camera frame, in front of the camera)."""
    b = p / np.linalg.norm(p, axis=1, keepdims=True)
    axis = np.cross([0.0, 0.0, 1.0], b)
    s = np.linalg.norm(axis, axis=1, keepdims=True)
    ang = np.arctan2(s[:, 0], b[:, 2])
    rv = np.where(s > 1e-12, axis / np.maximum(s, 1e-300), 0.0) * ang[:, None]
    return Rotation.from_rotvec(rv).as_matrix()


def _to_frames(A: np.ndarray, R: np.ndarray, covs: np.ndarray):
    """Rotations R (n, 3, 3) and pose covariances covs (n, 6, 6) [dtheta, dt] expressed with the
    rotation in the frames A (n, 3, 3): R' = A^T R, dtheta' = A^T dtheta (dt unchanged)."""
    R2 = np.einsum("nji,njk->nik", A, R)
    B = np.zeros_like(covs)
    B[:, :3, :3] = np.transpose(A, (0, 2, 1))
    B[:, 3:, 3:] = np.eye(3)
    return R2, B @ covs @ np.transpose(B, (0, 2, 1))


def _rts(times, Rm, pm, covs, R_bar, q_acc, q_alpha, use, p0_scale=1e2, q_scale=None):
    """One RTS pass. q_alpha: scalar or per axis (3,) [rad^2/s^3]. Rm (n, 3, 3), pm (n, 3) measurements, covs (n, 6, 6) [dtheta, dt],
    R_bar (n, 3, 3) nominal rotations, use (n,) bool: measurements taken (the others are only
    predicted through); q_scale (n, 2): factor on the process noise of the step into frame k,
    [rotation block, position block] (None: 1). Returns (R_s (n, 3, 3), p_s (n, 3), P_s (n, 12, 12),
    d2 (n,)) with d2 the leave-one-out squared Mahalanobis distance of each measurement (see
    below)."""
    n = len(times)
    H = np.zeros((6, 12))
    H[:3, 0:3] = np.eye(3)
    H[3:, 6:9] = np.eye(3)
    xf = np.zeros((n, 12))
    Pf = np.zeros((n, 12, 12))
    xp = np.zeros((n, 12))
    Pp = np.zeros((n, 12, 12))
    Fs = np.zeros((n, 12, 12))
    # rotations in one scipy call each (per-frame Rotation objects cost ~0.1 ms apiece)
    z_all = np.hstack([geo.so3_log(Rm @ np.transpose(R_bar, (0, 2, 1))), pm])
    u_rot = np.zeros((n, 3))
    if n > 1:
        u_rot[1:] = -geo.so3_log(R_bar[1:] @ np.transpose(R_bar[:-1], (0, 2, 1)))
    q_diag = [(sl, np.diag(np.broadcast_to(np.asarray(q, float), (3,))))   # per axis
              for sl, q in ((slice(0, 6), q_alpha), (slice(6, 12), q_acc))]
    FQ_of_dt: dict[float, tuple[np.ndarray, np.ndarray]] = {}
    I12 = np.eye(12)
    first = int(np.argmax(use))
    x = np.zeros(12)
    x[0:3] = z_all[first, :3]
    x[6:9] = z_all[first, 3:]
    P = np.diag([p0_scale] * 3 + [10.0] * 3 + [p0_scale] * 3 + [4.0] * 3)
    for k in range(n):
        if k > 0:
            dt = max(times[k] - times[k - 1], 1e-6)
            FQ = FQ_of_dt.get(dt)
            if FQ is None:   # frame intervals repeat: build each one's F and Q once
                F = np.eye(12)
                F[0:3, 3:6] = np.eye(3) * dt
                F[6:9, 9:12] = np.eye(3) * dt
                Q = np.zeros((12, 12))
                for sl, q in q_diag:
                    Q[sl, sl] = np.block([[q * dt ** 3 / 3, q * dt ** 2 / 2], [q * dt ** 2 / 2, q * dt]])
                FQ = FQ_of_dt[dt] = (F, Q)
            F, Q = FQ
            if q_scale is not None and (q_scale[k] != 1.0).any():
                Q = Q.copy()
                Q[0:6, 0:6] *= q_scale[k, 0]
                Q[6:12, 6:12] *= q_scale[k, 1]
            x = F @ x
            x[0:3] += u_rot[k]      # the nominal rotation's step (input on dphi only)
            P = F @ P @ F.T + Q
            Fs[k] = F
        xp[k], Pp[k] = x, P
        if use[k]:
            y = z_all[k] - H @ x
            S = H @ P @ H.T + covs[k]
            Kg = np.linalg.solve(S, H @ P).T          # P H^T S^-1 (S, P symmetric)
            x = x + Kg @ y
            IKH = I12 - Kg @ H
            P = IKH @ P @ IKH.T + Kg @ covs[k] @ Kg.T   # Joseph form: stays symmetric PSD
        xf[k], Pf[k] = x, P
    xs = xf.copy()
    Ps = Pf.copy()
    if n > 1:   # the smoother gains Pf F^T Pp^-1 of all frames in one batched solve
        Cs = np.transpose(np.linalg.solve(Pp[1:], Fs[1:] @ Pf[:-1]), (0, 2, 1))
    for k in range(n - 2, -1, -1):
        C = Cs[k]
        xs[k] = xf[k] + C @ (xs[k + 1] - xp[k + 1])
        Ps[k] = Pf[k] + C @ (Ps[k + 1] - Pp[k + 1]) @ C.T
    # leave-one-out test of each measurement: for a used one the smoothed residual r has
    # covariance R - H P_s H^T, and r^T (R - H P_s H^T)^-1 r equals the squared Mahalanobis
    # distance of z_k from the track smoothed without it; an unused one is compared with
    # covariance R + H P_s H^T
    # (all frames at once: batched eigh)
    r = z_all - xs @ H.T
    HPH = H @ Ps @ H.T
    A = np.where(use[:, None, None], covs - HPH, covs + HPH)
    w, V = np.linalg.eigh(0.5 * (A + np.transpose(A, (0, 2, 1))))
    w = np.maximum(w, 1e-6 * np.maximum(w.max(axis=1), 1e-300)[:, None])
    d2 = ((np.einsum("nji,nj->ni", V, r) ** 2) / w).sum(axis=1)
    R_s = geo.so3_exp(xs[:, 0:3]) @ R_bar
    return R_s, xs[:, 6:9].copy(), Ps, d2


def _reject(times, Rm, pm, covs, c, q_scale):
    """Fixed-interval outlier rejection: smooth, drop measurements far from the track smoothed
    without them (leave-one-out Mahalanobis > gate_chi2), smooth again (relinearising the
    rotation each time) until the set is stable. Returns (use (n,) bool, R_bar (n, 3, 3))."""
    use = np.ones(len(times), bool)
    R_bar = Rm.copy()
    # the outlier test uses q_alpha about all axes: a stiffer model across the line of
    # sight would reject good frames where the pose changes faster (e.g. when the visible
    # tag set changes on a rig with placement errors); q_tilt only shapes the final pass
    for it in range(max(1, c.iterations) + 3):
        R_s, _p, _P, d2 = _rts(times, Rm, pm, covs, R_bar, c.q_acc, c.q_alpha, use, q_scale=q_scale)
        R_bar = R_s
        new_use = d2 <= c.gate_chi2
        if not new_use.any():
            new_use = d2 <= np.min(d2)
        if it + 1 >= c.iterations and np.array_equal(new_use, use):
            break
        use = new_use
    return use, R_bar


def _robust_pass(times, Rm, pm, covs, c, eligible):
    """Outlier rejection with a maneuver alternative (module doc, "Maneuvers"). eligible (n,)
    bool: frames that may be explained by a maneuver (their own fit is good). Returns (use (n,)
    bool, R_bar (n, 3, 3) nominal rotations, q_scale (n, 2) process-noise factors per step
    [rotation, position])."""
    n = len(times)
    q_scale = np.ones((n, 2))
    use, R_bar = _reject(times, Rm, pm, covs, c, q_scale)
    for _ in range(c.maneuver_rounds):
        cand = ~use & eligible & (q_scale[:, 0] < c.maneuver_q_scale)
        if not cand.any():
            break
        # the hand may have jerked at the rejected frames: the process noise of the steps from
        # the frame before each one to the frame after it is raised to the maneuver model's
        # (bounded: a wrong decode or a flip jumps further than a hand in one frame and back)
        new = q_scale.copy()
        for k in np.flatnonzero(cand):
            new[max(k, 1):min(k + 2, n)] = c.maneuver_q_scale
        q_scale = new
        use, R_bar = _reject(times, Rm, pm, covs, c, q_scale)
    return use, R_bar, q_scale


@dataclass(frozen=True)
class SmootherConfig:
    """Settings of :func:`smooth_track` (the model: module doc)."""

    q_acc: float = 0.5                            # white-noise acceleration spectral density [m^2/s^3]
    q_alpha: float = 1.0                          # angular acceleration density [rad^2/s^3] (about the line of sight)
    q_tilt: float | None = 0.1                    # across the line of sight [rad^2/s^3]; None: one q_alpha for all axes
    gate_chi2: float = 22.5                       # Mahalanobis gate, 6 dof (22.5 = 99.9 %)
    max_gap_s: float = 0.5                        # longer gaps start a new track [s]
    rate_sigma: float = float(np.radians(90.0))   # typical rotation rate for the hypothesis choice [rad/s]
    iterations: int = 2                           # relinearisations of the rotation
    choose_hypotheses: bool = True                # re-decide ambiguous frames along the track
    max_rot_std: float | None = float(np.radians(2.0))  # smoothed rotation std above this [rad]: "uncertain"
    decisive_chi2: float = 25.0                   # a track needs one frame deciding the ambiguity by this chi^2
    maneuver_q_scale: float = 100.0               # process noise factor of a maneuver (hand jerk) step (1: none)
    maneuver_rounds: int = 2                      # rounds of the maneuver test (0: the fixed model)
    maneuver_reproj: float = 3.0                  # frames fitting worse than this x the track's median RMS ...
    maneuver_reproj_px: float = 1.0               # ... and worse than this [px] are never maneuvers


def smooth_track(estimates: list[PoseEstimate], config: SmootherConfig | None = None,
                 **overrides) -> list[PoseEstimate]:
    """Smooth a track (see module doc). estimates: one video's frames in time order.

    q_acc: white-noise acceleration spectral density [m^2/s^3]; q_alpha: same for the angular
    acceleration [rad^2/s^3]; gate_chi2: Mahalanobis gate (6 dof, 22.5 = 99.9 %); max_gap_s:
    longer gaps start a new track [s]; rate_sigma: typical rotation rate for the hypothesis choice
    [rad/s]; q_tilt: when given, the rotation is smoothed in the line-of-sight frame (see module
    doc) with ``q_tilt`` [rad^2/s^3] about the two axes across the line of sight and ``q_alpha``
    about it; iterations: relinearisations of the rotation; choose_hypotheses: re-decide ambiguous
    frames along the track (else the tracker's choice is kept and ambiguous frames stay out);
    max_rot_std: frames whose smoothed rotation standard deviation [rad] exceeds it stay
    unlabelled (gate "uncertain"; None = no limit). 2 deg by default (the tracker's per-frame
    limit is 1 deg): measured on 4K synth recordings, the smoothed far single-face frames this
    admits had rotation errors up to 1.8-2.5 deg, no flips. decisive_chi2: a track is smoothed
    only when one of its frames decides the ambiguity on its own (labelled by the tracker, a
    single minimum, or the best minimum better than the next by this chi^2, as the tracker's
    ``decisive_chi2``); the frames of a track without one stay unlabelled (gate "ambiguous").
    Returns a new list of the same length; smoothed frames have ``smoothed=True``.
    config: :class:`SmootherConfig`; keyword overrides replace its fields.
    """
    c = replace(config or SmootherConfig(), **overrides)
    q_acc, q_alpha, q_tilt, iterations = c.q_acc, c.q_alpha, c.q_tilt, c.iterations
    max_gap_s, rate_sigma, choose_hypotheses = c.max_gap_s, c.rate_sigma, c.choose_hypotheses
    max_rot_std, decisive_chi2 = c.max_rot_std, c.decisive_chi2
    out = list(estimates)
    for tr in track_indices(estimates, max_gap_s, choose_hypotheses):
        if choose_hypotheses and not _anchored([estimates[i] for i in tr], decisive_chi2):
            # no frame decides the two-fold ambiguity: choosing a branch would be luck
            for i in tr:
                out[i] = replace(estimates[i], T_cam_object=None, T_cam_cube=None, gate="ambiguous",
                                 ambiguous=True)
            continue
        times = np.array([estimates[i].time_s for i in tr], float)
        cands = [_candidates(estimates[i]) for i in tr]
        if not choose_hypotheses:
            cands = [c[:1] for c in cands]
        choice = _viterbi(cands, times, rate_sigma)
        chosen = [cands[k][c] for k, c in enumerate(choice)]
        Rm = np.array([c[0][:3, :3] for c in chosen])
        pm = np.array([c[0][:3, 3] for c in chosen])
        covs = np.array([0.5 * (c[2] + c[2].T) for c in chosen])
        q_rot = q_alpha
        if q_tilt is not None:
            A = _los_frames(pm)
            Rm, covs = _to_frames(A, Rm, covs)
            q_rot = np.array([q_tilt, q_tilt, q_alpha])
        rms = np.array([estimates[i].reproj_rms_px for i in tr], float)
        ok = np.isfinite(rms)
        limit = max(c.maneuver_reproj * (np.median(rms[ok]) if ok.any() else 0.0), c.maneuver_reproj_px)
        eligible = ok & (rms <= limit)
        use, R_bar, q_scale = _robust_pass(times, Rm, pm, covs, c, eligible)
        for _ in range(max(1, iterations)):   # the final passes (line-of-sight model)
            R_s, p_s, P_s, _d2 = _rts(times, Rm, pm, covs, R_bar, q_acc, q_rot, use, q_scale=q_scale)
            R_bar = R_s
        if q_tilt is not None:
            # back to the camera frame: R = A R', dtheta = A dtheta' (rows and columns of the
            # dphi and omega blocks)
            R_s = np.einsum("nij,njk->nik", A, R_s)
            P_s = P_s.copy()
            At = np.transpose(A, (0, 2, 1))
            for a in (0, 3):
                P_s[:, a:a + 3, :] = A @ P_s[:, a:a + 3, :]
                P_s[:, :, a:a + 3] = P_s[:, :, a:a + 3] @ At
        pose_rows = np.ix_([0, 1, 2, 6, 7, 8], [0, 1, 2, 6, 7, 8])   # [dphi, p] of the state
        for k, i in enumerate(tr):
            e = estimates[i]
            if not use[k]:
                out[i] = replace(e, T_cam_object=None, T_cam_cube=None, gate="outlier", smoothed=True)
                continue
            T_oc = e.T_object_cube if e.T_object_cube is not None else (
                geo.invert(e.T_cam_object) @ e.T_cam_cube if e.T_cam_object is not None else np.eye(4))
            T = geo.make_T(R_s[k], p_s[k])
            cov = P_s[k][pose_rows]
            if max_rot_std is not None and rot_std(cov) > max_rot_std:
                out[i] = replace(e, T_cam_object=None, T_cam_cube=None, gate="uncertain",
                                 smoothed=True, cov=cov)
                continue
            out[i] = replace(e, T_cam_cube=T, T_cam_object=T @ geo.invert(T_oc), gate="ok",
                             smoothed=True, cov=cov)
    return out
