"""The envelope machinery: exposure schedules, codecs and YUV ranges, speed reports (synth.envelope)."""
import av
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocap_gt.core.errors import InputError
from mocap_gt.core.geometry import make_T
from mocap_gt.synth.envelope import (CodecConfig, ExposureSchedule, GreyVideoWriter, luma_codes,
                                     read_luma, speed_report)

LEVELS = np.array([0, 16, 40, 100, 128, 200, 235, 255], float)


def _bars(w=256, h=64):
    """Grey bars of LEVELS (wide enough that 4:2:0 and the codec keep their centres exact)."""
    img = np.zeros((h, w), np.float32)
    for k, g in enumerate(LEVELS):
        img[:, k * w // len(LEVELS):(k + 1) * w // len(LEVELS)] = g
    return img


def _raw_y(path):
    with av.open(str(path)) as c:
        fr = next(c.decode(video=0))
        p = fr.planes[0]
        dt = np.uint16 if "10" in fr.format.name else np.uint8
        y = np.frombuffer(p, dt).reshape(fr.height, p.line_size // np.dtype(dt).itemsize)[:, :fr.width]
        return y.astype(float), int(fr.color_range), fr.format.name


def _centres(y, w=256):
    n = len(LEVELS)
    return np.array([y[:, k * w // n + 8:(k + 1) * w // n - 8].mean() for k in range(n)])


@pytest.mark.parametrize("codec", ["h264", "hevc"])
def test_full_and_limited_range_levels(tmp_path, codec):
    for full in (True, False):
        path = tmp_path / f"{codec}_{full}.mp4"
        with GreyVideoWriter(path, 30, (256, 64), CodecConfig(codec, 8, full, crf=0)) as w:
            for _ in range(2):
                w.write(_bars())
        y, rng, _ = _raw_y(path)
        got = _centres(y)
        want = LEVELS if full else 16 + 219 * LEVELS / 255
        assert rng == (2 if full else 1)                           # AVCOL_RANGE_JPEG / MPEG
        assert np.abs(got - want).max() <= 1.0, (full, got.round(1), want.round(1))
    # the two ranges really differ: black is 0 in full range, 16 in limited
    assert abs(_centres(_raw_y(tmp_path / f"{codec}_True.mp4")[0])[0]
               - _centres(_raw_y(tmp_path / f"{codec}_False.mp4")[0])[0]) > 15


def test_ten_bit_hevc_decodes_to_the_eight_bit_luma(tmp_path):
    rng = np.random.default_rng(0)
    img = np.clip(cv_blur(rng.uniform(0, 255, (120, 160)).astype(np.float32)) * 3 - 250, 0, 255)
    img = np.clip(_bars(160, 120) * 0.5 + img * 0.5, 0, 255).astype(np.float32)
    out = {}
    for depth in (8, 10):
        for full in (True, False):
            path = tmp_path / f"d{depth}_{full}.mp4"
            with GreyVideoWriter(path, 30, (160, 120), CodecConfig("hevc", depth, full, crf=4)) as w:
                for _ in range(3):
                    w.write(img)
            frames, info = read_luma(path)
            assert info["bit_depth"] == depth and info["full_range"] == full and len(frames) == 3
            out[depth, full] = frames[1]
    _, _, fmt = _raw_y(tmp_path / "d10_True.mp4")
    assert fmt == "yuv420p10le"
    for full in (True, False):
        # levels agree (no stretch); per pixel within 1 level but for the 8-bit file's own
        # rounding (+-0.5) and coding error
        d = out[10, full] - out[8, full]
        assert abs(d.mean()) < 0.1 and np.median(np.abs(d)) <= 0.5, (full, d.mean())
        # (a limited-range 8-bit code is 255 / 219 = 1.16 grey levels wide)
        assert np.mean(np.abs(d) <= 1.0) >= (0.98 if full else 0.95) and np.abs(d).max() <= 2.5
        assert abs(_centres(out[10, full], 160) - _centres(out[8, full], 160)).max() < 0.25
        assert np.percentile(np.abs(out[10, full] - img), 99) <= 1.0


def cv_blur(a):
    import cv2

    return cv2.GaussianBlur(a, (0, 0), 3.0)


def test_luma_codes():
    g = np.array([0.0, 51.0, 255.0])
    assert luma_codes(g, 8, True).tolist() == [0, 51, 255]
    assert luma_codes(g, 8, False).tolist() == [16, 60, 235]
    assert luma_codes(g, 10, True).tolist() == [0, 205, 1023]
    assert luma_codes(g, 10, False).tolist() == [64, 239, 940]


def test_codec_config_refuses_what_cannot_be_written():
    with pytest.raises(InputError, match="10-bit"):
        CodecConfig("h264", 10)
    with pytest.raises(InputError, match="codec"):
        CodecConfig("vp9")


def test_exposure_schedules():
    assert ExposureSchedule.parse("1/120").seconds == pytest.approx(1 / 120)
    assert ExposureSchedule.parse("0.001").seconds == 0.001
    out = ExposureSchedule.parse("auto-outdoor").per_frame(300, 30.0, 0)
    assert out.min() >= 0.6e-3 - 1e-12 and out.max() <= 1.0e-3 + 1e-12 and np.ptp(out) > 0.2e-3
    ind = ExposureSchedule.parse("auto-indoor").per_frame(300, 30.0, 0)
    assert ind.min() >= 1 / 60 - 1e-12 and ind.max() <= 1 / 30 + 1e-12 and np.ptp(ind) > 5e-3
    assert np.array_equal(ind, ExposureSchedule.parse("auto-indoor").per_frame(300, 30.0, 0))
    with pytest.raises(InputError, match="frame period"):
        ExposureSchedule.parse("1/20").per_frame(10, 30.0, 0)
    with pytest.raises(InputError, match="exposure must be"):
        ExposureSchedule.parse("fast")


def test_speed_report_of_a_known_motion():
    fps = 30.0
    poses = [make_T(Rotation.from_rotvec([0, 0, np.radians(90.0) * i / fps]).as_matrix(),
                    [1.0 * i / fps, 0, 0]) for i in range(31)]
    r = speed_report(np.array(poses), fps)
    assert r["m_per_s"]["median"] == pytest.approx(1.0, abs=1e-3)
    assert r["deg_per_s"]["p95"] == pytest.approx(90.0, abs=1e-2)
    assert r["max_step_mm"] == pytest.approx(1000 / 30, abs=0.01)


@pytest.mark.parametrize("full", [True, False])
def test_the_products_reader_gets_the_same_luma_from_8_and_10_bit(tmp_path, full):
    """synth writes, io.video reads: 10-bit HEVC gives the 8-bit file's codes within 1 level."""
    from mocap_gt.io.video import VideoReader

    img = np.clip(_bars(160, 120) * 0.6 + cv_blur(np.random.default_rng(1).uniform(0, 255, (120, 160))
                                                     .astype(np.float32)) * 0.4, 0, 255)
    got = {}
    for depth in (8, 10):
        path = tmp_path / f"d{depth}.mp4"
        with GreyVideoWriter(path, 30, (160, 120), CodecConfig("hevc", depth, full, crf=4)) as w:
            for _ in range(3):
                w.write(img.astype(np.float32))
        r = VideoReader(path)
        frames = [f.image.astype(float) for f in r.frames(gray=True)]
        r.close()
        assert len(frames) == 3
        got[depth] = frames[1]
    d = got[10] - got[8]
    assert abs(d.mean()) < 0.25 and np.mean(np.abs(d) <= 1.0) >= 0.95
