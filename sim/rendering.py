"""A lean offscreen camera renderer, tuned for tiny frames on a CPU (Mesa llvmpipe).

The measured facts behind the settings (``../shared/PLATFORM-NOTES.md``): the default shadow
map and multisampling make a 96x72 frame cost 30-45 ms; with shadows, multisampling,
reflections and the skybox off and an offscreen buffer the size of the image it costs a few
tenths of a millisecond, dominated by the number of vertices, which is why the model also
asks for one quad per box face and coarse spheres. Each renderer renders into an offscreen
buffer sized to its image, so the first-person camera never clears a bigger buffer than it
reads.

GL contexts: by default each renderer owns one. With ``share_context=True`` the renderers
of one thread share a single GL context (each keeps its own ``MjrContext`` and buffer):
a process that steps many arenas in one thread (the teleop arena processes) then never
switches contexts between them, and a context is made current only when another one was
(switching cost about 0.08 ms a frame on llvmpipe, and colder caches). A shared renderer
must be used and closed from the thread that created it. A renderer dropped without
:meth:`CameraRenderer.close` closes itself (on its own thread), so its GL objects are freed
in its own context and never in another renderer's.
"""

from __future__ import annotations

import threading

import mujoco
import numpy as np

_OFF_FLAGS = (
    mujoco.mjtRndFlag.mjRND_SHADOW,
    mujoco.mjtRndFlag.mjRND_REFLECTION,
    mujoco.mjtRndFlag.mjRND_SKYBOX,
    mujoco.mjtRndFlag.mjRND_HAZE,
)


def _gl_context_class() -> type:
    from mujoco.rendering.classic import gl_context

    if getattr(gl_context, "GLContext", None) is None:
        raise RuntimeError(
            "MuJoCo found no OpenGL backend. Set MUJOCO_GL=egl (Debian packages libegl1 "
            "libegl-mesa0 libgl1-mesa-dri) or MUJOCO_GL=osmesa (libosmesa6) before importing "
            "sim or mujoco."
        )
    return gl_context.GLContext


_orphans: list[tuple[object, object]] = []
"""GL state of renderers dropped on another thread than their own: kept, never freed."""

_thread = threading.local()
"""Per thread: ``current`` (the GL context last made current here by a renderer),
``shared`` (the context ``share_context`` renderers use) and ``users`` (how many)."""


def _make_current(gl) -> None:  # noqa: ANN001
    if getattr(_thread, "current", None) is not gl:
        gl.make_current()
        _thread.current = gl


def _shared_context(width: int, height: int):  # noqa: ANN202
    if getattr(_thread, "shared", None) is None:
        _thread.shared = _gl_context_class()(width, height)
        _thread.users = 0
    _thread.users += 1
    return _thread.shared


def _release(gl, shared: bool) -> None:  # noqa: ANN001
    if shared:
        _thread.users -= 1
        if _thread.users > 0:
            return
        _thread.shared = None
    if getattr(_thread, "current", None) is gl:
        _thread.current = None
    gl.free()


class CameraRenderer:
    """Renders one fixed camera of ``model`` to ``(height, width, 3)`` uint8 frames.

    ``geomgroups`` says which of MuJoCo's six geom groups this camera sees (1 = visible).
    Call :meth:`close` when done: the OSMesa backend complains at exit otherwise.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        camera: str,
        *,
        width: int,
        height: int,
        geomgroups: tuple[int, int, int, int, int, int],
        share_context: bool = False,
        segmentation: bool = False,
    ) -> None:
        self._model = model
        self._gl = None
        self._shared = share_context
        self._thread_id = threading.get_ident()
        self._context: mujoco.MjrContext | None = None
        camera_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if camera_id < 0:
            raise ValueError(f"the model has no camera named {camera!r}")
        self.width, self.height = width, height
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = camera_id
        self._option = mujoco.MjvOption()
        self._option.geomgroup[:] = geomgroups
        self._scene = mujoco.MjvScene(model, maxgeom=model.ngeom + 8)
        for flag in _OFF_FLAGS:
            self._scene.flags[flag] = 0
        # Segmentation: each drawn geom gets the flat colour (scene index + 1) as 24-bit RGB,
        # unlit; the scene is this renderer's own, so the RGB renderers never see the flags.
        self._segmentation = bool(segmentation)
        if segmentation:
            self._scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 1
            self._scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._buffer = np.empty((height, width, 3), dtype=np.uint8)

        # MjrContext sizes its offscreen buffer from the model when it is created; size it to
        # this camera's image and put the model's numbers back.
        saved = (model.vis.global_.offwidth, model.vis.global_.offheight)
        model.vis.global_.offwidth, model.vis.global_.offheight = width, height
        try:
            if share_context:
                self._gl = _shared_context(width, height)
            else:
                self._gl = _gl_context_class()(width, height)
            _make_current(self._gl)
            self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        except Exception:
            self.close()
            raise
        finally:
            model.vis.global_.offwidth, model.vis.global_.offheight = saved

    def render(self, data: mujoco.MjData) -> np.ndarray:
        """A new ``(height, width, 3)`` uint8 frame of ``data`` (kinematics must be current)."""
        if self._context is None:
            raise RuntimeError("this renderer was closed; make a new environment to render again")
        # Several environments (or this one's two cameras) may share the thread.
        self._check_thread()
        _make_current(self._gl)
        if self._shared:  # the context's framebuffer binding is the last renderer's
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        mujoco.mjv_updateScene(
            self._model,
            data,
            self._option,
            None,
            self._camera,
            mujoco.mjtCatBit.mjCAT_ALL,
            self._scene,
        )
        mujoco.mjr_render(self._rect, self._scene, self._context)
        mujoco.mjr_readPixels(self._buffer, None, self._rect, self._context)
        # OpenGL's rows run bottom-up.
        return self._buffer[::-1].copy()

    def render_geom_ids(self, data: mujoco.MjData) -> np.ndarray:
        """A new ``(height, width)`` int32 array: the id of the geom drawn at each pixel, -1
        where none is (needs ``segmentation=True``)."""
        if not self._segmentation:
            raise RuntimeError(
                "render_geom_ids needs a renderer made with segmentation=True; this one "
                "renders RGB frames"
            )
        rgb = self.render(data).astype(np.int32)
        segid = rgb[..., 0] | (rgb[..., 1] << 8) | (rgb[..., 2] << 16)
        scene = self._scene
        lut = np.full(scene.ngeom + 2, -1, dtype=np.int32)
        for i in range(scene.ngeom):
            g = scene.geoms[i]
            if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lut[g.segid + 1] = g.objid
        return lut[np.minimum(segid, scene.ngeom + 1)]

    def close(self) -> None:
        """Free the GL resources (idempotent)."""
        if self._gl is not None and self._shared:
            self._check_thread()
        if self._context is not None and self._gl is not None:
            _make_current(self._gl)
            self._context.free()
        self._context = None
        if self._gl is not None:
            _release(self._gl, self._shared)
        self._gl = None

    def __del__(self) -> None:
        # A renderer dropped without close() must still free its GL objects in its own
        # context: MjrContext's destructor frees them in whatever context is current, which
        # would delete another renderer's buffers (their frames then come out wrong). Only
        # the creating thread can make the context current; elsewhere it is left as it is.
        if getattr(self, "_context", None) is None:
            return
        if threading.get_ident() == self._thread_id:
            try:
                self.close()
            except Exception:  # noqa: BLE001  # at interpreter exit EGL may be gone already
                pass
        else:
            _orphans.append((self._context, self._gl))

    def _check_thread(self) -> None:
        if self._shared and threading.get_ident() != self._thread_id:
            raise RuntimeError(
                "this renderer shares its thread's GL context (share_context=True): use and "
                "close it from the thread that created it"
            )
