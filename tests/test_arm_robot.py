"""Robot YAML, forward kinematics and controller pose logs (Euler conventions, matrices, pulses)."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocap_gt.arm.robot import euler_matrix, load_robot, matrix_to_euler, read_pose_log, write_pose_log
from mocap_gt.core.errors import ConfigError, InputError


def Rx(a):
    c, s = np.cos(np.radians(a)), np.sin(np.radians(a))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def Ry(a):
    c, s = np.cos(np.radians(a)), np.sin(np.radians(a))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def Rz(a):
    c, s = np.cos(np.radians(a)), np.sin(np.radians(a))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_euler_default_is_zyx_formula():
    rx, ry, rz = 12.0, -35.0, 140.0
    assert np.allclose(euler_matrix([rx, ry, rz]), Rz(rz) @ Ry(ry) @ Rx(rx))
    assert np.allclose(euler_matrix([rx, ry, rz], "XYZ"), Rx(rx) @ Ry(ry) @ Rz(rz))
    assert np.allclose(euler_matrix([rx, ry, rz], "zyx"), Rx(rx) @ Ry(ry) @ Rz(rz))
    assert np.allclose(euler_matrix([rx, ry, rz], "xyz"), Rz(rz) @ Ry(ry) @ Rx(rx))
    for seq in ("ZYX", "XYZ", "zxy"):
        R = Rotation.random(5, random_state=1).as_matrix()
        assert np.allclose(euler_matrix(matrix_to_euler(R, seq), seq), R)
    with pytest.raises(InputError):
        euler_matrix([0, 0, 0], "ZZX")
    with pytest.raises(InputError):
        euler_matrix([0, 0, 0], "ZyX")


def test_gp7_forward_kinematics_home():
    robot = load_robot()
    T = robot.forward([0] * 6)
    # stretched GP7-like arm: base 330 mm, S-L offset 40, L arm 445, U offset 40, U-B 440, flange 80 [mm]
    assert np.allclose(T[:3, 3], [0.040 + 0.440 + 0.080, 0.0, 0.330 + 0.445 + 0.040], atol=1e-9)
    assert np.allclose(T[:3, 2], [1, 0, 0], atol=1e-9)  # tool axis forward
    # axis 6 turns about the tool axis only
    T6 = robot.forward([0, 0, 0, 0, 0, int(90 * robot.pulses_per_degree[5])])
    assert np.allclose(T6[:3, 3], T[:3, 3]) and np.allclose(T6[:3, 2], T[:3, 2])
    assert np.isclose(np.degrees(np.arccos(np.clip(T6[:3, 0] @ T[:3, 0], -1, 1))), 90.0)
    assert np.allclose(robot.pulses_to_rad(robot.rad_to_pulses([0.1] * 6)), 0.1, atol=1e-3)


def test_pose_log_round_trip_cartesian_and_pulses(tmp_path):
    robot = load_robot()
    rng = np.random.default_rng(3)
    pulses = rng.integers(-30000, 30000, (8, 6))
    T = robot.forward(pulses)
    write_pose_log(tmp_path / "log.csv", T, im_ids=range(10, 18), images=[f"{i}.png" for i in range(8)],
                   pulses=pulses)
    log = read_pose_log(tmp_path / "log.csv")
    assert log.im_ids == tuple(range(10, 18)) and log.images[0] == "0.png"
    # controller precision: 0.001 mm, 0.0001 deg
    assert np.max(np.abs(log.T_base_ee[:, :3, 3] - T[:, :3, 3])) < 1e-6
    ang = [np.degrees(np.arccos(np.clip((np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2, -1, 1)))
           for a, b in zip(log.T_base_ee, T)]
    assert max(ang) < 3e-4
    assert np.array_equal(log.pulses, pulses)
    # a pulse-only log goes through the DH model
    lines = (tmp_path / "log.csv").read_text().splitlines()
    head = lines[1].split(",")
    keep = [head.index(c) for c in ("im_id", "a1", "a2", "a3", "a4", "a5", "a6")]
    (tmp_path / "pulses.csv").write_text("\n".join(",".join(l.split(",")[k] for k in keep) for l in lines[1:]))
    with pytest.raises(InputError, match="robot YAML"):
        read_pose_log(tmp_path / "pulses.csv")
    plog = read_pose_log(tmp_path / "pulses.csv", robot=robot)
    assert np.allclose(plog.T_base_ee, T)


def test_pose_log_other_euler_and_matrix(tmp_path):
    R = Rx(10) @ Ry(20) @ Rz(30)
    (tmp_path / "xyz.csv").write_text("x,y,z,rx,ry,rz\n100,200,300,10,20,30\n")
    log = read_pose_log(tmp_path / "xyz.csv", euler="XYZ")
    assert np.allclose(log.T_base_ee[0, :3, :3], R) and np.allclose(log.T_base_ee[0, :3, 3], [0.1, 0.2, 0.3])
    assert log.im_ids == (0,)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [100, 200, 300]  # mm in the log
    cols = ",".join(f"t{r}{c}" for r in range(4) for c in range(4))
    (tmp_path / "m.csv").write_text(f"im_id,{cols}\n5," + ",".join(repr(float(v)) for v in T.reshape(-1)) + "\n")
    log = read_pose_log(tmp_path / "m.csv")
    assert log.im_ids == (5,) and np.allclose(log.T_base_ee[0, :3, 3], [0.1, 0.2, 0.3])
    T[0, 0] = 2.0
    (tmp_path / "bad.csv").write_text(f"{cols}\n" + ",".join(repr(float(v)) for v in T.reshape(-1)) + "\n")
    with pytest.raises(InputError, match="rigid"):
        read_pose_log(tmp_path / "bad.csv")


def test_pose_log_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_pose_log(tmp_path / "none.csv")
    (tmp_path / "a.csv").write_text("x,y,z\n1,2,3\n")
    with pytest.raises(InputError, match="columns"):
        read_pose_log(tmp_path / "a.csv")
    (tmp_path / "b.csv").write_text("# comment\nx,y,z,rx,ry,rz\n1,2,3,0,0,0\n1,2,nan,0,0,0\n")
    with pytest.raises(InputError, match=r"b.csv:3"):
        read_pose_log(tmp_path / "b.csv")
    (tmp_path / "c.csv").write_text("im_id,x,y,z,rx,ry,rz\n1,2,3,0,0,0,0\n1,2,3,0,0,0,0\n")
    with pytest.raises(InputError, match="duplicate"):
        read_pose_log(tmp_path / "c.csv")


def test_robot_yaml_errors(tmp_path):
    p = tmp_path / "r.yaml"
    p.write_text("pulses_per_degree: [1, 2, 3]\n")
    with pytest.raises(ConfigError, match="pulses_per_degree"):
        load_robot(p)
    p.write_text("pulses_per_degree: [1, 1, 1, 1, 1, 0]\n")
    with pytest.raises(ConfigError, match="non-zero"):
        load_robot(p)
    p.write_text("pulses_per_degree: [1, 1, 1, 1, 1, 1]\ndh: [{a: 1}]\n")
    with pytest.raises(ConfigError, match="dh"):
        load_robot(p)
    p.write_text("pulses_per_degree: [1, 1, 1, 1, 1, 1]\n")
    r = load_robot(p)
    assert r.dh is None and r.home_pulses == (0,) * 6
    with pytest.raises(ConfigError, match="dh"):
        r.forward([0] * 6)
