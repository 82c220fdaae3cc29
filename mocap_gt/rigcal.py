"""Bundle self-calibration of the tag poses on the cube (``mocap-gt rig calibrate``).

From frames where several tags are seen together, a bundle adjustment over all their corners
estimates each tag's true pose on the cube, T_cube_tag, while one reference tag is held at its
nominal pose (so the calibrated cube frame stays aligned with the nominal one and the rig's
T_object_cube still applies). Unknowns: a 6-vector per non-reference tag (rotation vector
[rad] and translation [m] of the correction, applied in the tag frame:
``T_cube_tag = T_nominal @ [R(dr) | dt]``) and a 6-vector per frame (an increment of T_cam_cube
on its joint-PnP initial value, rotation on the cube side). Residuals: reprojection of every corner in undistorted normalised coordinates,
multiplied by the focal length (so the robust loss scale is in px). ``scipy.optimize.
least_squares`` (trust-region reflective) with the sparse Jacobian pattern and a Huber loss.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix
from scipy.spatial.transform import Rotation

from . import geometry as geo
from .errors import CalibrationError
from .fusion import joint_pnp


@dataclass(frozen=True)
class TagCorrection:
    """How far one tag was from its nominal pose: translation [m], rotation [rad], frames seen."""

    tag_id: int
    translation: float
    rotation: float
    n_frames: int
    T_nominal_true: np.ndarray   # (4, 4) [m] calibrated tag pose in the nominal tag frame


@dataclass(frozen=True)
class RigCalibration:
    """Result of :func:`calibrate_rig`: the calibrated rig, per-tag corrections (reference
    first), reprojection RMS before/after [px], frames used."""

    rig: object
    reference: int
    corrections: tuple[TagCorrection, ...]
    rms_before_px: float
    rms_after_px: float
    n_frames: int
    n_observations: int
    gauge: str = "reference"


def _frame_obs(rig, detections) -> list:
    ids = rig.ids
    return [d for d in detections if d.tag_id in ids]


def calibrate_rig(camera, rig, frames: list, *, reference: int | None = None,
                  min_tags: int = 2, max_frames: int = 400, huber_px: float = 1.0,
                  max_reproj_px: float = 20.0, gauge: str = "planes") -> RigCalibration:
    """Bundle-adjust the tag poses of ``rig``.

    camera: ``camera.Camera`` (focal length for the px scale). rig: ``rig.Rig`` (nominal).
    frames: per frame a list of ``detect.TagDetection``. reference: tag id held at its nominal
    pose (default: the tag seen together with others most often, lowest id on ties).
    min_tags: frames with fewer tags are ignored; max_frames: evenly subsampled above this.
    huber_px: robust loss scale [px]; max_reproj_px: frames whose nominal-rig fit is worse are
    dropped (false detections).
    gauge (default "planes", measured best): "reference" keeps the reference tag at its nominal pose (the cube frame is that tag's
    nominal placement); "all" moves the whole calibrated layout by the rigid transform that best
    aligns all calibrated tag corners with their nominal positions (Kabsch, least squares), so
    the cube frame follows the average of the tags instead of one tag's gluing error;
    "planes" aligns only along the nominal face normals (point-to-plane least squares): tags are
    glued flat on their faces, so a gluing error shifts and turns a tag mostly *within* its face,
    and the face planes of the calibrated layout pin the cube frame down better than the tags'
    in-plane positions (needs tags on three non-parallel faces, else "reference" is used).
    Measured on a 4K synth recording with 3 mm / 2 deg gluing errors (5 faces seen): the
    calibrated tag poses were 0.9-1.3 mm / 0.3-0.6 deg from the truth with "planes",
    0.5-1.9 mm / 0.5-1.0 deg with "all", 1.5-3.8 mm / 1.0 deg with "reference" (nominal:
    1.6-2.9 mm / 1.1-1.8 deg); the relative layout is the same in all three.
    Raises CalibrationError when the tags are not connected.
    """
    if gauge not in ("reference", "all", "planes"):
        raise ValueError(f"gauge must be 'reference', 'all' or 'planes', got {gauge!r}")
    f_px = float(np.mean(np.diag(np.asarray(camera.K))[:2]))
    tags = {t.id: t for t in rig.tags}
    usable = []
    for dets in frames:
        dets = _frame_obs(rig, dets)
        ids = [d.tag_id for d in dets]
        if len(set(ids)) >= min_tags and len(set(ids)) == len(ids):
            usable.append(dets)
    if not usable:
        raise CalibrationError(f"no frame shows {min_tags} or more rig tags together")
    if len(usable) > max_frames:
        keep = np.linspace(0, len(usable) - 1, max_frames).round().astype(int)
        usable = [usable[i] for i in keep]
    counts: dict[int, int] = {}
    for dets in usable:
        for d in dets:
            counts[d.tag_id] = counts.get(d.tag_id, 0) + 1
    if reference is None:
        reference = sorted(counts, key=lambda i: (-counts[i], i))[0]
    if reference not in counts:
        raise CalibrationError(f"reference tag {reference} is never seen with other tags")
    # connectivity: every calibrated tag must be linked to the reference through shared frames
    linked = {reference}
    changed = True
    while changed:
        changed = False
        for dets in usable:
            s = {d.tag_id for d in dets}
            if s & linked and not s <= linked:
                linked |= s
                changed = True
    free = sorted(i for i in counts if i != reference and i in linked)
    unlinked = sorted(set(counts) - linked)
    # initial per-frame poses from the nominal rig
    poses, obs = [], []
    for dets in usable:
        obj = np.vstack([tags[d.tag_id].corners_cube() for d in dets])
        norm = np.vstack([d.corners_norm for d in dets])
        try:
            T, rss = joint_pnp(obj, norm)
        except (ValueError, Exception):
            continue
        if np.sqrt(rss / len(obj)) * f_px > max_reproj_px:
            continue
        fi = len(poses)
        poses.append(T)
        for d in dets:
            if d.tag_id in linked:
                obs.append((fi, d.tag_id, np.asarray(d.corners_norm, float)))
    if not poses or not free:
        raise CalibrationError("not enough frames with several connected tags to calibrate")
    n_f, n_t = len(poses), len(free)
    tag_col = {tid: k for k, tid in enumerate(free)}
    fi = np.array([o[0] for o in obs])
    tid = np.array([o[1] for o in obs])
    norm = np.array([o[2] for o in obs])                      # (M, 4, 2)
    corners_tag = np.array([tags[i].corners_tag() for i in tid])   # (M, 4, 3)
    T_nom = np.array([tags[i].T_cube_tag for i in tid])         # (M, 4, 4)
    tcol = np.array([tag_col.get(i, -1) for i in tid])

    # frame unknowns are increments on the initial poses, rotation applied on the cube side
    # (R = R0 exp(dr), t = t0 + dt): a rotation about the cube rather than the camera centre
    # keeps rotation and translation nearly uncorrelated, which the trust-region steps need
    R0 = np.array([T[:3, :3] for T in poses])
    t0 = np.array([T[:3, 3] for T in poses])
    x0 = np.zeros(6 * n_t + 6 * n_f)

    def unpack(x):
        dt = x[:6 * n_t].reshape(n_t, 6)
        fp = x[6 * n_t:].reshape(n_f, 6)
        return dt, fp

    def residuals(x):
        dt, fp = unpack(x)
        # corner positions in the cube frame
        R_corr = np.tile(np.eye(3), (len(tid), 1, 1))
        t_corr = np.zeros((len(tid), 3))
        m = tcol >= 0
        if m.any():
            R_corr[m] = Rotation.from_rotvec(dt[tcol[m], :3]).as_matrix()
            t_corr[m] = dt[tcol[m], 3:]
        p_tag = np.einsum("mij,mkj->mki", R_corr, corners_tag) + t_corr[:, None, :]
        p_cube = np.einsum("mij,mkj->mki", T_nom[:, :3, :3], p_tag) + T_nom[:, None, :3, 3]
        R_f = R0[fi] @ Rotation.from_rotvec(fp[fi, :3]).as_matrix()
        p_cam = np.einsum("mij,mkj->mki", R_f, p_cube) + (t0[fi] + fp[fi, 3:])[:, None, :]
        z = np.maximum(p_cam[..., 2:3], 1e-9)
        return ((p_cam[..., :2] / z - norm) * f_px).ravel()

    # sparsity: observation m (8 residuals) depends on its frame's 6 and its tag's 6 unknowns
    S = lil_matrix((8 * len(obs), len(x0)), dtype=np.int8)
    for m in range(len(obs)):
        rows = slice(8 * m, 8 * m + 8)
        c0 = 6 * n_t + 6 * fi[m]
        S[rows, c0:c0 + 6] = 1
        if tcol[m] >= 0:
            S[rows, 6 * tcol[m]:6 * tcol[m] + 6] = 1
    r0 = residuals(x0)
    # plain least squares converges in a few steps from the nominal rig; the robust (Huber)
    # pass then down-weights the corners that do not fit (bad detections)
    sol = least_squares(residuals, x0, jac_sparsity=S, method="trf", max_nfev=100)
    sol = least_squares(residuals, sol.x, jac_sparsity=S, loss="huber", f_scale=huber_px,
                        method="trf", max_nfev=100)
    r1 = sol.fun
    dt, _ = unpack(sol.x)
    cal = {}
    for t in rig.tags:
        if t.id in tag_col:
            d = dt[tag_col[t.id]]
            cal[t.id] = t.T_cube_tag @ geo.make_T(Rotation.from_rotvec(d[:3]).as_matrix(), d[3:])
        elif t.id == reference:
            cal[t.id] = t.T_cube_tag
    if gauge in ("all", "planes"):
        src = np.vstack([geo.transform_points(cal[i], tags[i].corners_tag()) for i in sorted(cal)])
        dst = np.vstack([tags[i].corners_cube() for i in sorted(cal)])
        normals = np.vstack([np.tile(tags[i].T_cube_tag[:3, 2], (4, 1)) for i in sorted(cal)])
        if gauge == "planes" and np.linalg.matrix_rank(normals, tol=0.1) < 3:
            import warnings
            warnings.warn("gauge 'planes' needs calibrated tags on three non-parallel faces: "
                          "the reference tag is held at its nominal pose instead",
                          RuntimeWarning, stacklevel=2)
            gauge = "reference"
        else:
            G = _align(src, dst) if gauge == "all" else _align_planes(src, dst, normals)
            cal = {i: G @ T for i, T in cal.items()}
    new_tags, corr = [], []
    for t in rig.tags:
        if t.id in cal:
            T_new = cal[t.id]
            T_nt = geo.invert(t.T_cube_tag) @ T_new
            new_tags.append(type(t)(t.id, t.size, T_new))
            corr.append(TagCorrection(t.id, float(np.linalg.norm(T_new[:3, 3] - t.T_cube_tag[:3, 3])),
                                      geo.rotation_angle(T_nt[:3, :3]), counts.get(t.id, 0), T_nt))
        else:
            new_tags.append(t)
    corr.sort(key=lambda c: (c.tag_id != reference, c.tag_id))
    out_rig = rig.replace_tags(new_tags)
    if unlinked:
        import warnings
        warnings.warn(f"tags {unlinked} are never seen together with the reference: kept nominal",
                      RuntimeWarning, stacklevel=2)
    return RigCalibration(out_rig, int(reference), tuple(corr),
                          float(np.sqrt(np.mean(r0 ** 2))), float(np.sqrt(np.mean(r1 ** 2))),
                          n_f, len(obs), gauge)


def _align(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Rigid T (4, 4) minimising sum |T src_i - dst_i|^2 over points (N, 3) (Kabsch via SVD;
    scipy's Rotation.align_vectors solves the rotation part on the centred points)."""
    cs, cd = src.mean(0), dst.mean(0)
    R, _ = Rotation.align_vectors(dst - cd, src - cs)
    Rm = R.as_matrix()
    return geo.make_T(Rm, cd - Rm @ cs)


def _align_planes(src: np.ndarray, dst: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Rigid T (4, 4) minimising sum ((T src_i - dst_i) . n_i)^2: points src (N, 3) onto the
    planes through dst (N, 3) with unit normals (N, 3) (scipy least_squares over 6 parameters)."""
    if np.linalg.matrix_rank(normals, tol=0.1) < 3:
        raise CalibrationError("gauge 'planes' needs calibrated tags on three non-parallel faces")

    def res(x):
        p = src @ Rotation.from_rotvec(x[:3]).as_matrix().T + x[3:]
        return np.einsum("ij,ij->i", p - dst, normals)

    x = least_squares(res, np.zeros(6), method="lm").x
    return geo.make_T(Rotation.from_rotvec(x[:3]).as_matrix(), x[3:])


def detect_in_videos(videos, camera, rig, *, stride: int = 1, max_hamming: int = 0,
                     progress: bool = False) -> list:
    """Tag detections of every ``stride``-th frame of each video: list (per frame) of lists of
    ``detect.TagDetection``. The camera is scaled to each video's resolution (same aspect
    ratio) as ``Camera.scaled`` allows."""
    from .detect import TagDetector
    from .video import VideoReader

    out = []
    for path in videos:
        with VideoReader(path) as vr:
            cam = camera
            if tuple(cam.resolution) != (vr.info.width, vr.info.height):
                cam = camera.scaled((vr.info.width, vr.info.height))
            det = TagDetector(cam, rig, max_hamming=max_hamming)
            it = vr.frames(gray=True, stride=stride)
            if progress:
                from tqdm import tqdm
                it = tqdm(it, desc=str(path), unit="frame",
                          total=(vr.info.n_frames // max(stride, 1)) or None)
            for fr in it:
                out.append(det.detect(fr.image))
            if vr.damage:
                import warnings
                warnings.warn(f"{path}: {vr.damage}", RuntimeWarning, stacklevel=2)
    return out
