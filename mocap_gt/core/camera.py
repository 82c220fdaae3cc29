"""Camera models (Kalibr's), resolution scaling and rectification to a pinhole output camera.

Models and parameter order follow Kalibr (see docs/conventions.md and kalibr.md §5):

=================  ======================================  ==========================
model              intrinsics                               distortion
=================  ======================================  ==========================
``pinhole``        (fu, fv, pu, pv)                         ()
``pinhole-radtan`` (fu, fv, pu, pv)                         (k1, k2, p1, p2)  = OpenCV
``pinhole-equi``   (fu, fv, pu, pv)                         (k1, k2, k3, k4)  = cv2.fisheye
``pinhole-radtan8`` (fu, fv, pu, pv)                        (k1, k2, p1, p2, k3, k4, k5, k6)
``ds``             (xi, alpha, fu, fv, pu, pv)              ()  double sphere
``eucm``           (alpha, beta, fu, fv, pu, pv)            ()  extended unified
=================  ======================================  ==========================

``pinhole-radtan8`` is OpenCV's 8-coefficient rational model (cv2.calibrateCamera with
CALIB_RATIONAL_MODEL; mrcal's LENSMODEL_OPENCV8), in OpenCV's coefficient order:
x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6) + tangential (as radtan).
It is an EXTENSION: Kalibr has no such model and its tools do not read it (see kalibr.py,
distortion_model ``radtan8``); Kalibr users should use the 4-parameter models.

Pixels: OpenCV convention, integer coordinates are pixel centres; the image covers
u in [-0.5, w - 0.5), v in [-0.5, h - 0.5). Camera frame: OpenCV (x right, y down, z forward).

``valid`` masks returned by project/unproject/normalize say that the point lies in the model's
domain (in front of the camera for pinhole models, inside the double-sphere/EUCM validity cone,
inside the monotonic range of the lens distortion so that the mapping is one-to-one). They do
NOT test the image bounds: use :meth:`Camera.in_image` for that.

The projection formulas are written out in numpy rather than calling cv2.projectPoints because
OpenCV has no double-sphere/EUCM model and gives no validity masks; radtan and equi are tested
to match cv2.projectPoints / cv2.fisheye.projectPoints to 1e-9 px.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from .errors import InputError

MODELS = ("pinhole", "pinhole-radtan", "pinhole-equi", "ds", "eucm", "pinhole-radtan8")
_N_INTRINSICS = {"pinhole": 4, "pinhole-radtan": 4, "pinhole-equi": 4, "ds": 6, "eucm": 6,
                 "pinhole-radtan8": 4}
_N_DISTORTION = {"pinhole": 0, "pinhole-radtan": 4, "pinhole-equi": 4, "ds": 0, "eucm": 0,
                 "pinhole-radtan8": 8}

_NEWTON_ITERS = 50
_NEWTON_TOL = 1e-15  # normalised-plane residual; ~1e-12 px at f = 1000 px


def _as_points(p, dim: int, name: str) -> np.ndarray:
    a = np.asarray(p, dtype=float)
    if a.ndim == 1 and a.shape[0] == dim:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != dim:
        raise InputError(f"{name} must have shape (N, {dim}), got {np.shape(p)}")
    return a


@functools.lru_cache(maxsize=64)
def _domain_limit(camera, which: str) -> float:
    """Camera._radtan_max_r2 / _equi_max_theta of a (hashable, immutable) camera, computed once."""
    return camera._radtan_max_r2_uncached() if which == "r2" else camera._equi_max_theta_uncached()


@dataclass(frozen=True)
class Camera:
    """A calibrated camera, immutable and hashable.

    model: one of MODELS. intrinsics: Kalibr order (see module docstring). distortion: radtan
    (k1, k2, p1, p2), equi (k1, k2, k3, k4), radtan8 (k1, k2, p1, p2, k3, k4, k5, k6),
    otherwise (). resolution: (width, height) [px].
    """

    model: str
    intrinsics: tuple
    distortion: tuple = ()
    resolution: tuple = (0, 0)

    def __post_init__(self):
        if self.model not in MODELS:
            raise InputError(f"unknown camera model '{self.model}' (expected one of {', '.join(MODELS)})")
        try:
            intr = tuple(float(v) for v in self.intrinsics)
            dist = tuple(float(v) for v in self.distortion)
        except (TypeError, ValueError):
            raise InputError(f"camera intrinsics/distortion must be numbers, got "
                             f"{self.intrinsics!r} / {self.distortion!r}") from None
        if len(intr) != _N_INTRINSICS[self.model]:
            raise InputError(f"camera model '{self.model}' needs {_N_INTRINSICS[self.model]} "
                             f"intrinsics, got {len(intr)}")
        if len(dist) != _N_DISTORTION[self.model]:
            raise InputError(f"camera model '{self.model}' needs {_N_DISTORTION[self.model]} "
                             f"distortion coefficients, got {len(dist)}")
        if not all(np.isfinite(intr + dist)):
            raise InputError("camera intrinsics/distortion must be finite")
        res = tuple(self.resolution)
        if (len(res) != 2 or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool)
                                     for v in res) or min(res) <= 0):
            raise InputError(f"camera resolution must be two positive integers (width, height), "
                             f"got {self.resolution!r}")
        fu, fv = intr[-4], intr[-3]
        if fu <= 0 or fv <= 0:
            raise InputError(f"focal lengths must be > 0, got fu={fu}, fv={fv}")
        if self.model == "ds":
            if not 0.0 <= intr[1] < 1.0:
                raise InputError(f"double-sphere alpha must be in [0, 1), got {intr[1]}")
        if self.model == "eucm":
            if not 0.0 <= intr[0] < 1.0:
                raise InputError(f"EUCM alpha must be in [0, 1), got {intr[0]}")
            if intr[1] < 0.0:
                raise InputError(f"EUCM beta must be >= 0, got {intr[1]}")
        object.__setattr__(self, "intrinsics", intr)
        object.__setattr__(self, "distortion", dist)
        object.__setattr__(self, "resolution", (int(res[0]), int(res[1])))

    # ---------------------------------------------------------------- basic properties
    @property
    def width(self) -> int:
        return self.resolution[0]

    @property
    def height(self) -> int:
        return self.resolution[1]

    @property
    def fu_fv_pu_pv(self) -> tuple[float, float, float, float]:
        return tuple(self.intrinsics[-4:])

    @property
    def K(self) -> np.ndarray:
        """(3, 3) pinhole matrix [[fu, 0, pu], [0, fv, pv], [0, 0, 1]] [px]."""
        fu, fv, pu, pv = self.fu_fv_pu_pv
        return np.array([[fu, 0.0, pu], [0.0, fv, pv], [0.0, 0.0, 1.0]])

    def cv_K_dist(self) -> tuple[np.ndarray, np.ndarray]:
        """(K (3, 3), dist (4,)) for OpenCV.

        pinhole/radtan: dist = (k1, k2, p1, p2) for cv2.projectPoints/undistortPoints/solvePnP;
        radtan8: dist (8,) = (k1, k2, p1, p2, k3, k4, k5, k6), OpenCV's rational model;
        equi: D = (k1, k2, k3, k4) for the cv2.fisheye functions. ds/eucm have no OpenCV model:
        InputError (use :meth:`normalize` and K = I instead).
        """
        if self.model in ("ds", "eucm"):
            raise InputError(f"camera model '{self.model}' has no OpenCV equivalent; "
                             "use Camera.normalize() with K = I")
        dist = np.array(self.distortion if self.distortion else (0.0, 0.0, 0.0, 0.0), float)
        return self.K, dist

    def in_image(self, uv) -> np.ndarray:
        """(N,) bool: uv (N, 2) [px] lies on the image, u in [-0.5, w-0.5), v in [-0.5, h-0.5)."""
        uv = _as_points(uv, 2, "uv")
        w, h = self.resolution
        return ((uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= -0.5)
                & (uv[:, 1] < h - 0.5) & np.all(np.isfinite(uv), axis=1))

    # ---------------------------------------------------------------- distortion helpers
    def _radtan_max_r2(self) -> float:
        """Largest r^2 in which the radial part r (1 + k1 r^2 + k2 r^4) is increasing
        (radtan8: r N(r^2) / D(r^2) increasing and D > 0). Cached per distortion (a polynomial
        root search, ~0.1 ms, on every project/unproject call otherwise)."""
        return _domain_limit(self, "r2")

    def _radtan_max_r2_uncached(self) -> float:
        if self.model == "pinhole-radtan8":
            return self._rational_max_r2()
        k1, k2 = self.distortion[:2]
        # d/dr [r (1 + k1 r^2 + k2 r^4)] = 1 + 3 k1 s + 5 k2 s^2, s = r^2
        roots = np.roots([5.0 * k2, 3.0 * k1, 1.0]) if (k1 or k2) else np.array([])
        pos = [r.real for r in np.atleast_1d(roots) if abs(r.imag) < 1e-12 and r.real > 0]
        return min(pos) if pos else np.inf

    def _equi_max_theta(self) -> float:
        """Largest incidence angle [rad] (<= pi/2) in which theta_d(theta) is increasing (cached)."""
        return _domain_limit(self, "theta")

    def _equi_max_theta_uncached(self) -> float:
        k1, k2, k3, k4 = self.distortion
        # d theta_d / d theta = 1 + 3k1 t^2 + 5k2 t^4 + 7k3 t^6 + 9k4 t^8, polynomial in s = t^2
        roots = np.roots([9 * k4, 7 * k3, 5 * k2, 3 * k1, 1.0]) if any(self.distortion) else []
        pos = [np.sqrt(r.real) for r in np.atleast_1d(roots) if abs(r.imag) < 1e-12 and r.real > 0]
        return min([np.pi / 2] + pos)

    def _rational_polys(self):
        """radtan8: numerator N(s), denominator D(s) of the radial factor, s = r^2."""
        k1, k2, _, _, k3, k4, k5, k6 = self.distortion
        return (np.polynomial.Polynomial([1.0, k1, k2, k3]),
                np.polynomial.Polynomial([1.0, k4, k5, k6]))

    def _rational_max_r2(self) -> float:
        """radtan8: smallest s = r^2 > 0 where D(s) = 0 or d/dr [r N/D] = 0, i.e.
        (N + 2 s N') D - 2 s N D' = 0 (the numerator of the derivative, a polynomial in s)."""
        N, D = self._rational_polys()
        s = np.polynomial.Polynomial([0.0, 1.0])
        g = (N + 2 * s * N.deriv()) * D - 2 * s * N * D.deriv()
        pos = []
        for poly in (g, D):
            if np.any(poly.coef[1:] != 0):
                pos += [r.real for r in np.atleast_1d(poly.roots())
                        if abs(r.imag) < 1e-12 and r.real > 0]
        return min(pos) if pos else np.inf

    def _radial(self, r2):
        """(factor, d factor / d r^2) of the radial distortion at r2 (radtan and radtan8)."""
        if self.model == "pinhole-radtan8":
            N, D = self._rational_polys()
            n, d = N(r2), D(r2)
            return n / d, (N.deriv()(r2) * d - n * D.deriv()(r2)) / (d * d)
        k1, k2 = self.distortion[:2]
        return 1.0 + k1 * r2 + k2 * r2 * r2, k1 + 2.0 * k2 * r2

    def _radtan(self, x, y):
        p1, p2 = self.distortion[2:4]
        r2 = x * x + y * y
        rad = self._radial(r2)[0]
        xd = x * rad + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * rad + 2.0 * p2 * x * y + p1 * (r2 + 2.0 * y * y)
        return xd, yd

    def _radtan_jac(self, x, y):
        p1, p2 = self.distortion[2:4]
        r2 = x * x + y * y
        rad, drad_ds = self._radial(r2)
        drad = 2.0 * drad_ds  # d rad / d x = drad * x
        j00 = rad + x * drad * x + 2.0 * p1 * y + 6.0 * p2 * x
        j01 = x * drad * y + 2.0 * p1 * x + 2.0 * p2 * y
        j10 = y * drad * x + 2.0 * p2 * y + 2.0 * p1 * x
        j11 = rad + y * drad * y + 2.0 * p2 * x + 6.0 * p1 * y
        return j00, j01, j10, j11

    def _equi_theta_d(self, theta):
        k1, k2, k3, k4 = self.distortion
        t2 = theta * theta
        return theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    # ---------------------------------------------------------------- projection
    def project(self, p_cam) -> tuple[np.ndarray, np.ndarray]:
        """Project points p_cam (N, 3) [m, camera frame] to uv (N, 2) [px, OpenCV centres].

        Returns (uv, valid); valid (N,) bool = in the model's domain (not the image bounds).
        uv of invalid points is still computed where finite, NaN otherwise.
        """
        p = _as_points(p_cam, 3, "p_cam")
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        fu, fv, pu, pv = self.fu_fv_pu_pv
        with np.errstate(divide="ignore", invalid="ignore"):
            if self.model.startswith("pinhole"):
                valid = z > 0
                mx, my = x / z, y / z
                if self.model in ("pinhole-radtan", "pinhole-radtan8"):
                    valid &= (mx * mx + my * my) < self._radtan_max_r2()
                    j00, j01, j10, j11 = self._radtan_jac(mx, my)
                    valid &= (j00 * j11 - j01 * j10) > 0
                    mx, my = self._radtan(mx, my)
                elif self.model == "pinhole-equi":
                    r = np.hypot(mx, my)
                    theta = np.arctan(r)
                    valid &= theta < self._equi_max_theta()
                    scale = np.where(r > 1e-8, self._equi_theta_d(theta) / np.where(r > 1e-8, r, 1.0),
                                     1.0)
                    mx, my = mx * scale, my * scale
            elif self.model == "ds":
                xi, alpha = self.intrinsics[:2]
                d1 = np.sqrt(x * x + y * y + z * z)
                k = xi * d1 + z
                d2 = np.sqrt(x * x + y * y + k * k)
                den = alpha * d2 + (1.0 - alpha) * k
                w1 = alpha / (1.0 - alpha) if alpha <= 0.5 else (1.0 - alpha) / alpha
                w2 = (w1 + xi) / np.sqrt(2.0 * w1 * xi + xi * xi + 1.0)
                valid = (z > -w2 * d1) & (den > 0)
                mx, my = x / den, y / den
            else:  # eucm
                alpha, beta = self.intrinsics[:2]
                d = np.sqrt(beta * (x * x + y * y) + z * z)
                den = alpha * d + (1.0 - alpha) * z
                w = alpha / (1.0 - alpha) if alpha <= 0.5 else (1.0 - alpha) / alpha
                valid = (z > -w * d) & (den > 0)
                mx, my = x / den, y / den
            uv = np.stack([fu * mx + pu, fv * my + pv], axis=1)
        valid &= np.all(np.isfinite(uv), axis=1)
        return uv, valid

    def unproject(self, uv) -> tuple[np.ndarray, np.ndarray]:
        """Back-project pixels uv (N, 2) [px] to unit rays (N, 3) in the camera frame.

        Returns (rays, valid); valid (N,) bool = the pixel has a ray in the model's domain
        (iterative inverses of radtan/equi converged). Rays of invalid pixels are NaN.
        """
        uv = _as_points(uv, 2, "uv")
        fu, fv, pu, pv = self.fu_fv_pu_pv
        mx = (uv[:, 0] - pu) / fu
        my = (uv[:, 1] - pv) / fv
        n = len(uv)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            if self.model == "pinhole":
                rays = np.stack([mx, my, np.ones(n)], axis=1)
                valid = np.all(np.isfinite(rays), axis=1)
            elif self.model in ("pinhole-radtan", "pinhole-radtan8"):
                x, y, valid = self._undistort_radtan(mx, my)
                rays = np.stack([x, y, np.ones(n)], axis=1)
            elif self.model == "pinhole-equi":
                rays, valid = self._unproject_equi(mx, my)
            elif self.model == "ds":
                # closed-form inverse, Usenko, Demmel, Cremers 2018, eq. (42)-(47)
                xi, alpha = self.intrinsics[:2]
                r2 = mx * mx + my * my
                s = 1.0 - (2.0 * alpha - 1.0) * r2
                valid = s >= 0
                mz = (1.0 - alpha * alpha * r2) / (alpha * np.sqrt(np.maximum(s, 0)) + 1.0 - alpha)
                q = mz * mz + (1.0 - xi * xi) * r2
                valid &= q >= 0
                f = (mz * xi + np.sqrt(np.maximum(q, 0))) / (mz * mz + r2)
                rays = np.stack([f * mx, f * my, f * mz - xi], axis=1)
            else:  # eucm, Khomutenko et al. 2016 closed-form inverse
                alpha, beta = self.intrinsics[:2]
                r2 = mx * mx + my * my
                s = 1.0 - (2.0 * alpha - 1.0) * beta * r2
                valid = s >= 0
                mz = (1.0 - beta * alpha * alpha * r2) / (alpha * np.sqrt(np.maximum(s, 0)) + 1.0 - alpha)
                rays = np.stack([mx, my, mz], axis=1)
            rays = rays / np.linalg.norm(rays, axis=1, keepdims=True)
            valid &= np.all(np.isfinite(rays), axis=1)
            if self.model in ("ds", "eucm"):
                # the closed forms return a ray for some pixels outside the projection's image;
                # keep only rays that project back into the model's domain onto the same pixel
                uv2, v2 = self.project(np.where(valid[:, None], rays, 0.0))
                valid &= v2 & (np.linalg.norm(uv2 - uv, axis=1) < 1e-6)
        rays[~valid] = np.nan
        return rays, valid

    def normalize(self, uv) -> tuple[np.ndarray, np.ndarray]:
        """Undistorted normalised coordinates xy (N, 2) (the point (x, y, 1)) of pixels uv (N, 2).

        Returns (xy, valid); pixels whose ray is not in front of the camera are invalid (NaN).
        PnP on these coordinates with K = I and no distortion works for every model.
        """
        rays, valid = self.unproject(uv)
        valid &= rays[:, 2] > 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = rays[:, :2] / rays[:, 2:3]
        xy[~valid] = np.nan
        return xy, valid

    def _undistort_radtan(self, xd, yd):
        # Newton's method on the 2x2 radtan map, vectorised, with a validity mask. OpenCV's
        # undistortPoints is a fixed-point iteration: its default 5 steps leave 0.2 px on the
        # EuRoC lens and it needs ~100 to converge; Newton needs < 10 and reports failures.
        x, y = xd.copy(), yd.copy()
        r2max = self._radtan_max_r2()
        for _ in range(_NEWTON_ITERS):
            fx, fy = self._radtan(x, y)
            ex, ey = fx - xd, fy - yd
            if np.all(~np.isfinite(ex) | (np.abs(ex) + np.abs(ey) < _NEWTON_TOL)):
                break
            j00, j01, j10, j11 = self._radtan_jac(x, y)
            det = j00 * j11 - j01 * j10
            dx = (j11 * ex - j01 * ey) / det
            dy = (-j10 * ex + j00 * ey) / det
            # damp steps that would leave the monotonic region
            step = np.ones_like(dx)
            for _ in range(30):
                nx, ny = x - step * dx, y - step * dy
                bad = (nx * nx + ny * ny) >= r2max
                if not np.any(bad):
                    break
                step = np.where(bad, step * 0.5, step)
            x, y = x - step * dx, y - step * dy
        fx, fy = self._radtan(x, y)
        j00, j01, j10, j11 = self._radtan_jac(x, y)
        valid = ((np.abs(fx - xd) + np.abs(fy - yd) < 1e-12) & ((x * x + y * y) < r2max)
                 & (j00 * j11 - j01 * j10 > 0))
        return x, y, valid

    def _unproject_equi(self, xd, yd):
        # Newton's method on theta_d(theta) (cv2.fisheye.undistortPoints stops at 1e-8 rad)
        k1, k2, k3, k4 = self.distortion
        rd = np.hypot(xd, yd)
        tmax = self._equi_max_theta()
        theta = np.minimum(rd, tmax * 0.999)
        for _ in range(_NEWTON_ITERS):
            t2 = theta * theta
            g = self._equi_theta_d(theta) - rd
            if np.all(~np.isfinite(g) | (np.abs(g) < _NEWTON_TOL)):
                break
            dg = 1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
            theta = np.clip(theta - g / dg, 0.0, tmax)
        valid = (np.abs(self._equi_theta_d(theta) - rd) < 1e-12) & (theta < tmax)
        # direction from the angle directly (accurate also close to 90 degrees)
        scale = np.where(rd > 1e-15, np.sin(theta) / np.where(rd > 1e-15, rd, 1.0), 1.0)
        rays = np.stack([xd * scale, yd * scale, np.cos(theta)], axis=1)
        return rays, valid

    # ---------------------------------------------------------------- resolution
    def scaled(self, resolution) -> "Camera":
        """The same camera for a video resized to ``resolution`` (width, height) [px].

        The resize maps the whole image extent onto the new one, so with s = w'/w (and h'/h)
        fu' = fu s, pu' = (pu + 0.5) s - 0.5 (pixel-centre convention), likewise v. Distortion
        and the ds/eucm shape parameters act on normalised coordinates and stay. The aspect
        ratio must be the same (up to the rounding of one pixel), else InputError.
        """
        try:
            w2, h2 = (int(v) for v in resolution)
            if (w2, h2) != tuple(resolution) or w2 <= 0 or h2 <= 0:
                raise ValueError
        except (TypeError, ValueError):
            raise InputError(f"resolution must be two positive integers (width, height), "
                             f"got {resolution!r}") from None
        w, h = self.resolution
        if (w2, h2) == (w, h):
            return self
        sx, sy = w2 / w, h2 / h
        # each side may differ from the exact aspect by at most one pixel of rounding
        if abs(w * sy - w2) > 1.0 or abs(h * sx - h2) > 1.0:
            raise InputError(f"calibration is for {w}x{h} but the video is {w2}x{h2}: different "
                             "aspect ratio; a calibration cannot be transferred (recalibrate at "
                             "this resolution)")
        fu, fv, pu, pv = self.fu_fv_pu_pv
        new = (fu * sx, fv * sy, (pu + 0.5) * sx - 0.5, (pv + 0.5) * sy - 0.5)
        return Camera(self.model, tuple(self.intrinsics[:-4]) + new, self.distortion, (w2, h2))


def pinhole_camera(fx: float, fy: float, cx: float, cy: float, resolution) -> Camera:
    """A distortion-free pinhole camera; fx, fy, cx, cy [px], resolution (width, height) [px]."""
    return Camera("pinhole", (fx, fy, cx, cy), (), tuple(resolution))


def _boundary_pixels(w: int, h: int, n: int) -> np.ndarray:
    """(M, 2) points along the outer edge of a w x h image (pixel extent, -0.5 .. w - 0.5)."""
    us = np.linspace(-0.5, w - 0.5, n)
    vs = np.linspace(-0.5, h - 0.5, n)
    return np.concatenate([
        np.stack([us, np.full(n, -0.5)], 1), np.stack([us, np.full(n, h - 0.5)], 1),
        np.stack([np.full(n, -0.5), vs], 1), np.stack([np.full(n, w - 0.5), vs], 1)])


def output_camera(src: Camera, size, policy: str = "fit") -> Camera:
    """Pinhole output camera of ``size`` (width, height) [px] looking along src's optical axis.

    Square pixels, principal point at the output image centre ((w-1)/2, (h-1)/2), identity
    rotation to src. ``policy``:
      - "fit": the largest field of view whose every output pixel sees a valid source pixel
        (no black border);
      - "keep-fov": the smallest field of view that still holds the whole source image
        (black border where the source has no pixels); InputError for fields of view that a
        pinhole cannot hold (rays 85 deg or more off the axis).
    """
    try:
        w, h = (int(v) for v in size)
        if w <= 0 or h <= 0:
            raise ValueError
    except (TypeError, ValueError):
        raise InputError(f"output size must be two positive integers (width, height), "
                         f"got {size!r}") from None
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    if policy == "keep-fov":
        rays, valid = src.unproject(_boundary_pixels(*src.resolution, 2000))
        rays = rays[valid]
        if len(rays) == 0:
            raise InputError("source camera has no valid pixels on its image border")
        if np.any(rays[:, 2] <= np.cos(np.radians(85.0))):
            raise InputError("policy 'keep-fov' impossible: the source field of view reaches 85 "
                             "degrees or more off the axis; use policy 'fit'")
        xy = rays[:, :2] / rays[:, 2:3]
        # half extents in normalised units: w / (2 f) >= max |x|, h / (2 f) >= max |y|
        f = min(w / (2.0 * np.abs(xy[:, 0]).max()), h / (2.0 * np.abs(xy[:, 1]).max()))
        return pinhole_camera(f, f, cx, cy, (w, h))
    if policy != "fit":
        raise InputError(f"unknown crop policy '{policy}' (expected 'fit' or 'keep-fov')")

    # Bisection on the half width a = w / (2 f) of the output rectangle in the normalised plane:
    # every point of the rectangle's border (and the axis) must project validly into the source.
    edge = _boundary_pixels(w, h, 1000)
    unit = np.stack([(edge[:, 0] - cx) / (w / 2.0), (edge[:, 1] - cy) / (w / 2.0)], 1)  # a = 1

    def ok(a: float) -> bool:
        p = np.concatenate([unit * a, np.ones((len(unit), 1))], 1)
        uv, valid = src.project(p)
        return bool(np.all(valid & src.in_image(uv)))

    axis_uv, axis_valid = src.project(np.array([[0.0, 0.0, 1.0]]))
    if not (axis_valid[0] and src.in_image(axis_uv)[0]):
        raise InputError("the source camera's optical axis does not hit its image")
    lo, hi = 0.0, 1.0
    while ok(hi) and hi < 1e3:
        lo, hi = hi, hi * 2.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    if lo <= 0.0:
        raise InputError("no valid output field of view for this source camera")
    f = w / (2.0 * lo)
    return pinhole_camera(f, f, cx, cy, (w, h))


class Rectifier:
    """Remap tables from ``src`` (any model) to ``dst`` (usually a pinhole), built once.

    Identity rotation: a pose in the source camera frame holds unchanged in the output camera.
    Output pixels whose ray is outside src's image or valid domain are black (``valid_mask``).
    """

    def __init__(self, src: Camera, dst: Camera, *, interpolation: int | None = None):
        self.src, self.dst = src, dst
        self.interpolation = cv2.INTER_LINEAR if interpolation is None else interpolation
        w, h = dst.resolution
        if src.model.startswith("pinhole") and dst.model == "pinhole":
            K, D = src.cv_K_dist()
            if src.model == "pinhole-equi":
                mx, my = cv2.fisheye.initUndistortRectifyMap(K, D, np.eye(3), dst.K, (w, h),
                                                             cv2.CV_32FC1)
            else:
                mx, my = cv2.initUndistortRectifyMap(K, D, np.eye(3), dst.K, (w, h), cv2.CV_32FC1)
            # OpenCV maps rays beyond the monotonic range of the distortion polynomial to wrong
            # ("folded back") source pixels; blank those with our validity mask.
            valid = self._over_dst_rays(lambda rows, rays, ok: src.project(rays)[1])
        else:
            # no OpenCV map for ds/eucm: project the output rays with our own models
            mx = np.empty((h, w), np.float32)
            my = np.empty((h, w), np.float32)

            def fill(rows, rays, ok):
                uvs, v = src.project(rays)
                uvs[~(v & ok)] = -1e6
                mx[rows] = uvs[:, 0].reshape(-1, w)
                my[rows] = uvs[:, 1].reshape(-1, w)
                return v

            valid = self._over_dst_rays(fill)
        valid &= ((mx >= -0.5) & (mx < src.width - 0.5) & (my >= -0.5) & (my < src.height - 0.5))
        # the outer half pixel [-0.5, 0) still belongs to pixel 0: clamp instead of blending
        # with the black border
        np.clip(mx, 0.0, src.width - 1.0, out=mx)
        np.clip(my, 0.0, src.height - 1.0, out=my)
        mx[~valid] = -1e6  # outside any image: BORDER_CONSTANT black
        my[~valid] = -1e6
        self.map_x, self.map_y = mx, my
        self.valid_mask = valid  # (H, W) bool at dst resolution: output pixels with image content

    def _over_dst_rays(self, fn, chunk_rows: int = 256) -> np.ndarray:
        """Call fn(rows, rays (N, 3), ok (N,)) on the output pixels' rays, a block of rows at a
        time (bounded memory at 4K); returns (H, W) bool = ok & fn(...)."""
        w, h = self.dst.resolution
        valid = np.zeros((h, w), bool)
        us = np.arange(w, dtype=float)
        for r0 in range(0, h, chunk_rows):
            rows = slice(r0, min(h, r0 + chunk_rows))
            vv, uu = np.meshgrid(np.arange(rows.start, rows.stop, dtype=float), us, indexing="ij")
            rays, ok = self.dst.unproject(np.stack([uu.ravel(), vv.ravel()], 1))
            rays = np.where(ok[:, None], rays, 0.0)
            valid[rows] = (fn(rows, rays, ok) & ok).reshape(-1, w)
        return valid

    def rectify(self, img: np.ndarray) -> np.ndarray:
        """img (H, W[, C]) at src resolution -> image at dst resolution (black outside)."""
        if img.shape[1] != self.src.width or img.shape[0] != self.src.height:
            raise InputError(f"image is {img.shape[1]}x{img.shape[0]} but the camera is "
                             f"{self.src.width}x{self.src.height}")
        return cv2.remap(img, self.map_x, self.map_y, self.interpolation,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
