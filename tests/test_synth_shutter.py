"""Motion blur integrated from the true motion, and the rolling shutter (synth.shutter)."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocap_gt.core.camera import Camera
from mocap_gt.core.geometry import make_T
from mocap_gt.synth.frames import FrameSynth, SensorConfig
from mocap_gt.synth.render import Patch
from mocap_gt.synth.textures import BitsTexture

PINHOLE = Camera("pinhole", (300.0, 300.0, 159.5, 119.5), (), (320, 240))
FLIP = Rotation.from_euler("x", 180, degrees=True).as_matrix()   # patch normal towards the camera
# a 1.2 m board, black left half, white right half: one vertical edge at its centre
BOARD = Patch(BitsTexture(np.array([[False, True]]), (0.6, 1.2), -0.6, 0.6), name="board", shaded=False)
CHECKER = Patch(BitsTexture(np.indices((6, 6)).sum(0) % 2 == 0, (0.1, 0.1), -0.3, 0.3),
                name="checker", shaded=False)
CLEAN = dict(read_noise=0.0, shot_noise=0.0, blur_sigma_px=0.0)


def _ramp_width(row: np.ndarray) -> float:
    """10 %-90 % width [px] of a rising edge profile (linear interpolation)."""
    lo, hi = np.percentile(row, 2), np.percentile(row, 98)
    a, b = lo + 0.1 * (hi - lo), lo + 0.9 * (hi - lo)
    x = np.arange(len(row), dtype=float)
    return float(np.interp(b, row, x) - np.interp(a, row, x))


@pytest.mark.parametrize("mode", ["exact", "warp"])
@pytest.mark.parametrize("kind", ["translation", "rotation"])
def test_blur_length_is_the_true_image_motion_during_the_exposure(mode, kind):
    """A box blur of length L has a 10-90 % ramp of 0.8 L; L = f V E / Z (translation) or
    f w E (a camera turning about its y axis, at the image centre); L = 12 px here."""
    E, Z, f = 1.0 / 120.0, 1.0, 300.0
    L = 12.0
    V = L * Z / (f * E)                 # board speed [m/s] (translation)
    w = L / (f * E)                     # camera turn rate [rad/s] (rotation, small angles)

    def scene(t):
        if kind == "translation":
            return np.eye(4), [(BOARD, make_T(FLIP, [V * t, 0.0, Z]))], []
        R = Rotation.from_rotvec([0.0, -w * t, 0.0]).as_matrix()  # image moves to +u
        T_wc = make_T(R, np.zeros(3))
        return T_wc, [(BOARD, np.linalg.inv(T_wc) @ make_T(FLIP, [0.0, 0.0, Z]))], []

    fs = FrameSynth(PINHOLE, 0, SensorConfig(exposure_s=E, blur_mode=mode, **CLEAN))
    img = fs.frame(scene, 0.0, as_float=True)[0]
    sharp = FrameSynth(PINHOLE, 0, SensorConfig(exposure_s=0.0, **CLEAN)).frame(scene, 0.0, as_float=True)[0]
    rows = slice(110, 130)
    prof = img[rows, 130:190].mean(0)
    assert _ramp_width(sharp[rows, 130:190].mean(0)) < 1.5
    assert abs(_ramp_width(prof) - 0.8 * L) < 0.4, _ramp_width(prof)
    # the blur is centred on the frame time: the 50 % crossing stays where the sharp edge is
    x = np.arange(60, dtype=float)
    half = lambda p: np.interp(0.5 * (p.min() + p.max()), p, x)   # noqa: E731
    assert abs(half(prof) - half(sharp[rows, 130:190].mean(0))) < 0.3


def _moving_checker(t):
    """A checkerboard 1 m away sliding right at 0.5 m/s and turning about the view axis."""
    R = Rotation.from_rotvec([0.0, 0.0, 2.0 * t]).as_matrix() @ FLIP
    return np.eye(4), [(CHECKER, make_T(R, [0.5 * t - 0.005, 0.0, 1.0]))], []


def test_each_row_is_the_global_shutter_image_at_that_rows_time():
    H, R = PINHOLE.height, 0.02
    sen = SensorConfig(exposure_s=0.0, readout_s=R, exact_step_px=0.1, warp_group=1, **CLEAN)
    rs = FrameSynth(PINHOLE, 0, sen).frame(_moving_checker, 0.0, as_float=True)[0]
    gs = FrameSynth(PINHOLE, 0, SensorConfig(exposure_s=0.0, **CLEAN))
    start = gs.frame(_moving_checker, 0.0, as_float=True)[0]
    worst_own, worst_start, mean_own = 0.0, 0.0, 0.0
    for r in (40, 80, 119, 160, 200):
        at_row = gs.frame(_moving_checker, r / (H - 1) * R, as_float=True)[0]
        worst_own = max(worst_own, float(np.abs(rs[r] - at_row[r]).max()))
        mean_own = max(mean_own, float(np.abs(rs[r] - at_row[r]).mean()))
        worst_start = max(worst_start, float(np.abs(rs[r] - start[r]).max()))
    # grey levels of 255 at edges of contrast 215: < 0.1 px (the 0.1 px time step and the
    # different super-sampling lattices of the two renders)
    assert worst_own < 20.0 and mean_own < 1.0
    assert worst_start > 100.0         # the rows really are at other times (up to ~6 px apart)


def test_rolling_shutter_with_blur_and_anchor_warps_stays_close():
    """Default settings (samples 1 px apart, 4 per exact render) against a dense reference,
    with a 1/120 s exposure on a 20 ms read-out."""
    base = dict(exposure_s=1.0 / 120.0, readout_s=0.02, **CLEAN)
    img = FrameSynth(PINHOLE, 0, SensorConfig(**base)).frame(_moving_checker, 0.0, as_float=True)[0]
    ref = FrameSynth(PINHOLE, 0, SensorConfig(**base, exact_step_px=0.1, warp_group=1,
                                              max_renders=512)).frame(_moving_checker, 0.0, as_float=True)[0]
    d = np.abs(img - ref)
    assert np.sqrt((d ** 2).mean()) < 1.2 and np.percentile(d, 99.9) < 12.0


def test_global_shutter_exact_equals_one_render_when_nothing_moves():
    def still(t):
        return np.eye(4), [(CHECKER, make_T(FLIP, [0.0, 0.0, 1.0]))], []

    a = FrameSynth(PINHOLE, 0, SensorConfig(exposure_s=1 / 60, blur_mode="exact", readout_s=0.02, **CLEAN))
    b = FrameSynth(PINHOLE, 0, SensorConfig(exposure_s=0.0, **CLEAN))
    assert np.abs(a.frame(still, 0.0, as_float=True)[0] - b.frame(still, 0.0, as_float=True)[0]).max() < 0.01


def test_background_bands_are_the_full_frames_rows():
    from mocap_gt.synth.frames import Panorama, gopro_camera
    from mocap_gt.synth.render import Renderer

    cam = gopro_camera("pinhole-radtan", (1920, 1080))     # > 1280 px: rendered at half size
    r, pano = Renderer(cam, 5), Panorama(0, 2048)
    R = Rotation.from_euler("zyx", [30, 10, -80], degrees=True).as_matrix()
    for motion in ((0.0, 0.0), (7.3, -2.1)):
        full = pano.render(r, R, motion)
        for r0, r1 in ((0, 13), (13, 50), (101, 160), (1043, 1080)):
            assert np.abs(pano.render(r, R, motion, rows=(r0, r1)) - full[r0:r1]).max() < 1e-4
