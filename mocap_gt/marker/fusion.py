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
(:func:`passes.resolve_backward`).

Gating (``PoseEstimate.gate``): ``"ok"``, ``"no-tags"``, ``"ambiguous"``, ``"reproj"`` (RMS
reprojection error above ``max_reproj_px`` even after dropping the worst tag), ``"jump"``
(the pose moved faster than ``max_speed`` m/s or ``max_rate`` rad/s from the prediction),
``"uncertain"`` (rotation standard deviation above ``max_rot_std``: a small far single face),
``"outlier"`` (rejected by the smoother's Mahalanobis gate); described in ``GATE_REASONS``.
"uncertain" and "ambiguous" are the tracker's per-frame verdicts, not final: such a frame keeps
its hypotheses (translation good, rotation poorly fixed or two-fold), and the post-pass
:func:`passes.resolve_backward` labels it from the track (:func:`passes.label_from_track`: the hypothesis
chosen along the track, the rotation fused with the neighbouring frames by covariance;
``ambiguous``/``smoothed`` record it). Only a frame whose track has no frame that decides the
ambiguity, or whose track-fused rotation is still too uncertain, stays unlabelled.

Covariance. Each labelled estimate carries ``cov`` (6, 6): the covariance of the pose error
of ``T_cam_cube`` as ``[dtheta (3) rad, dt (3) m]`` with ``R = exp(dtheta) R_hat`` (rotation
perturbed on the left, in the camera frame) and ``t = t_hat + dt``, from the Gauss-Newton normal
matrix of the corner residuals. The smoother (``smooth.py``) weights frames with it.
"""
from __future__ import annotations

import itertools
from dataclasses import astuple, dataclass, replace

import cv2
import numpy as np

from ..core import geometry as geo
from ..core import pnp
from .rs_track import neighbour_twist, refit_velocity
from .track import Hypothesis, PoseEstimate, rot_std

_COPLANAR_COS = np.cos(np.radians(5.0))   # tags whose normals are within 5 deg share a face


def _same_minimum(T: np.ndarray, U: np.ndarray) -> bool:
    """Two poses (4, 4) [m] are the same minimum of the reprojection error: within 0.5 deg and
    1 mm per metre of T's depth (at least 1 mm)."""
    return bool(geo.relative_angle(T[:3, :3], U[:3, :3]) <= np.radians(0.5)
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


@dataclass(frozen=True)
class TrackerConfig:
    """Settings of :class:`PoseTracker` (see the module doc for the gates)."""

    method: str = "joint"                           # "joint" (one PnP over all corners) | "average"
    corner_sigma_px: float = 0.3                    # assumed corner noise [px] (floor of the per-frame estimate)
    max_reproj_px: float = 3.0                      # gate on the RMS reprojection error [px]
    decisive_chi2: float = 25.0                     # a candidate wins without history when better by this many sigma^2
    max_speed: float = 5.0                          # plausible object speed relative to the camera [m/s]
    max_rate: float = float(np.radians(720.0))      # plausible rotation rate relative to the camera [rad/s]
    history_s: float = 0.5                          # how old the last pose may be to serve as a prediction [s]
    reset_after: int = 5                            # consecutive gated frames after which the history is dropped
    max_hyp_chi2: float = 100.0                     # hypotheses kept within this chi^2 of the best minimum
    max_rot_std: float | None = float(np.radians(1.0))  # largest rotation std of a labelled frame [rad] (None: no limit)
    multi_face_shortcut: bool = True                # >= 2 faces and SQPnP = predicted minimum: skip the planar flips
    min_view_cos: float | None = 0.3                # tags seen more obliquely (cos of normal to line of sight) leave the final fit (None: keep all)

    def __post_init__(self):
        if self.method not in ("joint", "average"):
            raise ValueError(f"unknown fusion method {self.method!r}")


class PoseTracker:
    """Frame-by-frame pose of the object from tag detections; keeps the recent motion to resolve
    ambiguities and gate jumps. One tracker per video (stateful), frames in time order.

    camera: ``camera.Camera`` (its focal length converts normalised residuals to px).
    rig: ``rig.Rig`` (tag poses on the cube, T_object_cube).
    method: overrides ``config.method`` when given; config: :class:`TrackerConfig`, keyword
    overrides replace its fields. readout_s: rolling-shutter read-out time [s] of the rows top
    to bottom (0: global shutter, the poses fitted to all corners at once); with a read-out the
    track's poses are at each frame's mid read-out (``time_s + readout_s / 2``), the labels at
    the cube's rows' time (``passes.to_label_time``, docs/conventions.md); see
    :meth:`refine_rolling_shutter`. ``multi_face_shortcut`` measured on four 4K recordings:
    tracking 1.5-3.0 -> 0.8-1.8 ms/frame, the same frames labelled, poses within 34 um /
    1.5e-4 deg of the full search (LM stopping).
    """

    def __init__(self, camera, rig, method: str | None = None, config: TrackerConfig | None = None,
                 readout_s: float = 0.0, **overrides):
        if method is not None:
            overrides["method"] = method
        c = replace(config or TrackerConfig(), **overrides)
        self.config = c
        (method, corner_sigma_px, max_reproj_px, decisive_chi2, max_speed, max_rate, history_s,
         reset_after, max_hyp_chi2, max_rot_std, multi_face_shortcut, min_view_cos) = astuple(c)
        self.camera = camera
        self.rig = rig
        if not readout_s >= 0:
            raise ValueError(f"readout_s must be >= 0, got {readout_s}")
        self.readout_s = float(readout_s)   # rolling-shutter read-out, row 0 to H-1 [s]; 0 = global
        self._row_scale = self.readout_s / max(int(camera.resolution[1]) - 1, 1)   # [s/px]
        self._twist: np.ndarray | None = None   # a frame's motion (6,) while rolling-shutter refitting
        self._rs_obs: dict[int, _Obs] = {}      # frame -> corners of its fit (with a read-out)
        self.rs_passes = 0                      # sweeps the last refine_rolling_shutter took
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
        self.min_view_cos = None if min_view_cos is None else float(min_view_cos)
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
        return geo.make_T(geo.scaled_rotation(T0[:3, :3], T1[:3, :3], s) @ T1[:3, :3],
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
            cands.append(pnp.joint_pnp(obs.obj, obs.norm))
        except (ValueError, cv2.error):
            pass
        groups = self._faces(obs)
        pred = pnp.joint_pnp(obs.obj, obs.norm, T_init=T_pred) if T_pred is not None else None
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
                sols = pnp.planar_pnp(obj_plane, norm)
            except cv2.error:
                continue
            for T_cam_plane, _ in sols:
                cands.append(pnp.joint_pnp(obs.obj, obs.norm, T_init=T_cam_plane @ T_plane_cube))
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
            ang = [geo.relative_angle(c[0][:3, :3], T_pred[:3, :3]) for c in plausible]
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
                out.append(Hypothesis(T, float(d), self._cov(T, obs.obj, obs.norm, obs.per_tag, sigma2)))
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
            rss_norm = self._rss(T_cube, obj, norm, sel)
            rms = float(np.sqrt(rss_norm / len(obj))) * self.f_px
            cov = self._cov(T_cube, obj, norm, sel, self._sigma2(rss_norm, len(obj)))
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

    def _frontal_refit(self, T: np.ndarray, obs: _Obs) -> tuple[np.ndarray, _Obs]:
        """(T_cam_cube, corners) refitted (LM from T) without the tags seen at a grazing angle
        (cos of the angle between the tag's normal and the line of sight below
        ``min_view_cos`` at T) when a better-seen tag remains and fixes the rotation within
        ``max_rot_std`` on its own; else (T, obs) unchanged. The
        minimum was chosen with every tag (ambiguity, gates); the corners of grazing tags are
        biased (measured, docs/decisions/accuracy-handheld.md: 0.2-0.4 px against 0.02-0.06 px
        on the frontal tags of the same frames) and pulled 2-4 m poses by 1 mm."""
        if self.min_view_cos is None or len(obs.per_tag) < 2:
            return T, obs
        keep = []
        for i, (tid, *_rest) in enumerate(obs.per_tag):
            T_cam_tag = T @ self._tags[tid].T_cube_tag
            ray = T_cam_tag[:3, 3] / max(float(np.linalg.norm(T_cam_tag[:3, 3])), 1e-12)
            if abs(float(T_cam_tag[:3, 2] @ ray)) >= self.min_view_cos:
                keep.append(i)
        if not keep or len(keep) == len(obs.per_tag):
            return T, obs
        sub = self._subset(obs, keep)
        T_sub = pnp.refine_lm(T, sub.obj, sub.norm)
        if self.max_rot_std is not None:
            rss = self._rss(T_sub, sub.obj, sub.norm, sub.per_tag)
            cov = self._cov(T_sub, sub.obj, sub.norm, sub.per_tag, self._sigma2(rss, len(sub.obj)))
            if rot_std(cov) > self.max_rot_std:
                return T, obs   # far away a grazing tag's corners still fix the rotation
        return T_sub, sub

    def _rms_px(self, T, obs: _Obs) -> float:
        return float(np.sqrt(self._rss(T, obs.obj, obs.norm, obs.per_tag) / len(obs.obj))) * self.f_px

    # -- rolling shutter -----------------------------------------------------------------------
    def _dt(self, per_tag) -> np.ndarray:
        """Times (N,) [s] of the corners of per_tag relative to mid read-out, from their rows."""
        v = np.concatenate([p[3][:, 1] for p in per_tag])
        return v * self._row_scale - 0.5 * self.readout_s

    def _rss(self, T, obj, norm, per_tag) -> float:
        if self._twist is None:
            return pnp.rss(T, obj, norm)
        return pnp.rs_rss(T, obj, norm, self._dt(per_tag), self._twist)

    def _cov(self, T, obj, norm, per_tag, sigma2) -> np.ndarray:
        if self._twist is None:
            return pnp.pose_covariance(T, obj, norm, sigma2)
        return pnp.rs_pose_covariance(T, obj, norm, sigma2, self._dt(per_tag), self._twist)

    def refine_rolling_shutter(self, estimates: list[PoseEstimate], max_passes: int = 20,
                               tol: float = 1e-8) -> list[PoseEstimate]:
        """The track refitted with each corner at its row's time (``pnp.refine_rs``): the poses
        at mid read-out, the motion over the read-out the twist from the neighbouring frames'
        poses (central differences). Starts from the global-shutter fits of :meth:`update` and
        sweeps the track (Jacobi steps: a frame's twist from its neighbours' poses of the
        previous sweep; converged faster than Gauss-Seidel on tests/test_rolling_shutter.py)
        until no pose moves by more than ``tol`` [rad, m] or after ``max_passes``.
        A frame without a neighbour pose keeps its global-shutter fit. Pose, covariance,
        reprojection RMS and hypotheses are replaced; gates and tags are kept. Readout 0: the
        estimates unchanged."""
        ests = list(estimates)
        if self.readout_s == 0:
            return ests
        poses = [e.T_cam_cube for e in ests]
        times = [e.time_s for e in ests]
        twists: list = [None] * len(ests)
        for n in range(max_passes):
            new, change = list(poses), 0.0
            for i, e in enumerate(ests):
                obs = self._rs_obs.get(e.frame)
                if poses[i] is None or obs is None:
                    continue
                twists[i] = neighbour_twist(times, poses, i, self.history_s, self._label_dt(obs))
                if twists[i] is not None:
                    new[i] = pnp.refine_rs(poses[i], obs.obj, obs.norm, self._dt(obs.per_tag), twists[i])
                    change = max(change, *geo.pose_error(new[i], poses[i]))
            poses = new
            self.rs_passes = n + 1
            if change < tol:
                break
        refit_velocity(poses, twists, [self._rs_corners(e) for e in ests])
        out = []
        for i, e in enumerate(ests):
            obs = self._rs_obs.get(e.frame)
            if obs is None:
                out.append(e)
                continue
            if twists[i] is None and e.hypotheses:   # unlabelled: motion from the labelled neighbours
                twists[i] = neighbour_twist(times, poses, i, self.history_s, self._label_dt(obs))
            out.append(self._rs_estimate(e, obs, poses[i], twists[i]))
        return out

    def _label_dt(self, obs: _Obs) -> float:
        """The cube's rows' mean time [s] from mid read-out (the label's time)."""
        return float(np.mean(self._dt(obs.per_tag)))

    def _rs_corners(self, e: PoseEstimate):
        """(obj, norm, dt) of estimate e's corners for the rolling-shutter fits, or None."""
        obs = self._rs_obs.get(e.frame)
        return None if obs is None else (obs.obj, obs.norm, self._dt(obs.per_tag))

    def _rs_estimate(self, e: PoseEstimate, obs: _Obs, T, twist) -> PoseEstimate:
        """e with pose T (4, 4) (or None) fitted under twist, its covariance, RMS, hypotheses."""
        label_dt = self._label_dt(obs)
        if twist is None:   # the global-shutter fit: about the pose when the cube's rows were read
            return replace(e, label_dt_s=label_dt)
        self._twist = twist
        e = replace(e, label_dt_s=label_dt, twist=np.asarray(twist, float))
        try:
            dt = self._dt(obs.per_tag)
            hyps = tuple(replace(h, T_cam_cube=pnp.refine_rs(h.T_cam_cube, obs.obj, obs.norm, dt, twist))
                         for h in e.hypotheses)
            if hyps:
                sigma2 = self._sigma2(min(self._rss(h.T_cam_cube, obs.obj, obs.norm, obs.per_tag)
                                          for h in hyps), len(obs.obj))
                rss = [self._rss(h.T_cam_cube, obs.obj, obs.norm, obs.per_tag) for h in hyps]
                hyps = tuple(replace(h, dchi2=float((r - min(rss)) / sigma2),
                                     cov=self._cov(h.T_cam_cube, obs.obj, obs.norm, obs.per_tag, sigma2))
                             for h, r in zip(hyps, rss))
            if T is None or e.T_cam_cube is None:
                return replace(e, hypotheses=hyps)
            rss_norm = self._rss(T, obs.obj, obs.norm, obs.per_tag)
            return replace(e, T_cam_cube=T, T_cam_object=T @ self.T_cube_object,
                           reproj_rms_px=float(np.sqrt(rss_norm / len(obs.obj))) * self.f_px,
                           cov=self._cov(T, obs.obj, obs.norm, obs.per_tag,
                                         self._sigma2(rss_norm, len(obs.obj))),
                           hypotheses=hyps)
        finally:
            self._twist = None

    def _is_jump(self, T: np.ndarray, T_pred: np.ndarray | None, time_s: float) -> bool:
        if T_pred is None:
            return False
        dt = max(time_s - self._history[-1][0], 1e-3)
        d_ang = geo.relative_angle(T[:3, :3], T_pred[:3, :3])
        d_pos = float(np.linalg.norm(T[:3, 3] - T_pred[:3, 3]))
        # allowance: plausible motion plus the depth uncertainty of a small target far away
        return bool(d_ang > self.max_rate * dt + np.radians(10.0)
                    or d_pos > self.max_speed * dt + 0.02 * T[2, 3])

    def update(self, frame: int, time_s: float, detections) -> PoseEstimate:
        """Pose of one frame from its detections (list of ``detect.TagDetection``), fitted with
        a global shutter; with a read-out the corners are kept for :meth:`refine_rolling_shutter`."""
        est, used = self._update(frame, time_s, detections)
        if self.readout_s > 0 and used is not None and (est.T_cam_cube is not None or est.hypotheses):
            self._rs_obs[int(frame)] = used
        return est

    def _update(self, frame: int, time_s: float, detections) -> tuple[PoseEstimate, _Obs | None]:
        obs = self._observations(detections)
        if obs is None:
            return PoseEstimate(int(frame), float(time_s), None, None, (), float("nan"), False,
                                "no-tags", T_object_cube=self.T_object_cube), None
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
                                  hypotheses=self._hypotheses(cands, used) if amb else ()), used
        if rms > self.max_reproj_px:
            return self._estimate(frame, time_s, T, used, used.ids, gate="reproj"), used
        # the chosen pose first, then the other minima (the smoother may choose again)
        hyps = self._hypotheses(cands, used)
        hyps = tuple(sorted(hyps, key=lambda h: not np.allclose(h.T_cam_cube, T)))
        hyps = hyps if len(hyps) > 1 else ()
        if self.method == "joint":
            T, used = self._frontal_refit(T, used)
        # residuals and covariance once; the gates below only unlabel this estimate
        est = self._estimate(frame, time_s, T, used, used.ids, hypotheses=hyps)
        if self.max_rot_std is not None and rot_std(est.cov) > self.max_rot_std:
            # a small, far, single face: the rotation is not determined well enough to label;
            # the smoother may still use it (with its covariance) between better frames
            hyps = hyps or self._hypotheses(cands[:1], used)
            return _unlabelled(est, "uncertain", hypotheses=hyps, ambiguous=not self._decisive(hyps)), used
        if self._is_jump(T, T_pred, time_s):
            self._n_gated += 1
            if self._n_gated >= self.reset_after:
                self.reset()  # the history itself was probably wrong: start afresh
            return _unlabelled(est, "jump"), used
        self._n_gated = 0
        self._history = (self._history + [(float(time_s), T)])[-2:]
        return replace(est, ambiguous=len(hyps) > 1 and not self._decisive(hyps)), used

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
                sols = pnp.planar_pnp(obj_tag, norm)
            except cv2.error:
                continue
            sols = [pnp.refine_lm(T, obj_tag, norm) for T, _ in sols]
            sols = sorted(((T, pnp.rss(T, obj_tag, norm)) for T in sols), key=lambda x: x[1])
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
                k = int(np.argmin([geo.relative_angle(s[0][:3, :3], ref[:3, :3]) for s in sols]))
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
        return T_cube, False, [(T_cube, pnp.rss(T_cube, obs.obj, obs.norm))]

    @staticmethod
    def _consensus(sols_per_tag, max_spread=np.radians(5.0), margin=np.radians(10.0)):
        """Cube pose on which one solution of every tag agrees: the combination of per-tag
        solutions with the smallest largest pairwise rotation difference, accepted when that
        spread is below ``max_spread`` and the next combination's is ``margin`` larger."""
        scores = []
        for combo in itertools.product(*[range(len(s)) for s in sols_per_tag]):
            Rs = [sols_per_tag[i][k][0][:3, :3] for i, k in enumerate(combo)]
            spread = max(geo.relative_angle(a, b) for a, b in itertools.combinations(Rs, 2))
            scores.append((spread, combo))
        scores.sort(key=lambda x: x[0])
        if scores[0][0] > max_spread or (len(scores) > 1 and scores[1][0] < scores[0][0] + margin):
            return None
        return sols_per_tag[0][scores[0][1][0]][0]
