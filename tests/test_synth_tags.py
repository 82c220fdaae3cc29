"""tag36h11 bit patterns: official orientation (vs the AprilRobotics images), Kalibr 2-bit border."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from mocap_gt.core.errors import InputError
from mocap_gt.tags.family import kalibr_tag_bits, tag36h11_bits

IMGS = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "AprilRobotics_apriltag-imgs" / "tag36h11"


@pytest.mark.parametrize("tag_id", [0, 1, 5, 17, 42, 100, 586])
def test_cube_tag_bits_match_official_images(tag_id):
    path = IMGS / f"tag36_11_{tag_id:05d}.png"
    if not path.exists():
        pytest.skip(f"../shared/realdata not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (10, 10)
    official = img > 127
    assert official[0].all() and official[-1].all() and official[:, 0].all() and official[:, -1].all()
    assert np.array_equal(tag36h11_bits(tag_id), official[1:9, 1:9])
    # OpenCV's own drawing is the official image rotated by 180 degrees (the trap this undoes)
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    raw = cv2.aruco.generateImageMarker(d, tag_id, 8, borderBits=1) > 127
    assert not np.array_equal(raw, official[1:9, 1:9]) or np.array_equal(raw, np.rot90(raw, 2))


def test_cube_tag_has_black_border_and_unique_codes():
    codes = set()
    for i in range(587):
        b = tag36h11_bits(i)
        assert b.shape == (8, 8)
        assert not b[0].any() and not b[-1].any() and not b[:, 0].any() and not b[:, -1].any()
        codes.add(b.tobytes())
    assert len(codes) == 587


def test_kalibr_tag_is_cube_tag_with_two_bit_border():
    for i in (0, 7, 35):
        k = kalibr_tag_bits(i)
        assert k.shape == (10, 10)
        assert not k[:2].any() and not k[-2:].any() and not k[:, :2].any() and not k[:, -2:].any()
        assert np.array_equal(k[1:9, 1:9], tag36h11_bits(i))


@pytest.mark.parametrize("bad", [-1, 587, 3.5, "1"])
def test_bad_tag_id(bad):
    with pytest.raises(InputError):
        tag36h11_bits(bad)
