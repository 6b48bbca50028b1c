"""The headless OpenGL context of the ``gl`` renderer (:mod:`.gl`): OSMesa
(``PYOPENGL_PLATFORM=osmesa``), or EGL surfaceless (``PYOPENGL_PLATFORM=egl``,
``EGL_PLATFORM=surfaceless``) where OSMesa is absent.  PyOpenGL picks its platform once per
process at import, so the environment is set just before that import (:func:`import_gl`)
and never at module import time: discovering the plugin must not touch OpenGL."""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

from flamecli.config.params import BadInput

PLATFORMS = ("auto", "osmesa", "egl")
_PLATFORM_CLASS = {"osmesa": "OSMesaPlatform", "egl": "EGLPlatform"}


def choose_platform(requested: str = "auto") -> str:
    """The PyOpenGL platform to use: the one already imported, else the request, else
    ``$PYOPENGL_PLATFORM`` if it names osmesa or egl, else OSMesa where its library is
    installed and EGL otherwise."""
    loaded = sys.modules.get("OpenGL.platform")
    if loaded is not None and getattr(loaded, "PLATFORM", None) is not None:
        name = type(loaded.PLATFORM).__name__
        for key, cls in _PLATFORM_CLASS.items():
            if name == cls:
                if requested not in ("auto", key):
                    raise BadInput(f"gl.platform = {requested!r}, but this process already loaded "
                                   f"OpenGL for {key!r} (PyOpenGL picks one platform per process)")
                return key
        raise BadInput(f"OpenGL was already imported in this process for platform {name}; "
                       f"the gl renderer needs osmesa or egl (set PYOPENGL_PLATFORM before starting)")
    if requested != "auto":
        return requested
    env = os.environ.get("PYOPENGL_PLATFORM", "")
    if env in ("osmesa", "egl"):
        return env
    return "osmesa" if ctypes.util.find_library("OSMesa") else "egl"


def import_gl(platform: str):
    """Import PyOpenGL for ``platform``, setting the environment first (only here)."""
    if "OpenGL.platform" not in sys.modules:
        os.environ["PYOPENGL_PLATFORM"] = platform
        if platform == "egl":
            os.environ.setdefault("EGL_PLATFORM", "surfaceless")
    from OpenGL import GL

    return GL


class Context:
    """A headless OpenGL context (OSMesa or EGL surfaceless); ``make_current`` before use."""

    def __init__(self, platform: str = "auto"):
        self.platform = choose_platform(platform)
        self.GL = import_gl(self.platform)
        if self.platform == "osmesa":
            self._create_osmesa()
        else:
            self._create_egl()
        GL = self.GL
        self.info = {
            "platform": self.platform,
            "vendor": GL.glGetString(GL.GL_VENDOR).decode(),
            "renderer": GL.glGetString(GL.GL_RENDERER).decode(),
            "version": GL.glGetString(GL.GL_VERSION).decode(),
        }

    def _create_osmesa(self) -> None:
        from OpenGL import osmesa

        self._osmesa = osmesa
        ctx = osmesa.OSMesaCreateContextExt(osmesa.OSMESA_RGBA, 0, 0, 0, None)
        if not ctx:
            raise RuntimeError("OSMesaCreateContextExt failed")
        self._ctx = ctx
        # a 1x1 default framebuffer: all drawing goes to our own FBO
        self._buffer = (ctypes.c_ubyte * 4)()
        self.make_current()

    def _create_egl(self) -> None:
        from OpenGL import EGL

        self._egl = EGL
        dpy = EGL.eglGetDisplay(EGL.EGL_DEFAULT_DISPLAY)
        major, minor = EGL.EGLint(), EGL.EGLint()
        if not dpy or not EGL.eglInitialize(dpy, ctypes.pointer(major), ctypes.pointer(minor)):
            get_platform_display = EGL.eglGetPlatformDisplayEXT  # EGL_EXT_platform_base
            dpy = get_platform_display(0x31DD, None, None)  # EGL_PLATFORM_SURFACELESS_MESA
            if not dpy or not EGL.eglInitialize(dpy, ctypes.pointer(major), ctypes.pointer(minor)):
                raise RuntimeError("eglInitialize failed (set EGL_PLATFORM=surfaceless?)")
        attribs = (EGL.EGLint * 9)(EGL.EGL_SURFACE_TYPE, EGL.EGL_PBUFFER_BIT,
                                   EGL.EGL_RENDERABLE_TYPE, EGL.EGL_OPENGL_BIT,
                                   EGL.EGL_RED_SIZE, 8, EGL.EGL_ALPHA_SIZE, 8, EGL.EGL_NONE)
        config, count = EGL.EGLConfig(), EGL.EGLint()
        if not EGL.eglChooseConfig(dpy, attribs, ctypes.pointer(config), 1, ctypes.pointer(count)) or count.value < 1:
            raise RuntimeError("eglChooseConfig found no OpenGL pbuffer configuration")
        # a 1x1 pbuffer where the driver offers one, else no surface at all
        # (EGL_KHR_surfaceless_context): all drawing goes to our own FBO either way
        surface = EGL.eglCreatePbufferSurface(
            dpy, config, (EGL.EGLint * 5)(EGL.EGL_WIDTH, 1, EGL.EGL_HEIGHT, 1, EGL.EGL_NONE))
        if not surface:
            surface = EGL.EGL_NO_SURFACE
        if not EGL.eglBindAPI(EGL.EGL_OPENGL_API):
            raise RuntimeError("eglBindAPI(EGL_OPENGL_API) failed")
        ctx = EGL.eglCreateContext(dpy, config, EGL.EGL_NO_CONTEXT, None)
        if not ctx:
            raise RuntimeError("eglCreateContext failed")
        self._dpy, self._surface, self._ctx = dpy, surface, ctx
        self.make_current()

    def make_current(self) -> None:
        if self.platform == "osmesa":
            GL = self.GL
            if not self._osmesa.OSMesaMakeCurrent(self._ctx, self._buffer, GL.GL_UNSIGNED_BYTE, 1, 1):
                raise RuntimeError("OSMesaMakeCurrent failed")
        else:
            EGL = self._egl
            if not EGL.eglMakeCurrent(self._dpy, self._surface, self._surface, self._ctx):
                raise RuntimeError("eglMakeCurrent failed")

    def destroy(self) -> None:
        if getattr(self, "_ctx", None) is None:
            return
        if self.platform == "osmesa":
            self._osmesa.OSMesaDestroyContext(self._ctx)
        else:
            EGL = self._egl
            EGL.eglMakeCurrent(self._dpy, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE, EGL.EGL_NO_CONTEXT)
            EGL.eglDestroyContext(self._dpy, self._ctx)
            if self._surface:
                EGL.eglDestroySurface(self._dpy, self._surface)
        self._ctx = None
