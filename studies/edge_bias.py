#!/usr/bin/env python
"""Signed size bias of tag corners on a controlled 2-D image (docs/decisions/accuracy-blur.md).

One factor at a time: a tag36h11 bitmap with a white quiet zone of ``quiet`` bits, beyond it a
surround of grey level ``outside`` (the neighbouring cube face or the background), warped by a
mild random homography, rendered by 8x super-sampling (exact area sampling), blurred by the lens
(Gaussian 0.6 px) and a straight motion of ``blur`` px (box kernel, random direction), 1.5 grey
levels of noise. Corners found by pupil (quad_decimate 1, refine_edges; -0.5 px) and refined by
``refine_tag_ecc`` (raw image, the rig's quiet zone); reported: the mean signed outward offset
of the corners from the tag centre [px] (> 0: the tag seen too big, the range too short) and the
median corner error [px], over ``--trials`` random poses per cell.

  python studies/edge_bias.py [--trials 20]
"""
from __future__ import annotations

import argparse
import itertools
from dataclasses import replace

import cv2
import numpy as np

from mocap_gt.tags.detect import pupil_detector
from mocap_gt.tags.family import tag36h11_bits
from mocap_gt.tags.refine import EccConfig, refine_tag_ecc

SS = 8          # super-sampling factor
FRACS = tuple(np.arange(9) / 8.0)   # candidate exposure / frame-interval ratios
WHITE, BLACK = 200.0, 30.0


def render(rng, tag_px: float, quiet: float, outside: float, blur: float, tag_id: int = 3,
           blur_dir: float | None = None):
    """(image uint8 (H, W), true corners (4, 2) [px, OpenCV centres, pupil order], motion (2,))."""
    bits = tag36h11_bits(tag_id)
    n = bits.shape[0]
    size = 4 * int(tag_px)
    # tag frame: bit units, the black square [0, n]^2, quiet zone [-quiet, n + quiet]^2
    ppb = tag_px / n
    c = size / 2.0
    src = np.array([[0, n], [n, n], [n, 0], [0, 0]], np.float64)     # BL, BR, TR, TL (y down)
    dst = (src - n / 2) * ppb + c + rng.uniform(-0.08, 0.08, (4, 2)) * tag_px + rng.uniform(-0.5, 0.5, 2)
    H = cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32))
    # hi-res pixel centres -> tag bit coordinates
    Hs = np.array([[SS, 0, SS / 2 - 0.5], [0, SS, SS / 2 - 0.5], [0, 0, 1.0]])  # lo-res -> hi-res
    Hi = np.linalg.inv(Hs @ H)
    ys, xs = np.mgrid[0:size * SS, 0:size * SS].astype(np.float64)
    p = np.stack([xs, ys, np.ones_like(xs)], -1) @ Hi.T
    u, v = p[..., 0] / p[..., 2], p[..., 1] / p[..., 2]
    img = np.full(u.shape, outside, np.float64)
    inq = (u >= -quiet) & (u < n + quiet) & (v >= -quiet) & (v < n + quiet)
    img[inq] = WHITE
    intag = (u >= 0) & (u < n) & (v >= 0) & (v < n)
    col = np.clip(np.floor(u).astype(int), 0, n - 1)
    row = np.clip(np.floor(v).astype(int), 0, n - 1)
    img[intag] = np.where(bits[row[intag], col[intag]], WHITE, BLACK)
    img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    motion = np.zeros(2)
    if blur > 0:
        ang = rng.uniform(0, np.pi) if blur_dir is None else blur_dir
        motion = blur * np.array([np.cos(ang), np.sin(ang)])
        k = int(np.ceil(blur)) * 2 + 3
        ker = np.zeros((k * SS, k * SS), np.float32)
        cc = k * SS / 2
        cv2.line(ker, (int(cc - motion[0] * SS / 2), int(cc - motion[1] * SS / 2)),
                 (int(cc + motion[0] * SS / 2), int(cc + motion[1] * SS / 2)), 1.0, 1)
        ker = cv2.resize(ker, (k, k), interpolation=cv2.INTER_AREA)
        img = cv2.filter2D(img, -1, ker / ker.sum(), borderType=cv2.BORDER_REPLICATE)
    img = img + rng.normal(0, 1.5, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), dst, motion


def outward(est, true):
    d = true - true.mean(0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return float(np.mean(np.sum((est - true) * d, 1)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--tag-px", default="40,80")
    ap.add_argument("--quiet", default="0.615,2")
    ap.add_argument("--outside", default="200,120,40")
    ap.add_argument("--blur", default="0,3,6")
    ap.add_argument("--ecc", default="", help="EccConfig overrides k=v;k=v for the ecc column")
    a = ap.parse_args(argv)
    det = pupil_detector(families="tag36h11", quad_decimate=1.0)
    bits = tag36h11_bits(3)
    over = {}
    for item in filter(None, a.ecc.split(";")):
        k, v = item.split("=")
        over[k] = type(getattr(EccConfig(), k))(v) if not isinstance(getattr(EccConfig(), k), str) else v
    print("tag px | quiet bits | outside | blur px || pupil outward / |err| || ecc outward / |err| (refused) || "
          "ecc + true motion || ecc + motion fitted from 2x the motion (fitted fraction)")
    for tag_px, quiet, outside, blur in itertools.product(
            [float(x) for x in a.tag_px.split(",")], [float(x) for x in a.quiet.split(",")],
            [float(x) for x in a.outside.split(",")], [float(x) for x in a.blur.split(",")]):
        rng = np.random.default_rng(0)
        po, pe, eo, ee, refused = [], [], [], [], 0
        mo, me, fo, fe, ff = [], [], [], [], []
        cfg = replace(EccConfig(quiet_bits=min(quiet, 1.0)), **over)
        if cfg.surround_bits > 0:
            cfg = replace(cfg, quiet_bits=quiet)
        for _ in range(a.trials):
            img, true, motion = render(rng, tag_px, quiet, outside, blur)
            ds = [d for d in det.detect(img) if d.tag_id == 3]
            if not ds:
                continue
            c = np.asarray(ds[0].corners, float) - 0.5
            po.append(outward(c, true))
            pe.append(np.median(np.linalg.norm(c - true, axis=1)))
            r = refine_tag_ecc(img, c, bits, config=cfg)
            if r is None:
                refused += 1
                continue
            eo.append(outward(r.corners_px, true))
            ee.append(np.median(np.linalg.norm(r.corners_px - true, axis=1)))
            for m, frs, o_, e_ in ((motion, None, mo, me), (2 * motion, FRACS, fo, fe)):
                r = refine_tag_ecc(img, c, bits, config=cfg, motion_px=m, exposure_fractions=frs)
                if r is not None:
                    o_.append(outward(r.corners_px, true))
                    e_.append(np.median(np.linalg.norm(r.corners_px - true, axis=1)))
                    if frs:
                        ff.append(r.exposure_frac)
        f = lambda x: f"{np.mean(x):+.3f}" if x else "-"
        g = lambda x: f"{np.median(x):.3f}" if x else "-"
        print(f"{tag_px:g} | {quiet:g} | {outside:g} | {blur:g} || {f(po)} / {g(pe)} ({len(po)}) || "
              f"{f(eo)} / {g(ee)} ({refused}) || {f(mo)} / {g(me)} || {f(fo)} / {g(fe)} ({g(ff)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
