"""Choosing a renderer: ``auto`` is the faster available renderer at matching quality: ``gl``
where a hardware OpenGL context can be created, else ``raymarch`` (on a software OpenGL such
as Mesa's llvmpipe the slicer shares the CPU with everything else and measured slower than
the ray marcher at matched quality: docs/speed.md, ``flame bench render``).

Whether a context can be created is asked of a child process (``python -c``), once per
process and cached: creating a context can crash a process outright (a driver abort), and
PyOpenGL fixes its platform at its first import, so the main process never imports OpenGL
just to find out.  The child tries OSMesa, then EGL surfaceless, and reports which worked.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

from ..config.params import BadInput
from ..plugins import Registry, registry as default_registry

PROBE_TIMEOUT_S = 60.0

# What the child runs: the gl plugin's own set-up (context, shaders, a float framebuffer),
# so the probe tests exactly what rendering needs.
_PROBE_CODE = r"""
import json, sys
from flamecli_plugins.renderers.gl import GLRenderer
print("FLAMECLI_GL_PROBE " + json.dumps(GLRenderer(platform=sys.argv[1]).check()))
"""


@dataclass(frozen=True)
class GLProbe:
    ok: bool
    platform: str | None = None
    info: dict = field(default_factory=dict)
    reason: str = ""


_PROBES: dict[tuple[str, ...], GLProbe] = {}


def _candidates() -> tuple[str, ...]:
    env = os.environ.get("PYOPENGL_PLATFORM", "")
    if env in ("osmesa", "egl"):
        return (env,)  # the user chose; a different one could not be loaded in-process anyway
    loaded = sys.modules.get("OpenGL.platform")
    if loaded is not None and getattr(loaded, "PLATFORM", None) is not None:
        name = type(loaded.PLATFORM).__name__
        return {"OSMesaPlatform": ("osmesa",), "EGLPlatform": ("egl",)}.get(name, ())
    return ("osmesa", "egl")


def probe_gl(platforms: tuple[str, ...] | None = None, timeout: float = PROBE_TIMEOUT_S) -> GLProbe:
    """Can this machine create the gl renderer's context?  Asked of a child process per
    candidate platform, first success wins; the answer is cached for this process."""
    cands = tuple(platforms) if platforms else _candidates()
    if cands in _PROBES:
        return _PROBES[cands]
    reasons = []
    result = None
    for platform in cands:
        env = dict(os.environ, PYOPENGL_PLATFORM=platform)
        if platform == "egl":
            env.setdefault("EGL_PLATFORM", "surfaceless")
        try:
            proc = subprocess.run([sys.executable, "-c", _PROBE_CODE, platform], env=env,
                                  capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            reasons.append(f"{platform}: timed out after {timeout:g} s")
            continue
        except OSError as exc:
            reasons.append(f"{platform}: {exc}")
            continue
        line = next((l for l in proc.stdout.splitlines() if l.startswith("FLAMECLI_GL_PROBE ")), None)
        if proc.returncode == 0 and line:
            result = GLProbe(True, platform, json.loads(line.split(" ", 1)[1]))
            break
        tail = (proc.stderr.strip().splitlines() or [f"exit status {proc.returncode}"])[-1]
        reasons.append(f"{platform}: {tail}")
    if result is None:
        result = GLProbe(False, reason="; ".join(reasons) if reasons else "no platform to try")
    _PROBES[cands] = result
    return result


def _settings_for(info_cls: type, settings: Mapping[str, Any]) -> dict[str, Any]:
    """The plugin's own settings from prefixed keys (``gl.slices``), validated."""
    from ..config.params import ParamSpace

    name = info_cls.name
    space = ParamSpace.of(info_cls.params, prefix=name)
    given = {k: v for k, v in settings.items() if k.startswith(name + ".")}
    values = {**space.defaults(), **space.validate(given)}
    return {k[len(name) + 1:]: v for k, v in values.items()}


def select_renderer(name: str, settings: Mapping[str, Any] | None = None, *,
                    say: Callable[[str], None] | None = None,
                    reg: Registry | None = None) -> tuple[Any, dict]:
    """Instantiate renderer ``name`` (``auto``, ``gl``, ``raymarch`` or a third-party plugin)
    with its prefixed settings.  Returns ``(renderer, description)``; ``auto`` says on
    ``say`` (stderr) which renderer it chose and why."""
    reg = reg or default_registry()
    settings = dict(settings or {})
    say = say or (lambda _msg: None)
    chosen = name
    why = ""
    if name == "auto":
        probe = probe_gl()
        if probe.ok and not probe.info.get("software"):
            chosen = "gl"
            why = f"hardware OpenGL context available ({probe.platform}: {probe.info.get('renderer', '?')})"
        elif probe.ok:
            chosen = "raymarch"
            why = (f"OpenGL is a software rasteriser ({probe.platform}: {probe.info.get('renderer', '?')}): "
                   f"the ray marcher is faster at matching quality; --renderer gl to use it anyway")
        else:
            chosen = "raymarch"
            why = f"no OpenGL context: {probe.reason}"
        say(f"flame render: renderer auto -> {chosen} ({why})")
    info = reg.get("renderer", chosen)
    own = _settings_for(info.cls, settings)
    if chosen == "gl":
        probe = probe_gl((own["platform"],) if own.get("platform", "auto") != "auto" else None)
        if not probe.ok:
            raise BadInput(f"renderer 'gl' needs an OpenGL context and none could be created "
                           f"({probe.reason}); use --renderer raymarch")
        if own.get("platform", "auto") == "auto":
            own["platform"] = probe.platform
    renderer = info.cls(**own)
    description = {"requested": name, "name": chosen, "plugin_version": getattr(info.cls, "version", None),
                   "distribution": info.origin, "distribution_version": info.version,
                   "settings": own}
    if why:
        description["why"] = why
    return renderer, description
