"""Offscreen RGB + geom-id rendering of a MuJoCo scene on the CPU.

Why not robosuite's own camera observations: they render inside ``env.step`` (so a scripted rollout
pays for frames it may throw away), they return images upside down, and robosuite maps segmentation
ids with a per-pixel Python loop. Here one GL context is made per process and reused across models
(a new model, e.g. after an OOD hard reset, only needs a new ``MjrContext``), the cheap settings that
the benchmark measured (no shadows, reflections or multisampling: ~3x faster on llvmpipe) are the
default, and segmentation returns MuJoCo geom ids, which :mod:`afp.sim.masks` turns into relevance
with one lookup-table gather.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from afp.sim.backend import import_mujoco, make_gl_context

_LOG = logging.getLogger(__name__)
_GL_CONTEXT = None
_MAX_SIZE = 1024  # the shared context's framebuffer bound; MuJoCo renders into its own offscreen FBO


def _shared_context():
    global _GL_CONTEXT
    if _GL_CONTEXT is None:
        _GL_CONTEXT = make_gl_context(_MAX_SIZE, _MAX_SIZE)
    _GL_CONTEXT.make_current()
    return _GL_CONTEXT


def _log_mujoco_warning(message: str) -> None:
    _LOG.debug("mujoco: %s", message.strip())


@dataclass(frozen=True)
class Frame:
    """One camera's view: ``rgb`` uint8 [H, W, 3] (upright) and ``geom`` int32 [H, W] (-1 = nothing)."""

    rgb: np.ndarray
    geom: np.ndarray | None


class SceneRenderer:
    """Render named cameras of one ``mujoco.MjModel`` at a fixed size.

    ``fast=True`` turns off shadows, reflections and multisampling. Keep it the same for the frames a
    policy is trained on and the frames it is evaluated on (collect and eval both use the default).
    """

    def __init__(self, model, width: int, height: int, *, fast: bool = True) -> None:
        if width <= 0 or height <= 0 or width > _MAX_SIZE or height > _MAX_SIZE:
            raise ValueError(f"render size must be in 1..{_MAX_SIZE}, got {width}x{height}")
        mj = import_mujoco()
        self._mj = mj
        self._ctx = _shared_context()
        self.model = model
        self.width, self.height = int(width), int(height)
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), self.width)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), self.height)
        if fast:
            model.vis.quality.offsamples = 0
        # Uploading some textures on llvmpipe makes MuJoCo warn "OpenGL error 0x502 in or before
        # mjr_makeContext" (harmless); its default handler would write MUJOCO_LOG.TXT into the cwd.
        previous = mj.get_mju_user_warning()
        mj.set_mju_user_warning(_log_mujoco_warning)
        try:
            self._con = mj.MjrContext(model, mj.mjtFontScale.mjFONTSCALE_50)
        finally:
            mj.set_mju_user_warning(previous)
        mj.mjr_setBuffer(mj.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._scene = mj.MjvScene(model, maxgeom=10000)
        if fast:
            self._scene.flags[mj.mjtRndFlag.mjRND_SHADOW] = 0
            self._scene.flags[mj.mjtRndFlag.mjRND_REFLECTION] = 0
        self._opt = mj.MjvOption()
        self._opt.geomgroup[0] = 0  # robosuite keeps collision geoms in group 0: show only visual meshes
        self._opt.sitegroup[:] = 0  # sites are markers, not scene content
        self._cam = mj.MjvCamera()
        self._cam.type = mj.mjtCamera.mjCAMERA_FIXED
        self._rect = mj.MjrRect(0, 0, self.width, self.height)
        self._rgb = np.empty((self.height, self.width, 3), np.uint8)
        self._seg = np.empty((self.height, self.width, 3), np.uint8)
        self._cam_ids: dict[str, int] = {}

    def camera_id(self, name: str) -> int:
        if name not in self._cam_ids:
            cid = self._mj.mj_name2id(self.model, self._mj.mjtObj.mjOBJ_CAMERA, name)
            if cid < 0:
                known = [self.model.camera(i).name for i in range(self.model.ncam)]
                raise ValueError(f"camera {name!r} is not in this scene; cameras: {known}")
            self._cam_ids[name] = cid
        return self._cam_ids[name]

    def render(self, data, camera: str, *, segmentation: bool = True) -> Frame:
        """Render ``camera`` for the current ``data`` (call ``mj_forward`` first after setting a state)."""
        mj = self._mj
        self._ctx.make_current()
        self._cam.fixedcamid = self.camera_id(camera)
        mj.mjv_updateScene(self.model, data, self._opt, None, self._cam, mj.mjtCatBit.mjCAT_ALL, self._scene)
        mj.mjr_render(self._rect, self._scene, self._con)
        mj.mjr_readPixels(self._rgb, None, self._rect, self._con)
        rgb = np.flipud(self._rgb).copy()
        if not segmentation:
            return Frame(rgb, None)
        flags = self._scene.flags
        old_seg, old_id = flags[mj.mjtRndFlag.mjRND_SEGMENT], flags[mj.mjtRndFlag.mjRND_IDCOLOR]
        flags[mj.mjtRndFlag.mjRND_SEGMENT] = 1
        flags[mj.mjtRndFlag.mjRND_IDCOLOR] = 1
        try:
            mj.mjr_render(self._rect, self._scene, self._con)
            mj.mjr_readPixels(self._seg, None, self._rect, self._con)
        finally:
            flags[mj.mjtRndFlag.mjRND_SEGMENT] = old_seg
            flags[mj.mjtRndFlag.mjRND_IDCOLOR] = old_id
        seg = np.flipud(self._seg).astype(np.int32)
        segid = seg[..., 0] | (seg[..., 1] << 8) | (seg[..., 2] << 16)  # 0 = background, k = scene geom k-1
        n = self._scene.ngeom
        lut = np.full(n + 1, -1, np.int32)
        geom_type = int(mj.mjtObj.mjOBJ_GEOM)
        for k in range(n):
            g = self._scene.geoms[k]
            if g.objtype == geom_type:
                lut[g.segid + 1] = g.objid
        return Frame(rgb, lut[np.clip(segid, 0, n)])

    def close(self) -> None:
        if self._con is not None:
            self._ctx.make_current()
            self._con.free()
            self._con = None

    def __del__(self) -> None:  # pragma: no cover - best effort at interpreter exit
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass
