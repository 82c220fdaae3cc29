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
from dataclasses import dataclass, replace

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
from .rigcal_board import N_GLOBAL, PrintPrior, huber_then_plain, print_prior, tag_std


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
    gauge: str = "reference"             # "planes" | "plane" (a flat board) | "reference" | "all"
    tag_motion: str = "free"             # "in-plane" | "free"
    board_scale: tuple[float, float] | None = None   # planar: per-axis layout scale (x, y of the board)
    nfev: int = 0                        # residual evaluations of the adjustment
    converged: bool = True
    huber_px: float = 1.0                # robust (Huber) loss scale used [px]
    n_screened: int = 0                  # tag detections left out as bad (RMS above the Huber scale)
    layout_prior: tuple[float, ...] | None = None   # printed-sheet prior used (sigma mm, deg, release mm, deg)
    off_print: tuple[int, ...] = ()      # tags released from the printed-sheet prior (off the print)


def _frame_obs(rig, detections) -> list:
    ids = rig.ids
    return [d for d in detections if d.tag_id in ids]


def _usable_frames(rig, frames: list, min_tags: int, max_frames: int) -> tuple[list, dict]:
    """Frames with ``min_tags`` or more distinct rig tags (evenly subsampled to ``max_frames``)
    and how often each tag is seen in them."""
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
    return usable, counts


def _linked_tags(usable: list, reference: int) -> set[int]:
    """Tags linked to the reference through shared frames (connectivity of the bundle)."""
    linked = {reference}
    changed = True
    while changed:
        changed = False
        for dets in usable:
            s = {d.tag_id for d in dets}
            if s & linked and not s <= linked:
                linked |= s
                changed = True
    return linked


def is_planar(tags, tol_m: float = 1e-3, tol_deg: float = 1.0) -> bool:
    """Whether the tags (``rig.RigTag``) lie on one plane: normals within ``tol_deg`` of their
    mean and centres within ``tol_m`` of the plane through their centroid (a flat board)."""
    n = np.array([t.T_cube_tag[:3, 2] for t in tags])
    c = np.array([t.T_cube_tag[:3, 3] for t in tags])
    m = n.mean(0)
    if np.linalg.norm(m) < 0.5:     # normals spread (a cube): not one plane
        return False
    m /= np.linalg.norm(m)
    return bool(np.all(n @ m >= np.cos(np.radians(tol_deg)))
                and np.all(np.abs((c - c.mean(0)) @ m) <= tol_m))


def _choose_model(tags: dict, linked: set, tag_motion: str, gauge: str) -> tuple[str, str, bool, bool]:
    """(tag_motion, gauge, hold_reference, planar) for the linked tags: in-plane tags on three
    non-parallel faces fix the cube frame by the face planes; tags all on one plane get the
    planar gauge (reference held during the adjustment, the in-plane motion aligned after);
    otherwise in-plane falls back to free tags with the reference gauge (warning)."""
    normals = np.array([tags[i].T_cube_tag[:3, 2] for i in sorted(linked)])
    three_faces = np.linalg.matrix_rank(normals, tol=0.1) >= 3
    planar = not three_faces and len(linked) >= 2 and is_planar([tags[i] for i in linked])
    if tag_motion == "in-plane" and not three_faces and not planar:
        warnings.warn("tags seen on fewer than three non-parallel faces: the face planes do not "
                      "fix the cube frame, so the tags are adjusted freely (6 unknowns each) "
                      "with the reference tag held at its nominal pose",
                      RuntimeWarning, stacklevel=3)
        tag_motion, gauge = "free", "reference"
    if gauge == "planes" and not three_faces and not (planar and tag_motion == "in-plane"):
        warnings.warn("gauge 'planes' needs calibrated tags on three non-parallel faces: "
                      "the reference tag is held at its nominal pose instead",
                      RuntimeWarning, stacklevel=3)
        gauge = "reference"
    # in-plane tags on three non-parallel faces: the nominal face planes fix the cube frame by
    # themselves, so no tag is held (the reference is adjusted like the others; the gauge is
    # applied afterwards as a rigid motion of the whole layout). On one plane the turn and
    # shift of the whole layout within it are free: the reference is held
    hold_reference = tag_motion == "free" or planar
    return tag_motion, gauge, hold_reference, bool(planar and tag_motion == "in-plane")


def _initial_poses(usable, tags, linked, f_px, max_reproj_px) -> tuple[list, list]:
    """Per usable frame T_cam_cube (4, 4) from the nominal rig (joint PnP; frames fitting worse
    than max_reproj_px dropped) and the observations [(frame index, tag id, corners_norm (4, 2),
    cos of the viewing angle)] of the linked tags."""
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
    return poses, obs


@dataclass(frozen=True)
class _Bundle:
    """The adjustment's data. Unknowns x: k_t per free tag (6 = rotation vector [rad] +
    translation [m] of the correction in the tag frame; 3 = turn about the face normal [rad] +
    shift along tag x, y [m]), then 6 per frame (rotation vector [rad], translation [m]
    increments on the initial pose, rotation on the cube side: a rotation about the cube rather
    than the camera centre keeps rotation and translation nearly uncorrelated, which the
    trust-region steps need). Per observation m: frame fi, corners_norm (M, 4, 2), weight
    cos(viewing angle)^view_weight, the tag's corners (M, 4, 3) and nominal pose (M, 4, 4), its
    column tcol (-1 = held). prior: the printed-sheet layout prior (a flat board; its
    :data:`rigcal_board.N_GLOBAL` unknowns follow the frames'), None: none."""

    k_t: int
    n_t: int
    n_f: int
    f_px: float
    fi: np.ndarray
    norm: np.ndarray
    w_obs: np.ndarray
    corners_tag: np.ndarray
    T_nom: np.ndarray
    tcol: np.ndarray
    R0: np.ndarray
    t0: np.ndarray
    prior: PrintPrior | None = None

    @property
    def n_g(self) -> int:
        return N_GLOBAL if self.prior is not None else 0

    def tag_six(self, p: np.ndarray) -> np.ndarray:
        """(n, k_t) tag unknowns -> (n, 6) rotation vector [rad] + translation [m]."""
        if self.k_t == 6:
            return p
        z = np.zeros((len(p), 1))
        return np.hstack([z, z, p[:, :1], p[:, 1:3], z])

    def unpack(self, x):
        k = self.k_t * self.n_t
        return (self.tag_six(x[:k].reshape(self.n_t, self.k_t)),
                x[k:k + 6 * self.n_f].reshape(self.n_f, 6))

    def residuals(self, x, weighted=True):
        """Reprojection residuals [px] (M * 8,) of every corner (normalised x focal length),
        then the prior's (3 per linked tag) if there is one."""
        r = self.corner_residuals(x, weighted)
        if self.prior is None:
            return r
        return np.concatenate([r, self.prior.residuals(self.unpack(x)[0], x[-N_GLOBAL:])])

    def corner_residuals(self, x, weighted=True):
        """Reprojection residuals [px] (M * 8,) of every corner."""
        dt, fp = self.unpack(x)
        fi, tcol = self.fi, self.tcol
        R_corr = np.tile(np.eye(3), (len(fi), 1, 1))
        t_corr = np.zeros((len(fi), 3))
        m = tcol >= 0
        if m.any():
            R_corr[m] = Rotation.from_rotvec(dt[tcol[m], :3]).as_matrix()
            t_corr[m] = dt[tcol[m], 3:]
        p_tag = np.einsum("mij,mkj->mki", R_corr, self.corners_tag) + t_corr[:, None, :]
        p_cube = np.einsum("mij,mkj->mki", self.T_nom[:, :3, :3], p_tag) + self.T_nom[:, None, :3, 3]
        R_f = self.R0[fi] @ Rotation.from_rotvec(fp[fi, :3]).as_matrix()
        p_cam = np.einsum("mij,mkj->mki", R_f, p_cube) + (self.t0[fi] + fp[fi, 3:])[:, None, :]
        z = np.maximum(p_cam[..., 2:3], 1e-9)
        r = (p_cam[..., :2] / z - self.norm) * self.f_px
        return (r * self.w_obs[:, None, None] if weighted else r).ravel()

    def sparsity(self) -> lil_matrix:
        """Jacobian pattern: observation m (8 residuals) depends on its frame's 6 and its tag's
        k_t unknowns."""
        k = self.k_t * self.n_t
        n_p = 0 if self.prior is None else len(self.prior.tcol)
        S = lil_matrix((8 * len(self.fi) + 3 * n_p, k + 6 * self.n_f + self.n_g), dtype=np.int8)
        for m in range(len(self.fi)):
            rows = slice(8 * m, 8 * m + 8)
            c0 = k + 6 * self.fi[m]
            S[rows, c0:c0 + 6] = 1
            if self.tcol[m] >= 0:
                S[rows, self.k_t * self.tcol[m]:self.k_t * self.tcol[m] + self.k_t] = 1
        for j in range(n_p):   # a prior row: its tag's unknowns and the layout's
            rows = slice(8 * len(self.fi) + 3 * j, 8 * len(self.fi) + 3 * j + 3)
            S[rows, k + 6 * self.n_f:] = 1
            if self.prior.tcol[j] >= 0:
                S[rows, self.k_t * self.prior.tcol[j]:self.k_t * (self.prior.tcol[j] + 1)] = 1
        return S


def _bundle(tags, free, poses, obs, tag_motion, f_px, view_weight) -> _Bundle:
    tag_col = {tid: k for k, tid in enumerate(free)}
    tid = np.array([o[1] for o in obs])
    # corners of a foreshortened tag are located worse (and with a bias along the short
    # direction): each observation's residuals are weighted by cos(viewing angle)^view_weight
    w_obs = np.clip(np.array([o[3] for o in obs]), 0.05, 1.0) ** view_weight   # (M,)
    return _Bundle(6 if tag_motion == "free" else 3, len(free), len(poses), f_px,
                   np.array([o[0] for o in obs]), np.array([o[2] for o in obs]), w_obs,
                   np.array([tags[i].corners_tag() for i in tid]),
                   np.array([tags[i].T_cube_tag for i in tid]),
                   np.array([tag_col.get(i, -1) for i in tid]),
                   np.array([T[:3, :3] for T in poses]), np.array([T[:3, 3] for T in poses]))


# robust loss scale when none is given: this many robust standard deviations (1.4826 x the
# median absolute residual) of the plain fit's residuals (docs/decisions/planar_gauge.md)
ROBUST_K = 3.0
_MIN_ROBUST_PX = 0.01
# printed-sheet prior of a flat board: sigma of a tag's centre [mm] and turn [deg] against the
# nominal layout scaled per axis (docs/decisions/planar_gauge.md)
# and how far off it (by the data alone) a tag is released as not printed there
LAYOUT_PRIOR = (0.002, 0.001, 0.1, 0.05)


def robust_scale(residuals: np.ndarray) -> float:
    """Huber scale [px] for residuals (N,) [px]: ROBUST_K robust standard deviations
    (1.4826 x median |r|), at least 0.01 px."""
    return max(ROBUST_K * 1.4826 * float(np.median(np.abs(residuals))), _MIN_ROBUST_PX)


def _solve(b: _Bundle, huber_px: float | None, max_nfev: int, layout_prior=None,
           screen: bool = True, max_screens: int = 5):
    """least_squares on the bundle: plain, then Huber (scale ``huber_px``, None: from the plain
    fit's residuals, :func:`robust_scale`) with the bad detections screened out
    (:func:`_screened`), then, when the bundle has a printed-sheet prior and ``layout_prior``
    = (sigma mm, deg, release mm, release deg), once more with the prior on the tags that the
    data put on the print. Returns (x without the prior's unknowns, nfev, converged, Huber
    scale, detections left out, tag ids released from the print)."""
    # plain least squares converges in a few steps from the nominal rig; the robust (Huber)
    # pass then down-weights the corners that do not fit (bad detections). The unknowns mix
    # radians and metres: x_scale="jac" lets the trust region see them on one scale (the
    # unscaled solver stopped at its evaluation limit, 100, before converging on a 4K recording;
    # scaled: 13 evaluations, 0.2 s). The inner LSMR solves to 1e-12: a flat board's layout
    # scale is fixed only by the tags' own sizes (a shallow valley), where LSMR's default 1e-6
    # left the Huber pass crawling (500 evaluations, not converged, on a 150-frame board
    # recording; 17 with 1e-12, to a lower cost: docs/decisions/planar_gauge.md)
    prior, b = b.prior, replace(b, prior=None)
    opts = dict(method="trf", x_scale="jac", max_nfev=max_nfev,
                tr_options={"atol": 1e-12, "btol": 1e-12})
    S = b.sparsity()
    sol = least_squares(b.residuals, np.zeros(b.k_t * b.n_t + 6 * b.n_f), jac_sparsity=S, **opts)
    # a fixed scale does not fit every recording: with corners good to 0.03 px (a sharp
    # render) a 1 px Huber scale treats 1-8 px outliers (blurred corners of a jerk) almost as
    # inliers, and they bias a flat board's layout scale by 0.01-0.02 %; the scale is taken
    # from the plain fit's residuals instead (0.1 px there, about 1 px on real footage)
    f_scale = robust_scale(sol.fun) if huber_px is None else float(huber_px)
    opts["loss"], opts["f_scale"] = "huber", f_scale
    x, keep, nfev, sol_h = _screened(b, sol.x, opts, max_screens if screen else 0, S)
    nfev, converged = nfev + sol.nfev, sol_h.status != 0
    released: tuple[int, ...] = ()
    if prior is not None and layout_prior is not None and b.k_t == 3:
        std = tag_std(sol_h.jac, b.k_t, prior.tcol, f_scale / ROBUST_K)
        p, g = prior.released(b.unpack(x)[0], *layout_prior[2:], std=std)
        released = tuple(i for i, on in zip(p.ids, p.on) if not on)
        if p.on.sum() >= max(3, len(p.on) / 2):   # else not one printed sheet: no prior
            bp = replace(b, prior=p.weighted(f_scale / ROBUST_K, *layout_prior[:2]), w_obs=b.w_obs * keep)
            # the held tags' prior residuals are plain least squares (the release above is its
            # robust part): under the Huber loss a tag starting tens of sigmas off the print
            # would feel only a bounded pull, and stay where the data alone put it
            opts["loss"] = huber_then_plain(8 * len(b.fi))
            sol = least_squares(bp.residuals, np.concatenate([x, g]), jac_sparsity=bp.sparsity(), **opts)
            x, nfev, converged = sol.x[:len(x)], nfev + sol.nfev, sol.status != 0
        else:
            released = tuple(p.ids)
    return x, nfev, converged, f_scale, int((~keep).sum()), released


def _screened(b: _Bundle, x0: np.ndarray, opts: dict, max_screens: int, S):
    """The Huber pass from x0, repeated with the tag detections whose RMS corner residual
    exceeds the Huber scale left out (judged from all detections again each time, until the
    set stops changing or max_screens repeats); S: the bundle's Jacobian sparsity. Returns (x,
    kept (M,) bool, nfev, the last least_squares result)."""
    keep, nfev, x = np.ones(len(b.fi), bool), 0, x0
    for it in range(max_screens + 1):
        sol = least_squares(replace(b, w_obs=b.w_obs * keep).residuals, x, jac_sparsity=S, **opts)
        x, nfev = sol.x, nfev + sol.nfev
        if it == max_screens:
            break
        # a blurred, cut or misfitted tag moves all four corners: a detection whose corners
        # are off by more than the Huber scale on average is bad as a whole (the Huber loss
        # alone still lets each of its corners pull with the force of a 3-sigma inlier)
        # (weighted by the viewing angle, as the loss and its scale see them)
        rms = np.sqrt(np.mean(b.corner_residuals(x).reshape(-1, 8) ** 2, 1))
        new = rms <= opts["f_scale"]
        if np.array_equal(new, keep):
            break
        keep = new
    return x, keep, nfev, sol


def _apply_gauge(cal: dict, tags: dict, reference: int, gauge: str, hold_reference: bool,
                 planar: bool) -> dict:
    """The calibrated tag poses {id: T_cube_tag} moved rigidly so the cube frame is tied to
    the nominal one as ``gauge`` says (see :func:`calibrate_rig`)."""
    if gauge == "reference" and not hold_reference:
        G = tags[reference].T_cube_tag @ geo.invert(cal[reference])
        return {i: G @ T for i, T in cal.items()}
    if gauge == "all" or (gauge == "planes" and hold_reference):
        src = np.vstack([geo.transform_points(cal[i], tags[i].corners_tag()) for i in sorted(cal)])
        dst = np.vstack([tags[i].corners_cube() for i in sorted(cal)])
        if gauge == "all" or planar:
            # one plane: the layout already lies on the nominal plane; the best rigid motion of
            # all corners onto the nominal ones turns and shifts it within that plane
            G = _align(src, dst)
        else:
            normals = np.vstack([np.tile(tags[i].T_cube_tag[:3, 2], (4, 1)) for i in sorted(cal)])
            G = _align_planes(src, dst, normals)
        return {i: G @ T for i, T in cal.items()}
    return cal


def board_scale(nominal: dict, calibrated: dict) -> tuple[float, float]:
    """Per-axis scale (along the board's x, y) of a planar layout: the 2-D fit
    c_cal = R(theta) diag(sx, sy) c_nom + t of the calibrated tag centres onto the nominal ones,
    in the frame of the first nominal tag (x, y in the plane). nominal, calibrated: {id:
    T_cube_tag (4, 4)} of the same tags (>= 3, not all on a line). A printer's scale error."""
    ids = sorted(calibrated)
    T_plane = nominal[ids[0]]
    inv = geo.invert(T_plane)
    cn = geo.transform_points(inv, np.array([nominal[i][:3, 3] for i in ids]))[:, :2]
    cc = geo.transform_points(inv, np.array([calibrated[i][:3, 3] for i in ids]))[:, :2]
    cn0, cc0 = cn - cn.mean(0), cc - cc.mean(0)

    def res(x):
        c, s = np.cos(x[0]), np.sin(x[0])
        p = (cn0 * x[1:3]) @ np.array([[c, s], [-s, c]])
        return (p - cc0).ravel()

    x = least_squares(res, np.array([0.0, 1.0, 1.0]), method="lm").x
    return float(x[1]), float(x[2])


def calibrate_rig(camera, rig, frames: list, *, reference: int | None = None,
                  min_tags: int = 2, max_frames: int = 400, huber_px: float | None = None,
                  max_reproj_px: float = 20.0, gauge: str = "planes",
                  tag_motion: str = "in-plane", view_weight: float = 2.0,
                  max_nfev: int = 500, layout_prior: tuple[float, ...] | None = LAYOUT_PRIOR,
                  screen: bool = True) -> RigCalibration:
    """Bundle-adjust the tag poses of ``rig``.

    camera: ``camera.Camera`` (focal length for the px scale). rig: ``rig.Rig`` (nominal).
    frames: per frame a list of ``detect.TagDetection``. reference: tag id held at its nominal
    pose (default: the tag seen together with others most often, lowest id on ties).
    min_tags: frames with fewer tags are ignored; max_frames: evenly subsampled above this.
    huber_px: robust loss scale [px] (default None: three robust standard deviations of the
    plain fit's residuals, :func:`robust_scale`); max_reproj_px: frames whose nominal-rig fit is
    worse are dropped (false detections); max_nfev: evaluation budget of each least-squares pass.
    gauge (default "planes"): how the calibrated cube frame is tied to the nominal one.
    "planes": the calibrated layout lies on the nominal face planes (with in-plane tags on three
    non-parallel faces this holds by construction; with free tags the layout is aligned to the
    planes by point-to-plane least squares; tags all on one plane, a flat board: the layout
    stays on the nominal plane and is turned and shifted within it onto the nominal tags), so
    in-plane gluing errors of all tags, the reference's included, are resolved as the truth
    resolves them; "reference": the reference tag keeps its nominal pose (the cube frame is
    that tag's nominal placement); "all": the rigid transform that best aligns all calibrated
    tag corners with their nominal positions (Kabsch), i.e. the cube frame follows the average
    of the tags.
    tag_motion: "in-plane" (default; 3 unknowns per tag, see the module docstring) or "free"
    (6 unknowns). In-plane tags need three non-parallel faces or one common plane (the planar
    gauge); otherwise falls back to "free" with gauge "reference" (warning).
    view_weight: exponent of the cosine of the viewing angle (tag normal vs line of sight, from
    the nominal fit) weighting each tag observation's residuals (default 2, 0 = unweighted):
    corners of strongly foreshortened tags are located worse. Measured on five 4K synth
    recordings (one with gluing errors, four calibrated from a rig perturbed by 3 mm / 2 deg
    in-plane errors): largest pairwise tag rotation error 0.085/0.042/0.12/0.10/0.031 deg
    with 0, 0.024/0.040/0.021/0.031/0.033 deg with 2 (1 was between, 3 and 4 no better).
    layout_prior: (sigma [mm], sigma [deg], release [mm], release [deg]) of the printed-sheet
    prior on a flat board (:mod:`.rigcal_board`): each tag's centre and turn are held to
    within sigma of the nominal layout scaled per axis, turned and shifted as a whole; a tag
    whose pose from the data alone is more than ``release`` off that layout is not held
    (``off_print``), nor is any tag when fewer than half of them (or 3) are on it; None:
    every tag on its own (hand-glued tags). Only with the planar gauge.
    screen: leave out tag detections whose RMS corner residual exceeds the Huber scale, refit
    (blurred, cut or misfitted tags; ``n_screened``).
    Returns reprojection RMS [px] (unweighted) with the nominal and the calibrated rig.
    Raises CalibrationError when the tags are not connected.
    """
    if gauge not in ("reference", "all", "planes"):
        raise ValueError(f"gauge must be 'reference', 'all' or 'planes', got {gauge!r}")
    if tag_motion not in ("in-plane", "free"):
        raise ValueError(f"tag_motion must be 'in-plane' or 'free', got {tag_motion!r}")
    f_px = float(np.mean(np.diag(np.asarray(camera.K))[:2]))
    tags = {t.id: t for t in rig.tags}
    usable, counts = _usable_frames(rig, frames, min_tags, max_frames)
    if reference is None:
        reference = sorted(counts, key=lambda i: (-counts[i], i))[0]
    if reference not in counts:
        raise CalibrationError(f"reference tag {reference} is never seen with other tags")
    linked = _linked_tags(usable, reference)
    unlinked = sorted(set(counts) - linked)
    tag_motion, gauge, hold_reference, planar = _choose_model(tags, linked, tag_motion, gauge)
    free = sorted(i for i in counts if i in linked and not (hold_reference and i == reference))
    poses, obs = _initial_poses(usable, tags, linked, f_px, max_reproj_px)
    if not poses or not free:
        raise CalibrationError("not enough frames with several connected tags to calibrate")
    b = _bundle(tags, free, poses, obs, tag_motion, f_px, view_weight)
    use_prior = planar and layout_prior is not None
    if use_prior:
        b = replace(b, prior=print_prior(tags, linked, {t: k for k, t in enumerate(free)}, reference))
    x, nfev, converged, f_scale, n_screened, released = _solve(b, huber_px, max_nfev, layout_prior, screen)
    if not converged:
        warnings.warn(f"bundle adjustment stopped after {nfev} evaluations without converging: "
                      "the calibrated rig may be inaccurate", RuntimeWarning, stacklevel=2)
    dt, _ = b.unpack(x)
    cal = {i: tags[i].T_cube_tag @ geo.T_from_rvec(dt[k, :3], dt[k, 3:]) for k, i in enumerate(free)}
    cal.setdefault(reference, tags[reference].T_cube_tag)
    cal = _apply_gauge(cal, tags, reference, gauge, hold_reference, planar)
    if unlinked:
        warnings.warn(f"tags {unlinked} are never seen together with the reference: kept nominal",
                      RuntimeWarning, stacklevel=2)
    scale = None
    if planar and len(cal) >= 3:
        scale = board_scale({i: tags[i].T_cube_tag for i in cal}, cal)
    new_tags, corr = [], []
    for t in rig.tags:
        if t.id not in cal:
            new_tags.append(t)
            continue
        T_new = cal[t.id]
        T_nt = geo.invert(t.T_cube_tag) @ T_new
        new_tags.append(type(t)(t.id, t.size, T_new))
        corr.append(TagCorrection(t.id, float(np.linalg.norm(T_new[:3, 3] - t.T_cube_tag[:3, 3])),
                                  geo.rotation_angle(T_nt[:3, :3]), counts.get(t.id, 0), T_nt))
    corr.sort(key=lambda c: (c.tag_id != reference, c.tag_id))
    return RigCalibration(rig.replace_tags(new_tags), int(reference), tuple(corr),
                          float(np.sqrt(np.mean(b.corner_residuals(np.zeros_like(x), weighted=False) ** 2))),
                          float(np.sqrt(np.mean(b.corner_residuals(x, weighted=False) ** 2))),
                          b.n_f, len(obs), "plane" if planar and gauge == "planes" else gauge, tag_motion,
                          board_scale=scale, nfev=nfev, converged=converged,
                          huber_px=f_scale, n_screened=n_screened,
                          layout_prior=tuple(layout_prior) if use_prior else None,
                          off_print=released)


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
    max_hamming, motion_blur) per frame, and its damage (None: decoded to the end)."""
    path, camera, rig, stride, max_hamming, motion_blur = item
    out = []
    with VideoReader(path) as vr:
        cam = camera.scaled((vr.info.width, vr.info.height))   # itself at its resolution
        det = TagDetector(cam, rig, max_hamming=max_hamming, motion_blur=motion_blur)
        report("start", (vr.info.n_frames // max(stride, 1)) or 0)
        for fr in vr.frames(gray=True, stride=stride):
            out.append(det.detect(fr.image))
            report("frames", 1)
        return out, vr.damage


def detect_in_videos(videos, camera, rig, *, stride: int = 1, max_hamming: int = 0,
                     motion_blur: bool = True, progress: bool = False, executor=None) -> list:
    """Tag detections of every ``stride``-th frame of each video: list (per frame, videos in
    order) of lists of ``detect.TagDetection``. The camera is scaled to each video's resolution
    (same aspect ratio) as ``Camera.scaled`` allows. motion_blur: the ECC template is smeared
    by each tag's image motion (``DetectorConfig.motion_blur``, exposure fitted to the blur).
    executor: a ``marker.executor.Executor`` running one task per video (default: one after
    the other in this process)."""
    # the motion template is on by default here, unlike in `process`: a calibration takes a
    # flat board's layout scale from the tags' own sizes, and a still template sees a blurred
    # tag stretched along its motion (by 0.018 % on a hand-held board recording moving
    # 14 px/frame vertically, 0.009 % with the motion template; the calibrated layout scale
    # error across the motion -0.027 % against -0.014 %: docs/decisions/planar_gauge.md)
    items = {k: (str(v), camera, rig, stride, max_hamming, bool(motion_blur))
             for k, v in enumerate(videos)}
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
