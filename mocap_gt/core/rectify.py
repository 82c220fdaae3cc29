"""Output frames in a pinhole output camera straight from decoded video frames (YUV planes).

``camera.Rectifier`` builds the remap tables from any lens model; :class:`FrameRectifier`
applies them to PyAV frames, resampling the Y, U, V planes at output size (a full-resolution
BGR conversion of a 4K frame costs about as much as decoding it).
"""
from __future__ import annotations

import cv2
import numpy as np

from .camera import Rectifier

# 4:2:0 pixel formats read plane by plane (bits per sample; 10/12-bit: little-endian words)
YUV420_BITS = {"yuv420p": 8, "yuvj420p": 8, "yuv420p10le": 10, "yuv420p12le": 12}


class FrameRectifier:
    """Output frames in the output pinhole camera from decoded PyAV frames, tables built once.

    For yuv420p / yuvj420p / yuv420p10le / yuv420p12le frames (8 to 12 bit, limited or full
    range: GoPro writes full-range 8- and 10-bit) the three planes are remapped at output size,
    brought to 8-bit limited range there, then converted to BGR with OpenCV's BT.601 I420
    conversion (FFmpeg's default for untagged video);
    the output carries 4:2:0 chroma like any JPEG or H.264 frame. When the output samples the
    source more than ``halve_above`` times more coarsely (4K -> 640x480 is about 4x), the luma
    plane is first halved (2x2 mean, cheap and exact) so that bilinear sampling aliases less; the
    halved luma has the chroma planes' grid. Other pixel formats are converted to full-resolution
    BGR first and remapped (slower).
    """

    def __init__(self, src_camera, out_camera, *, halve_above: float = 2.5):
        self.rect = Rectifier(src_camera, out_camera)
        w, h = out_camera.resolution
        self.size = (w, h)
        mx, my = self.rect.map_x, self.rect.map_y
        ratio = src_camera.K[0, 0] / out_camera.K[0, 0]
        self.halve = bool(ratio > halve_above)
        # a 4:2:0 chroma (or halved luma) sample j sits at luma coordinate 2 j + 0.5
        hx, hy = (mx - 0.5) / 2.0, (my - 0.5) / 2.0
        # only the part of the source the output sees is halved (a 4:3 output of a 16:9 frame
        # sees about 70 % of it): the block (x0, y0)-(x1, y1) of the halved grid, 2 px margin
        W2, H2 = src_camera.resolution[0] // 2, src_camera.resolution[1] // 2
        self._crop = (0, 0, W2, H2)
        if self.halve:
            v = self.rect.valid_mask
            if v.any():
                self._crop = (max(0, int(np.floor(hx[v].min())) - 2), max(0, int(np.floor(hy[v].min())) - 2),
                              min(W2, int(np.ceil(hx[v].max())) + 3), min(H2, int(np.ceil(hy[v].max())) + 3))
        x0, y0 = self._crop[:2]
        # fixed-point tables (1/32 px) are about twice as fast in cv2.remap as float ones
        self._y = cv2.convertMaps(hx - x0 if self.halve else mx, hy - y0 if self.halve else my,
                                  cv2.CV_16SC2)
        # chroma tables: the luma tables averaged over 2x2 output pixels; invalid source pixels
        # (-1e6) stay far outside after averaging and get the border colour
        cx = cv2.resize(hx, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        cy = cv2.resize(hy, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        self._c = cv2.convertMaps(cx, cy, cv2.CV_16SC2)

    def __call__(self, frame, rgb: bool = False) -> np.ndarray:
        """frame: av.VideoFrame at the source resolution -> BGR (``rgb``: RGB) uint8 (h, w, 3)
        at output size."""
        bits = YUV420_BITS.get(frame.format.name)
        if bits is not None:
            return self._from_planes(frame, bits, rgb)
        return self.rect.rectify(frame.to_ndarray(format="rgb24" if rgb else "bgr24"))

    def _from_planes(self, frame, bits: int, rgb: bool) -> np.ndarray:
        """The Y, U, V planes (8 to 12 bit, limited or full range) resampled at output size,
        brought to 8-bit limited range there (cheap at 640x480), then OpenCV's I420 -> BGR."""
        full = frame.format.name.startswith("yuvj") or getattr(frame, "color_range", 0) == 2
        dtype = np.dtype(np.uint8) if bits == 8 else np.dtype("<u2")
        W, H = frame.width, frame.height
        cw, ch = (W + 1) // 2, (H + 1) // 2
        planes = []
        for i, (pw, ph) in enumerate(((W, H), (cw, ch), (cw, ch))):
            p = frame.planes[i]
            planes.append(np.frombuffer(p, dtype).reshape(-1, p.line_size // dtype.itemsize)[:ph, :pw])
        y = planes[0]
        if self.halve:
            # exact 2x bilinear downscale = mean of each 2x2 block, of the part in view
            x0, y0, x1, y1 = self._crop
            y = cv2.resize(y[2 * y0: 2 * y1, 2 * x0: 2 * x1], (x1 - x0, y1 - y0),
                           interpolation=cv2.INTER_LINEAR)
        w, h = self.size
        sh = bits - 8
        y = cv2.remap(y, *self._y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                      borderValue=(0 if full else 16) << sh)
        u, v = (cv2.remap(c, *self._c, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=128 << sh) for c in planes[1:])
        if sh or full:
            # to 8-bit limited range (OpenCV's I420 conversion: Y 16-235, C 16-240 about 128) in
            # one rounded, saturated pass per plane: y' = ay y + by, c' = ac c + bc
            if full:
                ay, by, ac = 219.0 / ((1 << bits) - 1), 16.0, 224.0 / 255.0 * 2.0 ** -sh
            else:
                ay, by, ac = 2.0 ** -sh, 0.0, 2.0 ** -sh
            bc = 128.0 - (128 << sh) * ac
            y = cv2.convertScaleAbs(y, alpha=ay, beta=by)
            u, v = (cv2.convertScaleAbs(c, alpha=ac, beta=bc) for c in (u, v))
        # I420: the Y rows, then U and V back to back (h/2 odd: a chroma plane ends mid-row)
        i420 = np.concatenate([y.reshape(-1), u.reshape(-1), v.reshape(-1)]).reshape(-1, w)
        return cv2.cvtColor(i420, cv2.COLOR_YUV2RGB_I420 if rgb else cv2.COLOR_YUV2BGR_I420)
