"""Masks of the labelled object per frame: the rig's object links, or with a joint-states CSV
every URDF link at the frame's joint configuration."""
from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ..io.bop import mask_info
from ..robot.mask import MaskRenderer
from ..robot.model import load_joint_states, load_rig_model, rig_articulated_model
from .options import ProcessOptions


class _JointStateMasks:
    """Whole-robot masks: a MaskRenderer of every URDF link, rendered with the vertices of each
    frame's joint configuration. The configuration is looked up by the frame's source-video index
    when the CSV has a ``frame`` column, else by its timestamp (``time_s``, interpolated).
    Forward kinematics (yourdfpy's scene graph) is not thread-safe: one lock around it."""

    def __init__(self, art, joint_states, renderer):
        self.art, self.js, self.renderer = art, joint_states, renderer
        self._lock = threading.Lock()

    def vertices(self, frame: int, time_s: float) -> np.ndarray:
        """(N, 3) [m, object frame] vertices of the robot at one frame."""
        if self.js.key == "frame":
            cfg = self.js(frame=frame)
            cfg.pop("time_s", None)   # a time column beside the frame column is not a joint
        else:
            cfg = self.js(time_s=time_s, frame=frame)
        with self._lock:
            return self.art.vertices(cfg)

    def render(self, T_cam_obj, vertices):
        return self.renderer.render(T_cam_obj, vertices=vertices)


def check_joint_states(rig, path: Path, js=None):
    """(ArticulatedModel of every link, JointStates) after checking the CSV against the rig's
    URDF: InputError for a missing/malformed CSV, no object model, or joint columns that are not
    URDF joints (naming the file and the columns). js: the CSV already loaded (JointStates)."""
    path = Path(path)
    if js is None:
        js = load_joint_states(path)
    if getattr(rig, "object", None) is None:
        raise InputError("--joint-states needs a rig with an 'object' (URDF) section", file=path)
    art = rig_articulated_model(rig, links="all")
    unknown = [j for j in js.joints if j not in art.joint_names and not (js.key == "frame" and j == "time_s")]
    if unknown:
        raise InputError(f"unknown joint column(s) {', '.join(unknown)} (URDF joints: "
                         f"{', '.join(art.joint_names)})", file=path, line=1)
    return art, js


def _mask_tools(rig, out_camera, options: ProcessOptions, joint_states=None):
    """(renderer, message): a MaskRenderer (or _JointStateMasks) for the rig's object, or None
    and why not. joint_states: the loaded ``options.joint_states`` CSV (JointStates)."""
    if not options.masks:
        return None, None
    if getattr(rig, "object", None) is None:
        return None, None
    K, size = out_camera.K, tuple(out_camera.resolution)
    if options.joint_states:
        art, js = check_joint_states(rig, Path(options.joint_states), joint_states)
        return _JointStateMasks(art, js, MaskRenderer(art.model(), K, size, method=options.mask_method)), None
    model = load_rig_model(rig)
    return MaskRenderer(model, K, size, method=options.mask_method), None


def _render_mask(renderer, T_cam_obj, size, vertices=None):
    """(mask (H, W) bool in the image, scene_gt_info dict) from the renderer's output.
    vertices: (N, 3) [m, object frame] of the frame's joint configuration (_JointStateMasks)."""
    canvas, (ox, oy) = renderer.render(T_cam_obj, vertices)  # full silhouette, truncated parts too
    full = _as_bool(canvas)
    w, h = size
    m = full[oy:oy + h, ox:ox + w]
    return m, mask_info(full, size, (ox, oy), mask_visib=m)


def _as_bool(a) -> np.ndarray:
    """a > 0, without a copy when a is already bool."""
    a = np.asarray(a)
    return a if a.dtype == bool else a > 0
