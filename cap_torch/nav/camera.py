"""The forward camera: colour and depth renders, stereo-like depth noise, and back-projection.

MuJoCo's depth buffer stands in for stereo: planar depth ``z`` gets Gaussian noise of standard
deviation ``noise * z**2`` (stereo error grows with the square of range) and is dropped beyond
``max_range``. :func:`pixel_rays` and :func:`backproject` map pixels to world points from the
intrinsics (``fovy``, image size) and the camera pose, which :func:`camera_pose` derives from the
robot pose and the mount, the same way the MJCF places the camera.
"""

from __future__ import annotations

import numpy as np

from cap_torch.nav.config import CameraConfig
from cap_torch.sim.gl import free_contexts, import_mujoco


def camera_pose(pose, cam: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """World position (3,) and rotation (3, 3) (columns: camera x right, y up, z backwards)."""
    x, y, th = pose
    p = np.radians(cam.pitch)
    c, s = np.cos(th), np.sin(th)
    fwd, left = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
    up = np.array([0.0, 0.0, 1.0])
    cx = -left
    cy = np.sin(p) * fwd + np.cos(p) * up
    cz = np.cross(cx, cy)
    pos = np.array([x, y, 0.0]) + cam.mount_forward * fwd + cam.mount_height * up
    return pos, np.stack([cx, cy, cz], 1)


def pixel_rays(cam: CameraConfig) -> np.ndarray:
    """(H, W, 3) camera-frame direction of each pixel centre scaled to unit planar depth."""
    f = (cam.height / 2) / np.tan(np.radians(cam.fovy) / 2)
    u = (np.arange(cam.width) + 0.5 - cam.width / 2) / f
    v = -(np.arange(cam.height) + 0.5 - cam.height / 2) / f  # image rows run downwards
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv, -np.ones_like(uu)], -1)


def backproject(depth: np.ndarray, pose, cam: CameraConfig, rays: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) world points of each pixel from planar ``depth`` (H, W); NaN where depth is NaN."""
    rays = pixel_rays(cam) if rays is None else rays
    pos, R = camera_pose(pose, cam)
    pts_cam = rays * depth[..., None]  # (H, W, 3)
    return pts_cam @ R.T + pos


def noisy_depth(depth: np.ndarray, cam: CameraConfig, rng: np.random.Generator) -> np.ndarray:
    """Depth with range-dependent noise, NaN beyond ``max_range``."""
    z = depth + cam.noise * depth**2 * rng.standard_normal(depth.shape).astype(np.float32)
    return np.where((depth > 0) & (depth <= cam.max_range), z, np.nan).astype(np.float32)


class Camera:
    """Renders colour and depth from the model's ``eye`` camera in one pass."""

    def __init__(self, model, cam: CameraConfig, seed: int = 0) -> None:
        mj = self.mj = import_mujoco()
        from mujoco import gl_context

        self.cfg = cam
        self.model = model
        self._gl = gl_context.GLContext(max(cam.width, 64), max(cam.height, 64))
        self._gl.make_current()
        self._rect = mj.MjrRect(0, 0, cam.width, cam.height)
        self._ctx = mj.MjrContext(model, mj.mjtFontScale.mjFONTSCALE_50.value)
        mj.mjr_setBuffer(mj.mjtFramebuffer.mjFB_OFFSCREEN.value, self._ctx)
        self._ctx.readDepthMap = mj.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mj.MjvScene(model, maxgeom=model.ngeom + 50)
        self._opt = mj.MjvOption()
        self._cam = mj.MjvCamera()
        self._cam.type = mj.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = mj.mj_name2id(model, mj.mjtObj.mjOBJ_CAMERA, "eye")
        ext = model.stat.extent
        self.znear, self.zfar = model.vis.map.znear * ext, model.vis.map.zfar * ext
        self.rays = pixel_rays(cam)
        self.rng = np.random.default_rng(seed)
        self._rgb = np.empty((cam.height, cam.width, 3), dtype=np.uint8)
        self._depth = np.empty((cam.height, cam.width), dtype=np.float32)
        # static geoms (world body) are culled to the view cone: software GL pays per geom drawn
        static = (model.geom_bodyid == 0) & (model.geom_type != mj.mjtGeom.mjGEOM_PLANE)
        self._static = np.flatnonzero(static)
        self._centre = model.geom_pos[self._static, :2].copy()
        self._radius = np.linalg.norm(model.geom_size[self._static, :2], axis=1)
        self._alpha = model.geom_rgba[self._static, 3].copy()
        f = (cam.height / 2) / np.tan(np.radians(cam.fovy) / 2)
        self._half_fov = np.arctan2(cam.width / 2, f)

    def cull(self, pose) -> int:
        """Hide the static geoms outside the view cone of ``pose``; returns how many stay visible."""
        x, y, th = pose
        rel = self._centre - np.array([x, y])
        dist = np.linalg.norm(rel, axis=1)
        ang = np.abs((np.arctan2(rel[:, 1], rel[:, 0]) - th + np.pi) % (2 * np.pi) - np.pi)
        slack = np.arctan2(self._radius + 0.3, np.maximum(dist, 1e-3))
        keep = (dist < self.cfg.max_range + 1.0) & (ang < self._half_fov + slack)
        self.model.geom_rgba[self._static, 3] = np.where(keep, self._alpha, 0.0)
        return int(keep.sum())

    def render(self, data, pose=None) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 3) uint8 colour and (H, W) float32 noisy planar depth (NaN: no return).

        With ``pose`` (the robot's x, y, heading) geoms outside the view cone are skipped.
        """
        mj = self.mj
        self._gl.make_current()
        if pose is not None:
            self.cull(pose)
        mj.mjv_updateScene(self.model, data, self._opt, None, self._cam, mj.mjtCatBit.mjCAT_ALL, self._scene)
        mj.mjr_render(self._rect, self._scene, self._ctx)
        mj.mjr_readPixels(self._rgb, self._depth, self._rect, self._ctx)
        d = self._depth[::-1]
        n, f = self.znear, self.zfar
        z = (n * f / (n + d * (f - n))).astype(np.float32)  # inverse of the zero-far depth mapping
        z[d >= 1.0 - 1e-6] = 0.0  # background
        return self._rgb[::-1].copy(), noisy_depth(z, self.cfg, self.rng)

    def close(self) -> None:
        free_contexts(self)
