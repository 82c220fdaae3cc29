"""Flat-board calibration: screening of bad detections and the printed-sheet layout prior
(``mocap_gt.marker.rigcal_board``; docs/decisions/planar_gauge.md)."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.optimize import least_squares

from mocap_gt.core import geometry as geo
from mocap_gt.marker.rig import Rig, RigTag, board_tags
from mocap_gt.marker.rigcal import calibrate_rig
from mocap_gt.marker.rigcal_board import print_prior
from mocap_gt.tags.detect import TagDetection

from test_rigcal import BOARD_CAM, _board_views, _label_errors, in_plane_errors

NOMINAL = Rig(None, "tag36h11", board_tags(3, 4, 0.0955, 0.12), np.eye(4))
PRINTED = Rig(None, "tag36h11", board_tags(3, 4, 0.0955, (0.12 * 1.013, 0.12 * 0.993)), np.eye(4))


def _calibrate(frames, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("error")           # no fallback, no convergence warning
        return calibrate_rig(BOARD_CAM, NOMINAL, frames, **kw)


def _misfit(frames, rng, tag, share=0.3, deg=1.5, px=1.0):
    """A ``share`` of ``tag``'s detections misfitted as a whole (a cut or blurred tag): its
    four corners turned by ``deg`` about their centre and shifted by ``px`` [px]."""
    a = np.radians(deg)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    out, n = [], 0
    for f in frames:
        g = []
        for d in f:
            if d.tag_id == tag and rng.uniform() < share:
                m = d.corners_px.mean(0)
                c = (d.corners_px - m) @ R.T + m + [px, 0.0]
                d, n = TagDetection(d.tag_id, c, BOARD_CAM.normalize(c)[0], 0, 60.0), n + 1
            g.append(d)
        out.append(g)
    return out, n


def _aligned_errors(rig, true):
    """Per tag (translation [m], rotation [rad]) against the truth after the best rigid
    motion of the whole layout (the frame of a glued board is a convention)."""
    src = np.vstack([t.corners_cube() for t in rig.tags])
    dst = np.vstack([true.tag(t.id).corners_cube() for t in rig.tags])
    cs, cd = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
    R = (U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt).T
    G = geo.make_T(R, cd - R @ cs)
    return {t.id: geo.pose_error(G @ t.T_cube_tag, true.tag(t.id).T_cube_tag) for t in rig.tags}


def _off_scaled_layout(rig) -> float:
    """Largest distance [m] of a tag centre from the nominal layout scaled per axis, turned
    and shifted as a whole (fitted)."""
    cn = np.array([NOMINAL.tag(t.id).T_cube_tag[:2, 3] for t in rig.tags])
    cc = np.array([t.T_cube_tag[:2, 3] for t in rig.tags])

    def res(x):
        c, s = np.cos(x[0]), np.sin(x[0])
        p = cn * x[1:3]
        return (np.stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1]], 1) + x[3:5] - cc).ravel()

    r = res(least_squares(res, [0.0, 1.0, 1.0, 0.0, 0.0]).x).reshape(-1, 2)
    return float(np.hypot(r[:, 0], r[:, 1]).max())


def test_misfitted_detections_are_screened_out_as_a_whole():
    """30 % of one tag's detections misfitted as a whole (turned 1.5 deg, shifted 1 px) on
    sharp corners (0.03 px): the Huber loss alone lets them turn the tag by ~0.03-0.07 deg
    and shift it 40-70 um; screened out per detection, the tag is within 10 um / 0.01 deg."""
    for seed in (0, 1):
        rng = np.random.default_rng(seed)
        frames, _ = _board_views(PRINTED, 80, rng, sigma_px=0.03)
        frames, n_bad = _misfit(frames, rng, 3)
        on = _calibrate(frames, layout_prior=None)
        off = _calibrate(frames, layout_prior=None, screen=False)
        dt_on, dr_on = geo.pose_error(on.rig.tag(3).T_cube_tag, PRINTED.tag(3).T_cube_tag)
        dt_off, dr_off = geo.pose_error(off.rig.tag(3).T_cube_tag, PRINTED.tag(3).T_cube_tag)
        assert dt_on < 10e-6 and np.degrees(dr_on) < 0.01, (dt_on, np.degrees(dr_on))
        assert dt_off > 25e-6 and np.degrees(dr_off) > 0.02, (dt_off, np.degrees(dr_off))
        assert 0.8 * n_bad <= on.n_screened <= n_bad + 5 and off.n_screened == 0, (on.n_screened, n_bad)


def test_printed_sheet_prior_keeps_the_tags_on_the_scaled_print():
    """A mis-printed board (+1.3 % / -0.7 %), 0.3 px corners: every tag alone wanders 30-60 um
    off the scaled layout (noise); with the prior they stay on it (< 2 um), the print scale is
    still found within 0.05 %, no tag is released, and labels of new views are within 1.3 x of
    an exact board's (on pure noise the prior does not change them much: 0.93-1.11 x either
    way; it pays off against the corners' systematic errors, benchmarks/board_calibration.py)."""
    for seed in (0, 1):
        frames, _ = _board_views(PRINTED, 80, np.random.default_rng(seed))
        res, alone = _calibrate(frames), _calibrate(frames, layout_prior=None)
        assert res.off_print == () and res.layout_prior is not None and alone.layout_prior is None
        assert _off_scaled_layout(res.rig) < 2e-6 < 20e-6 < _off_scaled_layout(alone.rig)
        assert np.abs(np.array(res.board_scale) - [1.013, 0.993]).max() < 0.0005
        f_new, T_new = _board_views(PRINTED, 150, np.random.default_rng(seed + 10))
        f_ex, T_ex = _board_views(NOMINAL, 150, np.random.default_rng(seed + 10))
        dt, dr = _label_errors(res.rig, f_new, T_new)
        dt_ex, dr_ex = _label_errors(NOMINAL, f_ex, T_ex)
        assert dt < 1.3 * dt_ex and dr < 1.3 * dr_ex, (dt, dt_ex, dr, dr_ex)


def test_a_tag_glued_off_the_print_is_released():
    """The print with tag 5 re-glued 0.5 mm / 0.2 deg off: tag 5 alone is released and found
    as well as without the prior; the other tags stay on the print."""
    T5 = PRINTED.tag(5).T_cube_tag @ geo.T_from_rvec([0.0, 0.0, np.radians(0.2)], [0.0004, -0.0003, 0.0])
    true = PRINTED.replace_tags([RigTag(t.id, t.size, T5 if t.id == 5 else t.T_cube_tag)
                                 for t in PRINTED.tags])
    frames, _ = _board_views(true, 80, np.random.default_rng(0))
    res, alone = _calibrate(frames), _calibrate(frames, layout_prior=None)
    assert res.off_print == (5,)
    e, e_alone = _aligned_errors(res.rig, true)[5], _aligned_errors(alone.rig, true)[5]
    assert e[0] < max(1.3 * e_alone[0], 30e-6) and e[1] < max(1.3 * e_alone[1], np.radians(0.02)), (e, e_alone)
    held = res.rig.replace_tags([t for t in res.rig.tags if t.id != 5])
    assert _off_scaled_layout(held) < 2e-6


def test_hand_glued_board_is_not_held_to_a_print():
    """Tags glued 0.5-1 mm / 0.25-0.5 deg off (no print): every tag is released, and the
    calibration is the one without the prior."""
    for seed in (0, 1):
        true = in_plane_errors(NOMINAL, np.random.default_rng(seed), mm=1.0, deg=0.5)
        frames, _ = _board_views(true, 80, np.random.default_rng(seed))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = calibrate_rig(BOARD_CAM, NOMINAL, frames)
            alone = calibrate_rig(BOARD_CAM, NOMINAL, frames, layout_prior=None)
        assert res.off_print == tuple(range(12))
        for t in res.rig.tags:
            np.testing.assert_allclose(t.T_cube_tag, alone.rig.tag(t.id).T_cube_tag, atol=1e-12)


def test_print_prior_residuals_vanish_on_a_turned_shifted_scaled_print():
    """The prior's residuals are zero for tags exactly on the nominal layout scaled per axis
    and shifted as a whole (through the held reference tag, so not turned), and its fit
    recovers that shift and scale; a tag 0.1 mm off shows as 0.1 mm / sigma x sigma_px."""
    tags = {t.id: t for t in NOMINAL.tags}
    ref = 5
    free = [i for i in sorted(tags) if i != ref]
    p = print_prior(tags, set(tags), {t: k for k, t in enumerate(free)}, ref)
    g = np.array([0.0, 0.0, 0.0, 0.013, -0.007])
    # the corrections (tag frame = plane frame here) that put each tag on that layout; the
    # reference is held, so the layout is the one through it
    c = p.c
    ct, st = np.cos(g[0]), np.sin(g[0])
    s = c * (1 + g[3:5])
    ideal = np.stack([ct * s[:, 0] - st * s[:, 1], st * s[:, 0] + ct * s[:, 1]], 1)
    g[1:3] = -ideal[sorted(tags).index(ref)]          # through the (held) reference
    ideal = ideal + g[1:3]
    six = np.zeros((len(free), 6))
    for j, i in enumerate(sorted(tags)):
        if i != ref:
            six[p.tcol[j], 3:5] = ideal[j] - c[j]
    w = p.weighted(0.1, 0.002, 0.001)
    assert np.abs(w.residuals(six, g)).max() < 1e-9
    assert np.abs(p.fit(six) - g).max() < 1e-9
    six[0, 3] += 1e-4                                    # one tag 0.1 mm off: 0.1 mm / 2 um x 0.1 px
    assert abs(np.abs(w.residuals(six, g)).max() - 5.0) < 1e-6


@pytest.mark.e2e
def test_rig_calibrate_cli_passes_the_layout_prior_and_screening(tmp_path, monkeypatch, capsys):
    from mocap_gt.cli import main
    from mocap_gt.marker import rigcal

    from test_rigcal import cli_cube_recording

    _, _, args = cli_cube_recording(tmp_path)
    seen, real = [], rigcal.calibrate_rig

    def spy(*a, **kw):
        seen.append((kw["layout_prior"], kw["screen"]))
        return real(*a, **kw)

    monkeypatch.setattr(rigcal, "calibrate_rig", spy)
    assert main(args) == 0 and "left out as bad" in capsys.readouterr().out
    assert main(args + ["--no-layout-prior", "--no-screen"]) == 0
    assert main(args + ["--layout-prior", "0.01,0.005,0.2,0.1"]) == 0
    assert seen == [(rigcal.LAYOUT_PRIOR, True), (None, False), ((0.01, 0.005, 0.2, 0.1), True)]
    assert main(args + ["--layout-prior", "1,2"]) == 2 and "--layout-prior" in capsys.readouterr().err
