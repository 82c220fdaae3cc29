#!/usr/bin/env python
"""PNG encoding time of output frames: mocap_gt.io.png.encode_png (ISA-L deflate) against
cv2.imencode (libpng + zlib) with its default and its fastest settings.

Frames: a 640x480 frame rendered by ``mocap-gt synth rig`` (rectified, as ``process`` writes it)
and, when ../shared/realdata is there, real photos resized to 640x480. Thread CPU time per
encode [ms] (median of --repeat runs) and the file size [kB]; every encoding is decoded and
compared with the input (lossless). Prints a Markdown table; --json writes it.

  python benchmarks/bench_png.py [--repeat 30] [--json png.json]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from mocap_gt.io.png import _LEVEL, _deflate, encode_png

REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"


def frames() -> dict[str, np.ndarray]:
    from mocap_gt.cli import main

    out = {}
    with tempfile.TemporaryDirectory() as d:
        main(["synth", "rig", "--out", d, "--resolution", "1280x720", "--frames", "3", "--seed", "0"])
        main(["process", f"{d}/video.mp4", "--camera", f"{d}/camchain.yaml", "--rig", f"{d}/rig.yaml",
              "--out", f"{d}/ds", "--no-masks", "--no-progress"])
        p = sorted(Path(d, "ds").rglob("rgb/*.png"))[-1]
        out["synthetic (process output)"] = cv2.imread(str(p))
    lifecam = REALDATA / "PhotonVision_photonvision/test-resources/calibrationSquaresImg/lifecam"
    for q in sorted(lifecam.glob("*/img*.png"))[:1]:
        out[f"real LifeCam photo {q.name}"] = cv2.resize(cv2.imread(str(q)), (640, 480),
                                                         interpolation=cv2.INTER_AREA)
    return out


def timed(fn, repeat: int) -> tuple[float, bytes]:
    ts, b = [], b""
    for _ in range(repeat):
        t = time.thread_time()
        b = fn()
        ts.append(time.thread_time() - t)
    return float(np.median(ts)) * 1000, b


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=30, help="encodes per method and frame (default 30)")
    ap.add_argument("--json", type=Path, help="write the results here")
    a = ap.parse_args()
    methods = {
        "cv2.imencode default": lambda im: cv2.imencode(".png", im)[1].tobytes(),
        "cv2.imencode level 1, Up filter": lambda im: cv2.imencode(
            ".png", im, [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP])[1].tobytes(),
        f"mocap_gt.io.png ({_deflate.__name__} level {_LEVEL})": encode_png,
    }
    rows = []
    for fname, im in frames().items():
        for mname, fn in methods.items():
            ms, b = timed(lambda: fn(im), a.repeat)
            dec = cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_UNCHANGED)
            rows.append({"frame": fname, "method": mname, "ms": round(ms, 2), "kB": round(len(b) / 1000, 1),
                         "lossless": bool(np.array_equal(dec, im))})
    print(f"bench_png {time.strftime('%Y-%m-%d %H:%M', time.gmtime())} UTC, thread CPU ms per 640x480 frame\n")
    print("| frame | method | ms | kB | lossless |\n|---|---|---:|---:|---|")
    for r in rows:
        print(f"| {r['frame']} | {r['method']} | {r['ms']:.2f} | {r['kB']:.0f} | {r['lossless']} |")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
