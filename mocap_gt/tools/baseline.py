"""The strong baseline: what a careful user writes in 40 lines to get a tag-cube pose per frame.

Issue 14 item 2. Every accuracy figure of ``mocap-gt process`` is compared with this, side by
side on the same frames (``benchmarks/bench_process.py``, ``benchmarks/accuracy_envelope.py``,
the demo's table):

1. the whole frame undistorted with OpenCV to a pinhole image with the same K
   (``cv2.initUndistortRectifyMap`` + ``cv2.remap``, bilinear; ``cv2.fisheye`` for the
   equidistant model; ds/eucm, which OpenCV lacks, through ``Camera.project`` on the same grid);
2. pupil-apriltags at ``quad_decimate`` 1 (full resolution) with its default settings
   otherwise, on the undistorted frame; detections of ids outside the rig or with corrected
   bits dropped; corners shifted by -0.5 px (pupil puts pixel centres at +0.5, OpenCV at 0);
3. one joint pose over all corners of all rig tags of the frame: ``cv2.solvePnP`` SOLVEPNP_SQPNP,
   then ``cv2.solvePnPRefineLM``, on the undistorted pixels with K and no distortion;
4. ``T_cam_object = T_cam_cube @ inv(T_object_cube)``. No tracking, no gating, no smoothing: a
   frame with a detected tag gets a pose.

It deliberately uses nothing of ``mocap_gt.tags`` except :func:`detect.pupil_detector`, which is
pupil's own Detector with a destructor that does not crash at exit (the detection is pupil's).
"""
from __future__ import annotations

import cv2
import numpy as np

from ..core import geometry as geo
from ..tags.detect import pupil_detector


def undistort_maps(camera) -> tuple[np.ndarray, np.ndarray]:
    """(map_x, map_y) (H, W) float32: the source pixel [px, OpenCV centres] of each pixel of the
    pinhole image with the camera's own K (``cv2.remap`` maps)."""
    K, w, h = camera.K, camera.width, camera.height
    if camera.model in ("ds", "eucm"):
        # no OpenCV model: the same maps from the camera's own projection
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        fu, fv, pu, pv = camera.fu_fv_pu_pv
        rays = np.stack([(u - pu) / fu, (v - pv) / fv, np.ones_like(u)], -1).reshape(-1, 3)
        uv, ok = camera.project(rays)
        uv[~ok] = -1.0
        uv = uv.reshape(h, w, 2).astype(np.float32)
        return uv[..., 0].copy(), uv[..., 1].copy()
    K, dist = camera.cv_K_dist()
    if camera.model == "pinhole-equi":
        return cv2.fisheye.initUndistortRectifyMap(K, dist, np.eye(3), K, (w, h), cv2.CV_32FC1)
    return cv2.initUndistortRectifyMap(K, dist, None, K, (w, h), cv2.CV_32FC1)


class StrongBaseline:
    """Per-frame T_cam_object of the strong baseline (module doc). camera: ``Camera`` of the
    frames; rig: ``Rig``. One instance per thread (it owns a pupil Detector)."""

    def __init__(self, camera, rig):
        self.camera, self.rig = camera, rig
        self.map_x, self.map_y = undistort_maps(camera)
        self.K = camera.K
        self.det = pupil_detector(families=rig.tag_family or "tag36h11", quad_decimate=1.0)
        self.obj = {t.id: t.corners_cube() for t in rig.tags}
        self.T_cube_object = geo.invert(rig.T_object_cube)

    def undistort(self, gray: np.ndarray) -> np.ndarray:
        """(H, W) uint8 pinhole image with the camera's K."""
        return cv2.remap(gray, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def corners(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(obj (N, 3) [m] cube frame, px (N, 2) [px, undistorted pinhole image, OpenCV
        centres]) of all rig-tag corners detected in one frame gray (H, W) uint8."""
        obj, px = [], []
        for d in self.det.detect(np.ascontiguousarray(self.undistort(gray))):
            if d.tag_id in self.obj and d.hamming == 0:
                obj.append(self.obj[d.tag_id])
                px.append(np.asarray(d.corners, float) - 0.5)
        if not obj:
            return np.zeros((0, 3)), np.zeros((0, 2))
        return np.vstack(obj), np.vstack(px)

    def pose(self, gray: np.ndarray) -> np.ndarray | None:
        """T_cam_object (4, 4) [m] of one frame, or None (no rig tag detected)."""
        obj, px = self.corners(gray)
        if len(obj) < 4:
            return None
        ok, rvec, tvec = cv2.solvePnP(obj, px, self.K, None, flags=cv2.SOLVEPNP_SQPNP)
        if not ok:
            return None
        rvec, tvec = cv2.solvePnPRefineLM(obj, px, self.K, None, rvec, tvec)
        return geo.T_from_rvec(rvec.ravel(), tvec.ravel()) @ self.T_cube_object


def strong_baseline_poses(video, camera, rig, frames=None) -> dict[int, np.ndarray]:
    """{frame index: T_cam_object (4, 4) [m]} of the strong baseline over a video (every frame,
    or only the indices in ``frames``)."""
    from ..io.video import VideoReader

    base = StrongBaseline(camera, rig)
    want = None if frames is None else set(int(i) for i in frames)
    out = {}
    with VideoReader(video) as r:
        for fr in r.frames(gray=True):
            if want is not None and fr.index not in want:
                continue
            T = base.pose(fr.image)
            if T is not None:
                out[fr.index] = T
    return out
