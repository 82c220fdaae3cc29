"""Joint-space plan: nested sweeps (axis 4 outer, 6 inner), CSV round trip, CLI."""
import numpy as np
import pytest

from mocap_gt.arm.plan import AxisRange, describe_plan, make_plan, read_plan, write_plan
from mocap_gt.cli import main
from mocap_gt.core.errors import InputError


def test_default_plan_matches_original_ranges():
    plan = make_plan([11, 22, 33, 0, 0, 0])
    assert plan.shape == (21 * 26 * 11, 6)
    assert np.all(plan[:, :3] == [11, 22, 33])
    assert plan[:, 3].min() == -40000 and plan[:, 3].max() == 40000
    assert plan[:, 4].min() == -40000 and plan[:, 4].max() == 60000
    assert plan[:, 5].min() == 0 and plan[:, 5].max() == 100000
    # axis 6 innermost, then 5, axis 4 outermost
    assert list(plan[:12, 5]) == list(range(0, 110000, 10000)) + [0]
    assert plan[11, 4] == -36000 and plan[10, 4] == -40000
    assert np.all(plan[: 26 * 11, 3] == -40000) and plan[26 * 11, 3] == -36000
    # every combination exactly once
    assert len({tuple(r) for r in plan[:, 3:]}) == len(plan)


def test_stop_not_on_step_and_single_value():
    assert list(AxisRange(0, 25, 10).values()) == [0, 10, 20]
    assert list(AxisRange(5, 5, 1).values()) == [5]
    with pytest.raises(InputError):
        AxisRange(0, 10, 0).values()
    with pytest.raises(InputError):
        AxisRange(10, 0, 1).values()


def test_csv_round_trip(tmp_path):
    plan = make_plan([0, 0, 0, 0, 0, 0], ((0, 2, 1), (-1, 1, 2), (7, 7, 1)))
    write_plan(tmp_path / "p.csv", plan)
    assert np.array_equal(read_plan(tmp_path / "p.csv"), plan)
    text = describe_plan(plan)
    assert text.startswith("6 targets") and "axis 4: 0 .. 2 pulses, 3 values, step 1" in text
    (tmp_path / "bad.csv").write_text("step,a1,a2,a3,a4,a5,a6\n0,0,0,0,x,0,0\n")
    with pytest.raises(InputError, match="bad.csv:2"):
        read_plan(tmp_path / "bad.csv")


@pytest.mark.e2e
def test_cli_plan(tmp_path, capsys):
    out = tmp_path / "plan.csv"
    assert main(["arm", "plan", "--out", str(out), "--axis5", "0", "8000", "4000", "--home", "1", "2", "3"]) == 0
    text = capsys.readouterr().out
    assert text.startswith(f"{21 * 3 * 11} targets")
    assert "axis 6: 0 .. 100000 pulses, 11 values, step 10000" in text
    plan = read_plan(out)
    assert plan.shape == (693, 6) and np.all(plan[:, :3] == [1, 2, 3])
    assert main(["arm", "plan", "--out", str(tmp_path / "x.csv"), "--axis6", "0", "10", "0"]) == 2
    assert "step must be > 0" in capsys.readouterr().err


@pytest.mark.e2e
def test_cli_plan_bad_files_and_sizes(tmp_path, capsys):
    png = tmp_path / "robot.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(40))
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1, 2\n")
    for argv, msg in ((["--robot", str(png)], "not a text (YAML)"),
                      (["--robot", str(bad)], "bad.yaml:2: not valid YAML"),
                      (["--axis4", "0", "100000000", "1", "--axis5", "0", "1000", "1"], "more than"),
                      (["--out", str(tmp_path)], "is a folder")):
        if "--out" not in argv:
            argv = argv + ["--out", str(tmp_path / "p.csv")]
        assert main(["arm", "plan", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], (argv, err)
    assert not (tmp_path / "p.csv").exists() and not list(tmp_path.glob(".*.tmp"))
    with pytest.raises(InputError, match="not a text"):
        read_plan(png)
