#!/usr/bin/env python3
"""Why pupil-apriltags corners of big near tags sit ~0.4 px off the truth on synthetic 4K GoPro
frames: a controlled study, one factor at a time.

    python studies/corner_offset_study.py [--quick] [--recording REC] [--json OUT]

Part 1 (renders, a few seconds each): single frames of one tag36h11 tag on a cube face, rendered
by the project's renderer (``mocap_gt.synth.render.FrameSynth``, the code path of ``mocap-gt
synth rig``) into a 704 x 704 crop of the 3840 x 2160 GoPro-like camera (``gopro_camera``; the
crop camera is the same lens with the principal point moved, so the geometry is the 4K frame's).
Base condition: sharp (no lens blur, no motion blur, no noise), 8-bit lossless (no H.264). Then
one factor at a time: lens distortion (pinhole vs radtan), position in the image, tag size,
in-plane rotation by 90 deg steps, tilt, lens blur + noise, motion blur, H.264, pupil's
quad_decimate and the production ``TagDetector``. Per row, in OpenCV pixel centres [px]:

* ``pupil``: mean (du, dv) of pupil's 4 corners (-0.5 px, as mocap_gt.tags.detect) minus the truth
  (the tag's corners projected with the true camera), its radial component (+ = away from the
  principal point) and the corner RMS;
* ``edge``: an independent check of the renderer: the signed position of the rendered outer
  border edge along its normal, measured at 24 points per edge by the area of the normalised
  intensity profile (exact for a box-filtered step and for any symmetric blur), minus the
  true (curved, lens-projected) edge. ~0 = the renderer puts the edges where the lens does;
* ``line-fit``: corners from straight lines fitted to those measured edge points in the
  distorted image (what any straight-edge quad fitter does) minus the truth;
  ``curved``: the same edge points undistorted (``Camera.normalize``), lines fitted there
  (where the edges are straight) and the intersections projected back, minus the truth;
* ``model``: the geometric prediction of a straight-edge fit, no image at all: straight lines
  fitted to the exactly projected (curved) edges at pupil's sample positions
  (``straight_edge_corners``), intersected, minus the truth; ``pupil-model``: RMS of what
  that prediction leaves unexplained;
* ``corrected``: corner RMS after the proposed correction (``correct_edge_curvature``).

Part 2 (``--recording REC``, a ``mocap-gt synth rig`` folder): every frame detected with the
production ``TagDetector``; joint PnP (``mocap_gt.marker.fusion.joint_pnp``, all corners of all tags)
with pupil's corners as they are and after the correction; errors of T_cam_object against
gt.json per distance band (mocap_gt.synth.truth.FINE_BANDS; median translation [mm], median
rotation [deg]).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

CROP = 704                      # crop edge [px] (even: H.264 4:2:0)
TAG = 0.13                      # tag edge (outer edge of the black border) [m]
FACE = 0.15                     # cube face edge [m]: white quiet zone of 1 cm around the tag
TAG_ID = 0
# tag centres in the 4K frame [px]: A = where frame 0 of the bench recording had its 313 px tag
POSITIONS = {"A": (2244.0, 771.0), "B": (1500.0, 1450.0), "C": (1925.0, 1072.0), "D": (700.0, 450.0),
             "A'": (2244.27, 771.41)}   # A moved by a fraction of a pixel (sub-pixel phase)


# ------------------------------------------------------------------------------ geometry
def crop_camera(cam, x0: int, y0: int, size: int = CROP):
    """The same lens seen through a size x size window at (x0, y0) [px] of cam's image."""
    from mocap_gt.core.camera import Camera

    intr = list(cam.intrinsics)
    intr[-2] -= x0
    intr[-1] -= y0
    return Camera(cam.model, tuple(intr), cam.distortion, (size, size))


def _tls_line(pts: np.ndarray):
    """Total-least-squares line through pts (N, 2): (centroid (2,), unit normal (2,))."""
    E = pts.mean(0)
    _, v = np.linalg.eigh(np.cov((pts - E).T))
    return E, v[:, 0]


def _intersect(lines) -> np.ndarray:
    """Corner i = intersection of line i-1 and line i (line i runs from corner i to i+1)."""
    out = []
    for i in range(4):
        (E1, n1), (E2, n2) = lines[(i - 1) % 4], lines[i]
        out.append(np.linalg.solve(np.stack([n1, n2]), [n1 @ E1, n2 @ E2]))
    return np.array(out)


def straight_edge_corners(camera, corners_px: np.ndarray) -> np.ndarray:
    """The geometric model of a straight-edge quad fit (4, 2) [px] of the tag whose true
    corners are corners_px (4, 2): mocap_gt.tags.curvature.straight_fit_corners of one tag."""
    from mocap_gt.tags.curvature import straight_fit_corners

    return straight_fit_corners(camera, np.asarray(corners_px, float)[None])[0]


def correct_edge_curvature(camera, corners_px: np.ndarray) -> np.ndarray:
    """The correction of one tag's pupil corners (4, 2) [px]: mocap_gt.tags.curvature's."""
    from mocap_gt.tags import curvature

    return curvature.correct_edge_curvature(camera, np.asarray(corners_px, float)[None])[0][0]


# ------------------------------------------------------------------------------ rendering
def tag_pose(cam4k, centre_px, size_px: float, rot_deg: float = 0.0, tilt_deg: float = 0.0):
    """T_cam_tag (4, 4): tag centre on the ray of centre_px, facing the camera, at the depth that
    makes its edge ~size_px [px] (f * size / Z), turned rot_deg in-plane, tilted about its x."""
    from scipy.spatial.transform import Rotation

    from mocap_gt.core.geometry import make_T

    fu = cam4k.fu_fv_pu_pv[0]
    Z = fu * TAG / size_px
    ray, _ = cam4k.unproject(np.array([centre_px], float))
    o = ray[0] / ray[0, 2] * Z
    R0 = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])   # tag x right, y up, z to camera
    R = R0 @ Rotation.from_euler("zx", [rot_deg, tilt_deg], degrees=True).as_matrix()
    return make_T(R, o)


class Scene:
    """One tag on its cube face at T_cam_tag (4, 4), optionally translating at vel_mps (3,)
    [m/s, camera frame] (for motion blur); the truth is the pose at t = 0 (mid-exposure)."""

    def __init__(self, T_cam_tag, vel_mps=(0.0, 0.0, 0.0)):
        from mocap_gt.synth.render import Patch
        from mocap_gt.synth.textures import UniformTexture, tag_texture

        self.T = T_cam_tag
        self.vel = np.asarray(vel_mps, float)
        self.tag = Patch(tag_texture(TAG_ID, TAG), name="tag", depth_bias=0.25 * FACE)
        self.face = Patch(UniformTexture((-FACE / 2, FACE / 2, -FACE / 2, FACE / 2), 0.82), name="face")

    def __call__(self, t):
        T = self.T.copy()
        T[:3, 3] = T[:3, 3] + self.vel * t
        return np.eye(4), [(self.tag, T), (self.face, T)], []

    def true_corners(self, cam) -> np.ndarray:
        c = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float) * TAG / 2
        uv, _ = cam.project(c @ self.T[:3, :3].T + self.T[:3, 3])
        return uv


_SYNTHS: dict = {}


def synth_for(cam):
    """FrameSynth per crop camera (its background panorama costs ~5 s to build)."""
    from mocap_gt.synth.frames import FrameSynth, SensorConfig

    if cam not in _SYNTHS:
        _SYNTHS[cam] = FrameSynth(cam, seed=3, sensor=SensorConfig(0.0, 0.0, 0.0, 0.0))
    return _SYNTHS[cam]


def h264_roundtrip(img: np.ndarray, tmp: Path) -> np.ndarray:
    """img (H, W) uint8 through the synth writer's H.264 (crf 18, ultrafast, yuv420p) and back
    (luma plane, as mocap-gt process reads it)."""
    import cv2

    from mocap_gt.io.video import VideoReader, VideoWriter

    p = tmp / "f.mp4"
    with VideoWriter(p, 30.0, (img.shape[1], img.shape[0]), crf=18, preset="ultrafast") as vw:
        for _ in range(2):
            vw.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    with VideoReader(p) as vr:
        return next(iter(vr.frames(gray=True))).image.copy()


# ------------------------------------------------------------------------------ measuring
def pupil_corners(img: np.ndarray, decimate: float = 1.0):
    """pupil-apriltags corners (4, 2) of TAG_ID [px, OpenCV centres], or None."""
    from mocap_gt.tags.detect import pupil_detector

    det = pupil_detector(families="tag36h11", quad_decimate=float(decimate), refine_edges=1)
    det.tag_detector_ptr.contents.decode_sharpening = 0.25
    for d in det.detect(np.ascontiguousarray(img)):
        if d.tag_id == TAG_ID and d.hamming == 0:
            return np.asarray(d.corners, float) - 0.5
    return None


def pipeline_corners(img: np.ndarray, cam):
    """Corners from the production TagDetector (second call: ROI path with its decimation)."""
    from mocap_gt.tags.detect import TagDetector

    rig = SimpleNamespace(tag_family="tag36h11", tags=[SimpleNamespace(id=TAG_ID)])
    det = TagDetector(cam, rig)
    out = None
    for _ in range(2):
        ds = det.detect(img)
        out = ds[0].corners_px if ds else None
    return out


def edge_points(img: np.ndarray, cam, scene: Scene, n: int = 24, half: float | None = None):
    """Measured outer-border edge: per edge, points (n, 2) [px] on the rendered edge and their
    signed offset (n,) [px] from the true curved edge along its outward normal.

    Along the outward normal (black border -> white quiet zone) the profile I(t), t in
    [-h, h], is read by bilinear interpolation; with B, W its plateaus at the ends, the edge
    sits at t = h - integral (I - B) / (W - B) dt (area rule: exact for a box-filtered step,
    unchanged by any symmetric blur)."""
    import cv2

    c3 = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float) * TAG / 2
    T = scene.T
    uv_c = scene.true_corners(cam)
    size_px = float(np.mean(np.linalg.norm(uv_c - np.roll(uv_c, 1, 0), axis=1)))
    if half is None:   # inside the black bit (size/8) and the 1 cm quiet zone
        half = min(5.0, 0.4 * size_px * (FACE - TAG) / 2 / TAG)
    ts = np.arange(-half, half + 1e-9, 0.05)
    centre = uv_c.mean(0)
    f = img.astype(np.float32)
    pts, offs = [], []
    for e in range(4):
        a, b = c3[e], c3[(e + 1) % 4]
        u = np.linspace(0.12, 0.88, n)
        P = (a + (b - a) * u[:, None]) @ T[:3, :3].T + T[:3, 3]
        du = 1e-4
        P2 = (a + (b - a) * (u[:, None] + du)) @ T[:3, :3].T + T[:3, 3]
        p, _ = cam.project(P)
        p2, _ = cam.project(P2)
        tang = (p2 - p) / np.linalg.norm(p2 - p, axis=1, keepdims=True)
        nrm = np.column_stack([tang[:, 1], -tang[:, 0]])
        flip = np.sign(np.sum((p - centre) * nrm, axis=1))   # outward
        nrm *= flip[:, None]
        q = p[:, None, :] + ts[None, :, None] * nrm[:, None, :]            # (n, T, 2)
        prof = cv2.remap(f, q[..., 0].astype(np.float32), q[..., 1].astype(np.float32),
                         cv2.INTER_LINEAR)
        k = max(2, int(0.6 / 0.05))
        B, W = prof[:, :k].mean(1), prof[:, -k:].mean(1)
        frac = (prof - B[:, None]) / (W - B)[:, None]
        area = np.trapezoid(frac, ts, axis=1)
        off = half - area
        pts.append(p + off[:, None] * nrm)
        offs.append(off)
    return pts, offs


def line_fit_corners(pts, cam=None) -> np.ndarray:
    """Corners from straight lines fitted to the edge points: in the image (cam None) or in
    undistorted normalised coordinates (cam given; intersections projected back)."""
    if cam is None:
        return _intersect([_tls_line(p) for p in pts])
    lines = [_tls_line(cam.normalize(p)[0]) for p in pts]
    xy = _intersect(lines)
    uv, _ = cam.project(np.column_stack([xy, np.ones(4)]))
    return uv


def radial(cam, err_mean: np.ndarray, corners: np.ndarray) -> float:
    d = corners.mean(0) - np.array(cam.fu_fv_pu_pv[2:])
    return float(err_mean @ (d / (np.linalg.norm(d) + 1e-12)))


def expansion(e: np.ndarray, corners: np.ndarray) -> float:
    """Mean component of the corner errors e (4, 2) along the outward direction of each corner
    from the tag centre [px] (+ = the tag is found too big)."""
    d = corners - corners.mean(0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return float(np.mean(np.sum(e * d, axis=1)))


def rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


# ------------------------------------------------------------------------------ part 1
def conditions(quick: bool):
    """(name, model, position, size px, rot deg, tilt deg, sensor kwargs, h264, motion, detector)."""
    S = dict(exposure_s=0.0, blur_sigma_px=0.0, read_noise=0.0, shot_noise=0.0)
    BN = dict(exposure_s=0.0, blur_sigma_px=0.6, read_noise=1.5, shot_noise=0.25)
    rows = []
    for model in ("pinhole", "pinhole-radtan"):
        for rot in (0, 90, 180, 270):
            rows.append((f"{'pinh' if model == 'pinhole' else 'radt'} rot{rot}", model, "A", 300, rot, 0, S, False, False, "pupil"))
    rows.append(("pinh rot7", "pinhole", "A", 300, 7, 0, S, False, False, "pupil"))
    rows.append(("radt rot7", "pinhole-radtan", "A", 300, 7, 0, S, False, False, "pupil"))
    rows.append(("pinh phase", "pinhole", "A'", 300, 0, 0, S, False, False, "pupil"))
    for size in ((75, 150, 450) if not quick else (150,)):
        rows.append((f"radt size{size}", "pinhole-radtan", "A", size, 0, 0, S, False, False, "pupil"))
    for pos in (("B", "C", "D") if not quick else ("B",)):
        rows.append((f"radt pos{pos}", "pinhole-radtan", pos, 300, 0, 0, S, False, False, "pupil"))
    rows.append(("pinh tilt40", "pinhole", "A", 300, 0, 40, S, False, False, "pupil"))
    rows.append(("radt tilt40", "pinhole-radtan", "A", 300, 0, 40, S, False, False, "pupil"))
    rows.append(("pinh blur+noise", "pinhole", "A", 300, 0, 0, BN, False, False, "pupil"))
    rows.append(("radt blur+noise", "pinhole-radtan", "A", 300, 0, 0, BN, False, False, "pupil"))
    rows.append(("pinh h264", "pinhole", "A", 300, 0, 0, S, True, False, "pupil"))
    rows.append(("radt h264", "pinhole-radtan", "A", 300, 0, 0, S, True, False, "pupil"))
    rows.append(("radt motion", "pinhole-radtan", "A", 300, 0, 0,
                 dict(S, exposure_s=1.0 / 240.0), False, True, "pupil"))
    rows.append(("radt all+h264", "pinhole-radtan", "A", 300, 0, 0,
                 dict(BN, exposure_s=1.0 / 240.0), True, True, "pupil"))
    for dec in ((2, 3, 4) if not quick else (2,)):
        rows.append((f"pinh dec{dec}", "pinhole", "A", 300, 0, 0, S, False, False, f"dec{dec}"))
        rows.append((f"radt dec{dec}", "pinhole-radtan", "A", 300, 0, 0, S, False, False, f"dec{dec}"))
    rows.append(("pinh pipeline", "pinhole", "A", 300, 0, 0, BN, False, False, "pipeline"))
    rows.append(("radt pipeline", "pinhole-radtan", "A", 300, 0, 0, BN, False, False, "pipeline"))
    return rows


def part1(quick: bool) -> list[dict]:
    from mocap_gt.synth.frames import SensorConfig, gopro_camera

    cams4k = {m: gopro_camera(m) for m in ("pinhole", "pinhole-radtan")}
    results = []
    hdr = (f"{'condition':17s} {'L px':>5s} | {'pupil du,dv':>13s} {'rad':>5s} {'rms':>5s} | "
           f"{'exp':>5s} {'tag c0 du,dv':>13s} | {'edge mean/max':>12s} | {'line-fit du,dv':>13s} {'curved':>6s} | "
           f"{'model du,dv':>13s} {'p-m':>5s} | {'corr':>5s}")
    print("Part 1: corner error [px, OpenCV centres] = estimate - truth; rad = radial component "
          "(+ away from the principal point); rms over the 4 corners")
    print(hdr)
    print("-" * len(hdr))
    with tempfile.TemporaryDirectory() as td:
        for name, model, pos, size, rot, tilt, sen, h264, motion, detector in conditions(quick):
            cam4k = cams4k[model]
            cx, cy = POSITIONS[pos]
            x0, y0 = int(round(cx)) - CROP // 2, int(round(cy)) - CROP // 2
            cam = crop_camera(cam4k, x0, y0)
            T = tag_pose(cam4k, (cx, cy), size, rot, tilt)
            # motion blur: 0.4 m/s sideways at ~0.8 m = ~3.7 px of smear in 1/240 s
            scene = Scene(T, (0.4, 0.1, 0.0) if motion else (0.0, 0.0, 0.0))
            synth = synth_for(cam)
            synth.sensor = SensorConfig(**sen)
            img, _ = synth.frame(scene, 0.0)
            if h264:
                img = h264_roundtrip(img, Path(td))
            truth = scene.true_corners(cam)
            L = float(np.mean(np.linalg.norm(truth - np.roll(truth, 1, 0), axis=1)))
            if detector == "pupil":
                c = pupil_corners(img, 1.0)
            elif detector.startswith("dec"):
                c = pupil_corners(img, float(detector[3:]))
            else:
                c = pipeline_corners(img, cam)
            pts, offs = edge_points(img, cam, scene)
            off = np.concatenate(offs)
            lf = line_fit_corners(pts) - truth
            cv = line_fit_corners(pts, cam) - truth
            model_e = straight_edge_corners(cam, truth) - truth
            row = dict(condition=name, model=model, position=pos, size_px=L, rot_deg=rot,
                       tilt_deg=tilt, sensor=sen, h264=h264, detector=detector,
                       edge_offset_mean_px=float(off.mean()), edge_offset_maxabs_px=float(np.abs(off).max()),
                       linefit_mean_px=lf.mean(0).tolist(), curved_rms_px=rms(cv),
                       model_mean_px=model_e.mean(0).tolist(), found=c is not None)
            if c is None:
                print(f"{name:17s} {L:5.0f} | {'not found':>27s}", flush=True)
                results.append(row)
                continue
            e = c - truth
            corr = correct_edge_curvature(cam, c) - truth
            row.update(pupil_mean_px=e.mean(0).tolist(), pupil_radial_px=radial(cam, e.mean(0), truth),
                       pupil_rms_px=rms(e), pupil_expansion_px=expansion(e, truth),
                       pupil_corner0_px=e[0].tolist(), pupil_minus_model_rms_px=rms(e - model_e),
                       corrected_rms_px=rms(corr), corrected_mean_px=corr.mean(0).tolist())
            results.append(row)
            print(f"{name:17s} {L:5.0f} | {e.mean(0)[0]:+6.2f},{e.mean(0)[1]:+6.2f} "
                  f"{row['pupil_radial_px']:+5.2f} {rms(e):5.2f} {row['pupil_expansion_px']:+5.2f} "
                  f"{e[0, 0]:+6.2f},{e[0, 1]:+6.2f} | "
                  f"{off.mean():+5.2f}/{np.abs(off).max():5.2f} | "
                  f"{lf.mean(0)[0]:+6.2f},{lf.mean(0)[1]:+6.2f} {rms(cv):6.2f} | "
                  f"{model_e.mean(0)[0]:+6.2f},{model_e.mean(0)[1]:+6.2f} {rms(e - model_e):5.2f} | "
                  f"{rms(corr):5.2f}", flush=True)
    return results


def part1b() -> dict:
    """Size of the straight-edge-fit offset (the geometric model, validated by part 1 against
    pupil) on the 4K GoPro-like radtan lens: tag facing the camera, centred at distance r [px]
    from the principal point towards the image's top-right corner, edge L [px]."""
    from mocap_gt.synth.frames import gopro_camera

    cam = gopro_camera("pinhole-radtan")
    pu, pv = cam.fu_fv_pu_pv[2:]
    d = np.array([1915.0, -1072.0]) / np.hypot(1915.0, -1072.0)
    radii, sizes = (0, 300, 600, 900, 1200, 1600), (50, 100, 200, 300, 400, 600)
    print("\nPart 1b (model): mean corner offset along the radius / largest corner error [px] "
          "of a straight-edge fit, radtan GoPro-like lens at 3840x2160")
    print(f"{'L px | r px':>11s} " + " ".join(f"{r:>11d}" for r in radii))
    table = {}
    for L in sizes:
        cells = []
        for r in radii:
            T = tag_pose(cam, (pu + r * d[0], pv + r * d[1]), L)
            truth = Scene(T).true_corners(cam)
            if not cam.in_image(truth).all():
                cells.append(f"{'-':>11s}")
                continue
            e = straight_edge_corners(cam, truth) - truth
            rad = float(e.mean(0) @ d)
            mx = float(np.linalg.norm(e, axis=1).max())
            table[f"L{L}_r{r}"] = dict(radial_px=rad, max_px=mx)
            cells.append(f"{rad:+5.2f}/{mx:4.2f} ")
        print(f"{L:>11d} " + " ".join(cells))
    return table


# ------------------------------------------------------------------------------ part 2
def part2(rec: Path, max_frames: int | None) -> dict:
    from mocap_gt.core.geometry import invert
    from mocap_gt.core.pnp import joint_pnp
    from mocap_gt.io.kalibr import read_camchain
    from mocap_gt.io.video import VideoReader
    from mocap_gt.marker.rig import load_rig
    from mocap_gt.synth.truth import FINE_BANDS, band_stats, frame_errors, read_gt
    from mocap_gt.tags.detect import TagDetector, _longest_edge

    cam = read_camchain(rec / "camchain.yaml")
    rig = load_rig(rec / "rig.yaml")
    truth = read_gt(rec)
    # PnP with the TRUE tag placement: only the corners' error is measured
    true_tag = truth.true_tag_poses(rig)
    c_tag = {t.id: np.column_stack([t.corners_tag(), np.ones(4)]) for t in rig.tags}
    T_cube_object = invert(rig.T_object_cube)
    det = TagDetector(cam, rig)
    poses = {"raw": {}, "corrected": {}}    # frame index -> T_cam_object
    used = []                               # truth frames with a pose
    corner = {"raw": [], "corrected": []}
    with VideoReader(rec / "video.mp4") as vr:
        for n, fr in enumerate(vr.frames(gray=True)):
            if max_frames and n >= max_frames:
                break
            g = truth.frames.get(fr.index)
            dets = det.detect(fr.image)
            if g is None or not dets:
                continue
            used.append(g)
            obj = np.vstack([(true_tag[d.tag_id] @ c_tag[d.tag_id].T).T[:, :3] for d in dets])
            # the true corners (projected) and the true tag size [px], the same for both kinds
            truth_px = []
            for d in dets:
                uv, _ = cam.project((g.T_cam_cube @ true_tag[d.tag_id] @ c_tag[d.tag_id].T).T[:, :3])
                truth_px.append((uv, _longest_edge(uv)))
            for kind in ("raw", "corrected"):
                norms = []
                for d, (uv, size) in zip(dets, truth_px):
                    c = d.corners_px if kind == "raw" else correct_edge_curvature(cam, d.corners_px)
                    corner[kind].append((size, (c - uv).mean(0), rms(c - uv)))
                    norms.append(cam.normalize(c)[0])
                T, _ = joint_pnp(obj, np.vstack(norms))
                poses[kind][fr.index] = T @ T_cube_object
    print(f"\nPart 2: {rec.name}: joint PnP over all detected tags (true tag placement), "
          "T_cam_object error per distance band")
    print(f"{'band m':>8s} {'frames':>6s} | {'raw t mm':>8s} {'rot deg':>7s} | {'corr t mm':>9s} {'rot deg':>7s}")
    summary = {}
    raw = band_stats(frame_errors(poses["raw"], used), FINE_BANDS, include_all=False)
    cor = band_stats(frame_errors(poses["corrected"], used), FINE_BANDS, include_all=False)
    for r, c in zip(raw, cor):
        if not r.labelled:
            continue
        s = dict(frames=r.labelled, raw_t_med_mm=r.t_median_mm, raw_r_med_deg=r.r_median_deg,
                 corr_t_med_mm=c.t_median_mm, corr_r_med_deg=c.r_median_deg)
        summary[f"{r.lo:g}-{r.hi:g}"] = s
        print(f"{r.lo:3g}-{r.hi:<4g} {r.labelled:6d} | {s['raw_t_med_mm']:8.2f} {s['raw_r_med_deg']:7.3f} | "
              f"{s['corr_t_med_mm']:9.2f} {s['corr_r_med_deg']:7.3f}")
    print(f"\n{'tag px':>10s} {'tags':>5s} | {'raw mean du,dv':>15s} {'rms med':>7s} | "
          f"{'corr mean du,dv':>15s} {'rms med':>7s}")
    for lo, hi in ((30, 110), (110, 200), (200, 300), (300, 1e9)):
        r = [v for v in corner["raw"] if lo <= v[0] < hi]
        c = [v for v in corner["corrected"] if lo <= v[0] < hi]
        if not r:
            continue
        rm, cm = np.mean([v[1] for v in r], 0), np.mean([v[1] for v in c], 0)
        print(f"{lo:4.0f}-{hi if hi < 1e8 else float('inf'):<5.0f} {len(r):5d} | {rm[0]:+7.2f},{rm[1]:+7.2f} "
              f"{np.median([v[2] for v in r]):7.2f} | {cm[0]:+7.2f},{cm[1]:+7.2f} "
              f"{np.median([v[2] for v in c]):7.2f}")
        summary[f"corners_{lo:g}-{hi:g}px"] = dict(
            tags=len(r), raw_mean_px=rm.tolist(), raw_rms_median_px=float(np.median([v[2] for v in r])),
            corr_mean_px=cm.tolist(), corr_rms_median_px=float(np.median([v[2] for v in c])))
    return summary


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer rows in part 1")
    ap.add_argument("--skip-renders", action="store_true", help="skip part 1")
    ap.add_argument("--recording", type=Path, help="a `mocap-gt synth rig` folder for part 2")
    ap.add_argument("--max-frames", type=int, default=None, help="part 2: first N frames only")
    ap.add_argument("--json", type=Path, help="write the figures to this JSON file")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    res = {}
    if not a.skip_renders:
        res["renders"] = part1(a.quick)
        res["model"] = part1b()
    if a.recording:
        if not (a.recording / "gt.json").exists():
            print(f"error: {a.recording}: no gt.json (not a `mocap-gt synth rig` folder)", file=sys.stderr)
            return 2
        res["recording"] = part2(a.recording, a.max_frames)
    print(f"\n({time.perf_counter() - t0:.0f} s)")
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
