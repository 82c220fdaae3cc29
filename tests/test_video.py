"""video.py: VideoWriter refuses output paths it cannot write with one VideoError naming the file."""
from __future__ import annotations

import numpy as np
import pytest

from mocap_gt.core.errors import VideoError
from mocap_gt.io.video import VideoReader, VideoWriter


def test_writer_round_trip(tmp_path):
    with VideoWriter(tmp_path / "v.mp4", 10.0, (64, 48)) as w:
        for i in range(3):
            w.write(np.full((48, 64, 3), 40 * i, np.uint8))
    assert VideoReader(tmp_path / "v.mp4").info.n_frames == 3


@pytest.mark.parametrize("name, msg", [("", "is a folder"), ("v.txt", "cannot create video")])
def test_writer_bad_path(tmp_path, name, msg):
    with pytest.raises(VideoError, match=msg) as e:
        VideoWriter(tmp_path / name if name else tmp_path, 10.0, (64, 48))
    assert e.value.file == str(tmp_path / name if name else tmp_path)


def _mkv(path, n=60):
    with VideoWriter(path, 30.0, (64, 48)) as w:
        for i in range(n):
            w.write(np.full((48, 64, 3), (4 * i) % 255, np.uint8))
    return path


def test_complete_mkv_is_not_damaged(tmp_path):
    r = VideoReader(_mkv(tmp_path / "v.mkv"))
    assert len(list(r.frames())) == 60
    assert r.damage is None


def test_truncated_mkv_is_reported_by_its_header_duration(tmp_path):
    """MKV states no frame count, only a duration: a cut-off file is found through it."""
    p = _mkv(tmp_path / "v.mkv")
    data = p.read_bytes()
    cut = tmp_path / "cut.mkv"
    cut.write_bytes(data[: len(data) // 2])
    r = VideoReader(cut)
    n = len(list(r.frames()))
    if r.info.n_frames or not r.duration_s():
        pytest.skip("this FFmpeg build reports a frame count or no duration for MKV")
    assert 0 < n < 60
    assert r.damage and "truncated" in r.damage


# ----------------------------------------------------------------------------- bit depth, range

import av  # noqa: E402
from pathlib import Path  # noqa: E402

from mocap_gt.io.video import luma  # noqa: E402

KARMA = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "gopro_gpmf-parser" / "karma.mp4"


def _picture(w=96, h=64, seed=0):
    """8-bit full-range planes (Y (h, w), U, V (h/2, w/2)) of a textured picture with 0 and 255."""
    rng = np.random.default_rng(seed)
    y = np.clip(np.linspace(0, 255, w)[None, :] + rng.normal(0, 25, (h, w)), 0, 255)
    y[:4, :4], y[-4:, -4:] = 0, 255
    u = rng.integers(40, 216, (h // 2, w // 2))
    v = np.clip(255 - u + rng.integers(-20, 20, u.shape), 0, 255)
    return [np.rint(a).astype(np.uint8) for a in (y, u, v)]


def encode_planes(path, planes, pix_fmt: str, color_range: int, n: int = 3):
    """n frames of the given planes, losslessly (libx264 qp 0 for 8 bit, libx265 lossless for
    10 bit), tagged with color_range (1 limited, 2 full)."""
    y, u, v = planes
    h, w = y.shape
    stacked = np.concatenate([y, u.reshape(-1, w), v.reshape(-1, w)])
    codec = "libx264" if stacked.dtype == np.uint8 else "libx265"
    with av.open(str(path), "w") as oc:
        s = oc.add_stream(codec, rate=10)
        s.width, s.height, s.pix_fmt = w, h, pix_fmt
        s.codec_context.color_range = color_range
        s.options = ({"qp": "0", "preset": "ultrafast"} if codec == "libx264"
                     else {"x265-params": "lossless=1:log-level=error", "preset": "ultrafast"})
        for _ in range(n):
            fr = av.VideoFrame.from_ndarray(stacked, format=pix_fmt)
            fr.color_range = color_range
            for p in s.encode(fr):
                oc.mux(p)
        for p in s.encode():
            oc.mux(p)
    return path


def _first(path):
    with av.open(str(path)) as c:
        fr = next(iter(c.decode(video=0)))
        return fr, luma(fr).copy(), fr.to_ndarray(format="gray")


def _to_limited(planes):
    y, u, v = (a.astype(float) for a in planes)
    return [np.rint(16 + y * 219 / 255).astype(np.uint8),
            *(np.rint(128 + (c - 128) * 224 / 255).astype(np.uint8) for c in (u, v))]


@pytest.mark.parametrize("full", [True, False])
def test_10bit_luma_equals_the_8bit_luma(tmp_path, full):
    """The same pictures as 8-bit and as 10-bit HEVC (yuv420p10le), full or limited range: luma
    within one grey level per pixel, and 10-bit is read through the scaling path (uint8 out)."""
    p8 = _picture() if full else _to_limited(_picture())
    scale = (lambda a: np.rint(a.astype(float) * 1023 / 255)) if full else (lambda a: a.astype(float) * 4)
    p10 = [scale(p8[0]).astype(np.uint16), *(p8[k].astype(np.uint16) * 4 for k in (1, 2))]
    rng = 2 if full else 1
    f8, y8, _ = _first(encode_planes(tmp_path / "a8.mkv", p8, "yuvj420p" if full else "yuv420p", rng))
    f10, y10, _ = _first(encode_planes(tmp_path / "a10.mkv", p10, "yuv420p10le", rng))
    assert f10.format.name == "yuv420p10le" and y10.dtype == np.uint8
    assert np.array_equal(y8, p8[0])                       # 8 bit: the stored code values
    assert np.abs(y10.astype(int) - y8).max() <= 1
    assert VideoReader(tmp_path / "a10.mkv").info.color_range == ("full" if full else "limited")


def test_full_range_codes_tagged_limited_keep_their_levels(tmp_path):
    """The issue's case: full-range codes in a 10-bit file tagged limited (a re-encode that kept
    the levels but not the tag). luma keeps the levels; FFmpeg's grey conversion stretches them."""
    p8 = _picture()
    p8[0] = (100 + p8[0] // 2).astype(np.uint8)   # bright, unclipped: a stretch shows in the mean
    p10 = [a.astype(np.uint16) * 4 for a in p8]
    _, y8, _ = _first(encode_planes(tmp_path / "a8.mkv", p8, "yuvj420p", 2))
    _, y10, grey = _first(encode_planes(tmp_path / "a10.mkv", p10, "yuv420p10le", 1))
    assert np.abs(y10.astype(int) - y8).max() <= 1
    assert abs(grey.astype(float).mean() - y8.mean()) > 2.0   # what the old path returned


def test_limited_and_full_range_8bit_luma_are_the_stored_codes(tmp_path):
    full = _picture()
    lim = _to_limited(full)
    _, yf, _ = _first(encode_planes(tmp_path / "f.mp4", full, "yuvj420p", 2))
    _, yl, _ = _first(encode_planes(tmp_path / "l.mp4", lim, "yuv420p", 1))
    assert np.array_equal(yf, full[0]) and yf.min() == 0 and yf.max() == 255
    assert np.array_equal(yl, lim[0]) and yl.min() == 16 and yl.max() == 235
    assert VideoReader(tmp_path / "f.mp4").info.color_range == "full"


def test_10bit_hevc_reencode_of_a_real_gopro_clip(tmp_path):
    """karma.mp4 (HERO5, 8-bit full range) re-encoded to 10-bit HEVC through FFmpeg's own
    conversion (swscale, full range kept): luma within one grey level of the 8-bit file's."""
    if not KARMA.exists():
        pytest.skip(f"../shared/realdata not found: {KARMA}")
    out = tmp_path / "k10.mkv"
    y8 = []
    with av.open(str(KARMA)) as ic, av.open(str(out), "w") as oc:
        s = oc.add_stream("libx265", rate=30)
        s.width, s.height, s.pix_fmt = 854, 480, "yuv420p10le"
        s.codec_context.color_range = 2
        s.options = {"x265-params": "lossless=1:log-level=error", "preset": "ultrafast"}
        for i, fr in enumerate(ic.decode(video=0)):
            if i == 3:
                break
            y8.append(luma(fr).copy())
            f10 = fr.reformat(format="yuv420p10le", dst_color_range=2)
            f10.pts = None
            for p in s.encode(f10):
                oc.mux(p)
        for p in s.encode():
            oc.mux(p)
    with VideoReader(out) as r:
        y10 = [f.image.copy() for f in r.frames()]
    assert len(y10) == 3
    for a, b in zip(y8, y10):
        d = np.abs(a.astype(int) - b)
        assert d.max() <= 1, f"max {d.max()} grey levels"
