"""Time of the project's YAML reader (``mocap_gt.io.fileio.load_yaml``: libyaml, size cap,
alias-expansion check) against PyYAML's pure-Python ``yaml.safe_load`` on the same files:
a camchain-like file just below the size cap, a flow list of numbers at the cap, and the
"billion laughs" bomb of issue 18 (refused by ours; the baseline only builds the shared graph).

    python benchmarks/bench_yaml.py [--repeat 3]

Goal (issue 18): under 1 s for any file below the cap. Machine load changes the absolute
numbers; the ratio to the baseline in the same run is the comparable figure.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import yaml

from mocap_gt.core.errors import MocapGtError
from mocap_gt.io.fileio import YAML_MAX_BYTES, load_yaml


def _camchain_like(limit: int) -> str:
    parts, n, k = [], 0, 0
    while True:
        s = (f"cam{k}:\n  camera_model: pinhole\n  intrinsics: [500.123456789, 500.123456789, 320.5, 240.5]\n"
             f"  distortion_coeffs: [0.01, 0.02, 0.003, 0.0004]\n  distortion_model: radtan\n"
             f"  resolution: [640, 480]\n  rostopic: /cam{k}/image_raw\n  cam_overlaps: []\n")
        if n + len(s) > limit:
            return "".join(parts)
        parts.append(s)
        n += len(s)
        k += 1


def _numbers(limit: int) -> str:
    n = (limit - 8) // len("1.25, ")
    return "x: [" + ", ".join(["1.25"] * n) + "]\n"


def _bomb(levels: int = 9) -> str:
    lines = ["a0: &a0 [" + ", ".join(["lol"] * 10) + "]"]
    for i in range(1, levels):
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]")
    return "\n".join(lines) + "\n"


def _best(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        try:
            fn()
        except MocapGtError:
            pass
        best = min(best, time.perf_counter() - t)
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        files = {"camchain-like, just below the cap": _camchain_like(YAML_MAX_BYTES - 1),
                 "flow list of numbers, at the cap": _numbers(YAML_MAX_BYTES),
                 "alias bomb (627 bytes)": _bomb()}
        print(f"cap {YAML_MAX_BYTES} bytes; best of {a.repeat}")
        print("| file | bytes | load_yaml [s] | yaml.safe_load (pure Python) [s] | ratio |")
        print("|---|---:|---:|---:|---:|")
        for name, text in files.items():
            p = Path(d) / "f.yaml"
            p.write_text(text)
            ours = _best(lambda: load_yaml(p), a.repeat)
            base = _best(lambda: yaml.load(p.read_text(), Loader=yaml.SafeLoader), a.repeat)
            print(f"| {name} | {len(text.encode())} | {ours:.3f} | {base:.3f} | {base / ours:.1f}x |")


if __name__ == "__main__":
    main()
