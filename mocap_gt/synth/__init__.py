"""Exact synthetic world: rendered recordings with known ground truth.

- :func:`render_calibration_recording` (``synth.calibration``): a Kalibr aprilgrid or
  checkerboard moved in front of a GoPro-like lens; writes video, true camchain, target, gt.
- :func:`render_rig_recording` (``synth.rig``): the tag cube on its object, filmed by a
  hand-held camera; writes video, camchain, nominal rig, gt.json.
- ``synth.render``: the renderer (rays traced through the true lens model onto planar
  textured targets, adaptive super-sampling, meshes, background, blur, noise);
  ``synth.shutter``: exact motion blur and rolling shutter; ``synth.envelope``: per-frame
  exposure, codecs (H.264 / HEVC, 8 / 10 bit, full / limited range), speed reports;
  ``synth.presets``: the named envelope recordings of ``mocap-gt synth rig --preset``.
- ``synth.arm`` (robot-arm scenes) plugs into ``mocap-gt synth arm`` when present.
"""
from __future__ import annotations


# lazy: the CLI looks up ``mocap_gt.synth.arm`` at start-up, which imports this package; the
# renderer (scipy, trimesh) would add ~1-4 s to every ``mocap-gt`` command
def render_calibration_recording(*args, **kwargs):
    """See :func:`mocap_gt.synth.calibration.render_calibration_recording`."""
    from .calibration import render_calibration_recording as render

    return render(*args, **kwargs)


def render_rig_recording(*args, **kwargs):
    """See :func:`mocap_gt.synth.rig.render_rig_recording`."""
    from .rig import render_rig_recording as render

    return render(*args, **kwargs)


__all__ = ["render_calibration_recording", "render_rig_recording"]
