"""Tag detections -> cube pose -> object pose, frame by frame, with ambiguity handling and gating.

Two methods (``PoseTracker(method=...)``):

- ``"joint"`` (default): one PnP over all corners of all visible tags in the cube frame, on
  undistorted normalised coordinates (K = I): SQPnP, then Levenberg-Marquardt refinement, then
  ``T_cam_object = T_cam_cube @ inv(T_object_cube)``.
- ``"average"`` (the original method): one IPPE pose per tag (both solutions considered),
  each composed to an object pose, positions averaged, orientations by the weighted eigenvector
  quaternion average (``geometry.average_quaternions``).

Ambiguity. A planar target (one visible face) has two local minima of the reprojection error
(the IPPE pair); with two faces seen at a grazing angle the second minimum can come close too.
``joint`` therefore collects candidate poses (SQPnP, each visible face's two IPPE solutions
refined over all corners, the pose predicted from the track), and accepts the best one only when
it is *decisively* better: ``(RSS_2 - RSS_1) / sigma^2 > decisive_chi2`` (RSS in normalised
units, sigma^2 the corner noise variance). Otherwise the candidate nearest to the rotation
predicted from the previous frames' motion is taken; without usable history the frame is marked
ambiguous and left unlabelled, keeping both hypotheses for a backward pass
(:func:`resolve_backward`).

Gating (``PoseEstimate.gate``): ``"ok"``, ``"no-tags"``, ``"ambiguous"``, ``"reproj"`` (RMS
reprojection error above ``max_reproj_px`` even after dropping the worst tag), ``"jump"``
(the pose moved faster than ``max_speed`` m/s or ``max_rate`` rad/s from the prediction),
``"uncertain"`` (rotation standard deviation above ``max_rot_std``: a small far single face),
``"outlier"`` (rejected by the smoother's Mahalanobis gate); described in ``GATE_REASONS``.
"uncertain" and "ambiguous" are the tracker's per-frame verdicts, not final: such a frame keeps
its hypotheses (translation good, rotation poorly fixed or two-fold), and the post-pass
:func:`resolve_backward` labels it from the track (:func:`label_from_track`: the hypothesis
chosen along the track, the rotation fused with the neighbouring frames by covariance;
``ambiguous``/``smoothed`` record it). Only a frame whose track has no frame that decides the
ambiguity, or whose track-fused rotation is still too uncertain, stays unlabelled.

Covariance. Each labelled estimate carries ``cov`` (6, 6): the covariance of the pose error
of ``T_cam_cube`` as ``[dtheta (3) rad, dt (3) m]`` with ``R = exp(dtheta) R_hat`` (rotation
perturbed on the left, in the camera frame) and ``t = t_hat + dt``, from the Gauss-Newton normal
matrix of the corner residuals. The smoother (``smooth.py``) weights frames with it.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from ..core import geometry as geo

GATE_REASONS: dict[str, str] = {
    "ok": "labelled (by this frame's own fit, or -- ``ambiguous``/``smoothed`` set -- by the track: "
          "the hypothesis chosen by the motion, with the track-fused pose when the frame alone "
          "does not determine the rotation)",
    "no-tags": "no detection of a rig tag in the frame (never labelled, not even by the smoother)",
    "ambiguous": "two or more minima of the reprojection error fit comparably well (planar two-fold "
                 "ambiguity) and no motion history (forwards, backwards or along the smoothed "
                 "track) decides between them",
    "reproj": "RMS reprojection error above max_reproj_px even after leaving one tag out",
    "jump": "the pose moved faster than max_speed / max_rate from the motion prediction",
    "uncertain": "the rotation standard deviation is above the limit (a small far single face) "
                 "and the track could not support it: tracker output before the backward pass, or "
                 "left so when the smoothed rotation is still too uncertain",
    "outlier": "rejected by the smoother's Mahalanobis gate (inconsistent with the track)",
}
"""Why a frame is (un)labelled: ``PoseEstimate.gate`` -> description (the quality file's ``gate``)."""
GATES = tuple(GATE_REASONS)


@dataclass(frozen=True)
class PoseEstimate:
    """Pose of one frame. T_* are (4, 4) [m]; ``None`` = unlabelled (see ``gate``)."""

    frame: int
    time_s: float
    T_cam_object: np.ndarray | None
    T_cam_cube: np.ndarray | None
    tags_used: tuple[int, ...]
    reproj_rms_px: float
    ambiguous: bool
    gate: str
    # optional additions (not in the original contract)
    cov: np.ndarray | None = None              # (6, 6) [rad, m]^2 of T_cam_cube, see module doc
    hypotheses: tuple["Hypothesis", ...] = ()  # competing minima (best first), for the smoother
    smoothed: bool = False
    max_tag_px: float = 0.0                    # longest edge of the largest tag used [px]
    T_object_cube: np.ndarray | None = field(default=None, repr=False)  # (4, 4) the rig's


@dataclass(frozen=True)
class Hypothesis:
    """One local minimum of a frame's reprojection error: T_cam_cube (4, 4) [m], its RSS excess
    over the best minimum in units of the corner noise variance (chi^2, 0 for the best) and its
    covariance (6, 6) (see module doc)."""

    T_cam_cube: np.ndarray
    dchi2: float
    cov: np.ndarray


# ----------------------------------------------------------------------------- PnP building blocks

_LM_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 50, 1e-14)
_COPLANAR_COS = np.cos(np.radians(5.0))   # tags whose normals are within 5 deg share a face


def _residuals(T: np.ndarray, obj: np.ndarray, norm: np.ndarray) -> np.ndarray:
    """Normalised reprojection residuals (2N,) of obj (N, 3) [m] under T (4, 4) vs norm (N, 2)."""
    p = geo.transform_points(T, obj)
    z = np.where(p[:, 2] > 1e-9, p[:, 2], 1e-9)
    return (p[:, :2] / z[:, None] - norm).ravel()


def _rss(T: np.ndarray, obj: np.ndarray, norm: np.ndarray) -> float:
    """Residual sum of squares [normalised units^2] of :func:`_residuals`."""
    r = _residuals(T, obj, norm)
    return float(r @ r)


def _scaled_motion(R0: np.ndarray, R1: np.ndarray, s: float) -> np.ndarray:
    """exp(s * log(R1 R0^T)): the rotation R0 -> R1 (camera frame) scaled by s, for
    constant-rate extrapolation (s in units of the R0 -> R1 interval; negative = backwards)."""
    return Rotation.from_rotvec(s * Rotation.from_matrix(R1 @ R0.T).as_rotvec()).as_matrix()


def _rodrigues(v: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a rotation vector (3,) [rad] (cv2.Rodrigues: ~10x faster than
    scipy's Rotation for a single rotation, which matters at several calls per frame)."""
    return cv2.Rodrigues(np.asarray(v, np.float64).reshape(3, 1))[0]


def _rvec(R: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.ascontiguousarray(R, np.float64))[0].ravel()


def _T(rvec, tvec) -> np.ndarray:
    return geo.make_T(_rodrigues(rvec), np.ravel(tvec))


def _perturb(T: np.ndarray, d: np.ndarray) -> np.ndarray:
    """T with the left rotation perturbation d[:3] [rad] (camera frame) and translation d[3:] [m]."""
    out = T.copy()
    out[:3, :3] = _rodrigues(d[:3]) @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + d[3:]
    return out


def pose_covariance(T: np.ndarray, obj: np.ndarray, norm: np.ndarray, sigma2: float) -> np.ndarray:
    """Covariance (6, 6) of the pose T (4, 4) fitted to obj (N, 3) / norm (N, 2), corner noise
    variance sigma2 [normalised units^2]: sigma2 * (J^T J)^-1 with J the Jacobian of the
    residuals in the (dtheta, dt) parametrisation of the module doc (see :func:`_perturb`),
    analytic: for p = R X + t, d p / d dtheta = -[R X]_x, d p / d dt = I, and the residual
    (p_x / p_z, p_y / p_z) has d/dp = [[1/z, 0, -x/z^2], [0, 1/z, -y/z^2]]."""
    RX = np.asarray(obj, float) @ T[:3, :3].T
    p = RX + T[:3, 3]
    z = np.where(p[:, 2] > 1e-9, p[:, 2], 1e-9)
    n = len(p)
    D = np.zeros((n, 2, 3))
    D[:, 0, 0] = D[:, 1, 1] = 1.0 / z
    D[:, 0, 2] = -p[:, 0] / z ** 2
    D[:, 1, 2] = -p[:, 1] / z ** 2
    skew = np.zeros((n, 3, 3))          # -[RX]_x
    skew[:, 0, 1], skew[:, 0, 2] = RX[:, 2], -RX[:, 1]
    skew[:, 1, 0], skew[:, 1, 2] = -RX[:, 2], RX[:, 0]
    skew[:, 2, 0], skew[:, 2, 1] = RX[:, 1], -RX[:, 0]
    J = np.concatenate([D @ skew, D], axis=2).reshape(2 * n, 6)
    try:
        return sigma2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return np.eye(6) * 1e6


def refine_lm(T: np.ndarray, obj: np.ndarray, norm: np.ndarray) -> np.ndarray:
    """Levenberg-Marquardt refinement (cv2.solvePnPRefineLM, K = I) of T_cam_cube (4, 4)."""
    rvec = _rvec(T[:3, :3]).reshape(3, 1)
    tvec = T[:3, 3].reshape(3, 1).copy()
    rvec, tvec = cv2.solvePnPRefineLM(obj.astype(np.float64), norm.astype(np.float64), np.eye(3),
                                      None, rvec, tvec, _LM_CRITERIA)
    return _T(rvec, tvec)


def joint_pnp(obj: np.ndarray, norm: np.ndarray, T_init: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """One PnP over all corners: obj (N, 3) [m] in the cube frame, norm (N, 2) undistorted
    normalised image coordinates. SQPnP (global) then LM; with ``T_init`` (4, 4) LM starts there
    instead. Returns (T_cam_cube (4, 4), residual sum of squares [normalised units^2])."""
    obj = np.ascontiguousarray(obj, np.float64).reshape(-1, 3)
    norm = np.ascontiguousarray(norm, np.float64).reshape(-1, 2)
    if T_init is None:
        ok, rvec, tvec = cv2.solvePnP(obj, norm, np.eye(3), None, flags=cv2.SOLVEPNP_SQPNP)
        if not ok:
            raise ValueError("SQPnP failed")
        T_init = _T(rvec, tvec)
    T = refine_lm(T_init, obj, norm)
    return T, _rss(T, obj, norm)


def planar_pnp(obj_plane: np.ndarray, norm: np.ndarray) -> list[tuple[np.ndarray, float]]:
    """Both IPPE solutions for coplanar points obj_plane (N, 3) with z = 0 [m] (the plane's
    frame). Uses SOLVEPNP_IPPE_SQUARE for one square tag (4 points in IPPE order is not required
    here: the generic SOLVEPNP_IPPE takes any coplanar layout). Returns [(T_cam_plane, RSS), ...]
    sorted by RSS (normalised units^2)."""
    obj_plane = np.ascontiguousarray(obj_plane, np.float64).reshape(-1, 3)
    norm = np.ascontiguousarray(norm, np.float64).reshape(-1, 2)
    n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj_plane, norm, np.eye(3), None,
                                            flags=cv2.SOLVEPNP_IPPE)
    out = []
    for rv, tv in zip(rvecs[:n], tvecs[:n]):
        T = _T(rv, tv)
        if T[2, 3] <= 0:
            continue
        out.append((T, _rss(T, obj_plane, norm)))
    return sorted(out, key=lambda x: x[1])


def _rot_std(cov: np.ndarray | None) -> float:
    """Largest standard deviation [rad] of the rotation part of a pose covariance (6, 6)."""
    if cov is None:
        return float("inf")
    return float(np.sqrt(max(np.linalg.eigvalsh(cov[:3, :3]).max(), 0.0)))


def _rot_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return geo.rotation_angle(Ra.T @ Rb)


def _same_minimum(T: np.ndarray, U: np.ndarray) -> bool:
    """Two poses (4, 4) [m] are the same minimum of the reprojection error: within 0.5 deg and
    1 mm per metre of T's depth (at least 1 mm)."""
    return bool(_rot_angle(T[:3, :3], U[:3, :3]) <= np.radians(0.5)
                and np.linalg.norm(T[:3, 3] - U[:3, 3]) <= 1e-3 * max(1.0, T[2, 3]))


def _unlabelled(est: PoseEstimate, gate: str, **changes) -> PoseEstimate:
    """est without its pose (gate != "ok"): what ``PoseTracker._estimate`` gives for that gate."""
    return replace(est, T_cam_object=None, T_cam_cube=None, cov=None, gate=gate, **changes)


# ----------------------------------------------------------------------------- the tracker

@dataclass(frozen=True)
class _Obs:
    """Corners of the usable detections of one frame."""
    ids: tuple[int, ...]
    obj: np.ndarray        # (N, 3) [m] cube frame
    norm: np.ndarray       # (N, 2) normalised
    per_tag: tuple         # ((id, obj (4,3), norm (4,2), px (4,2)), ...)


class PoseTracker:
    """Frame-by-frame pose of the object from tag detections; keeps the recent motion to resolve
    ambiguities and gate jumps. One tracker per video (stateful), frames in time order.

    camera: ``camera.Camera`` (its focal length converts normalised residuals to px).
    rig: ``rig.Rig`` (tag poses on the cube, T_object_cube).
    method: "joint" or "average".
    corner_sigma_px: assumed corner noise [px] (floor of the per-frame estimate).
    max_reproj_px: gate on the RMS reprojection error [px].
    decisive_chi2: a candidate wins without history when its RSS is lower by this many sigma^2.
    max_speed [m/s], max_rate [rad/s]: plausible motion of the object relative to the camera.
    max_rot_std: largest rotation standard deviation [rad] of a labelled frame (None = no limit).
    history_s: how old the last pose may be to serve as a prediction [s].
    multi_face_shortcut: with two or more faces seen and SQPnP's pose equal to the minimum the
        prediction converges to (0.5 deg, 1 mm per m), skip the search of the faces' planar
        flips. Measured on four 4K recordings: tracking 1.5-3.0 -> 0.8-1.8 ms/frame, the same
        frames labelled, poses within 34 um / 1.5e-4 deg of the full search (LM stopping).
    """

    def __init__(self, camera, rig, method: str = "joint", *, corner_sigma_px: float = 0.3,
                 max_reproj_px: float = 3.0, decisive_chi2: float = 25.0,
                 max_speed: float = 5.0, max_rate: float = np.radians(720.0),
                 history_s: float = 0.5, reset_after: int = 5, max_hyp_chi2: float = 100.0,
                 max_rot_std: float | None = np.radians(1.0), multi_face_shortcut: bool = True):
        if method not in ("joint", "average"):
            raise ValueError(f"unknown fusion method {method!r}")
        self.camera = camera
        self.rig = rig
        self.method = method
        K = np.asarray(camera.K, float)
        self.f_px = float((K[0, 0] + K[1, 1]) / 2.0)
        self.sigma2_prior = (corner_sigma_px / self.f_px) ** 2
        self.max_reproj_px = max_reproj_px
        self.decisive_chi2 = decisive_chi2
        self.max_speed = max_speed
        self.max_rate = max_rate
        self.history_s = history_s
        self.reset_after = reset_after
        self.max_hyp_chi2 = max_hyp_chi2
        self.max_rot_std = max_rot_std
        self.multi_face_shortcut = bool(multi_face_shortcut)
        self.T_object_cube = np.asarray(rig.T_object_cube, float)
        self.T_cube_object = geo.invert(self.T_object_cube)
        self._tags = {t.id: t for t in rig.tags}
        # per-tag constants, once per video instead of per frame
        self._corners_cube = {t.id: np.asarray(t.corners_cube(), float) for t in rig.tags}
        self._T_tag_cube = {t.id: geo.invert(t.T_cube_tag) for t in rig.tags}
        for a in (*self._corners_cube.values(), *self._T_tag_cube.values()):
            a.setflags(write=False)
        self._history: list[tuple[float, np.ndarray]] = []  # (time_s, T_cam_cube) of accepted frames
        self._n_gated = 0

    # -- prediction ----------------------------------------------------------------------------
    def predict(self, time_s: float) -> np.ndarray | None:
        """T_cam_cube (4, 4) extrapolated at constant velocity from the last accepted poses, or
        None when there is no recent history."""
        if not self._history or time_s - self._history[-1][0] > self.history_s:
            return None
        t1, T1 = self._history[-1]
        if len(self._history) < 2:
            return T1
        t0, T0 = self._history[-2]
        if t1 - t0 <= 0 or t1 - t0 > self.history_s:
            return T1
        s = (time_s - t1) / (t1 - t0)
        # constant velocity in the camera frame: rotation and translation extrapolated
        return geo.make_T(_scaled_motion(T0[:3, :3], T1[:3, :3], s) @ T1[:3, :3],
                          T1[:3, 3] + s * (T1[:3, 3] - T0[:3, 3]))

    def reset(self):
        """Forget the motion history (e.g. at a cut in the video)."""
        self._history.clear()
        self._n_gated = 0

    # -- observations --------------------------------------------------------------------------
    def _observations(self, detections) -> _Obs | None:
        per_tag = []
        seen = set()
        for d in detections:
            tag = self._tags.get(int(d.tag_id))
            if tag is None or d.tag_id in seen:
                continue  # unknown id, or a duplicate id (cannot both be the cube's tag)
            seen.add(d.tag_id)
            per_tag.append((int(d.tag_id), self._corners_cube[tag.id],
                            np.asarray(d.corners_norm, float), np.asarray(d.corners_px, float)))
        if not per_tag:
            return None
        per_tag.sort(key=lambda x: x[0])
        return _Obs(tuple(p[0] for p in per_tag), np.vstack([p[1] for p in per_tag]),
                    np.vstack([p[2] for p in per_tag]), tuple(per_tag))

    def _faces(self, obs: _Obs) -> list[list[int]]:
        """Groups of indices into obs.per_tag whose tags are coplanar (normals within 5 deg)."""
        groups: list[list[int]] = []
        normals = []
        for i, (tid, *_rest) in enumerate(obs.per_tag):
            n = self._tags[tid].T_cube_tag[:3, 2]
            for g, ng in zip(groups, normals):
                if n @ ng > _COPLANAR_COS:
                    g.append(i)
                    break
            else:
                groups.append([i])
                normals.append(n)
        return groups

    def _sigma2(self, rss: float, n_pts: int) -> float:
        dof = 2 * n_pts - 6
        return max(self.sigma2_prior, rss / dof if dof > 0 else 0.0)

    # -- candidates ----------------------------------------------------------------------------
    def _candidates(self, obs: _Obs, T_pred: np.ndarray | None) -> list[tuple[np.ndarray, float]]:
        """Local minima of the joint reprojection error: [(T_cam_cube, RSS)], sorted, deduplicated."""
        cands = []
        try:
            cands.append(joint_pnp(obs.obj, obs.norm))
        except (ValueError, cv2.error):
            pass
        groups = self._faces(obs)
        pred = joint_pnp(obs.obj, obs.norm, T_init=T_pred) if T_pred is not None else None
        if (self.multi_face_shortcut and len(groups) >= 2 and pred is not None and cands
                and _same_minimum(cands[0][0], pred[0])):
            # two or more faces, and the global solution is the minimum the motion predicts:
            # the planar flips of single faces are not searched (they matter when one face
            # dominates the fit; then SQPnP and the prediction disagree or a face is missing)
            return [min(cands[0], pred, key=lambda c: c[1])]
        for g in groups:
            T_plane_cube = self._T_tag_cube[obs.per_tag[g[0]][0]]
            obj_plane = geo.transform_points(T_plane_cube, np.vstack([obs.per_tag[i][1] for i in g]))
            obj_plane[:, 2] = 0.0
            norm = np.vstack([obs.per_tag[i][2] for i in g])
            try:
                sols = planar_pnp(obj_plane, norm)
            except cv2.error:
                continue
            for T_cam_plane, _ in sols:
                cands.append(joint_pnp(obs.obj, obs.norm, T_init=T_cam_plane @ T_plane_cube))
        if pred is not None:
            cands.append(pred)
        cands = [c for c in cands if np.all(geo.transform_points(c[0], obs.obj)[:, 2] > 0)]
        cands.sort(key=lambda c: c[1])
        out: list[tuple[np.ndarray, float]] = []
        for T, rss in cands:
            if not any(_same_minimum(T, U) for U, _ in out):
                out.append((T, rss))
        return out

    def _choose(self, cands, n_pts: int, T_pred: np.ndarray | None):
        """(T_cam_cube or None, ambiguous flag) from candidate minima."""
        if not cands:
            return None, False
        T1, rss1 = cands[0]
        if len(cands) == 1:
            return T1, False
        sigma2 = self._sigma2(rss1, n_pts)
        decisive = (cands[1][1] - rss1) / sigma2 > self.decisive_chi2
        if decisive:
            return T1, False
        if T_pred is not None:
            # only minima that fit the corners comparably well compete
            plausible = [c for c in cands if (c[1] - rss1) / sigma2 <= self.decisive_chi2]
            ang = [_rot_angle(c[0][:3, :3], T_pred[:3, :3]) for c in plausible]
            order = np.argsort(ang)
            return plausible[order[0]][0], False
        return None, True

    # -- update --------------------------------------------------------------------------------
    def _hypotheses(self, cands, obs: _Obs) -> tuple[Hypothesis, ...]:
        """Candidates within ``max_hyp_chi2`` of the best, with covariances."""
        if not cands:
            return ()
        sigma2 = self._sigma2(cands[0][1], len(obs.obj))
        out = []
        for T, rss in cands:
            d = (rss - cands[0][1]) / sigma2
            if d <= self.max_hyp_chi2:
                out.append(Hypothesis(T, float(d), pose_covariance(T, obs.obj, obs.norm, sigma2)))
        return tuple(out)

    def _estimate(self, frame, time_s, T_cube, obs: _Obs, ids, gate="ok", ambiguous=False,
                  hypotheses=()):
        cov = None
        rms = float("nan")
        max_px = 0.0
        sel = [p for p in obs.per_tag if p[0] in ids]
        if ids:
            max_px = max(float(np.max(np.linalg.norm(p[3] - np.roll(p[3], 1, axis=0), axis=1)))
                         for p in sel)
        if T_cube is not None:
            obj = np.vstack([p[1] for p in sel])
            norm = np.vstack([p[2] for p in sel])
            rss_norm = _rss(T_cube, obj, norm)
            rms = float(np.sqrt(rss_norm / len(obj))) * self.f_px
            cov = pose_covariance(T_cube, obj, norm, self._sigma2(rss_norm, len(obj)))
        labelled = gate == "ok" and T_cube is not None
        return PoseEstimate(
            frame=int(frame), time_s=float(time_s),
            T_cam_object=(T_cube @ self.T_cube_object) if labelled else None,
            T_cam_cube=T_cube if labelled else None,
            tags_used=tuple(ids), reproj_rms_px=rms, ambiguous=ambiguous, gate=gate,
            cov=cov if labelled else None, hypotheses=tuple(hypotheses), max_tag_px=max_px,
            T_object_cube=self.T_object_cube)

    def _decisive(self, hyps) -> bool:
        d = sorted(h.dchi2 for h in hyps)
        return len(d) < 2 or d[1] - d[0] > self.decisive_chi2

    def _solve_joint(self, obs: _Obs, T_pred):
        cands = self._candidates(obs, T_pred)
        T, amb = self._choose(cands, len(obs.obj), T_pred)
        return T, amb, cands

    def _subset(self, obs: _Obs, keep: list[int]) -> _Obs:
        pt = tuple(obs.per_tag[i] for i in keep)
        return _Obs(tuple(p[0] for p in pt), np.vstack([p[1] for p in pt]),
                    np.vstack([p[2] for p in pt]), pt)

    def _rms_px(self, T, obs: _Obs) -> float:
        return float(np.sqrt(_rss(T, obs.obj, obs.norm) / len(obs.obj))) * self.f_px

    def _is_jump(self, T: np.ndarray, T_pred: np.ndarray | None, time_s: float) -> bool:
        if T_pred is None:
            return False
        dt = max(time_s - self._history[-1][0], 1e-3)
        d_ang = _rot_angle(T[:3, :3], T_pred[:3, :3])
        d_pos = float(np.linalg.norm(T[:3, 3] - T_pred[:3, 3]))
        # allowance: plausible motion plus the depth uncertainty of a small target far away
        return bool(d_ang > self.max_rate * dt + np.radians(10.0)
                    or d_pos > self.max_speed * dt + 0.02 * T[2, 3])

    def update(self, frame: int, time_s: float, detections) -> PoseEstimate:
        """Pose of one frame from its detections (list of ``detect.TagDetection``)."""
        obs = self._observations(detections)
        if obs is None:
            return PoseEstimate(int(frame), float(time_s), None, None, (), float("nan"), False,
                                "no-tags", T_object_cube=self.T_object_cube)
        T_pred = self.predict(time_s)
        solve = self._solve_joint if self.method == "joint" else self._solve_average
        T, amb, cands = solve(obs, T_pred)
        used = obs
        rms = self._rms_px(T, obs) if T is not None else float("nan")
        if rms > self.max_reproj_px and len(obs.per_tag) > 1:
            # leave one tag out: a false or badly localised detection spoils the joint fit
            best = None
            for drop in range(len(obs.per_tag)):
                sub = self._subset(obs, [i for i in range(len(obs.per_tag)) if i != drop])
                Ts, amb_s, c_s = solve(sub, T_pred)
                if Ts is not None:
                    e = self._rms_px(Ts, sub)
                    if best is None or e < best[0]:
                        best = (e, Ts, amb_s, c_s, sub)
            if best is not None and best[0] <= self.max_reproj_px:
                rms, T, amb, cands, used = best
        if T is None:
            return self._estimate(frame, time_s, None, used, used.ids,
                                  gate="ambiguous" if amb else "reproj", ambiguous=amb,
                                  hypotheses=self._hypotheses(cands, used) if amb else ())
        if rms > self.max_reproj_px:
            return self._estimate(frame, time_s, T, used, used.ids, gate="reproj")
        # the chosen pose first, then the other minima (the smoother may choose again)
        hyps = self._hypotheses(cands, used)
        hyps = tuple(sorted(hyps, key=lambda h: not np.allclose(h.T_cam_cube, T)))
        hyps = hyps if len(hyps) > 1 else ()
        # residuals and covariance once; the gates below only unlabel this estimate
        est = self._estimate(frame, time_s, T, used, used.ids, hypotheses=hyps)
        if self.max_rot_std is not None and _rot_std(est.cov) > self.max_rot_std:
            # a small, far, single face: the rotation is not determined well enough to label;
            # the smoother may still use it (with its covariance) between better frames
            hyps = hyps or self._hypotheses(cands[:1], used)
            return _unlabelled(est, "uncertain", hypotheses=hyps, ambiguous=not self._decisive(hyps))
        if self._is_jump(T, T_pred, time_s):
            self._n_gated += 1
            if self._n_gated >= self.reset_after:
                self.reset()  # the history itself was probably wrong: start afresh
            return _unlabelled(est, "jump")
        self._n_gated = 0
        self._history = (self._history + [(float(time_s), T)])[-2:]
        return replace(est, ambiguous=len(hyps) > 1 and not self._decisive(hyps))

    # -- average fusion ------------------------------------------------------------------------
    def _solve_average(self, obs: _Obs, T_pred):
        """Per-tag IPPE poses composed to cube poses and averaged. Returns (T_cam_cube, amb, cands).

        Per tag, both IPPE solutions (refined by LM on the tag's 4 corners) are considered: the
        best is taken when decisive (as in ``joint``), else the one nearest the prediction, else
        the one nearest the decisive tags' consensus; a tag left ambiguous is dropped.
        Weights: w = area_px * cos(viewing angle) / (1 + (rms_px / corner_sigma)^2) -- bigger,
        more frontal tags with smaller residuals weigh more (pixel area ~ corner count per
        metre, the viewing angle foreshortens one axis, residual ~ detection quality).
        """
        per = []  # (id, [T_cam_cube candidates], decisive, weight inputs)
        sig_px = np.sqrt(self.sigma2_prior) * self.f_px
        for tid, obj_cube, norm, px in obs.per_tag:
            T_tag_cube = self._T_tag_cube[tid]
            obj_tag = geo.transform_points(T_tag_cube, obj_cube)
            obj_tag[:, 2] = 0.0
            try:
                sols = planar_pnp(obj_tag, norm)
            except cv2.error:
                continue
            sols = [refine_lm(T, obj_tag, norm) for T, _ in sols]
            sols = sorted(((T, _rss(T, obj_tag, norm)) for T in sols), key=lambda x: x[1])
            if not sols:
                continue
            decisive = len(sols) == 1 or (sols[1][1] - sols[0][1]) / self._sigma2(sols[0][1], 4) \
                > self.decisive_chi2
            d1, d2 = px[2] - px[0], px[3] - px[1]
            area = 0.5 * abs(d1[0] * d2[1] - d1[1] * d2[0])   # quad area from its diagonals
            per.append((tid, [(T @ T_tag_cube, T, rss) for T, rss in sols],
                        decisive, area))
        if not per:
            return None, False, []
        ref = T_pred
        if ref is None:
            dec = [p[1][0][0] for p in per if p[2]]
            if dec:
                ref = geo.average_poses(np.array(dec)) if len(dec) > 1 else dec[0]
        if ref is None and len(per) > 1:
            ref = self._consensus([p[1] for p in per])
        chosen = []
        for tid, sols, decisive, area in per:
            if decisive:
                chosen.append((tid, sols[0], area))
            elif ref is not None:
                k = int(np.argmin([_rot_angle(s[0][:3, :3], ref[:3, :3]) for s in sols]))
                chosen.append((tid, sols[k], area))
        if not chosen:
            hyps = [(s[0], s[2]) for s in per[0][1]]
            return None, True, hyps
        Ts, w = [], []
        for tid, (T_cam_cube, T_cam_tag, rss), area in chosen:
            view = T_cam_tag[:3, 2]           # tag z (out of the face) in the camera
            ray = T_cam_tag[:3, 3] / np.linalg.norm(T_cam_tag[:3, 3])
            cos_view = max(abs(float(view @ ray)), 0.05)
            rms_px = np.sqrt(rss / 4.0) * self.f_px
            w.append(area * cos_view / (1.0 + (rms_px / sig_px) ** 2))
            Ts.append(T_cam_cube @ self.T_cube_object)   # object poses are what gets averaged
        T_obj = geo.average_poses(np.array(Ts), np.array(w)) if len(Ts) > 1 else Ts[0]
        T_cube = T_obj @ self.T_object_cube
        used_ids = [c[0] for c in chosen]
        if len(used_ids) != len(obs.ids):
            obs = self._subset(obs, [i for i, p in enumerate(obs.per_tag) if p[0] in used_ids])
        return T_cube, False, [(T_cube, _rss(T_cube, obs.obj, obs.norm))]

    @staticmethod
    def _consensus(sols_per_tag, max_spread=np.radians(5.0), margin=np.radians(10.0)):
        """Cube pose on which one solution of every tag agrees: the combination of per-tag
        solutions with the smallest largest pairwise rotation difference, accepted when that
        spread is below ``max_spread`` and the next combination's is ``margin`` larger."""
        import itertools

        scores = []
        for combo in itertools.product(*[range(len(s)) for s in sols_per_tag]):
            Rs = [sols_per_tag[i][k][0][:3, :3] for i, k in enumerate(combo)]
            spread = max(_rot_angle(a, b) for a, b in itertools.combinations(Rs, 2))
            scores.append((spread, combo))
        scores.sort(key=lambda x: x[0])
        if scores[0][0] > max_spread or (len(scores) > 1 and scores[1][0] < scores[0][0] + margin):
            return None
        return sols_per_tag[0][scores[0][1][0]][0]


# ----------------------------------------------------------------------------- backward pass

def resolve_backward(estimates: list[PoseEstimate], *, max_gap_s: float = 0.5,
                     max_dev: float = np.radians(20.0), margin: float = np.radians(3.0),
                     max_rot_std: float | None = np.radians(1.0),
                     from_track: bool = True) -> list[PoseEstimate]:
    """Label ambiguous frames (typically the start of a track, before any decisive frame) with
    the hypothesis nearest to the motion extrapolated backwards from the following labelled
    frames. Walks the list from the end; an ambiguous frame is resolved only when the nearest
    hypothesis is within ``max_dev`` [rad] of the prediction and every other one is ``margin``
    [rad] further away (or within ``margin`` of the chosen one, so that either is as good), and
    its rotation standard deviation is at most ``max_rot_std`` [rad] (as the tracker's gate).
    estimates: in time order. Returns a new list (resolved frames get gate "ok"; ``ambiguous``
    stays True as a record that motion resolved them).

    from_track: then label the frames still gated "uncertain" or "ambiguous" from the track
    (:func:`label_from_track`): their own fit fixes the translation but not the rotation."""
    out = list(estimates)
    nxt: list[tuple[float, np.ndarray]] = []   # the two following accepted (time, T_cam_cube)
    for i in range(len(out) - 1, -1, -1):
        e = out[i]
        if e.T_cam_cube is not None:
            nxt = [(e.time_s, e.T_cam_cube)] + nxt[:1]
            continue
        if not (e.gate == "ambiguous" and e.hypotheses and nxt):
            continue
        t1, T1 = nxt[0]
        if t1 - e.time_s > max_gap_s:
            continue
        R_pred = T1[:3, :3]
        if len(nxt) > 1 and 0 < nxt[1][0] - t1 <= max_gap_s:
            s = (e.time_s - t1) / (nxt[1][0] - t1)   # negative: backwards
            R_pred = _scaled_motion(T1[:3, :3], nxt[1][1][:3, :3], s) @ T1[:3, :3]
        ang = [_rot_angle(h.T_cam_cube[:3, :3], R_pred) for h in e.hypotheses]
        k = int(np.argmin(ang))
        if ang[k] > max_dev:
            continue
        if max_rot_std is not None and _rot_std(e.hypotheses[k].cov) > max_rot_std:
            continue
        Rk = e.hypotheses[k].T_cam_cube[:3, :3]
        if not all(a > ang[k] + margin or _rot_angle(h.T_cam_cube[:3, :3], Rk) < margin
                   for j, (a, h) in enumerate(zip(ang, e.hypotheses)) if j != k):
            continue
        T = e.hypotheses[k].T_cam_cube
        T_oc = e.T_object_cube if e.T_object_cube is not None else np.eye(4)
        out[i] = replace(e, T_cam_cube=T, T_cam_object=T @ geo.invert(T_oc), gate="ok",
                         cov=e.hypotheses[k].cov)
        nxt = [(e.time_s, T)] + nxt[:1]
    return label_from_track(out) if from_track else out


def label_from_track(estimates: list[PoseEstimate], **smooth_kwargs) -> list[PoseEstimate]:
    """Label the frames gated "uncertain" or "ambiguous" (with hypotheses) from the track.

    Such a frame (typically one small face far away) has a good translation but a rotation the
    corners alone do not fix (standard deviation above the tracker's limit; two-fold ambiguity).
    The fixed-interval smoother (``smooth.smooth_track``, with ``smooth_kwargs``) chooses its
    hypothesis along the track (Viterbi over the minima, anchored by decisive frames) and fuses
    its rotation with the neighbouring frames by their covariances; the frame takes that smoothed
    pose (``smoothed=True``, ``ambiguous`` kept as recorded) when the smoother labels it. Frames
    labelled by their own fit are returned unchanged (no smoothing of them here), and a frame the
    smoother leaves unlabelled (no decisive frame in its track, outlier, smoothed rotation still
    too uncertain) keeps the smoother's gate. Only the tracks that contain such frames are
    smoothed. estimates: one video's frames in time order. Returns a new list.
    """
    from .smooth import smooth_track, track_indices

    todo = {i for i, e in enumerate(estimates)
            if e.T_cam_cube is None and e.hypotheses and e.gate in ("uncertain", "ambiguous")}
    if not todo:
        return list(estimates)
    tracks = [tr for tr in track_indices(estimates, smooth_kwargs.get("max_gap_s", 0.5))
              if todo.intersection(tr)]
    sel = [i for tr in tracks for i in tr]
    sm = smooth_track([estimates[i] for i in sel], **smooth_kwargs)
    out = list(estimates)
    for i, e in zip(sel, sm):
        if i in todo:
            out[i] = e if e.T_cam_cube is not None else replace(estimates[i], gate=e.gate)
    return out
