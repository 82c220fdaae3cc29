#!/usr/bin/env python
"""GoPro metadata readers compared on the shared real clips (docs/decisions/gopro_metadata.md).

- py-gpmf-parser (a binding of GoPro's C gpmf-parser), through ``mocap_gt.io.gopro``: header
  settings (SROT, VFOV, ZFOV, EISE, EISA), per-frame SHUT / ISOE / ISOG / IORI / CORI with SCAL
  applied, IMU rates and start offsets from the C library's timing code;
- with ``--gpmf-target DIR``: the pure-Python KLV parser of the ``gpmf`` package (PyPI 0.1;
  ``pip install --no-deps --target DIR gpmf``; its ``parse.py`` is loaded from DIR on its own
  because the package's __init__ pulls in gpxpy/geopandas for its GPS plots) on the telemetry
  track demuxed by PyAV. ``pygpmf-oz`` (PyPI 0.3.2) is a fork with the same parser.

  python studies/gpmf_parsers.py --gpmf-target ../bench_cache/gpmf_pkg
"""
from __future__ import annotations

import argparse
import importlib.util
import statistics
import time
from pathlib import Path

import av
import numpy as np

from mocap_gt.io.gopro import read_gopro_metadata

DATA = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "gopro_gpmf-parser"
KEYS = ("SHUT", "ISOE", "ISOG", "IORI", "CORI", "GYRO", "ACCL")


def timed(fn, repeat: int = 5):
    out, dts = None, []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        dts.append(time.perf_counter() - t0)
    return out, 1000 * statistics.median(dts)


def pure_python(path: Path, parse) -> dict:
    """{key: [first value, entries]} of KEYS from the gpmf package's KLV walk (no SCAL)."""
    with av.open(str(path)) as c:
        s = next(x for x in c.streams.data if "GoPro MET" in x.metadata.get("handler_name", ""))
        raw = b"".join(bytes(p) for p in c.demux(s))
    out: dict = {}
    for item in parse.filter_klv(raw, list(KEYS)):
        v = np.atleast_1d(np.asarray(item.value, float)).reshape(item.length.repeat, -1)
        out.setdefault(item.key, [v[0].tolist(), 0])[1] += len(v)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DATA, help="folder of karma.mp4 and max-heromode.mp4")
    ap.add_argument("--gpmf-target", type=Path, help="pip --target folder holding the gpmf package")
    a = ap.parse_args(argv)
    parse = None
    if a.gpmf_target:
        spec = importlib.util.spec_from_file_location("gpmf_parse", a.gpmf_target / "gpmf" / "parse.py")
        parse = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(parse)
    print("| clip | reader | ms (median of 5) | read-out [ms] | lens / FOV [deg] | EIS | SHUT frame 0 [ms] (n) | "
          "ISO frame 0 (n) | IORI max [deg] / CORI w0 | GYRO rate [Hz] / start [s] |")
    print("|---|---|---:|---|---|---|---|---|---|---|")
    for name in ("karma.mp4", "max-heromode.mp4"):
        path = a.data / name
        if not path.exists():
            print(f"| {name} | missing: {path} |")
            continue
        m, ms = timed(lambda: read_gopro_metadata(path))
        iso = m.iso if len(m.iso) else m.sensor_gain
        rot = m.image_rotation_deg
        g = m.imu.get("GYRO")
        print(f"| {name} | py-gpmf-parser (mocap_gt.io.gopro) | {ms:.1f} | "
              f"{'-' if m.readout_s is None else f'{m.readout_s * 1000:.2f}'} | "
              f"{m.lens_mode_name or '-'} / {'-' if m.fov_diag_deg is None else f'{m.fov_diag_deg:.1f}'} | "
              f"{m.eis_applied or '-'} | {1000 * m.shutter_s[0]:.3f} ({len(m.shutter_s)}) | "
              f"{iso[0]:.3g} ({len(iso)}{'' if len(m.iso) else ', ISOG gain'}) | "
              f"{f'{rot.max():.1f}' if rot.size else '-'} / "
              f"{f'{m.cori_wxyz[0, 0]:.4f}' if len(m.cori_wxyz) else '-'} | "
              f"{g.rate_hz:.1f} / {g.start_s:+.3f} |")
        if parse is not None:
            d, ms = timed(lambda: pure_python(path, parse))
            shut = d.get("SHUT")
            iso = d.get("ISOE") or d.get("ISOG")
            cori = d.get("CORI")
            print(f"| {name} | gpmf 0.1 (pure Python, PyAV demux) | {ms:.1f} | not read | not read | not read | "
                  f"{1000 * shut[0][0]:.3f} ({shut[1]}) | {iso[0][0]:.3g} ({iso[1]}) | "
                  f"- / {f'{cori[0][0]:.0f} (raw: SCAL not applied)' if cori else '-'} | no timing |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
