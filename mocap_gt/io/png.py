"""Fast lossless PNG encoding of output frames and masks.

Written here because the PNG encoders at hand spend most of their time outside the compressor:
on 640x480 RGB output frames OpenCV's libpng path takes 7.7-9.6 ms at zlib level 1 with any row
filter and strategy (even Huffman-only), imagecodecs' libpng 8-10 ms and its libspng 17 ms,
while the deflate stream itself costs 1.8-2.4 ms with ISA-L (the ``isal`` package, Intel's
maintained deflate library) and the PNG container around it is three fixed chunks (PNG spec,
ISO/IEC 15948: signature, IHDR, IDAT, IEND, each with a CRC-32). Measured by
``benchmarks/bench_png.py``: 3-4x faster than ``cv2.imencode`` for files of about the same size. Without ``isal`` the standard library's zlib (level 1) is used.

Colour rows use the "Up" filter (type 2: each byte minus the byte above it, modulo 256), grey
rows (masks) none: measured with ISA-L on 640x480 frames, Up gives 165 kB instead of 228 kB on a
real LifeCam photo (cv2 level 1 + Up: 161 kB) and 283 instead of 220 kB on a synthetic frame;
masks are flat and compress best unfiltered.
"""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

try:  # ISA-L deflate, zlib-format output (level 0-3; 2 measured fastest and smallest here)
    from isal import isal_zlib as _deflate

    _LEVEL = 2
except ImportError:  # pragma: no cover - exercised only where isal has no wheel
    _deflate = zlib
    _LEVEL = 1

_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(data, zlib.crc32(kind)))


def encode_png(image: np.ndarray, *, bgr: bool = True) -> bytes:
    """PNG bytes of an 8-bit image.

    image: (H, W) uint8 grey, or (H, W, 3) uint8 colour in BGR (OpenCV's order, default) or RGB
    (``bgr=False``). bool images are written as 0/255 grey. Raises ValueError otherwise.
    """
    a = np.asarray(image)
    if a.dtype == bool:
        a = a.view(np.uint8) * np.uint8(255)
    if a.dtype != np.uint8 or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3) or 0 in a.shape:
        raise ValueError(f"encode_png needs (H, W) or (H, W, 3) uint8, got {a.shape} {a.dtype}")
    h, w = a.shape[:2]
    colour = a.ndim == 3
    rows = np.empty((h, 1 + w * (3 if colour else 1)), np.uint8)
    if colour:
        px = rows[:, 1:].reshape(h, w, 3)
        if bgr:
            px[..., 0], px[..., 1], px[..., 2] = a[..., 2], a[..., 1], a[..., 0]
        else:
            px[...] = a
        rows[1:, 1:] = np.subtract(rows[1:, 1:], rows[:-1, 1:])   # Up filter (from the unfiltered rows)
        rows[:, 0] = 2
        rows[0, 0] = 0   # the first row has no row above: filter None
    else:
        rows[:, 0] = 0
        rows[:, 1:] = a
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2 if colour else 0, 0, 0, 0)
    return b"".join((_SIGNATURE, _chunk(b"IHDR", ihdr),
                     _chunk(b"IDAT", _deflate.compress(rows.data, _LEVEL)), _chunk(b"IEND", b"")))


def write_png(path: str | Path, image: np.ndarray, *, bgr: bool = True) -> None:
    """Write ``encode_png(image)`` to ``path`` (not atomic: for files inside a temporary scene
    folder that is renamed into place when complete)."""
    Path(path).write_bytes(encode_png(image, bgr=bgr))
