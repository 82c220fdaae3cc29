"""The README's accuracy figures of ``mocap-gt process`` on a mid-size synthetic recording.

``mocap-gt synth rig --resolution 1920x1080 --frames 150`` (seed 0, base 1-6 m, the GoPro-like
radtan lens, noise, motion blur, H.264), then ``mocap-gt process`` with its defaults; per distance
band (``synth.truth.BANDS``) the median translation / rotation errors of T_cam_object against the
truth must stay within 1.3x of the figures measured on main on 2026-12-18 (README "Measured
figures", docs/decisions/accuracy-test.md), so a 30 % regression of any median fails.
"""
from __future__ import annotations

import pytest

from mocap_gt.cli import main
from mocap_gt.io.bop import read_scene
from mocap_gt.synth.truth import BANDS, band_stats, frame_errors, read_gt

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

# measured on main (14430b7), docs/decisions/accuracy-test.md:
# band: (frames, labelled, median translation [mm], median rotation [deg])
MEASURED = {
    "1-2 m": (41, 41, 0.446, 0.0535),
    "2-4 m": (36, 36, 4.19, 0.516),
    "4-6 m": (56, 53, 36.9, 0.552),
}
REGRESSION = 1.3       # a median 30 % above the measured one fails
LABELLED_SLACK = 0.05  # labelled share may drop by at most 5 points


def test_band_medians_hold_the_readme_figures(tmp_path):
    rec, ds = tmp_path / "rec", tmp_path / "ds"
    assert main(["synth", "rig", "--out", str(rec), "--resolution", "1920x1080", "--frames", "150",
                 "--seed", "0"]) == 0
    assert main(["process", str(rec / "video.mp4"), "--camera", str(rec / "camchain.yaml"),
                 "--rig", str(rec / "rig.yaml"), "--out", str(ds), "--no-masks", "--no-progress"]) == 0
    scene = read_scene(ds / "train" / "000001")
    bands = {b.name: b for b in band_stats(frame_errors(scene.poses, read_gt(rec)), BANDS)}
    report = {k: (b.frames, b.labelled, b.t_median_mm, b.r_median_deg) for k, b in bands.items()}
    print(report)
    for name, (frames, labelled, t_mm, r_deg) in MEASURED.items():
        b = bands[name]
        assert b.frames == frames, f"{name}: the recording changed ({b.frames} frames, measured on {frames})"
        assert b.labelled_share >= labelled / frames - LABELLED_SLACK, f"{name}: labelled {b.labelled}/{b.frames}"
        assert b.t_median_mm <= REGRESSION * t_mm, f"{name}: median translation {b.t_median_mm:.3f} mm"
        assert b.r_median_deg <= REGRESSION * r_deg, f"{name}: median rotation {b.r_median_deg:.4f} deg"
