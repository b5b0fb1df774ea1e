"""Camera sensors: RGB images and per-pixel semantic labels for the ``front`` and ``wrist`` cameras.

``CameraRig.render(data)`` returns ``(images, segmentation)``: dicts camera → (H, W, 3) uint8 RGB
and camera → (H, W) uint8 label ids (the scene's label table; 0 = background). One
``mujoco.Renderer`` is kept per rig (one image size) and mode (RGB, segmentation) and reused every
step (toggling one renderer between the modes is slower).
Rendering needs an OpenGL backend; the package sets ``MUJOCO_GL=egl`` (headless) by default.
"""

from __future__ import annotations

import importlib.util
import logging
import os

import mujoco
import numpy as np
from mujoco.rendering.classic import gl_context

log = logging.getLogger(__name__)

CAMERAS = ("front", "wrist")
_GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)  # a plain int: comparing arrays with the enum is slow


def ensure_headless_gl() -> None:
    """Use EGL when MuJoCo was imported before ``MUJOCO_GL`` was set and there is no display.

    ``services.sim`` sets ``MUJOCO_GL=egl`` on import, but a program that imported ``mujoco``
    first got GLFW, which needs an X display. Swapping in the EGL context class fixes that.
    """
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return
    cls = gl_context.GLContext
    if cls is not None and cls.__module__.startswith("mujoco.glfw"):
        from mujoco.egl import GLContext as EglContext

        log.info("no display: rendering through EGL instead of GLFW")
        gl_context.GLContext = EglContext


def set_render_threads(n: int | None) -> None:
    """Rasterise with ``n`` threads in Mesa's software renderer (llvmpipe; ``LP_NUM_THREADS``; 0:
    in the rendering thread itself, no rasteriser threads); None keeps the environment's
    ``LP_NUM_THREADS`` if it has one, else 1. Takes effect only before this process's first GL
    context (MuJoCo opens the EGL display with its first context, not at import). By default
    llvmpipe starts a thread per core and splits each frame between them: where other processes want
    those cores too (the services of one system on 2 cores), a frame waits for its preempted slices.
    One thread renders a 96×96 frame alone and leaves the other core to the rest (``aba bench
    stack`` measures it)."""
    if n is None:
        os.environ.setdefault("LP_NUM_THREADS", "1")
        return
    if n < 0:
        raise ValueError(f"render threads must be >= 0, got {n}")
    os.environ["LP_NUM_THREADS"] = str(n)


_LLVM_ORDERED = False


def load_llvm_users_first() -> None:
    """Load triton's native library (its own LLVM) before the first EGL context, once per process.

    Headless EGL here is Mesa's llvmpipe, which links the system's LLVM. Loading triton's LLVM
    *after* it — torch imports triton when diffusers or ``torch._dynamo`` is first imported —
    crashes the process with a segmentation fault (two LLVMs' symbols resolve against each
    other); loading it before is fine. A process that renders and later builds the policy (the
    test suite, a notebook, a script that collects then trains) would otherwise crash depending
    on import order. Costs a fraction of a second, once; nothing when triton is not installed.
    """
    global _LLVM_ORDERED
    if _LLVM_ORDERED:
        return
    _LLVM_ORDERED = True
    try:
        if importlib.util.find_spec("triton") is not None:
            import triton._C.libtriton  # noqa: F401
    except Exception as exc:  # a broken triton must not stop rendering
        log.debug("triton not preloaded: %s", exc)


class CameraRig:
    """Renders the scene's cameras at one resolution (``height`` × ``width`` pixels)."""

    def __init__(self, model: mujoco.MjModel, geom_label: np.ndarray, height: int = 96, width: int | None = None,
                 cameras: tuple[str, ...] = CAMERAS, segmentation: bool = True) -> None:
        self.model = model
        self.height, self.width = int(height), int(width or height)
        self.cameras = tuple(cameras)
        self.segmentation = segmentation
        ensure_headless_gl()
        load_llvm_users_first()
        self.renderer = mujoco.Renderer(model, self.height, self.width)
        self.seg_renderer: mujoco.Renderer | None = None
        if segmentation:
            self.seg_renderer = mujoco.Renderer(model, self.height, self.width)
            self.seg_renderer.enable_segmentation_rendering()
        # label lookup indexed by geom id + 1 (segmentation reports −1 for "nothing")
        self._lut = np.concatenate([[0], np.asarray(geom_label, dtype=np.uint8)]).astype(np.uint8)

    def close(self) -> None:
        self.renderer.close()
        if self.seg_renderer is not None:
            self.seg_renderer.close()

    def render_rgb(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """(H, W, 3) uint8 image from ``camera``."""
        self.renderer.update_scene(data, camera)
        return self.renderer.render().copy()

    def render_labels(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """(H, W) uint8 semantic label ids from ``camera``."""
        if self.seg_renderer is None:
            self.seg_renderer = mujoco.Renderer(self.model, self.height, self.width)
            self.seg_renderer.enable_segmentation_rendering()
        self.seg_renderer.update_scene(data, camera)
        seg = self.seg_renderer.render()
        ids, types = seg[..., 0], seg[..., 1]
        ids = np.where(types == _GEOM, ids, -1)
        return self._lut[ids + 1]

    def render(self, data: mujoco.MjData) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        images = {cam: self.render_rgb(data, cam) for cam in self.cameras}
        seg = {cam: self.render_labels(data, cam) for cam in self.cameras} if self.segmentation else {}
        return images, seg
