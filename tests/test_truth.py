"""synth/truth.py: gt.json written and read back, errors against the truth, distance bands."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocap_gt.core.errors import InputError
from mocap_gt.core.geometry import make_T
from mocap_gt.marker.rig import Rig, cube_tags
from mocap_gt.synth.truth import (BANDS, FINE_BANDS, band_name, band_stats, frame_errors, frame_record,
                                  read_gt, write_gt)


def _pose(d, yaw_deg=0.0):
    """T_cam_object with the object d [m] in front of the camera."""
    return make_T(Rotation.from_euler("y", yaw_deg, degrees=True).as_matrix(), [0.0, 0.0, d])


def _write(tmp_path, dists, **extra):
    T_oc = make_T(np.eye(3), [0.0, 0.0, 0.3])
    frames = [frame_record(i, i / 30.0, _pose(d), _pose(d) @ T_oc, {3: 41.5} if i % 2 == 0 else {})
              for i, d in enumerate(dists)]
    return write_gt(tmp_path / "gt.json", frames, fps=30, resolution=(640, 360),
                    placement_errors={3: make_T(np.eye(3), [0.001, 0.0, 0.0])}, **extra)


def test_written_file_reads_back(tmp_path):
    path = _write(tmp_path, [1.5, 2.5], pixel_size="sqrt area")
    raw = json.loads(path.read_text())
    assert list(raw) == ["camera", "rig", "fps", "resolution", "pixel_size", "tag_placement_errors", "frames"]
    assert raw["frames"][0]["visible_tags"] == {"3": 41.5} and raw["fps"] == 30.0
    gt = read_gt(tmp_path)                              # the folder or the file
    assert read_gt(path).frames.keys() == gt.frames.keys() == {0, 1}
    f = gt.frames[1]
    assert f.distance_m == pytest.approx(2.5) and f.visible_tags == {} and f.largest_tag_px == 0.0
    assert gt.frames[0].largest_tag_px == 41.5 and gt.resolution == (640, 360)
    np.testing.assert_allclose(f.T_cam_cube[:3, 3], [0.0, 0.0, 2.8])
    assert gt.data["pixel_size"] == "sqrt area"
    # true tag pose = nominal @ inv(T_true_nominal); tags without an error stay nominal
    rig = Rig(None, "tag36h11", tuple(cube_tags(0.15, {"+x": 3, "-x": 4}, 0.13)), np.eye(4), cube_edge=0.15)
    true = gt.true_tag_poses(rig)
    np.testing.assert_allclose(true[3][:3, 3], rig.tag(3).T_cube_tag[:3, 3] - rig.tag(3).T_cube_tag[:3, 0] * 0.001)
    np.testing.assert_array_equal(true[4], rig.tag(4).T_cube_tag)


def test_extra_frame_keys_are_kept(tmp_path):
    frames = [frame_record(0, 0.0, _pose(1.0), _pose(1.0), {}, row_times_s=[0.0, 0.01], T_mid=_pose(2.0))]
    write_gt(tmp_path / "gt.json", frames, fps=30, resolution=(8, 8), readout_s=0.01)
    raw = json.loads((tmp_path / "gt.json").read_text())
    assert list(raw) == ["camera", "rig", "fps", "resolution", "tag_placement_errors", "readout_s", "frames"]
    gt = read_gt(tmp_path)
    assert gt.frames[0].data["row_times_s"] == [0.0, 0.01] and gt.data["readout_s"] == 0.01
    assert gt.frames[0].data["T_mid"] == [float(v) for v in _pose(2.0).ravel()]


@pytest.mark.parametrize("text,key", [
    ('{"frames": 3}', "frames"),
    ('{"frames": [{"index": 0}]}', "frames[0]"),
    ('{"frames": [{"index": 0, "T_cam_object": [1, 2]}]}', "frames[0].T_cam_object"),
    ('{"frames": [], "tag_placement_errors": {"1": {"T_true_nominal": [0]}}}', "tag_placement_errors.1"),
])
def test_bad_files_name_file_and_key(tmp_path, text, key):
    (tmp_path / "gt.json").write_text(text)
    with pytest.raises(InputError) as e:
        read_gt(tmp_path / "gt.json")
    assert "gt.json" in str(e.value) and f"'{key}'" in str(e.value)
    with pytest.raises(InputError, match="file not found"):
        read_gt(tmp_path / "nothing")


def test_frame_errors_translation_rotation_and_signed_range(tmp_path):
    _write(tmp_path, [1.5, 2.5, 3.0])
    gt = read_gt(tmp_path)
    far = _pose(2.5 + 0.004, yaw_deg=0.5)           # 4 mm too far along the ray, turned 0.5 deg
    errs = frame_errors({1: far, 2: None}, gt)
    assert [e.index for e in errs] == [0, 1, 2] and [e.labelled for e in errs] == [False, True, False]
    e = errs[1]
    assert e.t_m == pytest.approx(0.004) and np.degrees(e.r_rad) == pytest.approx(0.5)
    assert e.range_m == pytest.approx(0.004) and e.distance_m == pytest.approx(2.5)
    near = frame_errors({1: _pose(2.5 - 0.002)}, [gt.frames[1]])   # a subset of the frames
    assert len(near) == 1 and near[0].range_m == pytest.approx(-0.002)


def test_bands_are_half_open_and_all_holds_every_frame(tmp_path):
    dists = [0.9, 1.0, 1.99, 2.0, 3.5, 4.0, 5.999, 6.0, 6.2]
    _write(tmp_path, dists)
    gt = read_gt(tmp_path)
    poses = {i: _pose(d + 0.001 * (i + 1)) for i, d in enumerate(dists) if i != 4}
    stats = band_stats(frame_errors(poses, gt))
    assert [b.name for b in stats] == ["1-2 m", "2-4 m", "4-6 m", "all"]
    by = {b.name: b for b in stats}
    assert (by["1-2 m"].frames, by["2-4 m"].frames, by["4-6 m"].frames, by["all"].frames) == (2, 2, 2, 9)
    b = by["2-4 m"]                                # frames 3 (labelled, 4 mm) and 4 (unlabelled)
    assert (b.labelled, b.labelled_share) == (1, 0.5)
    assert b.t_median_mm == pytest.approx(4.0) and b.range_median_mm == pytest.approx(4.0)
    assert b.t_median_pct == pytest.approx(100 * 0.004 / 2.0) and b.flips == 0
    b = by["1-2 m"]                                # frames 1 (2 mm) and 2 (3 mm)
    assert b.t_median_mm == pytest.approx(2.5) and b.t_max_mm == pytest.approx(3.0)
    assert b.t_percentile_mm(90) == pytest.approx(2.9) and list(b.index) == [1, 2]
    # frames with a visible tag: the even indices (41.5 px, >= 30 px)
    assert (b.frames_visible, b.labelled_visible, b.frames_tag30) == (1, 1, 1)
    assert b.labelled_share_tag30 == 1.0
    empty = band_stats([], FINE_BANDS, include_all=False)
    assert [x.name for x in empty] == ["1-2 m", "2-3 m", "3-4 m", "4-6 m"]
    assert empty[0].t_median_mm is None and empty[0].labelled_share is None and empty[0].flips == 0
    assert band_name(4.0, 6.0) == "4-6 m" and BANDS[-1] == (4.0, 6.0)


def test_flips_count_rotations_above_5_deg(tmp_path):
    _write(tmp_path, [1.5, 1.6, 1.7])
    gt = read_gt(tmp_path)
    stats = band_stats(frame_errors({0: _pose(1.5, 4.9), 1: _pose(1.6, 5.1), 2: _pose(1.7, 170)}, gt), BANDS)
    assert stats[0].flips == 2 and stats[0].r_max_deg == pytest.approx(170.0)


def test_pose_at_interpolates_the_readout_truth_and_refuses_other_times(tmp_path):
    from mocap_gt.core.geometry import se3_exp
    from mocap_gt.synth.truth import pose_at, truth_at

    xi = np.array([0.4, -1.2, 0.3, 0.5, -0.2, 0.9])      # a constant twist: the geodesic is exact
    T0 = _pose(2.0, 20.0)
    at = lambda t: se3_exp(t * xi) @ T0                  # noqa: E731
    ts = np.linspace(0.0, 0.02, 21)
    rec = frame_record(0, 0.0, at(0.0), at(0.0), {}, readout_times_s=[float(v) for v in ts],
                       T_cam_object_readout=[[float(v) for v in at(t).ravel()] for t in ts])
    gs = frame_record(1, 1 / 30, at(1 / 30), at(1 / 30), {})
    write_gt(tmp_path / "gt.json", [rec, gs], fps=30, resolution=(640, 360))
    gt = read_gt(tmp_path / "gt.json")
    for t in (0.0, 0.00731, 0.0105, 0.02):
        np.testing.assert_allclose(pose_at(gt.frames[0], t), at(t), atol=1e-12)
    np.testing.assert_allclose(pose_at(gt.frames[1], 1 / 30), at(1 / 30))
    with pytest.raises(InputError, match="frame 0.*outside its read-out"):
        pose_at(gt.frames[0], 0.021)
    with pytest.raises(InputError, match="frame 1: no truth"):
        pose_at(gt.frames[1], 1 / 30 + 0.005)
    frames = truth_at(gt, {0: 0.012, 7: 0.0})
    assert list(frames) == [0]
    np.testing.assert_allclose(frames[0].T_cam_object, at(0.012), atol=1e-12)
