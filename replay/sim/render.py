"""Offscreen RGB and depth images of tabletop models, with one OpenGL context reused across models and episodes.

`mujoco.Renderer` ties a GL context and MuJoCo's rendering context to one model: built per episode, it cost more
than a tenth of a second of CPU each time (mostly `MjrContext`, which allocates the 640 x 640 offscreen buffers and
builds fonts and primitives). `FrameRenderer` keeps the GL context for its lifetime and rebuilds the rendering
context only for a model whose rendering resources differ from the last one's. The tabletop's scenes never differ
in those (no meshes, textures or skins; the same floor plane, quality and buffer size), so an evaluation worker
builds it once. The images are those `mujoco.Renderer` makes, bit for bit: the same calls in the same order, the
same depth linearisation (tests compare both on every kind of scene).
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import Any

import mujoco
import numpy as np
import numpy.typing as npt

FONT_SCALE = mujoco.mjtFontScale.mjFONTSCALE_150  # as mujoco.Renderer
MAX_GEOM = 10000  # as mujoco.Renderer

Array = npt.NDArray[Any]


def load_triton_first() -> None:
    """Import triton (torch's compiler) before the first GL context, if it is installed.

    Mesa's software EGL (llvmpipe) and triton each load an LLVM; measured here, importing triton
    after a GL context exists (as loading the text encoder after a first render does) segfaults,
    while importing it first is safe. Costs about 0.3 s once per process.
    """
    if importlib.util.find_spec("triton") is not None:
        importlib.import_module("triton")


def context_key(model: Any) -> tuple[Any, ...]:
    """What MuJoCo's rendering context takes from a model, besides the scene extent (see `FrameRenderer`).

    Two models with equal keys render identically through one context. A model with meshes, textures, height
    fields, skins or flexes gets a key of its own (its identity), so its context is always built for it.
    """
    v = model.vis
    planes = tuple((i, tuple(float(s) for s in model.geom_size[i]))
                   for i in range(model.ngeom) if model.geom_type[i] == mujoco.mjtGeom.mjGEOM_PLANE)  # fmt: skip
    resources = (model.nmesh, model.ntex, model.nhfield, model.nskin, model.nflex, model.nmat)
    own = id(model) if any(resources) else None
    return (
        own,
        resources,
        planes,
        (v.global_.offwidth, v.global_.offheight, float(v.global_.linewidth)),
        (v.quality.shadowsize, v.quality.offsamples, v.quality.numslices, v.quality.numstacks, v.quality.numquads),
        float(v.map.shadowscale),
        tuple(float(c) for c in v.rgba.fog),
    )


class FrameRenderer:
    """Renders `height` x `width` RGB (uint8) and depth (float32, metres) images from a named camera of any model.

    Not thread-safe; one per process (or per worker) is the intended use. `close()` frees the GL resources; the
    renderer must not be used afterwards. The GL context is created on the first render.
    """

    def __init__(self, height: int, width: int) -> None:
        self.height, self.width = height, width
        self._gl: Any = None
        self._context: Any = None
        self._scene: Any = None
        self._key: tuple[Any, ...] | None = None
        self._model: Any = None
        self._option = mujoco.MjvOption()
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self.contexts_built = 0  # how many rendering contexts this renderer has built (for tests and figures)
        self._closed = False

    def _bind(self, model: Any) -> None:
        if self._closed:
            raise RuntimeError("render cannot be called after close.")
        if self._gl is None:
            load_triton_first()
            self._gl = mujoco.GLContext(self.width, self.height)
        self._gl.make_current()
        if model is self._model:
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._context)  # whatever ran meanwhile
            return
        if self.width > model.vis.global_.offwidth or self.height > model.vis.global_.offheight:
            raise ValueError(f"image {self.width}x{self.height} exceeds the model's offscreen buffer "
                             f"{model.vis.global_.offwidth}x{model.vis.global_.offheight}")  # fmt: skip
        key = context_key(model)
        if key != self._key:
            if self._context is not None:
                self._context.free()
            self._context = mujoco.MjrContext(model, FONT_SCALE.value)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._context)
            self._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
            self._scene = mujoco.MjvScene(model=model, maxgeom=MAX_GEOM)
            self._key = key
            self.contexts_built += 1
        else:
            # The only model values a context keeps that its key leaves out: those scaled by the scene's extent.
            extent, m = model.stat.extent, model.vis.map
            self._context.shadowClip = extent * m.shadowclip
            self._context.fogStart = extent * m.fogstart
            self._context.fogEnd = extent * m.fogend
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._context)
        self._model = model  # held, so that `is` above never matches a freed model's successor

    def _camera(self, model: Any, camera: str) -> Any:
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA.value, camera)
        if cam_id == -1:
            raise ValueError(f'The camera "{camera}" does not exist.')
        cam = mujoco.MjvCamera()
        cam.fixedcamid = cam_id
        cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        return cam

    def render_rgb(self, model: Any, data: Any, camera: str) -> npt.NDArray[np.uint8]:
        """The RGB image of `data` (kinematics and camera poses computed) seen from `camera`."""
        self._bind(model)
        cam = self._camera(model, camera)
        mujoco.mjv_updateScene(model, data, self._option, None, cam, mujoco.mjtCatBit.mjCAT_ALL.value, self._scene)
        image = np.empty((self.height, self.width, 3), dtype=np.uint8)
        mujoco.mjr_render(self._rect, self._scene, self._context)
        mujoco.mjr_readPixels(image, None, self._rect, self._context)
        return np.flipud(image).copy()

    def render(self, model: Any, data: Any, camera: str) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.float32]]:
        """The RGB image and the depth map (metres) of `data` seen from `camera`."""
        image = self.render_rgb(model, data, camera)
        # Depth as mujoco.Renderer makes it: a second scene update and render with segmentation flags set.
        scene = self._scene
        cam = self._camera(model, camera)
        mujoco.mjv_updateScene(model, data, self._option, None, cam, mujoco.mjtCatBit.mjCAT_ALL.value, scene)
        flags = scene.flags.copy()
        try:
            scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
            scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
            raw = np.empty((self.height, self.width), dtype=np.float32)
            mujoco.mjr_render(self._rect, scene, self._context)
            mujoco.mjr_readPixels(None, raw, self._rect, self._context)
        finally:
            np.copyto(scene.flags, flags)
        return image, np.flipud(_metric_depth(raw, model, scene)).copy()

    def close(self) -> None:
        """Free the rendering context and the GL context (idempotent)."""
        if self._context is not None and self._gl is not None:
            with self._gl.as_current():
                self._context.free()
        self._context = self._scene = self._model = self._key = None
        if self._gl is not None:
            self._gl.free()
        self._gl = None
        self._closed = True

    def __enter__(self) -> FrameRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _metric_depth(raw: npt.NDArray[np.float32], model: Any, scene: Any) -> npt.NDArray[np.float32]:
    """mujoco.Renderer's conversion of the reversed-Z depth buffer to metres, operation for operation."""
    extent = model.stat.extent
    zfar = np.float32(model.vis.map.zfar * extent)
    znear = np.float32(model.vis.map.znear * extent)
    out_64 = raw.astype(np.float64)
    if scene.camera[0].orthographic:
        out_64 = zfar - out_64 * (zfar - znear)
    else:
        c_coef = -(zfar + znear) / (zfar - znear)
        d_coef = -(np.float32(2) * zfar * znear) / (zfar - znear)
        c_coef = np.float32(-0.5) * c_coef - np.float32(0.5)
        d_coef = np.float32(-0.5) * d_coef
        out_64 = d_coef / (out_64 + c_coef)
    out = np.empty_like(raw)
    out[:] = out_64.astype(np.float32)
    return out
