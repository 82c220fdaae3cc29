"""Rig files: the issue's form as written, cube shorthand, round trips, errors naming file + key."""
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

from mocap_gt.core.errors import ConfigError, InputError
from mocap_gt.core.geometry import T_from_xyz_quat
from mocap_gt.marker.rig import load_rig, save_rig

REPO = Path(__file__).resolve().parents[1]

ISSUE_FORM = """\
tag_family: tag36h11
tags:   # apriltag_ros tag_bundles layout: each tag's pose in the cube frame
  - {id: 0, size: 0.13, x: 0.075, y: 0.0, z: 0.0, qw: 0.5, qx: 0.5, qy: 0.5, qz: 0.5}
mount:  # pose of the cube frame in the object frame (T_object_cube)
  xyz: [0.0, 0.0, 0.5]
  quat_wxyz: [1.0, 0.0, 0.0, 0.0]
object:
  urdf: anymal_c/urdf/anymal.urdf   # relative to the rig file
  frame: base
  links: [base, top_shell, bottom_shell, face_front, face_rear, battery, hatch]
"""


def _rig(tmp_path, text, name="rig.yaml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def test_issue_form_accepted_as_written(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning for the documented form
        rig = load_rig(_rig(tmp_path, ISSUE_FORM))
    assert rig.tag_family == "tag36h11" and rig.ids == frozenset({0})
    t = rig.tag(0)
    assert t.size == 0.13
    # q = (0.5, 0.5, 0.5, 0.5): tag x -> cube +y, tag y (up) -> cube +z, tag z (out) -> cube +x
    np.testing.assert_allclose(t.T_cube_tag[:3, :3], [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-15)
    np.testing.assert_allclose(t.T_cube_tag[:3, 3], [0.075, 0, 0])
    np.testing.assert_allclose(rig.T_object_cube, T_from_xyz_quat([0, 0, 0.5], [1, 0, 0, 0]))
    assert rig.object.urdf == (tmp_path / "anymal_c/urdf/anymal.urdf").resolve()
    assert rig.object.frame == "base"
    assert rig.object.links == ("base", "top_shell", "bottom_shell", "face_front", "face_rear",
                                "battery", "hatch")
    assert rig.shaft is None and rig.cube_edge is None and rig.extra == {}
    np.testing.assert_allclose(rig.T_object_tag(0)[:3, 3], [0.075, 0, 0.5])


def test_corners_cube_in_pupil_order(tmp_path):
    t = load_rig(_rig(tmp_path, ISSUE_FORM)).tag(0)
    s = 0.065
    # tag frame (-s,-s), (s,-s), (s,s), (-s,s) = BL, BR, TR, TL; tag x = cube y, tag y = cube z
    np.testing.assert_allclose(t.corners_cube(), [[0.075, -s, -s], [0.075, s, -s], [0.075, s, s],
                                                  [0.075, -s, s]], atol=1e-15)


def test_cube_shorthand_expands_to_tags(tmp_path):
    rig = load_rig(_rig(tmp_path, """\
        cube:
          edge: 0.15
          tag_size: 0.13
          faces: {+x: 0, -x: 1, +y: 2, -y: 3, +z: 4, -z: {id: 5, size: 0.1, rot_deg: 90}}
        """))
    assert rig.cube_edge == 0.15 and rig.ids == frozenset(range(6))
    # +x face is exactly the issue's explicit tag
    explicit = load_rig(_rig(tmp_path, ISSUE_FORM, "explicit.yaml")).tag(0)
    np.testing.assert_allclose(rig.tag(0).T_cube_tag, explicit.T_cube_tag, atol=1e-15)
    normals = {0: [1, 0, 0], 1: [-1, 0, 0], 2: [0, 1, 0], 3: [0, -1, 0], 4: [0, 0, 1], 5: [0, 0, -1]}
    for tid, n in normals.items():
        t = rig.tag(tid)
        R = t.T_cube_tag[:3, :3]
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R[:, 2], n, atol=1e-15)           # z out of the face
        np.testing.assert_allclose(t.T_cube_tag[:3, 3], np.array(n) * 0.075, atol=1e-15)
        c = t.corners_cube()
        # corners lie on the face and go counter-clockwise seen from outside (right-handed about n)
        np.testing.assert_allclose(c @ np.array(n, float), 0.075, atol=1e-15)
        assert np.dot(np.cross(c[1] - c[0], c[2] - c[1]), n) > 0
        if tid < 4:  # side faces: the tag's "up" is cube +z
            np.testing.assert_allclose(R[:, 1], [0, 0, 1], atol=1e-15)
    assert rig.tag(5).size == 0.1 and rig.tag(4).size == 0.13
    # rot_deg 90 turns the -z tag about its normal: tag x is the unrotated tag y
    np.testing.assert_allclose(rig.tag(5).T_cube_tag[:3, 0], [0, -1, 0], atol=1e-15)


def test_save_load_round_trip(tmp_path):
    rig = load_rig(REPO / "rigs" / "toybot_cube.yaml")
    out = save_rig(rig, tmp_path / "sub" / "saved.yaml")
    back = load_rig(out)
    assert back.ids == rig.ids and back.tag_family == rig.tag_family
    for t in rig.tags:
        np.testing.assert_allclose(back.tag(t.id).T_cube_tag, t.T_cube_tag, atol=1e-15)
        assert back.tag(t.id).size == t.size
    np.testing.assert_allclose(back.T_object_cube, rig.T_object_cube, atol=1e-15)
    assert back.object == rig.object and back.cube_edge == rig.cube_edge
    assert back.shaft.shape == "cylinder" and back.shaft.radius == rig.shaft.radius
    np.testing.assert_allclose(back.shaft.T_frame_shaft, rig.shaft.T_frame_shaft, atol=1e-15)
    assert "builtin:toybot" in out.read_text()


def test_save_keeps_relative_urdf_and_package_paths(tmp_path):
    (tmp_path / "robot" / "urdf").mkdir(parents=True)
    p = _rig(tmp_path, ISSUE_FORM.replace("anymal_c/urdf/anymal.urdf", "robot/urdf/r.urdf")
             + "  package_paths: {my_robot: robot}\n")
    rig = load_rig(p)
    assert rig.object.package_paths == (("my_robot", (tmp_path / "robot").resolve()),)
    out = save_rig(rig, tmp_path / "a" / "b" / "rig.yaml")
    d = yaml.safe_load(out.read_text())
    assert d["object"]["urdf"] == "../../robot/urdf/r.urdf"
    assert d["object"]["package_paths"] == {"my_robot": "../../robot"}
    assert load_rig(out).object == rig.object


def test_unknown_keys_are_errors_by_default(tmp_path):
    # a typo such as ``mout:`` must stop every command that reads the rig, not only process
    p = _rig(tmp_path, ISSUE_FORM + "camera_hint: {fps: 60}\n")
    with pytest.raises(ConfigError, match="camera_hint"):
        load_rig(p)
    q = _rig(tmp_path, ISSUE_FORM.replace("mount:", "mout:") if "mount:" in ISSUE_FORM else ISSUE_FORM + "mout: {}\n")
    with pytest.raises(ConfigError, match="mout"):
        load_rig(q)


def test_unknown_keys_are_kept_with_a_warning_when_lenient(tmp_path):
    p = _rig(tmp_path, ISSUE_FORM + "camera_hint: {fps: 60}\nnotes: glued 2026-01-05\n")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rig = load_rig(p, strict=False)
    msgs = [str(w.message) for w in caught]
    assert any("unknown key 'camera_hint'" in m and str(p) in m for m in msgs), msgs
    assert any("unknown key 'notes'" in m for m in msgs), msgs
    assert rig.extra == {"camera_hint": {"fps": 60}, "notes": "glued 2026-01-05"}
    with pytest.warns(UserWarning):
        back = load_rig(save_rig(rig, tmp_path / "o.yaml"), strict=False)
    assert back.extra == rig.extra


def test_shipped_rigs():
    rig = load_rig(REPO / "rigs" / "anymal_c_cube.yaml")
    assert rig.ids == frozenset(range(5)) and rig.cube_edge == 0.15
    assert all(t.size == 0.13 for t in rig.tags)
    # no tag on the -z face (the shaft holds it)
    assert all(t.T_cube_tag[2, 3] >= 0 for t in rig.tags)
    np.testing.assert_allclose(rig.T_object_cube[:3, 3], [0, 0, 0.45])
    assert rig.object.frame == "base" and "top_shell" in rig.object.links
    assert rig.object.urdf == (REPO.parent / "shared/realdata/anymal_c_simple_description/urdf/anymal.urdf").resolve()
    assert rig.shaft.shape == "cylinder" and rig.shaft.frame == "object"
    # the shaft runs from the shell up to the cube's bottom face
    top = rig.shaft.T_frame_shaft[2, 3] + rig.shaft.length / 2
    assert top == pytest.approx(0.45 - 0.075)
    toy = load_rig(REPO / "rigs" / "toybot_cube.yaml")
    assert toy.object.urdf == (REPO / "mocap_gt/data/toybot/urdf/toybot.urdf").resolve()
    assert toy.object.urdf.exists()


def test_anymal_rig_links_exist_in_the_real_urdf():
    rig = load_rig(REPO / "rigs" / "anymal_c_cube.yaml")
    if not rig.object.urdf.exists():
        pytest.skip(f"../shared/realdata not found: {rig.object.urdf}")
    text = rig.object.urdf.read_text()
    for link in rig.object.links:
        assert f'<link name="{link}"' in text, link


BAD = [
    ("tag_family: tag36h11\n", "tags", "missing"),
    ("tags: []\n", "tags", "non-empty"),
    ("tags: {id: 0}\n", "tags", "list"),
    ("tags:\n  - {size: 0.1}\n", "tags[0].id", "missing"),
    ("tags:\n  - {id: 0}\n", "tags[0].size", "missing"),
    ("tags:\n  - {id: 0, size: 0}\n", "tags[0].size", "> 0"),
    ("tags:\n  - {id: 0, size: -0.1}\n", "tags[0].size", "> 0"),
    ("tags:\n  - {id: 0, size: '13cm'}\n", "tags[0].size", "number"),
    ("tags:\n  - {id: 1.5, size: 0.1}\n", "tags[0].id", "integer"),
    ("tags:\n  - {id: -1, size: 0.1}\n", "tags[0].id", "integer"),
    ("tags:\n  - {id: 0, size: 0.1, qw: 0, qx: 0, qy: 0, qz: 0}\n", "tags[0].qw", "zero"),
    ("tags:\n  - {id: 0, size: 0.1}\n  - {id: 0, size: 0.1, x: 1.0}\n", "tags", "duplicate"),
    ("tags:\n  - {id: 0, size: 0.1, xyz: [0, 0]}\n", "tags[0].xyz", "3 numbers"),
    ("tags:\n  - {id: 0, size: 0.1, x: 0.1, xyz: [0, 0, 0]}\n", "tags[0]", "not both"),
    ("tag_family: tag99h1\ntags:\n  - {id: 0, size: 0.1}\n", "tag_family", "unknown family"),
    ("tags:\n  - {id: 0, size: 0.1}\nmount: {xyz: [0, 0, 1], quat_wxyz: [0, 0, 0, 0]}\n",
     "mount.quat_wxyz", "zero"),
    ("tags:\n  - {id: 0, size: 0.1}\nmount: {}\n", "mount", "xyz"),
    ("tags:\n  - {id: 0, size: 0.1}\nobject: {urdf: r.urdf, frame: base}\n", "mount", "missing"),
    ("tags:\n  - {id: 0, size: 0.1}\nmount: {xyz: [0, 0, 0]}\nobject: {urdf: r.urdf}\n",
     "object.frame", "missing"),
    ("tags:\n  - {id: 0, size: 0.1}\nmount: {xyz: [0, 0, 0]}\nobject: {urdf: r.urdf, frame: base, links: base}\n",
     "object.links", "list"),
    ("tags:\n  - {id: 0, size: 0.1}\nmount: {xyz: [0, 0, 0]}\nobject: {urdf: 'builtin:nobot', frame: base}\n",
     "object.urdf", "built-in"),
    ("tags:\n  - {id: 0, size: 0.1}\nshaft: {shape: cone, xyz: [0, 0, 0]}\n", "shaft.shape", "box"),
    ("tags:\n  - {id: 0, size: 0.1}\nshaft: {shape: box, xyz: [0, 0, 0], size: [0.1, 0, 0.1]}\n",
     "shaft.size", "> 0"),
    ("tags:\n  - {id: 0, size: 0.1}\nshaft: {shape: cylinder, xyz: [0, 0, 0], radius: 0.01}\n",
     "shaft.length", "missing"),
    ("tags:\n  - {id: 0, size: 0.1}\nshaft: {shape: cylinder, frame: world, xyz: [0, 0, 0]}\n",
     "shaft.frame", "cube"),
    ("cube: {edge: 0.15, tag_size: 0.13, faces: {+w: 0}}\n", "cube.faces.+w", "unknown face"),
    ("cube: {edge: 0.15, tag_size: 0.13, faces: {+x: 0, -x: 0}}\n", "cube.faces", "duplicate"),
    ("cube: {edge: 0.15, faces: {+x: 0}}\n", "cube.tag_size", "missing"),
    ("cube: {edge: 0.1, tag_size: 0.13, faces: {+x: 0}}\n", "cube.faces.+x", "larger"),
    ("cube: {edge: 0, tag_size: 0.13, faces: {+x: 0}}\n", "cube.edge", "> 0"),
    ("cube: {edge: 0.15, tag_size: 0.13, faces: {+x: {id: 0, rot_deg: 45}}}\n", "cube.faces.+x.rot_deg",
     "multiple of 90"),
    ("cube: {edge: 0.15, tag_size: 0.13, faces: {+x: 0}}\ntags:\n  - {id: 0, size: 0.1}\n", "cube",
     "not both"),
]


@pytest.mark.parametrize("text, key, msg", BAD, ids=[f"{k}-{m}" for _, k, m in BAD])
def test_bad_rig_names_file_and_key(tmp_path, text, key, msg):
    p = _rig(tmp_path, text, "bad-rig.yaml")
    with pytest.raises(ConfigError) as e:
        load_rig(p)
    s = str(e.value)
    assert s.startswith(str(p)) and f"key '{key}'" in s and msg in s, s
    assert "\n" not in s


def test_bad_rig_files(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        load_rig(tmp_path / "missing.yaml")
    with pytest.raises(ConfigError, match=r"broken.yaml:2: not valid YAML"):
        load_rig(_rig(tmp_path, "tags:\n  - {id: 0, size: [0.1}\n", "broken.yaml"))
    with pytest.raises(ConfigError, match="mapping"):
        load_rig(_rig(tmp_path, "- 1\n- 2\n", "list.yaml"))


def test_non_unit_quaternion_normalised_with_warning(tmp_path):
    p = _rig(tmp_path, "tags:\n  - {id: 0, size: 0.1, qw: 2.0, qx: 0.0, qy: 0.0, qz: 0.0}\n")
    with pytest.warns(UserWarning, match="normalised"):
        rig = load_rig(p)
    np.testing.assert_allclose(rig.tag(0).T_cube_tag, np.eye(4))
    # apriltag_ros defaults: missing pose fields are position 0, identity rotation
    assert rig.object is None and np.array_equal(rig.T_object_cube, np.eye(4))
    with pytest.raises(KeyError):
        rig.tag(7)


@pytest.mark.e2e
def test_cli_bad_rig_one_line_error(tmp_path, capsys):
    """End to end through the real CLI: exit code 2, one stderr line naming file and key."""
    from mocap_gt.cli import main
    from mocap_gt.io.kalibr import write_camchain
    from mocap_gt.core.camera import pinhole_camera

    cc = write_camchain(tmp_path / "camchain.yaml", pinhole_camera(500.0, 500.0, 319.5, 179.5, (640, 360)))
    rig = _rig(tmp_path, "tags:\n  - {id: 0, size: 0.1}\n  - {id: 0, size: 0.1}\n", "dup.yaml")
    out = tmp_path / "calibrated.yaml"
    rc = main(["rig", "calibrate", str(tmp_path / "v.mp4"), "--camera", str(cc), "--rig", str(rig),
               "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert str(rig) in err and "key 'tags'" in err and "duplicate" in err, err
    assert not out.exists()


def test_binary_file_is_an_input_error(tmp_path):
    p = tmp_path / "rig.yaml"
    p.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(40))
    with pytest.raises(InputError, match="not a text"):
        load_rig(p)
