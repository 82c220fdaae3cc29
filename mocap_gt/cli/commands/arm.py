"""Robot-arm labeller: an object fixed on a 6-axis arm's end-effector, filmed by a fixed camera.

  plan      joint targets [motor pulses]: axes 4 (outer), 5, 6 (inner) swept, axes 1-3 at home
  handeye   eye-to-hand calibration: T_cam_base and T_ee_target from target images + robot poses
  label     object pose in every image -> BOP dataset (same layout as `mocap-gt process`)
  collect   run the collection loop (plan -> move -> capture -> record) on a driver (--sim: simulator)

Units: robot logs x, y, z [mm] and rx, ry, rz [deg] (default R = Rz(rz) @ Ry(ry) @ Rx(rx), the
z-y-x convention of the original work; --euler for other controllers); YAML/JSON poses in metres;
BOP files in millimetres.
"""
from __future__ import annotations

import argparse

from ...arm.plan import DEFAULT_RANGES


class _Fmt(argparse.ArgumentDefaultsHelpFormatter):
    """Shows defaults, except None/False and where the help already names the default."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False or "default" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


def _add_log_args(p):
    p.add_argument("--poses", required=True, help="robot pose log CSV (x,y,z [mm], rx,ry,rz [deg]; or t00..t33 "
                   "with translation [mm]; or a1..a6 [pulses] with --robot)")
    p.add_argument("--euler", default="ZYX", help="Euler sequence of rx,ry,rz in scipy notation, letters name the "
                   "angles; upper case intrinsic (default ZYX: R = Rz(rz) @ Ry(ry) @ Rx(rx))")
    p.add_argument("--robot", default=None, help="robot YAML (pulse-to-degree factors, DH table; default: the "
                   "shipped nominal GP7)")


def add_arguments(parser):
    sub = parser.add_subparsers(dest="arm_command", metavar="SUBCOMMAND")
    sub.required = True
    fmt = _Fmt

    p = sub.add_parser("plan", help="write the joint-space plan CSV", formatter_class=fmt,
                       description="Nested sweeps of axes 4 (outer), 5 and 6 (inner) [motor pulses]; stop "
                                   "values are included when a step lands on them; axes 1-3 held at --home.")
    for a, (s0, s1, st) in zip((4, 5, 6), DEFAULT_RANGES):
        p.add_argument(f"--axis{a}", type=int, nargs=3, default=[s0, s1, st], metavar=("START", "STOP", "STEP"),
                       help=f"axis {a} sweep [pulses]")
    p.add_argument("--home", type=int, nargs=3, default=None, metavar=("A1", "A2", "A3"),
                   help="axes 1-3 [pulses] (default: the robot YAML's home_pulses)")
    p.add_argument("--robot", default=None, help="robot YAML (default: shipped nominal GP7)")
    p.add_argument("--out", required=True, help="plan CSV to write (columns step,a1..a6)")

    p = sub.add_parser("handeye", help="eye-to-hand calibration", formatter_class=fmt,
                       description="Camera fixed, target on the end-effector. Target poses from the images "
                                   "(--images, --camchain, --target) or a CSV (--target-poses); estimates "
                                   "T_cam_base and T_ee_target, refined on reprojection (images) or pose "
                                   "residuals, rejects outlier poses, writes YAML (metres).")
    _add_log_args(p)
    p.add_argument("--images", help="folder of the target images (named by the log's image column or <im_id>.png)")
    p.add_argument("--camchain", help="Kalibr camchain YAML of the camera (with --images)")
    p.add_argument("--target", help="Kalibr target YAML, aprilgrid or checkerboard (with --images)")
    p.add_argument("--target-poses", help="CSV im_id + t00..t33 or x,y,z,qw,qx,qy,qz of the target in the camera [m]")
    p.add_argument("--no-reject", action="store_true", help="keep every pose (no outlier rejection)")
    p.add_argument("--out", required=True, help="hand-eye YAML to write")

    p = sub.add_parser("label", help="label a session into a BOP dataset", formatter_class=fmt,
                       description="T_ee_obj = inv(T_cam_base @ T_base_ee_0) @ T_cam_obj_0 once, then "
                                   "T_cam_obj_i = T_cam_base @ T_base_ee_i @ T_ee_obj for every image.")
    _add_log_args(p)
    p.add_argument("--images", required=True, help="folder of the session images")
    p.add_argument("--camchain", required=True, help="Kalibr camchain YAML of the camera")
    p.add_argument("--handeye", required=True, help="hand-eye YAML (from `mocap-gt arm handeye`)")
    p.add_argument("--mesh", required=True, help="object mesh (STL/PLY/OBJ) in the object frame")
    p.add_argument("--mesh-units", choices=("m", "mm"), default="m", help="length unit of the mesh file")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--first-pose", help="YAML with the object pose T_cam_obj of the first frame [m] (any annotation tool)")
    g.add_argument("--first-from-tags", metavar="RIG", help="rig YAML of AprilTags fixed on the object: "
                   "their pose in the first frame gives T_cam_obj_0")
    p.add_argument("--first-im-id", type=int, default=None,
                   help="frame of the first pose (default: the YAML's im_id, else the log's first row)")
    p.add_argument("--dataset", required=True, help="dataset folder (created)")
    p.add_argument("--split", default="train", help="split folder")
    p.add_argument("--scene-id", type=int, default=0, help="scene number")
    p.add_argument("--image-format", choices=("png", "jpg"), default="png", help="rgb image format")

    p = sub.add_parser("collect", help="run the collection loop", formatter_class=fmt,
                       description="For every plan row: move_to(pulses), wait_until_arrived, read_pose, "
                                   "trigger the camera; writes OUT/images/<im_id>.png and OUT/poses.csv. "
                                   "--sim: simulated GP7-like arm + camera filming the jig of `synth arm` "
                                   "(also writes the world files and the exact first pose). --driver "
                                   "MODULE:FACTORY: FACTORY(options) returns (ArmDriver, CameraTrigger), see "
                                   "mocap_gt/arm/driver.py.")
    p.add_argument("--plan", required=True, help="plan CSV (from `mocap-gt arm plan`)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--sim", action="store_true", help="use the simulator")
    g.add_argument("--driver", help="MODULE:FACTORY of a real driver")
    p.add_argument("--driver-options", default="", help="string passed to the driver factory")
    p.add_argument("--timeout", type=float, default=30.0, help="wait per move [s]")
    p.add_argument("--settle", type=float, default=0.0, help="pause after arrival before the exposure [s]")
    p.add_argument("--noise", type=float, default=1.0, help="--sim image noise std [grey levels]")
    p.add_argument("--out", required=True, help="output folder")


def _progress():
    import sys
    return sys.stderr.isatty()


def run(args) -> int:
    return {"plan": _plan, "handeye": _handeye, "label": _label, "collect": _collect}[args.arm_command](args)


def _plan(args) -> int:
    from ...arm.plan import describe_plan, make_plan, write_plan
    from ...arm.robot import load_robot
    robot = load_robot(args.robot)
    home = list(robot.home_pulses)
    if args.home is not None:
        home[:3] = args.home
    plan = make_plan(home, (args.axis4, args.axis5, args.axis6))
    write_plan(args.out, plan)
    print(describe_plan(plan))
    print(f"wrote {args.out}")
    return 0


def _read_log(args):
    from ...arm.robot import load_robot, read_pose_log
    robot = load_robot(args.robot)
    return read_pose_log(args.poses, euler=args.euler, robot=robot)


def _handeye(args) -> int:
    from pathlib import Path

    import numpy as np

    from ...arm.handeye import MIN_POSES, handeye_summary, observe_target_images, read_target_pose_csv, solve_hand_eye, write_handeye_yaml
    from ...arm.label import image_path
    from ...core.errors import CalibrationError, InputError
    if Path(args.out).is_dir():  # before the (slow) calibration
        raise InputError("is a folder; give the hand-eye YAML file", file=args.out, key="--out")
    log = _read_log(args)
    pos = {i: k for k, i in enumerate(log.im_ids)}
    if args.target_poses:
        ids, A = read_target_pose_csv(args.target_poses)
        missing = [i for i in ids if i not in pos]
        if missing:
            raise InputError(f"im_id {missing[0]} of the target poses is not in the robot log", file=args.target_poses)
        B = log.T_base_ee[[pos[i] for i in ids]]
        res = solve_hand_eye(A, B, reject=not args.no_reject)
        meta = {"target_poses": str(args.target_poses)}
    else:
        if not (args.images and args.camchain and args.target):
            raise InputError("give --images, --camchain and --target, or --target-poses")
        from ...io.kalibr import read_target
        from ...io.kalibr import load_camera
        cam = load_camera(Path(args.camchain))
        target = read_target(args.target)
        paths = [image_path(Path(args.images), n, i) for i, n in zip(log.im_ids, log.images)]
        for p in paths:
            if not p.exists():
                raise InputError("image missing", file=p)
        idx, A, obs, _ = observe_target_images(paths, cam, target, progress=_progress())
        if len(idx) < MIN_POSES:
            raise CalibrationError(f"target found in {len(idx)} of {len(paths)} images (need >= {MIN_POSES})")
        ids = [log.im_ids[k] for k in idx]
        B = log.T_base_ee[idx]
        if not hasattr(target, "tag_rows"):  # checkerboard: corner order may be reversed per view
            from ...arm.handeye import unflip_checkerboard
            A, obs, flipped = unflip_checkerboard(A, B, target, obs)
            if flipped.any():
                print(f"checkerboard corner order reversed in {int(flipped.sum())} views: made consistent")
        res = solve_hand_eye(A, B, obs, focal=float(cam.K[0, 0]), reject=not args.no_reject)
        found = set(idx)
        meta = {"images": str(args.images), "camchain": str(args.camchain), "target": str(args.target),
                "images_without_target": [log.im_ids[k] for k in range(len(paths)) if k not in found]}
    meta.update({"poses": str(args.poses), "euler": args.euler})
    write_handeye_yaml(args.out, res, im_ids=ids, meta=meta)
    print(f"{'im_id':>6} {'inlier':>6} {'err_t [mm]':>10} {'err_r [deg]':>11}" +
          (" reproj [px]" if res.reproj_rms_px is not None else ""))
    for k, i in enumerate(ids):
        line = f"{i:>6} {'yes' if res.inliers[k] else 'NO':>6} {res.err_t[k] * 1000:10.3f} {np.rad2deg(res.err_r[k]):11.4f}"
        if res.reproj_rms_px is not None:
            line += f" {res.reproj_rms_px[k]:11.3f}"
        print(line)
    s = handeye_summary(res)
    print(f"{s['inliers']} of {s['poses']} poses kept; RMS {s['rms_err_t_mm']:.3f} mm, "
          f"{s['rms_err_r_deg']:.4f} deg; wrote {args.out}")
    return 0


def _label(args) -> int:
    from pathlib import Path

    from ...arm.handeye import read_handeye_yaml
    from ...arm.label import label_session, read_first_pose
    from ...robot.model import load_mesh_model
    from ...io.kalibr import load_camera
    from ...core.errors import InputError
    if args.scene_id < 0:
        raise InputError(f"scene number must be >= 0, got {args.scene_id}", key="--scene-id")
    if not args.split or Path(args.split).name != args.split or args.split in (".", ".."):
        raise InputError(f"split must be a folder name inside the dataset, got '{args.split}'",
                         key="--split")
    log = _read_log(args)
    T_cam_base, _ = read_handeye_yaml(args.handeye)
    cam = load_camera(Path(args.camchain))
    model = load_mesh_model(args.mesh, scale=0.001 if args.mesh_units == "mm" else 1.0)
    T0, first, rig = None, args.first_im_id, None
    if args.first_pose:
        yid, T0 = read_first_pose(args.first_pose)
        first = yid if first is None else first
    else:
        from ...marker.rig import load_rig
        rig = load_rig(args.first_from_tags)
    res = label_session(args.images, log, T_cam_base, model, cam, args.dataset, T_cam_obj_0=T0,
                        first_im_id=first, first_from_tags=rig, split=args.split, scene_id=args.scene_id,
                        image_ext=args.image_format, progress=_progress(),
                        source_meta={"poses_file": str(args.poses), "handeye_file": str(args.handeye),
                                     "mesh_file": str(args.mesh), "euler": args.euler})
    print(f"{res.n_labelled} of {res.n_frames} frames labelled (first pose: frame {res.first_im_id}); "
          f"wrote {res.scene_dir}" + (f"; {len(res.missing_images)} images missing" if res.missing_images else ""))
    return 0


def _collect(args) -> int:
    from ...arm.plan import read_plan
    from ...core.errors import InputError
    plan = read_plan(args.plan)
    for name, v in (("--timeout", args.timeout), ("--settle", args.settle), ("--noise", args.noise)):
        if not v >= 0:
            raise InputError(f"must be >= 0, got {v}", key=name)
    from pathlib import Path
    if (Path(args.out) / "poses.csv").exists():  # a collected session is not overwritten
        raise InputError("a session was collected here already (poses.csv); choose another --out",
                         file=args.out)
    if args.sim:
        from ...synth.arm import simulate_session, write_world_files
        write_world_files(args.out)
        exact = simulate_session(plan, args.out, noise=args.noise, progress=_progress())
        print(f"simulator: {len(exact)} of {len(plan)} targets captured; wrote {args.out}/images, "
              f"{args.out}/poses.csv, world files and first_pose.yaml (exact)")
        return 0
    import importlib

    from ...arm.driver import ArmDriver, CameraTrigger, collect
    mod_name, _, fac_name = args.driver.partition(":")
    try:
        factory = getattr(importlib.import_module(mod_name), fac_name)
    except (ImportError, AttributeError, ValueError) as e:
        raise InputError(f"cannot load driver factory '{args.driver}' ({e})", key="--driver") from None
    driver, camera = factory(args.driver_options)
    if not isinstance(driver, ArmDriver) or not isinstance(camera, CameraTrigger):
        raise InputError("driver factory must return (ArmDriver, CameraTrigger)", key="--driver")
    try:
        res = collect(driver, camera, plan, args.out, timeout_s=args.timeout, settle_s=args.settle,
                      progress=_progress())
    finally:
        driver.close()
    print(f"{res.n_captured} of {len(plan)} targets captured"
          + (f", {len(res.skipped)} not reached (steps {list(res.skipped)[:10]})" if res.skipped else "")
          + f"; wrote {res.pose_log}")
    return 0
