"""Frames of a synthetic recording: the background panorama at infinity, the GoPro-like lens,
the sensor (exposure, lens blur, signal-dependent noise, sharpening, read-out) and
:class:`FrameSynth`, which turns rendered scenes into video frames: motion blur (the exact
render at the frame time warped to sub-frames of the exposure by fitted homographies, or exact
sub-frame renders and a rolling shutter via ``synth/shutter.py``; a directional kernel for the
background), 8-bit or float output (compression is done by the writer).

Image values are float32 in [0, 1] inside, uint8 BGR at the output.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..core.camera import Camera
from ..core.errors import InputError
from ..core.geometry import transform_points
from .render import Renderer
from .shutter import timed_frame

# ----------------------------------------------------------------------------- background


class Panorama:
    """A seeded textured background at infinity (equirectangular, periodic in longitude).

    World directions (z up) map to longitude/latitude; rendered through the camera's cached
    rays on a coarse grid (every 8 px) and bilinearly interpolated (background is context,
    not a metrology target). Texture: 1/f noise plus random bright/dark bars and blobs.
    """

    def __init__(self, seed: int, width: int = 4096):
        rng = np.random.default_rng(seed)
        w, h = int(width), int(width) // 2
        fy = np.fft.fftfreq(h)[:, None]
        fx = np.fft.rfftfreq(w)[None, :]
        f = np.sqrt(fx * fx + fy * fy)
        f[0, 0] = 1.0
        spec = (rng.normal(size=f.shape) + 1j * rng.normal(size=f.shape)) / f ** 1.6
        spec[0, 0] = 0.0
        tex = np.fft.irfft2(spec, s=(h, w)).astype(np.float32)
        tex = (tex - tex.mean()) / (tex.std() + 1e-12)
        tex = 0.45 + 0.12 * tex
        for _ in range(160):  # structure: bars and blobs of random grey (edges for detectors)
            c = float(rng.uniform(0.1, 0.85))
            x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
            if rng.random() < 0.5:
                bw, bh = int(rng.integers(8, w // 20)), int(rng.integers(8, h // 8))
                for sx in (0, -w):  # draw twice so the wrap-around seam stays continuous
                    cv2.rectangle(tex, (x + sx, y), (x + sx + bw, y + bh), c, -1)
            else:
                r = int(rng.integers(6, h // 20))
                for sx in (0, -w, w):
                    cv2.circle(tex, (x + sx, y), r, c, -1, lineType=cv2.LINE_AA)
        self.texture = np.clip(cv2.GaussianBlur(tex, (0, 0), 1.0), 0.02, 0.98)
        self.width, self.height = w, h

    def _grid_maps(self, renderer: Renderer, R_world_cam, gv, gu, lc=None):
        """Panorama coordinates (mx, my) (len(gv), len(gu)) float64 of the pixels (gv x gu),
        longitude unwrapped around lc (default: the grid's centre point's)."""
        xy = renderer.xy[gv][:, gu].astype(float)
        r = np.concatenate([xy, np.ones(xy.shape[:2] + (1,))], axis=2)
        r = (r / np.linalg.norm(r, axis=2, keepdims=True)) @ R_world_cam.T
        lon = np.arctan2(r[..., 1], r[..., 0])
        lat = np.arcsin(np.clip(r[..., 2], -1, 1))
        if lc is None:
            lc = lon[len(gv) // 2, len(gu) // 2]
        lon = lc + np.angle(np.exp(1j * (lon - lc)))   # unwrap around the view direction
        mx = (np.mod(lc / (2 * np.pi), 1.0) + (lon - lc) / (2 * np.pi)) * self.width
        my = (0.5 - lat / np.pi) * self.height
        return mx, my

    def maps(self, renderer: Renderer, R_world_cam: np.ndarray, step: int = 8, scale: int = 1,
             rows: tuple[int, int] | None = None):
        """(map_x, map_y) float32 (H / scale, W / scale): panorama coordinates of the pixels of
        the image downscaled by ``scale`` (a grid every ``step`` px, bilinearly resized);
        rows (d0, d1): only those rows of the downscaled maps, the same values (rolling-shutter
        bands)."""
        W, H = renderer.width, renderer.height
        gu = np.arange(0, W + step, step).clip(0, W - 1)
        gv = np.arange(0, H + step, step).clip(0, H - 1)
        h, w = -(-H // scale), -(-W // scale)
        size = (len(gu) * step // scale, len(gv) * step // scale)
        if rows is None:
            mx, my = self._grid_maps(renderer, R_world_cam, gv, gu)
            mx = cv2.resize(mx.astype(np.float32), size, interpolation=cv2.INTER_LINEAR)[:h, :w]
            my = cv2.resize(my.astype(np.float32), size, interpolation=cv2.INTER_LINEAR)[:h, :w]
            return mx, my
        # cv2.resize's rows: source coordinate (i + 1/2) len(gv) / size[1] - 1/2, clamped
        i = np.arange(rows[0], rows[1])
        g = np.clip((i + 0.5) * len(gv) / size[1] - 0.5, 0, len(gv) - 1)
        k0 = np.floor(g).astype(int)
        k1 = np.minimum(k0 + 1, len(gv) - 1)
        a = (g - k0).astype(np.float32)[:, None]
        lo, hi = int(k0.min()), int(k1.max()) + 1
        # the longitude of the full grid's centre point, as the full frame unwraps around it
        c = np.append(renderer.xy[gv[len(gv) // 2], gu[len(gu) // 2]].astype(float), 1.0)
        c = R_world_cam @ c
        lc = float(np.arctan2(c[1], c[0]))
        out = []
        for m in self._grid_maps(renderer, R_world_cam, gv[lo:hi], gu, lc=lc):
            m = cv2.resize(m.astype(np.float32), (size[0], hi - lo), interpolation=cv2.INTER_LINEAR)[:, :w]
            out.append((1 - a) * m[k0 - lo] + a * m[k1 - lo])
        return out[0], out[1]

    def render(self, renderer: Renderer, R_world_cam: np.ndarray, motion_px=(0.0, 0.0),
               rows: tuple[int, int] | None = None) -> np.ndarray:
        """(H, W) float32 background seen by a camera with orientation R_world_cam (3, 3),
        smeared along ``motion_px`` (dx, dy) [px] (motion blur). Rendered at half resolution
        above 1280 px width (the texture is smooth) and upsampled. rows (r0, r1): only those
        image rows ((r1 - r0, W)), as the full frame has them (rolling-shutter bands; rendered
        with margins so that the blur and the upsampling see the rows around)."""
        W, H = renderer.width, renderer.height
        scale = 2 if W > 1280 else 1
        k = _line_kernel(motion_px[0] / scale, motion_px[1] / scale)
        if rows is None:
            mx, my = self.maps(renderer, R_world_cam, scale=scale)
        else:
            m = ((0 if k is None else k.shape[0] // 2) + 2) * scale
            d0 = max(0, rows[0] - m) // scale
            d1 = min(-(-H // scale), -(-(rows[1] + m) // scale))
            mx, my = self.maps(renderer, R_world_cam, scale=scale, rows=(d0, d1))
        img = cv2.remap(self.texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        if k is not None:
            img = cv2.filter2D(img, -1, k, borderType=cv2.BORDER_REFLECT)
        if scale > 1:
            img = cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale),
                             interpolation=cv2.INTER_LINEAR)[:, :W]
        if rows is None:
            return img[:H]
        return img[rows[0] - d0 * scale:rows[1] - d0 * scale]


# ----------------------------------------------------------------------------- frames


def gopro_camera(model: str = "pinhole-radtan", resolution=(3840, 2160)) -> Camera:
    """A plausible wide GoPro-like lens (about 115 deg diagonal at 16:9) in each Kalibr model.

    Defined at 3840 x 2160 and scaled to ``resolution`` (width, height) [px]; other aspect
    ratios keep the focal length per pixel of width and centre the principal point.
    """
    cx, cy = 1925.3, 1071.8
    if model == "pinhole-radtan":
        cam = Camera(model, (1800.0, 1798.0, cx, cy), (-0.25, 0.07, 2e-4, -3e-4), (3840, 2160))
    elif model == "pinhole-equi":
        cam = Camera(model, (1650.0, 1649.0, cx, cy), (0.03, -0.01, 0.002, -0.0005), (3840, 2160))
    elif model == "ds":
        cam = Camera(model, (-0.2, 0.6, 1440.0, 1439.0, cx, cy), (), (3840, 2160))
    elif model == "eucm":
        cam = Camera(model, (0.55, 1.0, 1800.0, 1798.0, cx, cy), (), (3840, 2160))
    elif model == "pinhole":
        cam = Camera(model, (1800.0, 1798.0, cx, cy), (), (3840, 2160))
    else:
        raise InputError(f"unknown camera model '{model}' (expected pinhole-radtan, pinhole-equi, "
                         "ds, eucm or pinhole)")
    w, h = (int(v) for v in resolution)
    if w <= 0 or h <= 0:
        raise InputError(f"resolution must be positive, got {w}x{h}")
    if abs(w * 2160 - h * 3840) <= 2160:  # 16:9 within one pixel of width (Camera.scaled's bound)
        return cam.scaled((w, h))
    s = w / 3840.0
    intr = list(cam.intrinsics)
    intr[-4:] = [intr[-4] * s, intr[-3] * s, (w - 1) / 2.0 + (cx - 1919.5) * s,
                 (h - 1) / 2.0 + (cy - 1079.5) * s]
    return Camera(model, tuple(intr), cam.distortion, (w, h))


@dataclass(frozen=True)
class SensorConfig:
    """Image degradations. exposure_s [s]: shutter time (motion blur); blur_sigma_px: lens PSF
    (Gaussian sigma [px]); read_noise / shot_noise: noise sigma = sqrt(read^2 + shot^2 * I)
    in grey levels for I in grey levels; max_subframes: cap of the motion-blur sub-frames
    (one per ~1.5 px of image motion during the exposure, a power of two) of blur_mode "warp".
    Rolling shutter: row r is exposed around t_start + r / (H - 1) * readout_s."""

    exposure_s: float = 1.0 / 240.0
    blur_sigma_px: float = 0.6
    read_noise: float = 1.5
    shot_noise: float = 0.25
    max_subframes: int = 16
    readout_s: float = 0.0          # rolling-shutter read-out, row 0 to row H-1 [s]; 0 = global shutter
    blur_mode: str = "warp"         # "warp": one render warped to sub-frames; "exact": re-rendered sub-frames
    exact_step_px: float = 1.0      # "exact" / rolling shutter: image motion between two time samples [px]
    max_renders: int = 64           # "exact" / rolling shutter: cap of exact renders per frame
    warp_group: int = 4             # "exact" / rolling shutter: time samples per exact render (1 = all exact)
    sharpen_amount: float = 0.0     # unsharp mask after the noise (GoPro sharpening): I + a (I - G*I)
    sharpen_sigma_px: float = 1.0   # Gaussian sigma of the unsharp mask [px]

    @property
    def timed(self) -> bool:
        """Rendered by :func:`mocap_gt.synth.shutter.timed_frame` (exact sub-frames, rows
        at their own times) rather than the warped single render."""
        return self.readout_s > 0 or self.blur_mode == "exact"


def _line_kernel(dx: float, dy: float) -> np.ndarray | None:
    """Normalised motion-blur kernel of a straight motion (dx, dy) [px], or None if < 0.75 px."""
    L = float(np.hypot(dx, dy))
    if L < 0.75:
        return None
    n = int(np.ceil(L)) | 1
    n += 2
    k = np.zeros((n * 8, n * 8), np.float32)
    c = n * 4
    cv2.line(k, (int(round((c - dx * 4) * 16)), int(round((c - dy * 4) * 16))),
             (int(round((c + dx * 4) * 16)), int(round((c + dy * 4) * 16))), 1.0, 8,
             lineType=cv2.LINE_AA, shift=4)
    k = cv2.resize(k, (n, n), interpolation=cv2.INTER_AREA)
    return k / k.sum()


class FrameSynth:
    """Synthesises frames of one camera: background + sub-frame renders + degradations.

    scene(t) -> (T_world_cam (4, 4), patches [(Patch, T_cam_patch)], meshes [(Mesh, T_cam_mesh)])
    describes the world at time t [s]. ``light_world``: direction the light travels (world).
    """

    def __init__(self, camera: Camera, seed: int, sensor: SensorConfig = SensorConfig(),
                 samples: int | None = None, light_world=(0.3, 0.2, -1.0)):
        self.camera = camera
        # sub-pixel rays per edge pixel: the per-pixel lattice shift makes each pixel's
        # coverage unbiased, so above 1920 px width (many pixels per edge) 13 suffice
        if samples is None:
            samples = 21 if camera.width <= 1920 else 13
        self.renderer = Renderer(camera, samples)
        self.panorama = Panorama(seed, width=int(min(8192, max(2048, 2 ** np.ceil(
            np.log2(2 * np.pi * camera.fu_fv_pu_pv[0] / 2.0))))))
        self.sensor = sensor
        self.rng = np.random.default_rng(seed + 1)
        lw = np.asarray(light_world, float)
        self.light_world = lw / np.linalg.norm(lw)
        w, h = camera.resolution
        self._noise = self.rng.standard_normal((2 * h, 2 * w), dtype=np.float32)

    def _outline_points(self, patches, meshes):
        """Points fixed on the scene items (item frames) for fitting the sub-frame image motion."""
        pts = []
        for patch, _ in patches:
            x0, x1, y0, y1 = patch.texture.extent
            pts.append(np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0],
                                 [(x0 + x1) / 2, (y0 + y1) / 2, 0]], float))
        for mesh, _ in meshes:
            step = max(1, len(mesh.vertices) // 64)
            pts.append(mesh.vertices[::step])
        return pts

    def _project_items(self, items, pts):
        uv, ok = [], []
        for (_, T), p in zip(items, pts):
            u, v = self.camera.project(transform_points(T, p))
            uv.append(u)
            ok.append(v)
        if not uv:
            return np.zeros((0, 2)), np.zeros(0, bool)
        return np.concatenate(uv), np.concatenate(ok)

    def frame(self, scene, t: float, exposure_s: float | None = None, as_float: bool = False):
        """Render time t: returns (grey uint8 (H, W), stats of the patches at exactly t).

        exposure_s: this frame's shutter time (default: the sensor's); as_float: return the
        grey levels as float32 [0, 255] before the 8-bit rounding (10-bit output). With a
        rolling shutter or blur_mode "exact" the frame is :func:`~mocap_gt.synth.shutter.
        timed_frame` (t = the frame's start: row 0's mid-exposure). Otherwise:

        The scene is rendered exactly (see :class:`Renderer`) at t, the middle of the
        exposure. Motion blur: the exposure is split into n sub-frames (a power of two) so that
        the scene moves at most ~1.5 px between two; each sub-frame is the exact render at t
        warped by a homography fitted to the motion of the scene's projected points (constant
        velocity within the exposure), summed by log2(n) doublings (cheap; blur is a
        degradation, the geometry that matters is the frame at t, exact when exposure_s = 0
        or the motion is < 1.5 px). The background gets a directional kernel.
        """
        sen = self.sensor
        if exposure_s is not None and exposure_s != sen.exposure_s:
            sen = replace(sen, exposure_s=float(exposure_s))
        if sen.timed:
            img, stats = timed_frame(self, sen, scene, t)
            return self._finish(img, sen, as_float), stats
        img, stats = self._warped_frame(sen, scene, t)
        return self._finish(img, sen, as_float), stats

    def _warped_frame(self, sen: SensorConfig, scene, t: float):
        """The frame before noise: (float32 (H, W) in [0, 1], stats) (see :meth:`frame`)."""
        cam = self.camera
        T_wc_mid, patches_mid, meshes_mid = scene(t)
        R_mid = T_wc_mid[:3, :3]
        motion_bg = (0.0, 0.0)
        if sen.exposure_s > 0:  # background blur: image motion of the centre ray
            T0 = scene(t - sen.exposure_s / 2)[0]
            T1 = scene(t + sen.exposure_s / 2)[0]
            ray = np.append(self.renderer.xy[cam.height // 2, cam.width // 2].astype(float), 1.0)
            uv0, _ = cam.project((T0[:3, :3].T @ R_mid @ ray)[None])
            uv1, _ = cam.project((T1[:3, :3].T @ R_mid @ ray)[None])
            motion_bg = tuple(uv1[0] - uv0[0])
        bg = self.panorama.render(self.renderer, R_mid, motion_bg)
        img = bg
        stats = {}
        items = list(patches_mid) + list(meshes_mid)
        pts = self._outline_points(patches_mid, meshes_mid)
        uv_mid, ok_mid = self._project_items(items, pts)
        blur = None  # (n sub-frames, mid -> exposure start, one sub-frame step) homographies
        motion = 0.0
        if sen.exposure_s > 0 and np.count_nonzero(ok_mid) >= 4:
            ends = []
            for tt in (t - sen.exposure_s / 2, t + sen.exposure_s / 2):
                _, pp, mm = scene(tt)
                ends.append(self._project_items(list(pp) + list(mm), pts))
            ok = ok_mid & ends[0][1] & ends[1][1]
            if np.count_nonzero(ok) >= 4:
                motion = float(np.linalg.norm(ends[1][0][ok] - ends[0][0][ok], axis=1).max())
            # sub-frames: a power of two, so that the sum is built by log2(n) doublings
            n_sub = 1
            while motion / n_sub > 1.5 and n_sub < sen.max_subframes:
                n_sub *= 2
            if n_sub > 1:
                # homographies fitted to the projected scene points: mid -> first sub-frame
                # (start + exposure / 2n) and one sub-frame step (first -> second)
                t_first = t - sen.exposure_s / 2 + sen.exposure_s / (2 * n_sub)
                uv = []
                for tt in (t_first, t_first + sen.exposure_s / n_sub):
                    _, pp, mm = scene(tt)
                    uv.append(self._project_items(list(pp) + list(mm), pts))
                sel = ok & uv[0][1] & uv[1][1]
                first = step = None
                if np.count_nonzero(sel) >= 4:
                    first, _ = cv2.findHomography(uv_mid[sel], uv[0][0][sel], 0)
                    step, _ = cv2.findHomography(uv[0][0][sel], uv[1][0][sel], 0)
                if first is not None and step is not None:
                    blur = (n_sub, first, step)
        region = self.renderer.footprint(patches_mid, meshes_mid)
        if region is not None:
            if blur:  # grow the region by the motion so the warped copies fit
                m = int(np.ceil(motion)) + 2
                region = (max(0, region[0] - m), max(0, region[1] - m),
                          min(cam.width, region[2] + m), min(cam.height, region[3] + m))
            res = self.renderer.render(None, patches_mid, meshes_mid,
                                       R_mid.T @ self.light_world, region)
            stats = res.stats
            P, A = res.image, res.alpha
            if blur:
                # sum over sub-frames j = 0..n-1 at times start + (j + 1/2) exposure / n: the
                # exact render at t moved to each sub-frame by homographies (constant velocity
                # within the exposure), accumulated by doubling: B <- B + warp(B, step^(2^k))
                n_sub, first, step = blur
                x0, y0 = region[0], region[1]
                S = np.array([[1.0, 0, x0], [0, 1.0, y0], [0, 0, 1.0]])
                Si = np.array([[1.0, 0, -x0], [0, 1.0, -y0], [0, 0, 1.0]])
                size = (P.shape[1], P.shape[0])
                PA = np.ascontiguousarray(np.stack([P, A], axis=2))
                acc = cv2.warpPerspective(PA, Si @ first @ S, size, flags=cv2.INTER_LINEAR)
                M, k = step, 1
                while k < n_sub:
                    acc = acc + cv2.warpPerspective(acc, Si @ M @ S, size, flags=cv2.INTER_LINEAR)
                    M, k = M @ M, 2 * k
                P, A = acc[..., 0] / n_sub, acc[..., 1] / n_sub
            x0, y0, x1, y1 = region
            img = bg.copy()
            img[y0:y1, x0:x1] = P + (1.0 - A) * bg[y0:y1, x0:x1]
            # lens blur where the sharp renders are (the background is smooth already)
            self.lens_blur(img, region, sen)
        return img, stats

    def lens_blur(self, img: np.ndarray, region, sen: SensorConfig) -> None:
        """Gaussian lens PSF in place, where the sharp renders are (region x0, y0, x1, y1)."""
        if sen.blur_sigma_px <= 0 or region is None:
            return
        x0, y0, x1, y1 = region
        m = int(np.ceil(3 * sen.blur_sigma_px)) + 1
        X0, Y0 = max(0, x0 - m), max(0, y0 - m)
        X1, Y1 = min(self.camera.width, x1 + m), min(self.camera.height, y1 + m)
        img[Y0:Y1, X0:X1] = cv2.GaussianBlur(img[Y0:Y1, X0:X1], (0, 0), sen.blur_sigma_px)

    def _finish(self, img: np.ndarray, sen: SensorConfig, as_float: bool) -> np.ndarray:
        """Noise, sharpening, output levels of a frame img (H, W) float32 [0, 1]."""
        # noise: sigma = sqrt(read^2 + shot^2 I) [grey levels] looked up per rounded level; the
        # unit normal field is a random window of a pre-drawn field twice the frame size
        # (drawing 8 M normals per 4K frame is slow); values stay in [0, 1] until the output
        levels = np.arange(256, dtype=np.float32)
        table = (np.sqrt(sen.read_noise ** 2 + sen.shot_noise ** 2 * levels) / 255.0).astype(np.float32)
        sigma = cv2.LUT(cv2.convertScaleAbs(img, alpha=255.0), table)     # img >= 0
        h, w = img.shape
        oy = int(self.rng.integers(0, self._noise.shape[0] - h + 1))
        ox = int(self.rng.integers(0, self._noise.shape[1] - w + 1))
        noise = cv2.multiply(self._noise[oy:oy + h, ox:ox + w], sigma)
        if sen.sharpen_amount <= 0 and not as_float:
            return cv2.addWeighted(img, 255.0, noise, 255.0, 0.0, dtype=cv2.CV_8U)
        out = cv2.addWeighted(img, 255.0, noise, 255.0, 0.0, dtype=cv2.CV_32F)
        if sen.sharpen_amount > 0:   # unsharp mask after the noise, as the camera's ISP does
            a = float(sen.sharpen_amount)
            out = cv2.addWeighted(out, 1.0 + a, cv2.GaussianBlur(out, (0, 0), sen.sharpen_sigma_px),
                                  -a, 0.0)
        if as_float:
            return np.clip(out, 0.0, 255.0)
        return cv2.convertScaleAbs(np.clip(out, 0.0, 255.0))
