"""Hand-eye solver on real data: yac's motion-capture set (a D435i with mocap markers filming an
aprilgrid whose body is also tracked). Same chain as the arm: T_cam_grid_i = X @ B_i @ Y with
B_i = inv(T_world_body_i) @ T_world_target_i (mocap), X = T_cam_body, Y = T_target_grid.
No ground truth for X, Y is published, so the check is the fit: reprojection of 4000+ corners."""
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from mocap_gt.arm.handeye import TargetObservation, solve_hand_eye
from mocap_gt.core.geometry import invert, make_T

DATA = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "chutsu_yac" / "yac" / "tests" / "test_data" / "mocap_data"


def _mocap(p):
    a = np.loadtxt(p, delimiter=",", skiprows=1)
    return a[:, 0], a[:, 1:4], a[:, 4:8]


def _pose_at(ts, mocap):
    t, xyz, q = mocap
    k = int(np.clip(np.searchsorted(t, ts), 1, len(t) - 1))
    s = (ts - t[k - 1]) / (t[k] - t[k - 1])
    R = Slerp([0, 1], Rotation.from_quat(q[[k - 1, k]]))([s])[0].as_matrix()
    return make_T(R, xyz[k - 1] * (1 - s) + xyz[k] * s)


@pytest.fixture(scope="module")
def data():
    if not DATA.is_dir():
        pytest.skip(f"../shared/realdata not found: {DATA}")
    body, target = _mocap(DATA / "body0/data.csv"), _mocap(DATA / "target0/data.csv")
    frames = []
    for f in sorted((DATA / "grid0/cam0/data").glob("*.csv")):
        a = np.loadtxt(f, delimiter=",", comments="#")  # yac's corners: kp_x, kp_y [px], p_x..p_z [m]
        frames.append((float(f.stem), a[:, 5:7], a[:, 7:10]))
    # intrinsics are not published with the set: calibrate them from the same corners (radtan)
    rms, K, dist, rv, tv = cv2.calibrateCamera([p.astype(np.float32) for _, _, p in frames],
                                               [kp.astype(np.float32) for _, kp, _ in frames], (640, 480), None, None)
    assert rms < 0.5
    A = np.stack([make_T(Rotation.from_rotvec(r.ravel()).as_matrix(), t.ravel()) for r, t in zip(rv, tv)])
    obs = [TargetObservation(p, cv2.undistortPoints(kp.reshape(-1, 1, 2), K, dist).reshape(-1, 2))
           for _, kp, p in frames]
    return frames, body, target, A, obs, K


def _B(frames, body, target, offset_s=0.0):
    return np.stack([invert(_pose_at(ts + offset_s * 1e9, body)) @ _pose_at(ts + offset_s * 1e9, target)
                     for ts, _, _ in frames])


def test_real_mocap_chain_fits_to_a_pixel(data):
    frames, body, target, A, obs, K = data
    r = solve_hand_eye(A, _B(frames, body, target), obs, focal=K[0, 0])
    assert r.n_inliers >= 28 and len(r.inliers) == 30
    rms = r.reproj_rms_px[np.array(r.inliers)]
    assert np.median(rms) < 1.2          # measured 0.86 px
    assert abs(r.T_ee_target[2, 3]) < 0.02  # the grid lies on the tracked target body's plane
    # pose-only refinement (no corners) agrees with the reprojection solution within 2 cm
    r2 = solve_hand_eye(A, _B(frames, body, target))
    assert np.linalg.norm(r2.T_cam_base[:3, 3] - r.T_cam_base[:3, 3]) < 0.02


def test_real_mocap_sync_and_wrong_chain(data):
    frames, body, target, A, obs, K = data
    med = {}
    for off in (-0.04, 0.0, 0.04):
        r = solve_hand_eye(A, _B(frames, body, target, off), obs, focal=K[0, 0], reject=False)
        med[off] = float(np.median(r.reproj_rms_px))
    assert med[0.0] < min(med[-0.04], med[0.04])   # camera and mocap clocks agree
    # the wrong composition (body in target instead of target in body) does not fit at all
    Bw = np.stack([invert(b) for b in _B(frames, body, target)])
    rw = solve_hand_eye(A, Bw, obs, focal=K[0, 0], reject=False)
    assert np.median(rw.reproj_rms_px) > 10 * med[0.0]
