"""Whole-track passes after the per-frame tracker: ambiguous frames resolved backwards from the
following motion, uncertain/ambiguous frames labelled from the smoothed track, and (rolling
shutter) each pose moved to its label time."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..core import geometry as geo
from .smooth import SmootherConfig, smooth_track, track_indices
from .track import PoseEstimate, rot_std


def resolve_backward(estimates: list[PoseEstimate], *, max_gap_s: float = 0.5,
                     max_dev: float = np.radians(20.0), margin: float = np.radians(3.0),
                     max_rot_std: float | None = np.radians(1.0),
                     from_track: bool = True, smoother: SmootherConfig | None = None) -> list[PoseEstimate]:
    """Label ambiguous frames (typically the start of a track, before any decisive frame) with
    the hypothesis nearest to the motion extrapolated backwards from the following labelled
    frames. Walks the list from the end; an ambiguous frame is resolved only when the nearest
    hypothesis is within ``max_dev`` [rad] of the prediction and every other one is ``margin``
    [rad] further away (or within ``margin`` of the chosen one, so that either is as good), and
    its rotation standard deviation is at most ``max_rot_std`` [rad] (as the tracker's gate).
    estimates: in time order. Returns a new list (resolved frames get gate "ok"; ``ambiguous``
    stays True as a record that motion resolved them).

    from_track: then label the frames still gated "uncertain" or "ambiguous" from the track
    (:func:`label_from_track`, with the ``smoother`` config): their own fit fixes the
    translation but not the rotation."""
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
            R_pred = geo.scaled_rotation(T1[:3, :3], nxt[1][1][:3, :3], s) @ T1[:3, :3]
        ang = [geo.relative_angle(h.T_cam_cube[:3, :3], R_pred) for h in e.hypotheses]
        k = int(np.argmin(ang))
        if ang[k] > max_dev:
            continue
        if max_rot_std is not None and rot_std(e.hypotheses[k].cov) > max_rot_std:
            continue
        Rk = e.hypotheses[k].T_cam_cube[:3, :3]
        if not all(a > ang[k] + margin or geo.relative_angle(h.T_cam_cube[:3, :3], Rk) < margin
                   for j, (a, h) in enumerate(zip(ang, e.hypotheses)) if j != k):
            continue
        T = e.hypotheses[k].T_cam_cube
        T_oc = e.T_object_cube if e.T_object_cube is not None else np.eye(4)
        out[i] = replace(e, T_cam_cube=T, T_cam_object=T @ geo.invert(T_oc), gate="ok",
                         cov=e.hypotheses[k].cov)
        nxt = [(e.time_s, T)] + nxt[:1]
    return label_from_track(out, smoother) if from_track else out


def label_from_track(estimates: list[PoseEstimate], config: SmootherConfig | None = None,
                     **smooth_kwargs) -> list[PoseEstimate]:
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
    smoothed. estimates: one video's frames in time order; config: the smoother's settings
    (``smooth_kwargs`` override fields). Returns a new list.
    """
    todo = {i for i, e in enumerate(estimates)
            if e.T_cam_cube is None and e.hypotheses and e.gate in ("uncertain", "ambiguous")}
    if not todo:
        return list(estimates)
    gap = smooth_kwargs.get("max_gap_s", (config or SmootherConfig()).max_gap_s)
    tracks = [tr for tr in track_indices(estimates, gap) if todo.intersection(tr)]
    sel = [i for tr in tracks for i in tr]
    sm = smooth_track([estimates[i] for i in sel], config, **smooth_kwargs)
    out = list(estimates)
    for i, e in zip(sel, sm):
        if i in todo:
            out[i] = e if e.T_cam_cube is not None else replace(estimates[i], gate=e.gate)
    return out


def to_label_time(estimates: list[PoseEstimate]) -> list[PoseEstimate]:
    """The poses moved from mid read-out (the track's, evenly spaced in time for the passes and
    the smoother) to each frame's label time, mid read-out + ``label_dt_s`` (the cube's rows'
    mean time, docs/conventions.md): T <- Exp(label_dt_s * twist) T, exact under the motion the
    rolling-shutter fit assumed (a frame fitted without a twist keeps its pose: a global-shutter
    fit is about the pose when the cube's rows were read). Hypotheses, covariance and times are
    kept; ``label_dt_s`` stays (the written ``label_time_s`` is built from it)."""
    out = []
    for e in estimates:
        if e.T_cam_cube is None or e.twist is None or e.label_dt_s == 0.0:
            out.append(e)
            continue
        M = geo.se3_exp(e.label_dt_s * e.twist)
        out.append(replace(e, T_cam_cube=M @ e.T_cam_cube,
                           T_cam_object=None if e.T_cam_object is None else M @ e.T_cam_object))
    return out
