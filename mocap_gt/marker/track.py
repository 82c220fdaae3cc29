"""Records of a pose track: per-frame estimates, their competing hypotheses, why a frame is
(un)labelled. Produced by ``fusion.PoseTracker``, consumed by the whole-track passes
(``passes.py``, ``smooth.py``) and the writers."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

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
    # rolling shutter: the label's time minus the pose's (mid read-out) [s]: the mean time of the
    # corners fitted (the cube's rows); the camera-frame twist (6,) [rad/s, m/s] fitted with them
    label_dt_s: float = 0.0
    twist: np.ndarray | None = field(default=None, repr=False)


@dataclass(frozen=True)
class Hypothesis:
    """One local minimum of a frame's reprojection error: T_cam_cube (4, 4) [m], its RSS excess
    over the best minimum in units of the corner noise variance (chi^2, 0 for the best) and its
    covariance (6, 6) (see module doc)."""

    T_cam_cube: np.ndarray
    dchi2: float
    cov: np.ndarray


def rot_std(cov: np.ndarray | None) -> float:
    """Largest standard deviation [rad] of the rotation part of a pose covariance (6, 6)."""
    if cov is None:
        return float("inf")
    return float(np.sqrt(max(np.linalg.eigvalsh(cov[:3, :3]).max(), 0.0)))
