"""Bundle self-calibration of the tag poses on the cube (``mocap-gt rig calibrate``).

From frames where several tags are seen together, a bundle adjustment over all their corners
estimates each tag's true pose on the cube, T_cube_tag. Unknowns: per tag a correction in the
tag frame, ``T_cube_tag = T_nominal @ [R(dr) | dt]`` -- by default (``tag_motion="in-plane"``)
only the turn about the face normal and the shift within the face (3 unknowns: a printed tag
glued on a flat face cannot tilt off it or sink into it), else (``"free"``) a full rotation
vector [rad] and translation [m] -- and a 6-vector per frame (an increment of T_cam_cube on its
joint-PnP initial value, rotation on the cube side). Residuals: reprojection of every corner in
undistorted normalised coordinates, multiplied by the focal length (so the robust loss scale is
in px) and by cos(viewing angle)^view_weight. ``scipy.optimize.least_squares`` (trust-region
reflective) with the sparse Jacobian pattern and a Huber loss.

The cube frame (gauge): with in-plane tags on three non-parallel faces the nominal face planes
fix it by themselves (no tag is held); otherwise one reference tag is held at its nominal pose
during the adjustment. Afterwards ``gauge`` moves the whole layout (see :func:`calibrate_rig`)
so the rig's T_object_cube still applies.

Why in-plane by default (measured, benchmarks/rigcal_check.py, 4K synth recordings with in-plane
gluing errors of 3 mm / 2 deg): with free tags the adjustment fits the corners better than the
true layout does (0.138 vs 0.144 px) by tilting the tags and sinking them into their faces
(0.1 deg tilts, 0.26 mm), so pairwise tag errors stay 0.1-0.2 deg; in-plane tags leave
0.02-0.08 deg and, with the viewing-angle weight, 0.02-0.04 deg.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from ..core import geometry as geo
from ..core.errors import CalibrationError
from ..core.pnp import joint_pnp
from ..io.video import VideoReader
from ..tags.detect import TagDetector
from .executor import LocalExecutor, TaskLost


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
    tag_motion: str = "free"


def _frame_obs(rig, detections) -> list:
    ids = rig.ids
    return [d for d in detections if d.tag_id in ids]


def calibrate_rig(camera, rig, frames: list, *, reference: int | None = None,
                  min_tags: int = 2, max_frames: int = 400, huber_px: float = 1.0,
                  max_reproj_px: float = 20.0, gauge: str = "planes",
                  tag_motion: str = "in-plane", view_weight: float = 2.0) -> RigCalibration:
    """Bundle-adjust the tag poses of ``rig``.

    camera: ``camera.Camera`` (focal length for the px scale). rig: ``rig.Rig`` (nominal).
    frames: per frame a list of ``detect.TagDetection``. reference: tag id held at its nominal
    pose (default: the tag seen together with others most often, lowest id on ties).
    min_tags: frames with fewer tags are ignored; max_frames: evenly subsampled above this.
    huber_px: robust loss scale [px]; max_reproj_px: frames whose nominal-rig fit is worse are
    dropped (false detections).
    gauge (default "planes"): how the calibrated cube frame is tied to the nominal one.
    "planes": the calibrated layout lies on the nominal face planes (with in-plane tags on three
    non-parallel faces this holds by construction; with free tags the layout is aligned to the
    planes by point-to-plane least squares), so in-plane gluing errors of all tags, the
    reference's included, are resolved as the truth resolves them; "reference": the reference
    tag keeps its nominal pose (the cube frame is that tag's nominal placement); "all": the
    rigid transform that best aligns all calibrated tag corners with their nominal positions
    (Kabsch), i.e. the cube frame follows the average of the tags.
    tag_motion: "in-plane" (default; 3 unknowns per tag, see the module docstring) or "free"
    (6 unknowns). With in-plane tags seen on fewer than three non-parallel faces the face
    planes do not fix the cube frame: falls back to "free" with gauge "reference" (warning).
    view_weight: exponent of the cosine of the viewing angle (tag normal vs line of sight, from
    the nominal fit) weighting each tag observation's residuals (default 2, 0 = unweighted):
    corners of strongly foreshortened tags are located worse. Measured on five 4K synth
    recordings (one with gluing errors, four calibrated from a rig perturbed by 3 mm / 2 deg
    in-plane errors): largest pairwise tag rotation error 0.085/0.042/0.12/0.10/0.031 deg
    with 0, 0.024/0.040/0.021/0.031/0.033 deg with 2 (1 was between, 3 and 4 no better).
    Returns reprojection RMS [px] (unweighted) with the nominal and the calibrated rig.
    Raises CalibrationError when the tags are not connected.
    """
    if gauge not in ("reference", "all", "planes"):
        raise ValueError(f"gauge must be 'reference', 'all' or 'planes', got {gauge!r}")
    if tag_motion not in ("in-plane", "free"):
        raise ValueError(f"tag_motion must be 'in-plane' or 'free', got {tag_motion!r}")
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
    unlinked = sorted(set(counts) - linked)
    normals_linked = np.array([tags[i].T_cube_tag[:3, 2] for i in sorted(linked)])
    three_faces = np.linalg.matrix_rank(normals_linked, tol=0.1) >= 3
    if tag_motion == "in-plane" and not three_faces:
        warnings.warn("tags seen on fewer than three non-parallel faces: the face planes do not "
                      "fix the cube frame, so the tags are adjusted freely (6 unknowns each) "
                      "with the reference tag held at its nominal pose",
                      RuntimeWarning, stacklevel=2)
        tag_motion, gauge = "free", "reference"
    if gauge == "planes" and not three_faces:
        warnings.warn("gauge 'planes' needs calibrated tags on three non-parallel faces: "
                      "the reference tag is held at its nominal pose instead",
                      RuntimeWarning, stacklevel=2)
        gauge = "reference"
    # in-plane tags on three non-parallel faces: the nominal face planes fix the cube frame by
    # themselves, so no tag is held (the reference is adjusted like the others; the gauge is
    # applied afterwards as a rigid motion of the whole layout)
    hold_reference = tag_motion == "free"
    free = sorted(i for i in counts if i in linked and not (hold_reference and i == reference))
    # initial per-frame poses from the nominal rig
    poses, obs = [], []
    for dets in usable:
        obj = np.vstack([tags[d.tag_id].corners_cube() for d in dets])
        norm = np.vstack([d.corners_norm for d in dets])
        try:
            T, rss = joint_pnp(obj, norm)
        except Exception:
            continue
        if np.sqrt(rss / len(obj)) * f_px > max_reproj_px:
            continue
        fi = len(poses)
        poses.append(T)
        for d in dets:
            if d.tag_id in linked:
                # cosine of the viewing angle (tag normal vs line of sight) in the nominal fit
                T_cam_tag = T @ tags[d.tag_id].T_cube_tag
                view_cos = -T_cam_tag[:3, 2] @ T_cam_tag[:3, 3] / np.linalg.norm(T_cam_tag[:3, 3])
                obs.append((fi, d.tag_id, np.asarray(d.corners_norm, float), view_cos))
    if not poses or not free:
        raise CalibrationError("not enough frames with several connected tags to calibrate")
    n_f, n_t = len(poses), len(free)
    # unknowns per tag: "free" = rotation vector [rad] + translation [m] of the correction in the
    # tag frame; "in-plane" = turn about the face normal [rad] + shift along tag x, y [m]
    k_t = 6 if tag_motion == "free" else 3
    tag_col = {tid: k for k, tid in enumerate(free)}
    fi = np.array([o[0] for o in obs])
    tid = np.array([o[1] for o in obs])
    norm = np.array([o[2] for o in obs])                      # (M, 4, 2)
    # corners of a foreshortened tag are located worse (and with a bias along the short
    # direction): each observation's residuals are weighted by cos(viewing angle)^view_weight
    w_obs = np.clip(np.array([o[3] for o in obs]), 0.05, 1.0) ** view_weight   # (M,)
    corners_tag = np.array([tags[i].corners_tag() for i in tid])   # (M, 4, 3)
    T_nom = np.array([tags[i].T_cube_tag for i in tid])         # (M, 4, 4)
    tcol = np.array([tag_col.get(i, -1) for i in tid])

    # frame unknowns are increments on the initial poses, rotation applied on the cube side
    # (R = R0 exp(dr), t = t0 + dt): a rotation about the cube rather than the camera centre
    # keeps rotation and translation nearly uncorrelated, which the trust-region steps need
    R0 = np.array([T[:3, :3] for T in poses])
    t0 = np.array([T[:3, 3] for T in poses])
    x0 = np.zeros(k_t * n_t + 6 * n_f)

    def tag_six(p):
        """(n, k_t) tag unknowns -> (n, 6) rotation vector [rad] + translation [m]."""
        if k_t == 6:
            return p
        z = np.zeros((len(p), 1))
        return np.hstack([z, z, p[:, :1], p[:, 1:3], z])

    def unpack(x):
        dt = tag_six(x[:k_t * n_t].reshape(n_t, k_t))
        fp = x[k_t * n_t:].reshape(n_f, 6)
        return dt, fp

    def residuals(x, weighted=True):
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
        r = (p_cam[..., :2] / z - norm) * f_px
        return (r * w_obs[:, None, None] if weighted else r).ravel()

    # sparsity: observation m (8 residuals) depends on its frame's 6 and its tag's k_t unknowns
    S = lil_matrix((8 * len(obs), len(x0)), dtype=np.int8)
    for m in range(len(obs)):
        rows = slice(8 * m, 8 * m + 8)
        c0 = k_t * n_t + 6 * fi[m]
        S[rows, c0:c0 + 6] = 1
        if tcol[m] >= 0:
            S[rows, k_t * tcol[m]:k_t * tcol[m] + k_t] = 1
    r0 = residuals(x0, weighted=False)
    # plain least squares converges in a few steps from the nominal rig; the robust (Huber)
    # pass then down-weights the corners that do not fit (bad detections). The unknowns mix
    # radians and metres: x_scale="jac" lets the trust region see them on one scale (the
    # unscaled solver stopped at its evaluation limit, 100, before converging on a 4K recording;
    # scaled: 13 evaluations, 0.2 s)
    opts = dict(jac_sparsity=S, method="trf", x_scale="jac", max_nfev=500)
    sol = least_squares(residuals, x0, **opts)
    sol = least_squares(residuals, sol.x, loss="huber", f_scale=huber_px, **opts)
    if sol.status == 0:
        warnings.warn(f"bundle adjustment stopped after {sol.nfev} evaluations without "
                      "converging: the calibrated rig may be inaccurate", RuntimeWarning, stacklevel=2)
    r1 = residuals(sol.x, weighted=False)
    dt, _ = unpack(sol.x)
    cal = {}
    for t in rig.tags:
        if t.id in tag_col:
            d = dt[tag_col[t.id]]
            cal[t.id] = t.T_cube_tag @ geo.T_from_rvec(d[:3], d[3:])
        elif t.id == reference:
            cal[t.id] = t.T_cube_tag
    if gauge == "reference" and not hold_reference:
        G = tags[reference].T_cube_tag @ geo.invert(cal[reference])
        cal = {i: G @ T for i, T in cal.items()}
    elif gauge == "all" or (gauge == "planes" and hold_reference):
        src = np.vstack([geo.transform_points(cal[i], tags[i].corners_tag()) for i in sorted(cal)])
        dst = np.vstack([tags[i].corners_cube() for i in sorted(cal)])
        normals = np.vstack([np.tile(tags[i].T_cube_tag[:3, 2], (4, 1)) for i in sorted(cal)])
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
        warnings.warn(f"tags {unlinked} are never seen together with the reference: kept nominal",
                      RuntimeWarning, stacklevel=2)
    return RigCalibration(out_rig, int(reference), tuple(corr),
                          float(np.sqrt(np.mean(r0 ** 2))), float(np.sqrt(np.mean(r1 ** 2))),
                          n_f, len(obs), gauge, tag_motion)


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
    return geo.T_from_rvec(x[:3], x[3:])


def _detect_task(item, report) -> tuple[list, str | None]:
    """Executor task: the detections of one video (``item``: path, camera, rig, stride,
    max_hamming) per frame, and its damage (None: decoded to the end)."""
    path, camera, rig, stride, max_hamming = item
    out = []
    with VideoReader(path) as vr:
        cam = camera.scaled((vr.info.width, vr.info.height))   # itself at its resolution
        det = TagDetector(cam, rig, max_hamming=max_hamming)
        report("start", (vr.info.n_frames // max(stride, 1)) or 0)
        for fr in vr.frames(gray=True, stride=stride):
            out.append(det.detect(fr.image))
            report("frames", 1)
        return out, vr.damage


def detect_in_videos(videos, camera, rig, *, stride: int = 1, max_hamming: int = 0,
                     progress: bool = False, executor=None) -> list:
    """Tag detections of every ``stride``-th frame of each video: list (per frame, videos in
    order) of lists of ``detect.TagDetection``. The camera is scaled to each video's resolution
    (same aspect ratio) as ``Camera.scaled`` allows. executor: a ``marker.executor.Executor``
    running one task per video (default: one after the other in this process)."""
    items = {k: (str(v), camera, rig, stride, max_hamming) for k, v in enumerate(videos)}
    bar = tqdm(desc="detecting tags", unit="frame", disable=not progress, dynamic_ncols=True)
    done = {}

    def on_progress(key, kind, n):
        if kind == "frames":
            bar.update(n)

    with bar:
        for k, res in (executor or LocalExecutor()).map(_detect_task, items, on_progress):
            if isinstance(res, TaskLost):
                raise CalibrationError(f"{videos[k]}: tag detection failed: its worker died "
                                       f"({res.reason})")
            done[k] = res
    out = []
    for k, path in enumerate(videos):
        frames, damage = done[k]
        if damage:
            warnings.warn(f"{path}: {damage}", RuntimeWarning, stacklevel=2)
        out += frames
    return out
