"""process --detector/--tracker/--smoother NAME=VALUE: typed parsing, reserved names, ranges."""
from __future__ import annotations

import argparse

import pytest

from mocap_gt.cli import main
from mocap_gt.cli.config_args import config_help, parse_config
from mocap_gt.marker.fusion import TrackerConfig
from mocap_gt.marker.options import RESERVED, STAGE_LIMITS, ProcessOptions
from mocap_gt.marker.smooth import SmootherConfig
from mocap_gt.tags.detect import DetectorConfig


def test_parse_typed_values():
    c = parse_config(SmootherConfig, ["q_acc=2", "iterations=3", "choose-hypotheses=no", "q_tilt=none"])
    assert (c.q_acc, c.iterations, c.choose_hypotheses, c.q_tilt) == (2.0, 3, False, None)
    for bad in (["iterations=1.5"], ["q_acc=nan"], ["choose_hypotheses=maybe"], ["bogus=1"], ["q_acc"]):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_config(SmootherConfig, bad)


def test_reserved_names_refused_and_hidden():
    """--max-hamming and --fusion always win over detector.max_hamming / tracker.method: setting
    those fields was silently ignored (and changed the input hash)."""
    with pytest.raises(argparse.ArgumentTypeError, match="--max-hamming"):
        parse_config(DetectorConfig, ["max_hamming=2"], RESERVED["detector"])
    with pytest.raises(argparse.ArgumentTypeError, match="--fusion"):
        parse_config(TrackerConfig, ["method=average"], RESERVED["tracker"])
    assert "max_hamming=" not in config_help(DetectorConfig, RESERVED["detector"])
    assert "roi_margin=" in config_help(DetectorConfig, RESERVED["detector"])


def test_limits_name_real_fields_and_defaults_pass():
    for group, cls in (("detector", DetectorConfig), ("tracker", TrackerConfig), ("smoother", SmootherConfig)):
        fields = set(cls.__dataclass_fields__)
        assert set(STAGE_LIMITS[group]) <= fields, group
    ProcessOptions()   # the defaults are inside the limits


@pytest.mark.e2e
@pytest.mark.parametrize("opt, msg", [
    (["--detector", "nthreads=0"], "--detector nthreads must be >= 1"),        # was SIGFPE in pupil
    (["--detector", "max_decimate=0"], "--detector max_decimate must be >= 1"),  # was ZeroDivisionError
    (["--smoother", "gate_chi2=-1"], "--smoother gate_chi2 must be > 0"),        # was 1 of 20 labelled
    (["--smoother", "q_acc=0"], "--smoother q_acc must be > 0"),
    (["--tracker", "corner_sigma_px=0"], "--tracker corner_sigma_px must be > 0"),
    (["--detector", "max_hamming=2"], "--detector: max_hamming is set by --max-hamming"),
    (["--tracker", "method=average"], "--tracker: method is set by --fusion"),
    (["--smoother", "iterations=1.5"], "--smoother: iterations: expected int"),
])
def test_cli_bad_setting_is_one_line_before_any_work(synth_rig_small, tmp_path, capsys, opt, msg):
    out = tmp_path / "ds"
    rec = synth_rig_small
    assert main(["process", str(rec / "video.mp4"), "--camera", str(rec / "camchain.yaml"), "--rig",
                 str(rec / "rig.yaml"), "--out", str(out), "--no-progress", *opt]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and msg in err, err
    assert not out.exists()
