"""Simulated arm and camera behind the driver interface (for tests, `synth arm` and `arm collect --sim`).

:class:`SimArm` moves instantly to a pulse target and reports its pose by the forward kinematics of
the robot YAML's DH table. :class:`SimCamera` is a fixed camera (any Kalibr model, at T_cam_base)
that renders what is attached to the end-effector with the synthetic world's exact renderer
(mocap_gt.synth.render: textured planar patches such as an aprilgrid or a tag, and flat-shaded
meshes such as the jig).
"""
from __future__ import annotations

import cv2
import numpy as np

from ..arm.driver import ArmDriver, CameraTrigger
from ..arm.robot import Robot
from .render import Renderer


class SimArm(ArmDriver):
    """Ideal arm: ``move_to`` reaches the target at once; pose = DH forward kinematics."""

    def __init__(self, robot: Robot, *, unreachable=None):
        self.robot = robot
        self._pulses = np.asarray(robot.home_pulses, np.int64)
        self._target = self._pulses
        self._unreachable = set() if unreachable is None else {tuple(map(int, u)) for u in unreachable}

    def move_to(self, pulses) -> None:
        self._target = np.asarray(pulses, np.int64).reshape(6)

    def wait_until_arrived(self, timeout_s: float) -> bool:
        if tuple(int(v) for v in self._target) in self._unreachable:
            return False  # simulates a target the controller refuses (limit, collision zone)
        self._pulses = self._target.copy()
        return True

    def read_pulses(self) -> np.ndarray:
        return self._pulses.copy()

    def read_pose(self) -> np.ndarray:
        return self.robot.forward(self._pulses)


class SimCamera(CameraTrigger):
    """Fixed camera filming what is on the end-effector of ``arm``.

    camera: mocap_gt.core.camera.Camera (true lens); T_cam_base (4, 4) [m]; patches: [(render.Patch,
    T_ee_patch (4, 4))]; meshes: [(render.Mesh, T_ee_mesh (4, 4))]; background: grey reflectance
    in [0, 1]; noise: std of Gaussian image noise [grey levels] (fixed seed). trigger() returns
    a BGR uint8 image (H, W, 3).
    """

    def __init__(self, arm: SimArm, camera, T_cam_base: np.ndarray, patches=(), meshes=(), *,
                 background: float = 0.12, samples: int = 21, noise: float = 0.0, seed: int = 0,
                 light_cam=(0.3, 0.5, 1.0)):
        self.arm, self.camera, self.T_cam_base = arm, camera, np.asarray(T_cam_base, float)
        self.patches, self.meshes = list(patches), list(meshes)
        self.background, self.noise, self.light_cam = float(background), float(noise), light_cam
        self.renderer = Renderer(camera, samples)
        self._rng = np.random.default_rng(seed)

    def trigger(self) -> np.ndarray:
        T_cam_ee = self.T_cam_base @ self.arm.read_pose()
        w, h = self.camera.resolution
        img = np.full((h, w), self.background, np.float32)
        res = self.renderer.render(img, [(p, T_cam_ee @ T) for p, T in self.patches],
                                   [(m, T_cam_ee @ T) for m, T in self.meshes], light_cam=self.light_cam)
        if res is not None:
            x0, y0, x1, y1 = res.region
            img[y0:y1, x0:x1] = res.image
        out = img * 255.0
        if self.noise > 0:
            out = out + self._rng.normal(0, self.noise, out.shape)
        return cv2.cvtColor(np.clip(np.rint(out), 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)
