"""Textures on planar targets for the renderer: uniform, tag bits (tag36h11 with its 1-bit
border), Kalibr aprilgrids (2-bit border) and checkerboards, looked up analytically at a ray's
hit point (x, y) [m] in the patch frame, with the colour class used to find edges.

Reflectances in [0, 1]: printed black ``BLACK``, paper white ``WHITE``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..tags.family import kalibr_tag_bits, tag36h11_bits

BLACK = 0.06   # reflectance of printed black
WHITE = 0.90   # reflectance of paper white

# ----------------------------------------------------------------------------- textures


class Texture:
    """A texture on a plane: ``lookup(x, y)`` with x, y [m] in the patch frame (any shape).

    Returns (value float32 reflectance in [0, 1], cls int8 colour class used to find edges).
    ``extent`` = (xmin, xmax, ymin, ymax) [m]: the patch exists only there.
    ``feature`` [m]: smallest feature size (a bit, a square) for the super-sampling decision.
    """

    extent: tuple[float, float, float, float]
    feature: float

    def lookup(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError


@dataclass(frozen=True)
class UniformTexture(Texture):
    """A plain rectangle of reflectance ``value``."""

    extent: tuple[float, float, float, float]
    value: float = 0.85

    @property
    def feature(self) -> float:
        return min(self.extent[1] - self.extent[0], self.extent[3] - self.extent[2])

    def lookup(self, x, y):
        return (np.full(np.shape(x), self.value, np.float32), np.zeros(np.shape(x), np.int8))


@dataclass(frozen=True, eq=False)
class BitsTexture(Texture):
    """A bitmap of rectangular cells: bits (rows, cols) bool, True = white, row 0 at the top
    (+y), column 0 at the left (-x); cells of cell = (width, height) [m]; the top-left corner of
    the bitmap at (left, top) [m] in the patch frame. Exact for any texture whose edges lie on
    the cell lattice (a cell is looked up by the floor of the hit point's cell coordinates)."""

    bits: np.ndarray
    cell: tuple[float, float]
    left: float
    top: float

    def __post_init__(self):
        object.__setattr__(self, "bits_u8", np.ascontiguousarray(self.bits, np.uint8))

    @property
    def extent(self):
        r, c = self.bits.shape
        return (self.left, self.left + c * self.cell[0], self.top - r * self.cell[1], self.top)

    @property
    def feature(self) -> float:
        return min(self.cell)

    def lookup(self, x, y):
        r, c = self.bits.shape
        col = np.clip(np.floor((x - self.left) / self.cell[0]).astype(np.int64), 0, c - 1)
        row = np.clip(np.floor((self.top - y) / self.cell[1]).astype(np.int64), 0, r - 1)
        white = self.bits[row, col]
        return np.where(white, WHITE, BLACK).astype(np.float32), white.astype(np.int8)


def tag_texture(tag_id: int, size: float) -> BitsTexture:
    """A rig tag: tag36h11 ``tag_id`` whose black border's outer edge is ``size`` [m], centred
    at the origin of its frame (x right, y up, as the official image is printed)."""
    s = float(size)
    return BitsTexture(tag36h11_bits(tag_id), (s / 8.0, s / 8.0), -s / 2.0, s / 2.0)


def lattice_texture(texture: Texture, cell_x: float, cell_y: float) -> BitsTexture | None:
    """The same texture as a bitmap on cells of cell_x x cell_y [m] (much faster lookups), or
    None if the texture's extent is not a whole number of cells. The caller guarantees that
    every colour edge of ``texture`` lies on the lattice (checked by the tests per texture)."""
    x0, x1, y0, y1 = texture.extent
    nc, nr = (x1 - x0) / cell_x, (y1 - y0) / cell_y
    if abs(nc - round(nc)) > 1e-6 or abs(nr - round(nr)) > 1e-6:
        return None
    nc, nr = int(round(nc)), int(round(nr))
    xs = x0 + (np.arange(nc) + 0.5) * cell_x
    ys = y1 - (np.arange(nr) + 0.5) * cell_y
    _, cls = texture.lookup(*np.meshgrid(xs, ys))
    bits = cls.astype(bool)
    bits.setflags(write=False)
    return BitsTexture(bits, (float(cell_x), float(cell_y)), float(x0), float(y1))


@dataclass(frozen=True, eq=False)
class AprilGridTexture(Texture):
    """A Kalibr aprilgrid in the target frame (origin = outer corner of tag 0, x right, y up).

    Exact Kalibr geometry (kalibr.md §2): tag i at column i % cols, row i // cols, its
    bottom-left corner at ((i % cols), (i // cols)) * (1 + spacing) * size; 2-bit black border
    (bit = size / 10); black squares of side spacing * size in every gap crossing (also on the
    outer ring); white margin of ``margin`` [m] outside the printed extent.
    """

    rows: int
    cols: int
    size: float
    spacing: float
    margin: float = 0.0

    def __post_init__(self):
        bits = np.stack([kalibr_tag_bits(i) for i in range(self.rows * self.cols)])
        object.__setattr__(self, "_bits", bits)

    @property
    def extent(self):
        g, s, m = self.spacing * self.size, self.size, self.margin
        pitch = (1.0 + self.spacing) * s
        return (-g - m, self.cols * pitch + m, -g - m, self.rows * pitch + m)

    @property
    def feature(self) -> float:
        return min(self.size / 10.0, self.spacing * self.size)

    def lookup(self, x, y):
        s = self.size
        pitch = (1.0 + self.spacing) * s
        kx = np.floor(x / pitch).astype(np.int64)
        ky = np.floor(y / pitch).astype(np.int64)
        fx = x - kx * pitch
        fy = y - ky * pitch
        in_x, in_y = fx < s, fy < s
        tag = in_x & in_y & (kx >= 0) & (kx < self.cols) & (ky >= 0) & (ky < self.rows)
        gap = ~in_x & ~in_y & (kx >= -1) & (kx < self.cols) & (ky >= -1) & (ky < self.rows)
        tid = np.clip(ky, 0, self.rows - 1) * self.cols + np.clip(kx, 0, self.cols - 1)
        col = np.clip(np.floor(fx / (s / 10.0)).astype(np.int64), 0, 9)
        row = np.clip(9 - np.floor(fy / (s / 10.0)).astype(np.int64), 0, 9)
        white = np.where(tag, self._bits[tid, row, col], ~gap)
        return np.where(white, WHITE, BLACK).astype(np.float32), white.astype(np.int8)


@dataclass(frozen=True, eq=False)
class CheckerboardTexture(Texture):
    """A checkerboard of ``rows`` x ``cols`` inner corners in the frame of
    ``mocap_gt.io.kalibr.CheckerboardTarget.object_points``: corner r * cols + c at
    (c * col_spacing, r * row_spacing, 0); the squares around the inner corners complete the
    board ((cols + 1) x (rows + 1) squares); a white margin of ``margin_squares`` squares."""

    rows: int
    cols: int
    row_spacing: float
    col_spacing: float
    margin_squares: int = 1

    @property
    def extent(self):
        m = 1 + self.margin_squares
        return (-m * self.col_spacing, (self.cols - 1 + m) * self.col_spacing,
                -m * self.row_spacing, (self.rows - 1 + m) * self.row_spacing)

    @property
    def feature(self) -> float:
        return min(self.row_spacing, self.col_spacing)

    def lookup(self, x, y):
        i = np.floor(x / self.col_spacing).astype(np.int64)
        j = np.floor(y / self.row_spacing).astype(np.int64)
        board = (i >= -1) & (i < self.cols) & (j >= -1) & (j < self.rows)
        white = ~(board & ((i + j) % 2 == 0))
        return np.where(white, WHITE, BLACK).astype(np.float32), white.astype(np.int8)
