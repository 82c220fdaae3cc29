"""mocap_gt.io.png: the PNG bytes decode (OpenCV, and Pillow when installed) to exactly the input."""
import io

import cv2
import numpy as np
import pytest

from mocap_gt.io import png


def _decode(b: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_UNCHANGED)


@pytest.fixture
def frame():
    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur(rng.integers(0, 256, (97, 131, 3), dtype=np.uint8), (5, 5), 1.0)
    img[10:40, 20:70] = (0, 128, 255)   # flat block: the compressor's easy case
    return img


def test_bgr_round_trip(frame):
    assert np.array_equal(_decode(png.encode_png(frame)), frame)


def test_rgb_order(frame):
    rgb = frame[:, :, ::-1]
    assert np.array_equal(_decode(png.encode_png(rgb, bgr=False)), frame)


def test_grey_and_bool():
    rng = np.random.default_rng(4)
    g = rng.integers(0, 256, (50, 61), dtype=np.uint8)
    assert np.array_equal(_decode(png.encode_png(g)), g)
    m = rng.random((50, 61)) > 0.5
    assert np.array_equal(_decode(png.encode_png(m)), m.astype(np.uint8) * 255)


def test_pillow_reads_it(frame):
    Image = pytest.importorskip("PIL.Image", reason="Pillow not installed")
    im = Image.open(io.BytesIO(png.encode_png(frame)))
    im.verify()   # checks the chunk CRCs
    im = Image.open(io.BytesIO(png.encode_png(frame)))
    assert im.mode == "RGB" and np.array_equal(np.asarray(im)[:, :, ::-1], frame)


def test_zlib_fallback(frame, monkeypatch):
    import zlib

    monkeypatch.setattr(png, "_deflate", zlib)
    monkeypatch.setattr(png, "_LEVEL", 1)
    assert np.array_equal(_decode(png.encode_png(frame)), frame)


@pytest.mark.parametrize("bad", [np.zeros((4, 4), np.uint16), np.zeros((4, 4, 4), np.uint8),
                                 np.zeros((0, 4), np.uint8), np.zeros(5, np.uint8)])
def test_rejects_other_arrays(bad):
    with pytest.raises(ValueError):
        png.encode_png(bad)


def test_write_png(tmp_path, frame):
    p = tmp_path / "a.png"
    png.write_png(p, frame)
    assert np.array_equal(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), frame)
