"""tag36h11 bit patterns for rendering: cube tags (1-bit black border) and Kalibr grid tags (2-bit).

Bits come from OpenCV's copy of the family (``cv2.aruco.DICT_APRILTAG_36h11``). OpenCV draws
these codes rotated by 180 degrees with respect to the official AprilRobotics images
(``tag36_11_<id>.png``), so the pattern is rotated back here; a test checks the result against
the official bitmaps.

Arrays are (rows, cols) with row 0 at the TOP of the upright tag (the official image as printed)
and column 0 at its LEFT; ``True`` = white, ``False`` = black. In the tag frame (x right, y up,
origin at the centre) cell (row, col) of an n x n pattern of edge ``size`` covers
x in [-size/2 + col*size/n, ...), y in (size/2 - (row+1)*size/n, size/2 - row*size/n].
"""
from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from ..core.errors import InputError

TAG36H11_COUNT = 587


def _check_id(tag_id: int) -> int:
    if not isinstance(tag_id, (int, np.integer)) or not 0 <= int(tag_id) < TAG36H11_COUNT:
        raise InputError(f"tag36h11 id must be an integer in [0, {TAG36H11_COUNT - 1}], got {tag_id!r}")
    return int(tag_id)


@lru_cache(maxsize=None)
def _pattern(tag_id: int, border_bits: int) -> np.ndarray:
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    n = 6 + 2 * border_bits
    img = cv2.aruco.generateImageMarker(d, tag_id, n, borderBits=border_bits)
    bits = np.rot90(img, 2) > 127  # back to the official orientation
    bits.setflags(write=False)
    return bits


def tag36h11_bits(tag_id: int) -> np.ndarray:
    """(8, 8) bool, True = white: the tag inside the outer edge of its 1-bit black border.

    This is what the rig's ``size`` measures (the white quiet zone around it is not included);
    equal to the official 10 x 10 image without its outer white ring.
    """
    return _pattern(_check_id(tag_id), 1)


def kalibr_tag_bits(tag_id: int) -> np.ndarray:
    """(10, 10) bool, True = white: a Kalibr aprilgrid tag (2-bit black border, bit = tagSize/10).

    Same data bits and orientation as :func:`tag36h11_bits` (Kalibr's target generator draws
    the official orientation), with one more ring of black.
    """
    return _pattern(_check_id(tag_id), 2)
