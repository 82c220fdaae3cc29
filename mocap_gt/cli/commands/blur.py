"""Blur the marker assembly (tag cube + shaft) out of labelled frames.

Each frame's label (T_cam_object) projects the cube (box of the rig's cube edge and the tags'
extent) and the rig's shaft into the frame's camera (scene_camera.json cam_K; frames are rectified
pinhole); that region, grown by --margin pixels, is blurred (strong Gaussian) or inpainted.

INPUT is a dataset scene (DATASET/<split>/<scene>) or a whole dataset (every scene). The output
is a dataset under --out mirroring <split>/<scene>, with models/ and root target lists copied.
The input is never modified unless --in-place. Blurred frames are written as PNG (lossless): outside
the region the pixels equal the decoded input, also for JPG input; frames needing no change are
copied byte for byte. Frames without a label are listed in the summary and, by --unlabelled,
dropped (default), blurred entirely (full) or copied unchanged (copy). Several objects (--rig
once per object): every object's marker is blurred; a frame where one of them is unlabelled
counts as unlabelled (its marker may be in view).
A summary is written to OUT/blur_report.json and printed.

INPUT may also be a raw video with --labels (a gt.json-like file {"camera": camchain, "frames":
[{"index", "T_cam_object"}]} or a dataset scene folder) and the video's camera (--camchain, or the
labels file's "camera" key); distortion is handled. The output OUT/<name>_blurred.mp4 is
re-encoded H.264 (lossy, so outside pixels are close to but not byte-identical with the input);
unlabelled frames are blurred entirely (--unlabelled full, default) or copied (copy).
"""
from __future__ import annotations

from pathlib import Path


def add_arguments(p):
    p.add_argument("input", type=Path, help="dataset scene folder (has scene_gt.json) or dataset folder")
    p.add_argument("--rig", type=Path, required=True, action="append",
                   help="rig YAML (tags, cube edge, shaft); a dataset of several objects: once per "
                        "object in obj_id order (as given to process)")
    p.add_argument("--out", type=Path, default=None, help="output dataset folder (required unless --in-place)")
    p.add_argument("--in-place", action="store_true", help="overwrite the input images (each atomically)")
    p.add_argument("--margin", type=int, default=8, help="grow the region by this many pixels [px] (default 8)")
    p.add_argument("--method", choices=("gaussian", "inpaint"), default="gaussian",
                   help="gaussian: blur, sigma = region size / 5 px (default); inpaint: cv2.inpaint (Telea)")
    p.add_argument("--unlabelled", choices=("drop", "full", "copy"), default=None,
                   help="frames without a label: leave out (default for scenes), blur the whole frame "
                        "(default for videos), or copy unchanged")
    p.add_argument("--verify", action="store_true",
                   help="run the tag detector on every output frame; exit 4 if a rig tag still decodes")
    p.add_argument("--labels", type=Path, default=None, help="video mode: gt.json-like labels or scene folder")
    p.add_argument("--camchain", type=Path, default=None, help="video mode: Kalibr camchain YAML of the video")


def run(args) -> int:
    import sys

    from ...tools import blur
    from ...io import bop
    from ...core.errors import InputError
    from ...marker.rig import load_rig

    if args.in_place == (args.out is not None):
        raise InputError("give exactly one of --out DIR or --in-place", key="--out")
    rigs = [load_rig(r) for r in args.rig]
    rig = rigs[0] if len(rigs) == 1 else rigs
    src = args.input
    if src.is_file():
        if len(rigs) > 1:
            raise InputError("a video input takes one --rig (its labels are one object's)", key="--rig")
        return _run_video(args, rig)
    if args.labels is not None or args.camchain is not None:
        raise InputError("--labels/--camchain are for a video input", key="--labels")
    args.unlabelled = args.unlabelled or "drop"
    if (src / "scene_gt.json").exists():
        scenes, dataset = [src], src.parent.parent
    elif src.is_dir():
        scenes, dataset = bop.list_scenes(src), src
        if not scenes:
            raise InputError("no dataset scenes (folders with scene_gt.json) found", file=src)
    else:
        raise InputError("not a dataset scene or dataset folder", file=src)
    if args.out is not None:
        if args.out.resolve() == dataset.resolve():
            raise InputError("--out is the input dataset; use --in-place to overwrite", file=args.out)
        for sd in scenes:
            o = args.out / sd.parent.name / sd.name
            if o.exists():
                raise InputError("output scene exists already", file=o)
    reports = []
    for sd in scenes:
        out_sd = None if args.in_place else args.out / sd.parent.name / sd.name
        s = blur.blur_scene(sd, rig, out_sd, margin_px=args.margin, method=args.method,
                            unlabelled=args.unlabelled, progress=sys.stderr.isatty(), verify=args.verify)
        reports.append(s.to_dict())
        print(f"{sd}: {len(s.blurred)} blurred, {len(s.out_of_view)} marker out of view (copied), "
              f"{len(s.unlabelled)} unlabelled ({s.unlabelled_policy})")
    out_root = dataset if args.in_place else args.out
    if not args.in_place:
        blur.copy_dataset_files(dataset, args.out)
    n_unl = blur.write_dataset_report(out_root / "blur_report.json",
                                      args.rig[0] if len(args.rig) == 1 else [str(r) for r in args.rig], args.method, args.margin,
                                      reports)["n_unlabelled"]
    print(f"unlabelled frames: {n_unl}" + (" (listed in blur_report.json)" if n_unl else ""))
    still = [(r["scene"], d["im_id"]) for r in reports for d in r["still_detected"]]
    if still:
        from ...core.errors import ProcessingError
        raise ProcessingError(f"{len(still)} output frames still show a decodable rig tag (first: "
                              f"{still[0][0]} frame {still[0][1]}); listed in {out_root / 'blur_report.json'}")
    return 0


def _run_video(args, rig) -> int:
    import sys

    from ...tools import blur
    from ...io import bop
    from ...core.errors import InputError
    from ...io.kalibr import read_camchain
    from ...tools.laser import load_labels

    if args.in_place:
        raise InputError("--in-place is not supported for a video (write to --out)", key="--in-place")
    if args.labels is None:
        raise InputError("a video input needs --labels (gt.json-like file or scene folder)", key="--labels")
    labels = load_labels(args.labels)
    cam_path = args.camchain
    if cam_path is None and args.labels.is_file():
        ref = bop.load_json(args.labels, keys_to_int=False).get("camera")
        if isinstance(ref, str):
            cam_path = args.labels.parent / ref
    if cam_path is None:
        raise InputError("no camera for the video: pass --camchain", key="--camchain")
    camera = read_camchain(cam_path)
    out_video = args.out / f"{args.input.stem}_blurred.mp4"
    s = blur.blur_video(args.input, labels.poses, camera, rig, out_video, margin_px=args.margin,
                        method=args.method, unlabelled=args.unlabelled or "full",
                        progress=sys.stderr.isatty())
    bop.save_json(args.out / "blur_report.json", {"rig": str(args.rig[0]), "labels": str(args.labels),
                  "camera": str(cam_path), **s.to_dict()}, int_keys_sorted=False)
    print(f"{args.input}: {len(s.blurred)} blurred, {len(s.out_of_view)} marker out of view, "
          f"{len(s.unlabelled)} unlabelled ({s.unlabelled_policy}) -> {out_video}")
    return 0
