"""Synthetic robot-arm world: a jig on a simulated GP7-like arm filmed by a fixed camera.

``mocap-gt synth arm --out DIR`` writes (all poses exact, metres)::

    DIR/camchain.yaml          true camera (640 x 480 pinhole-radtan, see default_world)
    DIR/robot.yaml             the robot (copy of the shipped nominal GP7)
    DIR/jig.stl                the object mesh [m]; DIR/jig_tags.yaml: rig with the tag on the jig
    DIR/target.yaml            Kalibr target fixed on the end-effector for the hand-eye recording
                               (aprilgrid; --target checkerboard for a checkerboard)
    DIR/handeye/images/, DIR/handeye/poses.csv      hand-eye recording (random poses, target seen)
    DIR/session/images/, DIR/session/poses.csv, DIR/session/plan.csv   the jig along the plan
    DIR/first_pose.yaml        exact T_cam_obj of session frame 0
    DIR/gt.json                {"T_cam_base", "T_ee_target", "T_ee_obj": 16 floats row-major [m],
                                "session": {im_id: T_cam_obj}, "handeye": {im_id: T_cam_target}}

Both recordings run through the real collection loop (mocap_gt.arm.driver.collect) on the
simulated arm and camera. Session frame 0 is a reference pose (axes 4-6 at 0, the jig and its
tag facing the camera) put before the plan, where a first pose is easy to annotate.
"""
from __future__ import annotations

# Imports inside the functions on purpose: ``mocap-gt synth`` imports this module at start-up
# (for its ``add_arguments``) and the renderer/arm modules would add seconds to every command.
from pathlib import Path

import numpy as np

from ..core.errors import InputError

JIG_STL = Path(__file__).resolve().parents[1] / "data" / "jig" / "jig.stl"
JIG_TAG_ID = 0
JIG_TAG_SIZE = 0.04                                   # [m] outer edge of the black border
# the tag sticker on the plate's top face (z = 15 mm), 0.2 mm thick so it is in front of the face
T_OBJ_TAG = np.array([[1, 0, 0, -0.015], [0, 1, 0, 0.0], [0, 0, 1, 0.0152], [0, 0, 0, 1.0]])
COARSE_RANGES = ((-40_000, 40_000, 20_000), (-40_000, 60_000, 25_000), (0, 100_000, 50_000))


def make_jig_mesh():
    """The built-in L-shaped jig (trimesh.Trimesh, metres): base plate 120 x 80 x 15 mm on z = 0,
    an upright 15 x 80 x 95 mm at its -x end and a pin (r 10 mm, 40 mm) at x = +40 mm.
    Object frame: origin at the centre of the plate's bottom face, z up out of the plate."""
    import trimesh
    plate = trimesh.creation.box((0.12, 0.08, 0.015))
    plate.apply_translation((0, 0, 0.0075))
    upright = trimesh.creation.box((0.015, 0.08, 0.095))
    upright.apply_translation((-0.0525, 0, 0.015 + 0.0475))
    pin = trimesh.creation.cylinder(radius=0.01, height=0.04, sections=24)
    pin.apply_translation((0.04, 0, 0.015 + 0.02))
    return trimesh.util.concatenate([plate, upright, pin])


def jig_mesh_path() -> Path:
    """Path of the shipped jig STL (make_jig_mesh() exported; a test checks they agree)."""
    if not JIG_STL.exists():
        raise InputError("package data missing (reinstall mocap-gt)", file=JIG_STL)
    return JIG_STL




def default_world():
    """The fixed geometry of the synthetic world: (camera, T_cam_base, T_ee_obj, T_ee_target).

    camera: 640 x 480 pinhole-radtan (f = 650 px, mild barrel distortion), 0.5 m from the flange
    at home; T_ee_obj: the jig on the flange (turned 25 deg, offset a few mm); T_ee_target: the
    aprilgrid centred on the flange, 10 mm in front of it, turned by 10 deg and tilted by 3 deg."""
    from scipy.spatial.transform import Rotation

    from ..core.camera import Camera
    from ..core.geometry import invert, look_at, make_T
    camera = Camera("pinhole-radtan", (650.0, 650.0, 319.5, 239.5), (-0.08, 0.03, 2e-4, -1e-4), (640, 480))
    T_cam_base = invert(look_at((1.08, 0.16, 0.93), (0.62, 0.0, 0.81), up=(0.0, 0.0, 1.0)))
    T_ee_obj = make_T(Rotation.from_euler("z", 25, degrees=True).as_matrix(), (0.005, -0.004, 0.002))
    # (the aprilgrid's centre; render_arm_recording re-centres other targets)
    T_ee_target = make_T(Rotation.from_euler("zx", [10, 3], degrees=True).as_matrix(), (0, 0, 0.01)) \
        @ make_T(np.eye(3), -target_centre(grid_target()))
    return camera, T_cam_base, T_ee_obj, T_ee_target


def _handeye_plan(robot, n, rng, camera, T_cam_base, T_ee_target, target):
    """Random pulse targets near home where the whole aprilgrid is in the image, facing the camera."""
    from ..core.geometry import transform_points

    corners = _target_points(target)
    spread_deg = np.array([6, 5, 5, 30, 30, 40])
    size = np.array(camera.resolution)
    plan = []
    for _ in range(200 * n):
        q = rng.uniform(-1, 1, 6) * spread_deg
        pulses = np.asarray(robot.home_pulses) + np.rint(q * np.asarray(robot.pulses_per_degree)).astype(np.int64)
        T = T_cam_base @ robot.forward(pulses) @ T_ee_target
        p = transform_points(T, corners)
        if np.any(p[:, 2] < 0.2):
            continue
        uv, ok = camera.project(p)
        view = -T[:3, 3] / np.linalg.norm(T[:3, 3])
        if ok.all() and np.all((uv > 15) & (uv < size - 16)) and T[:3, 2] @ view > 0.55:
            plan.append(pulses)
            if len(plan) == n:
                return np.asarray(plan)
    raise InputError("could not find hand-eye poses with the whole target in view")


def _flat(T):
    return [float(v) for v in np.asarray(T).reshape(-1)]


def jig_items():
    """(patches, meshes) of the jig on the end-effector (T_ee_obj of default_world()): the mesh and
    its tag (a decal on the plate, with a white quiet zone of one cell)."""
    from .render import Mesh, Patch
    from .textures import UniformTexture, tag_texture
    T_ee_obj = default_world()[2]
    mesh = make_jig_mesh()
    q = JIG_TAG_SIZE / 2 + JIG_TAG_SIZE / 8
    T_ee_tag = T_ee_obj @ T_OBJ_TAG
    patches = [(Patch(UniformTexture((-q, q, -q, q), 0.9), "quiet", depth_bias=5e-4), T_ee_tag),
               (Patch(tag_texture(JIG_TAG_ID, JIG_TAG_SIZE), "tag", depth_bias=1e-3), T_ee_tag)]
    meshes = [(Mesh.from_arrays(np.asarray(mesh.vertices), np.asarray(mesh.faces), 0.6), T_ee_obj)]
    return patches, meshes


def write_world_files(out: str | Path, target_kind: str = "aprilgrid"):
    """camchain.yaml, robot.yaml, jig.stl, jig_tags.yaml, target.yaml of the synthetic world into out."""
    import shutil

    from ..arm.robot import load_robot
    from ..io.kalibr import write_camchain, write_target
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(load_robot().path, out / "robot.yaml")
    write_camchain(out / "camchain.yaml", default_world()[0])
    shutil.copyfile(jig_mesh_path(), out / "jig.stl")
    write_target(grid_target(target_kind), out / "target.yaml")
    t = T_OBJ_TAG[:3, 3]
    (out / "jig_tags.yaml").write_text(
        "# the AprilTag glued on the jig's plate (tag frame = object axes), for --first-from-tags\n"
        f"tag_family: tag36h11\ntags:\n  - {{id: {JIG_TAG_ID}, size: {JIG_TAG_SIZE}, "
        f"x: {t[0]}, y: {t[1]}, z: {t[2]}, qw: 1.0, qx: 0.0, qy: 0.0, qz: 0.0}}\n")


def grid_target(kind: str = "aprilgrid"):
    """The target of the hand-eye recording: an aprilgrid of 4 x 5 tags of 30 mm, spacing 0.3, or
    a checkerboard of 6 x 8 inner corners, 20 mm squares."""
    from ..io.kalibr import AprilGridTarget, CheckerboardTarget
    if kind == "aprilgrid":
        return AprilGridTarget(4, 5, 0.03, 0.3)
    if kind == "checkerboard":
        return CheckerboardTarget(6, 8, 0.02, 0.02)
    raise InputError(f"unknown target kind '{kind}' (aprilgrid or checkerboard)")


def _target_points(target) -> np.ndarray:
    """All (N, 3) [m] points of a target in its frame (aprilgrid: every tag's corners)."""
    pts = target.object_points()
    return np.concatenate(list(pts.values())) if isinstance(pts, dict) else np.asarray(pts)


def target_centre(target) -> np.ndarray:
    """Centre (3,) [m] of the target's points in its frame."""
    pts = _target_points(target)
    return (pts.min(0) + pts.max(0)) / 2.0


def simulate_session(plan: np.ndarray, out: str | Path, *, noise: float = 1.0, seed: int = 1,
                     progress: bool = True) -> dict:
    """Run the collection loop on the simulated arm + camera filming the jig along ``plan``
    (N, 6) [pulses] into out/images, out/poses.csv; writes out/first_pose.yaml (exact pose of
    frame 0) and returns {im_id: T_cam_obj exact (4, 4)}."""
    from ..arm.driver import collect
    from ..arm.label import write_first_pose
    from ..arm.robot import load_robot
    from .arm_sim import SimArm, SimCamera
    out = Path(out)
    robot = load_robot()
    camera, T_cam_base, T_ee_obj, _ = default_world()
    arm = SimArm(robot)
    patches, meshes = jig_items()
    res = collect(arm, SimCamera(arm, camera, T_cam_base, patches, meshes, noise=noise, seed=seed),
                  plan, out, progress=progress)
    exact = {i: T_cam_base @ robot.forward(plan[i]) @ T_ee_obj for i in range(len(plan)) if i not in res.skipped}
    first = min(exact)
    write_first_pose(out / "first_pose.yaml", exact[first], im_id=first)
    from ..io.bop import save_json
    save_json(out / "gt.json", {"T_cam_base": _flat(T_cam_base), "T_ee_obj": _flat(T_ee_obj),
                                "session": {str(i): _flat(T) for i, T in exact.items()}}, int_keys_sorted=False)
    return exact


def render_arm_recording(out: str | Path, *, ranges=COARSE_RANGES, n_handeye: int = 20, seed: int = 0,
                         noise: float = 1.0, target_kind: str = "aprilgrid", progress: bool = True) -> dict:
    """Render the synthetic arm world into ``out`` (layout in the module docstring). Returns gt."""
    import shutil

    from ..arm.driver import collect
    from ..arm.plan import make_plan, write_plan
    from ..arm.robot import load_robot
    from ..core.geometry import make_T
    from ..io.bop import save_json
    from .arm_sim import SimArm, SimCamera
    from .render import Patch
    from .textures import AprilGridTexture, CheckerboardTexture
    out = Path(out)
    write_world_files(out, target_kind)
    rng = np.random.default_rng(seed)
    robot = load_robot()
    camera, T_cam_base, T_ee_obj, T_ee_target = default_world()
    size = camera.resolution
    target = grid_target(target_kind)
    if target_kind == "aprilgrid":
        grid = Patch(AprilGridTexture(target.tag_rows, target.tag_cols, target.tag_size, target.tag_spacing,
                                      margin=0.01), "aprilgrid")
    else:
        grid = Patch(CheckerboardTexture(target.rows, target.cols, target.row_spacing, target.col_spacing),
                     "checkerboard")
        T_ee_target = T_ee_target @ make_T(np.eye(3), target_centre(grid_target()) - target_centre(target))
    arm = SimArm(robot)
    he_plan = _handeye_plan(robot, n_handeye, rng, camera, T_cam_base, T_ee_target, target)
    collect(arm, SimCamera(arm, camera, T_cam_base, [(grid, T_ee_target)], noise=noise, seed=seed),
            he_plan, out / "handeye", progress=progress)
    write_plan(out / "handeye" / "plan.csv", he_plan)
    home = np.asarray(robot.home_pulses)
    plan = np.concatenate([home[None], make_plan(home, ranges)])
    write_plan(out / "session" / "plan.csv", plan)
    exact = simulate_session(plan, out / "session", noise=noise, seed=seed + 1, progress=progress)
    shutil.move(str(out / "session" / "first_pose.yaml"), str(out / "first_pose.yaml"))
    gt = {"camera": "camchain.yaml", "resolution": list(size),
          "T_cam_base": _flat(T_cam_base), "T_ee_target": _flat(T_ee_target), "T_ee_obj": _flat(T_ee_obj),
          "session": {str(i): _flat(T) for i, T in exact.items()},
          "handeye": {str(i): _flat(T_cam_base @ robot.forward(p) @ T_ee_target) for i, p in enumerate(he_plan)},
          "noise_grey_levels": noise, "seed": seed}
    save_json(out / "gt.json", gt, int_keys_sorted=False)
    return gt


def add_arguments(parser):
    parser.add_argument("--out", required=True, help="output folder")
    for a, (s0, s1, st) in zip((4, 5, 6), COARSE_RANGES):
        parser.add_argument(f"--axis{a}", type=int, nargs=3, default=[s0, s1, st], metavar=("START", "STOP", "STEP"),
                            help=f"axis {a} sweep of the session plan [pulses] (default: {s0} {s1} {st}; "
                                 "the original work's finer plan: see `mocap-gt arm plan`)")
    parser.add_argument("--handeye-poses", type=int, default=20, help="poses of the hand-eye recording (default 20)")
    parser.add_argument("--target", choices=("aprilgrid", "checkerboard"), default="aprilgrid",
                        help="hand-eye target on the end-effector (default aprilgrid: 4 x 5 tags of 30 mm; "
                             "checkerboard: 6 x 8 inner corners, 20 mm)")
    parser.add_argument("--noise", type=float, default=1.0, help="image noise std [grey levels] (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")


def run(args) -> int:
    import sys
    for a, (start, stop, step) in zip((4, 5, 6), (args.axis4, args.axis5, args.axis6)):
        if step <= 0 or stop < start:
            raise InputError(f"expected START <= STOP and STEP > 0 [pulses], got {start} {stop} {step}",
                             key=f"--axis{a}")
    if args.handeye_poses < 3:
        raise InputError(f"hand-eye calibration needs at least 3 poses, got {args.handeye_poses}",
                         key="--handeye-poses")
    if not args.noise >= 0:
        raise InputError(f"image noise std must be >= 0 [grey levels], got {args.noise}", key="--noise")
    gt = render_arm_recording(args.out, ranges=(args.axis4, args.axis5, args.axis6), n_handeye=args.handeye_poses,
                              seed=args.seed, noise=args.noise, target_kind=args.target,
                              progress=sys.stderr.isatty())
    print(f"wrote {args.out}: {len(gt['handeye'])} hand-eye images, {len(gt['session'])} session images")
    return 0
