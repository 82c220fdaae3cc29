"""Object model from the URDF: link sets, package resolution, scale/origins, FK, BOP model files."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from mocap_gt.cli import main
from mocap_gt.core.errors import ConfigError, InputError
from mocap_gt.robot.model import ArticulatedModel, diameter, load_joint_states, load_object_model, load_rig_model, resolve_uri, sample_surface, toybot_urdf, write_bop_models

REAL = Path(__file__).resolve().parents[2] / "shared" / "realdata"
TOY_PKG = toybot_urdf().parents[1]


def _real(sub: str) -> Path:
    p = REAL / sub / "urdf" / "anymal.urdf"
    if not p.exists():
        pytest.skip(f"../shared/realdata not found: {p}")
    return p


def _part(model, link):
    """Vertices of one link inside a merged model."""
    i = model.links.index(link)
    start = sum(model.link_vertex_counts[:i])
    return model.vertices[start:start + model.link_vertex_counts[i]]


def _box_urdf(tmp_path: Path, size=(0.8, 0.3, 0.2), origin="0 0 0", ext="obj") -> Path:
    """A one-link URDF with a box mesh: OBJ (text, exact decimals) or PLY (float64)."""
    mesh = trimesh.creation.box(extents=size)
    (tmp_path / f"box.{ext}").write_bytes(mesh.export(file_type=ext).encode() if ext == "obj"
                                          else mesh.export(file_type=ext))
    p = tmp_path / "box.urdf"
    p.write_text(f"""<robot name="box"><link name="base"><visual><origin xyz="{origin}"/>
      <geometry><mesh filename="box.{ext}"/></geometry></visual></link></robot>""")
    return p


# ------------------------------------------------------------------ toybot

def test_toybot_rigid_links_scale_and_visual_origins():
    m = load_object_model(toybot_urdf(), "base")
    assert m.links == ("base", "top_shell", "battery")
    assert m.skipped == ("imu_link",)
    assert m.faces.shape == (36, 3) and m.vertices.dtype == np.float64
    # battery: a 400x160x60 mm STL with scale "0.001 0.001   0.001", visual origin z -0.03,
    # joint at (-0.05, 0, -0.10) rotated pi about z -> x in [-0.25, 0.15], z in [-0.16, -0.10]
    b = _part(m, "battery")
    np.testing.assert_allclose(b.min(0), [-0.25, -0.08, -0.16], atol=1e-6)
    np.testing.assert_allclose(b.max(0), [0.15, 0.08, -0.10], atol=1e-6)
    # top shell: joint z 0.10 + visual origin (0.02, 0, 0.025), box 0.60 x 0.26 x 0.05
    t = _part(m, "top_shell")
    np.testing.assert_allclose(t.min(0), [-0.28, -0.13, 0.10], atol=1e-6)
    np.testing.assert_allclose(t.max(0), [0.32, 0.13, 0.15], atol=1e-6)


def test_joint_positions_forward_kinematics():
    art = ArticulatedModel(toybot_urdf(), "base", "all")
    q = 0.5
    m0, m1 = art.model(), art.model({"LF_HFE": q, "RH_HAA": -0.3})
    assert m1.faces is m0.faces                      # same topology for every configuration
    assert art.model({"LF_HFE": q, "RH_HAA": -0.3}).vertices is m1.vertices   # cached
    # independent: thigh.stl placed by hand: HAA at (0.33, 0.15, 0), HFE 0.05 further in x and
    # 0.075 in y, rotation about y by q, visual origin z -0.15
    thigh = trimesh.load(TOY_PKG / "meshes" / "thigh.stl")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0, q, 0]).as_matrix()
    T[:3, 3] = [0.38, 0.225, 0.0]
    expected = (np.asarray(thigh.vertices) + [0, 0, -0.15]) @ T[:3, :3].T + T[:3, 3]
    got = _part(m1, "LF_THIGH")
    assert cKDTree(expected).query(got)[0].max() < 1e-6
    assert cKDTree(got).query(expected)[0].max() < 1e-6
    # the unmoved legs and the base stay
    np.testing.assert_array_equal(_part(m1, "RF_THIGH"), _part(m0, "RF_THIGH"))
    np.testing.assert_array_equal(_part(m1, "base"), _part(m0, "base"))
    assert not np.allclose(_part(m1, "RH_THIGH"), _part(m0, "RH_THIGH"))
    with pytest.raises(InputError, match="unknown joint"):
        art.model({"LF_KNEE": 1.0})


def test_bad_frame_and_links():
    with pytest.raises(ConfigError, match="frame 'body'"):
        load_object_model(toybot_urdf(), "body")
    with pytest.raises(ConfigError, match="unknown link"):
        load_object_model(toybot_urdf(), "base", ("base", "wing"))
    with pytest.raises(InputError, match="no visual geometry"):
        load_object_model(toybot_urdf(), "base", ("imu_link",))
    assert load_object_model(toybot_urdf(), "base", "base,battery").links == ("base", "battery")


# ------------------------------------------------------------------ package resolution

@pytest.mark.e2e
def test_package_path_when_folder_is_renamed(tmp_path, monkeypatch):
    monkeypatch.delenv("ROS_PACKAGE_PATH", raising=False)
    pkg = tmp_path / "robot_copy"                    # not named after the package "toybot"
    shutil.copytree(TOY_PKG, pkg)
    urdf = pkg / "urdf" / "toybot.urdf"
    with pytest.raises(InputError, match=r"package://toybot/.*--package-path toybot=DIR"):
        load_object_model(urdf, "base")
    m = load_object_model(urdf, "base", package_paths={"toybot": pkg})
    assert m.links == ("base", "top_shell", "battery")
    # ROS_PACKAGE_PATH: a folder holding toybot/
    holder = tmp_path / "ws"
    shutil.copytree(TOY_PKG, holder / "toybot")
    monkeypatch.setenv("ROS_PACKAGE_PATH", str(tmp_path / "nothing") + ":" + str(holder))
    assert resolve_uri("package://toybot/meshes/base.stl", urdf) == holder / "toybot" / "meshes" / "base.stl"
    # explicit paths win over ROS_PACKAGE_PATH
    assert resolve_uri("package://toybot/x", urdf, {"toybot": pkg}) == pkg / "x"
    # CLI
    assert main(["model", "info", "--urdf", str(urdf), "--package-path", f"toybot={pkg}"]) == 0
    monkeypatch.delenv("ROS_PACKAGE_PATH")
    assert main(["model", "info", "--urdf", str(urdf)]) == 2
    assert main(["model", "info", "--urdf", str(urdf), "--package-path", "toybot"]) == 2
    # a rig naming that URDF: --package-path on the command line, or package_paths in the rig
    rig = tmp_path / "rig.yaml"
    rig_text = ("tag_family: tag36h11\ncube: {edge: 0.15, tag_size: 0.13, faces: {+z: 0}}\n"
                "mount: {xyz: [0, 0, 0.3], quat_wxyz: [1, 0, 0, 0]}\n"
                "object: {urdf: robot_copy/urdf/toybot.urdf, frame: base%s}\n")
    rig.write_text(rig_text % "")
    assert main(["model", "export", "--rig", str(rig), "--out", str(tmp_path / "ds")]) == 2
    assert not (tmp_path / "ds" / "models" / "obj_000001.ply").exists()
    assert main(["model", "export", "--rig", str(rig), "--out", str(tmp_path / "ds"),
                 "--package-path", f"toybot={pkg}"]) == 0
    rig.write_text(rig_text % ", package_paths: {toybot: robot_copy}")
    assert main(["model", "info", "--rig", str(rig)]) == 0


def test_missing_mesh_names_link_and_file(tmp_path):
    pkg = tmp_path / "toybot"
    shutil.copytree(TOY_PKG, pkg)
    (pkg / "meshes" / "battery_mm.stl").unlink()
    with pytest.raises(InputError) as e:
        load_object_model(pkg / "urdf" / "toybot.urdf", "base")
    assert "link 'battery'" in str(e.value) and "battery_mm.stl" in str(e.value)
    # a link set without the battery still loads
    assert load_object_model(pkg / "urdf" / "toybot.urdf", "base", ("base",)).links == ("base",)


# ------------------------------------------------------------------ real ANYmal descriptions

C_VISUAL = {"base", "top_shell", "bottom_shell", "face_front", "face_rear", "battery", "hatch", "handle",
            "remote", "lidar_cage", "lidar", "depth_camera_front_camera", "depth_camera_rear_camera",
            "depth_camera_left_camera", "depth_camera_right_camera", "wide_angle_camera_front_camera",
            "wide_angle_camera_rear_camera", "LF_HAA", "RF_HAA", "LH_HAA", "RH_HAA"}
D_VISUAL = {"base", "top_shell", "bottom_shell", "face_shell_front", "face_shell_rear", "battery",
            "docking_socket", "lidar", "LF_HAA_drive", "RF_HAA_drive", "LH_HAA_drive", "RH_HAA_drive"}


def test_anymal_c_link_sets_and_size():
    urdf = _real("anymal_c_simple_description")
    m = load_object_model(urdf, "base")
    # INDEX.md section 5; imu_link also has a small box visual (0.024 x 0.024 x 0.01) in the URDF
    assert set(m.links) == C_VISUAL | {"imu_link"}
    assert {"base_inertia", "docking_hatch_cover"} <= set(m.skipped)
    np.testing.assert_allclose(m.extent, [1.052, 0.319, 0.391], atol=1e-3)
    body = load_object_model(urdf, "base", ("base", "top_shell", "bottom_shell", "face_front",
                                            "face_rear", "battery", "hatch"))
    np.testing.assert_allclose(body.extent, [1.052, 0.319, 0.230], atol=1e-3)
    np.testing.assert_allclose(body.bounds[:, 2], [-0.107, 0.123], atol=1e-3)
    base = load_object_model(urdf, "base", ("base",))
    np.testing.assert_allclose(base.bounds[:, 0], [-0.415, 0.400], atol=1e-3)


def test_anymal_d_link_sets_and_size():
    urdf = _real("anymal_d_simple_description")
    m = load_object_model(urdf, "base")
    assert set(m.links) == D_VISUAL
    assert {"body_top", "face_front", "face_rear", "hbc_receiver", "imu_link", "base_inertia"} <= set(m.skipped)
    np.testing.assert_allclose(m.extent, [0.897, 0.337, 0.343], atol=1e-3)
    shells = load_object_model(urdf, "base", tuple(sorted(D_VISUAL - {"lidar", "LF_HAA_drive", "RF_HAA_drive",
                                                                      "LH_HAA_drive", "RH_HAA_drive"})))
    np.testing.assert_allclose(shells.extent, [0.897, 0.337, 0.253], atol=1e-3)


def test_anymal_b_mm_scale_and_missing_meshes(tmp_path):
    urdf = _real("anymal_b_simple_description")
    with pytest.raises(InputError) as e:
        load_object_model(urdf, "base")
    assert "link 'base'" in str(e.value) and "anymal_base.dae" in str(e.value)
    # same URDF with a millimetre base mesh supplied: scale "0.001 0.001     0.001" applies
    pkg = tmp_path / "anymal_b_simple_description"
    (pkg / "urdf").mkdir(parents=True)
    (pkg / "meshes").mkdir()
    shutil.copy(urdf, pkg / "urdf" / "anymal.urdf")
    box_mm = trimesh.creation.box(extents=(531.0, 270.0, 240.0))
    (pkg / "meshes" / "anymal_base.dae").write_bytes(trimesh.exchange.dae.export_collada(box_mm))
    m = load_object_model(pkg / "urdf" / "anymal.urdf", "base", ("base",))
    np.testing.assert_allclose(m.extent, [0.531, 0.270, 0.240], atol=1e-9)
    rigid = load_object_model(pkg / "urdf" / "anymal.urdf", "base")    # base + base_inertia (no visual)
    assert rigid.links == ("base",) and rigid.skipped == ("base_inertia",)
    # the whole robot still misses the leg meshes
    with pytest.raises(InputError, match=r"link 'LF_HIP' not found: .*anymal_hip_l\.dae"):
        load_object_model(pkg / "urdf" / "anymal.urdf", "base", "all")


# ------------------------------------------------------------------ geometry, BOP files

@pytest.mark.parametrize("ext", ["obj", "ply"])
def test_box_diameter_extent_and_bop_files(tmp_path, ext):
    m = load_object_model(_box_urdf(tmp_path, origin="0.1 -0.2 0.05", ext=ext), "base")
    # OBJ keeps the decimals; trimesh writes PLY coordinates as float32
    half = np.array([0.4, 0.15, 0.1])
    size = 2 * (half if ext == "obj" else half.astype(np.float32).astype(float))
    np.testing.assert_allclose(m.extent, size, rtol=0, atol=1e-12)
    assert diameter(m.vertices) == pytest.approx(np.linalg.norm(size), abs=1e-12)
    if ext == "ply":
        return
    ply = write_bop_models(tmp_path / "ds", m)
    assert ply == tmp_path / "ds" / "models" / "obj_000001.ply"
    back = trimesh.load(ply, process=False)
    np.testing.assert_allclose(np.sort(back.vertices, 0), np.sort(m.vertices * 1000.0, 0), atol=1e-3)
    assert b"property float nx" in ply.read_bytes()[:600]
    assert len(back.faces) == 12
    from mocap_gt.io.bop import load_json
    info = load_json(tmp_path / "ds" / "models" / "models_info.json")[1]
    assert info["diameter"] == pytest.approx(1000 * np.sqrt(0.77), abs=1e-9)
    assert [info[k] for k in ("min_x", "min_y", "min_z")] == pytest.approx([-300.0, -350.0, -50.0], abs=1e-9)
    assert [info[k] for k in ("size_x", "size_y", "size_z")] == pytest.approx([800.0, 300.0, 200.0], abs=1e-9)
    # a second object keeps the first's entry
    write_bop_models(tmp_path / "ds", load_object_model(toybot_urdf(), "base"), obj_id=2)
    assert set(load_json(tmp_path / "ds" / "models" / "models_info.json")) == {1, 2}


def test_diameter_matches_brute_force():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(400, 3)) * [1.0, 0.3, 0.1]
    brute = np.sqrt(((pts[:, None] - pts[None]) ** 2).sum(-1).max())
    assert diameter(pts) == pytest.approx(brute, abs=1e-12)
    flat = np.c_[rng.uniform(size=(50, 2)), np.zeros(50)]           # coplanar: hull fails
    assert diameter(flat) == pytest.approx(np.sqrt(((flat[:, None] - flat[None]) ** 2).sum(-1).max()), abs=1e-12)


def test_sample_surface_seeded_on_surface():
    m = load_object_model(toybot_urdf(), "base", ("base",))
    a, b = sample_surface(m, 500, seed=4), sample_surface(m, 500, seed=4)
    np.testing.assert_array_equal(a, b)
    # on the box surface: at least one coordinate at its face
    half = np.array([0.4, 0.15, 0.1])
    assert np.all(np.abs(np.abs(a) - half).min(1) < 1e-6)
    assert not np.array_equal(a, sample_surface(m, 500, seed=5))


# ------------------------------------------------------------------ joint states

def test_joint_states_csv(tmp_path):
    p = tmp_path / "js.csv"
    p.write_text("time_s,LF_HFE,RF_HFE\n0.0,0.0,1.0\n0.1,0.2,1.0\n0.2,0.4,0.0\n")
    js = load_joint_states(p)
    assert js(time_s=0.15) == pytest.approx({"LF_HFE": 0.3, "RF_HFE": 0.5})
    assert js(frame=3, time_s=0.0) == pytest.approx({"LF_HFE": 0.0, "RF_HFE": 1.0})
    with pytest.raises(InputError, match="outside"):
        js(frame=9, time_s=0.5)
    q = tmp_path / "jf.csv"
    q.write_text("frame,LF_HFE\n0,0.1\n2,0.3\n")
    jf = load_joint_states(q)
    assert jf(frame=2) == {"LF_HFE": 0.3}
    with pytest.raises(InputError, match="frame 1"):
        jf(frame=1)
    # masks follow the configuration: the model of a joint-state row moves the leg
    art = ArticulatedModel(toybot_urdf(), "base", "all")
    assert not np.allclose(art.vertices(jf(frame=2)), art.vertices(jf(frame=0)))
    for text, msg in (("a,b\n1,2\n", "'frame' or 'time_s'"), ("frame,LF_HFE\n0,x\n", "non-numeric"),
                      ("frame,LF_HFE\n0,1\n0,2\n", "duplicate"), ("frame,LF_HFE\n0\n", "fields")):
        p.write_text(text)
        with pytest.raises(InputError, match=msg):
            load_joint_states(p)


# ------------------------------------------------------------------ rig + CLI

@pytest.mark.e2e
def test_rig_model_and_cli_export(tmp_path, capsys):
    rig_yaml = tmp_path / "rig.yaml"
    rig_yaml.write_text("""tag_family: tag36h11
cube: {edge: 0.15, tag_size: 0.13, faces: {+x: 0, -x: 1, +y: 2, -y: 3, +z: 4}}
mount: {xyz: [0.0, 0.0, 0.3], quat_wxyz: [1.0, 0.0, 0.0, 0.0]}
object: {urdf: "builtin:toybot", frame: base, links: [base, battery]}
""")
    from mocap_gt.marker.rig import load_rig
    m = load_rig_model(load_rig(rig_yaml))
    assert m.links == ("base", "battery")
    assert main(["model", "info", "--rig", str(rig_yaml)]) == 0
    out = capsys.readouterr().out
    assert "battery" in out and "top_shell" not in out and "diameter [m]" in out
    assert main(["model", "export", "--rig", str(rig_yaml), "--out", str(tmp_path / "ds")]) == 0
    back = trimesh.load(tmp_path / "ds" / "models" / "obj_000001.ply", process=False)
    np.testing.assert_allclose(back.bounds, m.bounds * 1000.0, atol=1e-3)
    assert main(["model", "info", "--urdf", "builtin:toybot", "--links", "all"]) == 0
    assert "LF_THIGH" in capsys.readouterr().out
    assert main(["model", "info", "--urdf", str(tmp_path / "none.urdf")]) == 2


def _one_line_error(capsys, argv, msg, rc=2):
    assert main(argv) == rc, argv
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and msg in err[0], (argv, err)


@pytest.mark.e2e
def test_cli_bad_inputs_are_one_line_errors(tmp_path, capsys):
    png = tmp_path / "img.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(40))
    src = ["--urdf", "builtin:toybot"]
    # a non-URDF file: one line naming the parser's reason, no yourdfpy log lines on stderr
    _one_line_error(capsys, ["model", "info", "--urdf", str(png)], "cannot parse URDF: Start tag expected")
    _one_line_error(capsys, ["model", "mask", *src, "--out", str(tmp_path / "m.png"), "--size", "0x0"], "--size")
    _one_line_error(capsys, ["model", "mask", *src, "--out", str(tmp_path / "m.png"), "--size=-640x480"], "--size")
    _one_line_error(capsys, ["model", "mask", *src, "--out", str(tmp_path / "m.png"), "--focal=-5"], "--focal")
    _one_line_error(capsys, ["model", "mask", *src, "--out", str(tmp_path / "m.txt")], "m.txt")
    _one_line_error(capsys, ["model", "mask", *src, "--out", str(tmp_path)], str(tmp_path))
    assert not (tmp_path / "m.png").exists()
    _one_line_error(capsys, ["model", "export", *src, "--out", str(tmp_path / "ds"), "--obj-id", "0"], "--obj-id")
    assert not (tmp_path / "ds" / "models" / "obj_000000.ply").exists()
    # a models_info.json of the wrong type: refused before the PLY is replaced
    models = tmp_path / "ds2" / "models"
    models.mkdir(parents=True)
    (models / "models_info.json").write_text("[1, 2]\n")
    _one_line_error(capsys, ["model", "export", *src, "--out", str(tmp_path / "ds2")], "models_info.json")
    assert not (models / "obj_000001.ply").exists()
    assert (models / "models_info.json").read_text() == "[1, 2]\n"
