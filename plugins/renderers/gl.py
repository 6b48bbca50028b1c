"""``gl`` renderer: texture-based volume rendering with view-aligned slices (Cabral, Cam and
Foran 1994), as in thesis section 2.6, on a headless OpenGL context.

The volume ``(rho, rho t)`` is a 3D ``GL_RG32F`` texture with trilinear filtering; the
colour ramp a 1D ``GL_RGBA32F`` texture.  ``slices`` planes perpendicular to the view
direction cut the occupied box at equal depth steps ``dz``; each plane is drawn as one quad
covering the box's screen rectangle, and each fragment applies the transfer function of
:mod:`flamecli.render.colour` with path length ``ds = dz |p - eye| / ((p - eye) . forward)``
(the length of its own ray between two planes), so the slicer integrates the same
emission-absorption model as the ray marcher.  Planes are composited back to front with
premultiplied "over" (``GL_ONE, GL_ONE_MINUS_SRC_ALPHA``) into a ``GL_RGBA32F`` framebuffer
object, read back as floats, and converted to sRGB by the caller, exactly as for ``raymarch``.

The headless context (OSMesa, or EGL surfaceless) is :mod:`.gl_context`.  Nothing here
imports OpenGL until a renderer is first used (discovering the plugin must not touch OpenGL).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from flamecli.config.params import BadInput, Param

from .gl_context import PLATFORMS, Context

VERTEX_SHADER = """
#version 330 core
layout(location = 0) in vec3 world_in;
uniform mat4 mvp;
out vec3 world;
void main() {
    world = world_in;
    gl_Position = mvp * vec4(world_in, 1.0);
}
"""

FRAGMENT_SHADER = """
#version 330 core
in vec3 world;
out vec4 colour;
uniform sampler3D volume;     // (rho, rho t), trilinear, clamp to edge
uniform sampler1D ramp;       // linear rgb + opacity multiplier
uniform vec3 grid_lo;         // grid box
uniform vec3 grid_size;
uniform vec3 box_lo;          // occupied box: samples outside are empty
uniform vec3 box_hi;
uniform vec3 eye;
uniform vec3 forward;
uniform float dz;             // slice spacing along forward
uniform float opacity;        // extinction per metre at rest density
uniform float lut_size;
void main() {
    if (any(lessThan(world, box_lo)) || any(greaterThan(world, box_hi))) discard;
    vec2 s = texture(volume, (world - grid_lo) / grid_size).rg;
    if (s.r <= 1e-12) discard;
    float t = clamp(s.g / s.r, 0.0, 1.0);
    vec4 c = texture(ramp, (t * (lut_size - 1.0) + 0.5) / lut_size);
    vec3 r = world - eye;
    float ds = dz * length(r) / dot(r, forward);
    float a = 1.0 - exp(-opacity * s.r * c.a * ds);
    colour = vec4(c.rgb * a, a);
}
"""


def _look_at(view) -> np.ndarray:
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = view.right, view.up, -view.forward
    m[:3, 3] = -m[:3, :3] @ view.eye
    return m


def _perspective(tan_x: float, tan_y: float, near: float, far: float) -> np.ndarray:
    m = np.zeros((4, 4))
    m[0, 0], m[1, 1] = 1.0 / tan_x, 1.0 / tan_y
    m[2, 2] = -(far + near) / (far - near)
    m[2, 3] = -2.0 * far * near / (far - near)
    m[3, 2] = -1.0
    return m


def slice_geometry(volume, view, slices: int) -> tuple[np.ndarray, float]:
    """Triangles (6 vertices per slice, back to front) and the slice spacing ``dz``."""
    lo, hi = np.asarray(volume.occupied_lo, float), np.asarray(volume.occupied_hi, float)
    z_near, z_far = view.depth_range(lo, hi)
    z_near = max(z_near, 1e-4 * max(z_far, 1e-3))  # planes behind the eye are never drawn
    dz = (z_far - z_near) / slices
    x0, x1, y0, y1 = view.ndc_rect(lo, hi)
    z = z_far - (np.arange(slices) + 0.5) * dz  # back to front
    corners = np.array([(x0, y0), (x1, y0), (x1, y1), (x0, y0), (x1, y1), (x0, y1)])
    dirs = (view.forward[None, :] + corners[:, :1] * view.tan_x * view.right[None, :]
            + corners[:, 1:] * view.tan_y * view.up[None, :])
    verts = view.eye[None, None, :] + z[:, None, None] * dirs[None, :, :]
    return verts.reshape(-1, 3).astype(np.float32), float(dz)


#: OpenGL renderer strings of Mesa's CPU rasterisers: with one of them the slicer runs on the
#: same cores as the ray marcher and was measured slower at matching quality (docs/speed.md).
SOFTWARE_RENDERERS = ("llvmpipe", "softpipe", "swrast", "software rasterizer")


def is_software(info: dict) -> bool:
    """Whether a context's ``info`` (its ``GL_RENDERER`` string) is a CPU rasteriser."""
    text = str(info.get("renderer", "")).lower()
    return any(name in text for name in SOFTWARE_RENDERERS)


class GLRenderer:
    """View-aligned slices through a 3D texture on OSMesa/EGL (thesis 2.6, Cabral 1994)."""

    name = "gl"
    version = "1"
    params = (
        Param("slices", 64, "view-aligned slices through the flame's occupied box per frame "
              "(more: closer to the exact integral, slower)", "", 2, 4096, kind=int, group="gl"),
        Param("platform", "auto", "headless OpenGL platform: 'osmesa', 'egl' (surfaceless) or "
              "'auto' (osmesa where libOSMesa is installed, else egl)", choices=PLATFORMS, group="gl"),
    )

    def __init__(self, slices: int = 64, platform: str = "auto", **_ignored: Any) -> None:
        self.slices = int(slices)
        self.platform = platform
        self._ctx: Context | None = None
        self._fbo_size: tuple[int, int] | None = None
        self._tex_shape: tuple[int, ...] | None = None
        self._lut_key: bytes | None = None

    # ---------------------------------------------------------------- setup
    @property
    def info(self) -> dict:
        return dict(self._ctx.info) if self._ctx else {"platform": self.platform}

    def check(self) -> dict:
        """Create the context, the shaders and a small float framebuffer, exactly what a frame
        needs; returns :attr:`info` with ``software`` (:func:`is_software`).  Raises where
        any of it fails (``flame render``'s ``auto`` asks this of a child process)."""
        if self._ctx is None:
            self._setup()
        self._ensure_fbo(4, 4)
        return {**self.info, "software": is_software(self.info)}

    def _setup(self) -> None:
        try:
            self._ctx = Context(self.platform)
        except BadInput:
            raise
        except Exception as exc:
            raise RuntimeError(f"no OpenGL context ({self.platform}): {type(exc).__name__}: {exc}") from exc
        GL = self.GL = self._ctx.GL
        self._program = self._link(VERTEX_SHADER, FRAGMENT_SHADER)
        self._uniforms = {n: GL.glGetUniformLocation(self._program, n) for n in (
            "mvp", "volume", "ramp", "grid_lo", "grid_size", "box_lo", "box_hi", "eye",
            "forward", "dz", "opacity", "lut_size")}
        self._vao = GL.glGenVertexArrays(1)
        self._vbo = GL.glGenBuffers(1)
        GL.glBindVertexArray(self._vao)
        GL.glBindBuffer(GL.GL_ARRAY_BUFFER, self._vbo)
        GL.glEnableVertexAttribArray(0)
        GL.glVertexAttribPointer(0, 3, GL.GL_FLOAT, GL.GL_FALSE, 0, None)
        self._tex3d = self._texture(GL.GL_TEXTURE_3D)
        self._tex1d = self._texture(GL.GL_TEXTURE_1D)
        self._fbo = GL.glGenFramebuffers(1)
        self._colour = GL.glGenTextures(1)

    def _texture(self, target):
        GL = self.GL
        tex = GL.glGenTextures(1)
        GL.glBindTexture(target, tex)
        GL.glTexParameteri(target, GL.GL_TEXTURE_MIN_FILTER, GL.GL_LINEAR)
        GL.glTexParameteri(target, GL.GL_TEXTURE_MAG_FILTER, GL.GL_LINEAR)
        for wrap in (GL.GL_TEXTURE_WRAP_S, GL.GL_TEXTURE_WRAP_T, GL.GL_TEXTURE_WRAP_R):
            GL.glTexParameteri(target, wrap, GL.GL_CLAMP_TO_EDGE)
        return tex

    def _link(self, vs: str, fs: str):
        GL = self.GL
        prog = GL.glCreateProgram()
        for src, kind in ((vs, GL.GL_VERTEX_SHADER), (fs, GL.GL_FRAGMENT_SHADER)):
            sh = GL.glCreateShader(kind)
            GL.glShaderSource(sh, src)
            GL.glCompileShader(sh)
            if not GL.glGetShaderiv(sh, GL.GL_COMPILE_STATUS):
                raise RuntimeError("shader compile failed: " + GL.glGetShaderInfoLog(sh).decode())
            GL.glAttachShader(prog, sh)
        GL.glLinkProgram(prog)
        if not GL.glGetProgramiv(prog, GL.GL_LINK_STATUS):
            raise RuntimeError("shader link failed: " + GL.glGetProgramInfoLog(prog).decode())
        return prog

    def _ensure_fbo(self, width: int, height: int) -> None:
        GL = self.GL
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, self._fbo)
        if self._fbo_size != (width, height):
            GL.glBindTexture(GL.GL_TEXTURE_2D, self._colour)
            GL.glTexImage2D(GL.GL_TEXTURE_2D, 0, GL.GL_RGBA32F, width, height, 0, GL.GL_RGBA, GL.GL_FLOAT, None)
            GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MIN_FILTER, GL.GL_NEAREST)
            GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MAG_FILTER, GL.GL_NEAREST)
            GL.glFramebufferTexture2D(GL.GL_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0, GL.GL_TEXTURE_2D, self._colour, 0)
            status = GL.glCheckFramebufferStatus(GL.GL_FRAMEBUFFER)
            if status != GL.GL_FRAMEBUFFER_COMPLETE:
                raise RuntimeError(f"GL_RGBA32F framebuffer of {width}x{height} is incomplete (status {status:#x})")
            self._fbo_size = (width, height)

    def _upload(self, volume, transfer) -> None:
        GL = self.GL
        nz, ny, nx = volume.data.shape[:3]
        limit = int(GL.glGetIntegerv(GL.GL_MAX_3D_TEXTURE_SIZE))
        if max(nx, ny, nz) > limit:
            raise BadInput(f"render grid {nx}x{ny}x{nz} exceeds this OpenGL's 3D texture limit of "
                           f"{limit} voxels per side: raise render.voxel_size or use --renderer raymarch")
        GL.glActiveTexture(GL.GL_TEXTURE0)
        GL.glBindTexture(GL.GL_TEXTURE_3D, self._tex3d)
        GL.glPixelStorei(GL.GL_UNPACK_ALIGNMENT, 4)
        data = np.ascontiguousarray(volume.data, dtype=np.float32)
        if self._tex_shape == data.shape:
            GL.glTexSubImage3D(GL.GL_TEXTURE_3D, 0, 0, 0, 0, nx, ny, nz, GL.GL_RG, GL.GL_FLOAT, data)
        else:
            GL.glTexImage3D(GL.GL_TEXTURE_3D, 0, GL.GL_RG32F, nx, ny, nz, 0, GL.GL_RG, GL.GL_FLOAT, data)
            self._tex_shape = data.shape
        GL.glActiveTexture(GL.GL_TEXTURE1)
        GL.glBindTexture(GL.GL_TEXTURE_1D, self._tex1d)
        lut = np.ascontiguousarray(transfer.lut, dtype=np.float32)
        if self._lut_key != lut.tobytes():
            GL.glTexImage1D(GL.GL_TEXTURE_1D, 0, GL.GL_RGBA32F, len(lut), 0, GL.GL_RGBA, GL.GL_FLOAT, lut)
            self._lut_key = lut.tobytes()

    # ---------------------------------------------------------------- render
    def render(self, volume, camera, transfer, size: tuple[int, int]) -> np.ndarray:
        """Premultiplied linear RGBA float32 (height, width, 4), row 0 at the top."""
        width, height = int(size[0]), int(size[1])
        view = camera.view((width, height))
        if volume.empty:
            return np.zeros((height, width, 4), dtype=np.float32)
        if self._ctx is None:
            self._setup()
        self._ctx.make_current()
        GL = self.GL
        self._ensure_fbo(width, height)
        self._upload(volume, transfer)
        verts, dz = slice_geometry(volume, view, self.slices)
        z_near, z_far = view.depth_range(volume.occupied_lo, volume.occupied_hi)
        near = max(0.5 * z_near, 1e-5 * z_far, 1e-6)
        mvp = _perspective(view.tan_x, view.tan_y, near, 2.0 * z_far + 1e-3) @ _look_at(view)

        GL.glViewport(0, 0, width, height)
        GL.glDisable(GL.GL_DEPTH_TEST)
        GL.glDisable(GL.GL_CULL_FACE)
        GL.glClearColor(0.0, 0.0, 0.0, 0.0)
        GL.glClear(GL.GL_COLOR_BUFFER_BIT)
        GL.glEnable(GL.GL_BLEND)
        GL.glBlendFunc(GL.GL_ONE, GL.GL_ONE_MINUS_SRC_ALPHA)  # premultiplied "over", back to front
        GL.glUseProgram(self._program)
        u, g = self._uniforms, volume.grid
        GL.glUniformMatrix4fv(u["mvp"], 1, GL.GL_TRUE, mvp.astype(np.float32))
        GL.glUniform1i(u["volume"], 0)
        GL.glUniform1i(u["ramp"], 1)
        GL.glUniform3f(u["grid_lo"], *map(float, g.lo))
        GL.glUniform3f(u["grid_size"], *map(float, g.hi - g.lo))
        GL.glUniform3f(u["box_lo"], *map(float, volume.occupied_lo))
        GL.glUniform3f(u["box_hi"], *map(float, volume.occupied_hi))
        GL.glUniform3f(u["eye"], *map(float, view.eye))
        GL.glUniform3f(u["forward"], *map(float, view.forward))
        GL.glUniform1f(u["dz"], dz)
        GL.glUniform1f(u["opacity"], float(transfer.opacity))
        GL.glUniform1f(u["lut_size"], float(len(transfer.lut)))
        GL.glBindVertexArray(self._vao)
        GL.glBindBuffer(GL.GL_ARRAY_BUFFER, self._vbo)
        GL.glBufferData(GL.GL_ARRAY_BUFFER, verts.nbytes, verts, GL.GL_STREAM_DRAW)
        GL.glDrawArrays(GL.GL_TRIANGLES, 0, len(verts))
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 4)
        pixels = GL.glReadPixels(0, 0, width, height, GL.GL_RGBA, GL.GL_FLOAT)
        error = GL.glGetError()
        if error != GL.GL_NO_ERROR:
            raise RuntimeError(f"OpenGL error {error:#x} while rendering a {width}x{height} frame")
        image = np.frombuffer(pixels, dtype=np.float32).reshape(height, width, 4)
        return np.ascontiguousarray(image[::-1])  # GL's first row is the bottom one

    def close(self) -> None:
        if self._ctx is not None:
            self._ctx.destroy()
            self._ctx = None
