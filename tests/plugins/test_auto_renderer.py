"""``--renderer auto``: the faster available renderer at matching quality, chosen through the
renderer plugins' public ``check()``: gl on a hardware OpenGL, the ray marcher on a software
rasteriser (llvmpipe) or where there is no context."""
import sys

import pytest

from flamecli.render import select
from flamecli_plugins.renderers.gl import GLRenderer, is_software
from flamecli_plugins.renderers.raymarch import RaymarchRenderer


@pytest.mark.parametrize("renderer,software", [
    ("llvmpipe (LLVM 15.0.6, 256 bits)", True),
    ("softpipe", True),
    ("Mesa X11 swrast", True),
    ("NVIDIA GeForce RTX 4090/PCIe/SSE2", False),
    ("AMD Radeon RX 7900 XTX (radeonsi, navi31, LLVM 15.0.6, DRM 3.49)", False),
    ("", False),
])
def test_software_rasterisers_are_recognised(renderer, software):
    assert is_software({"renderer": renderer}) is software


def _auto(monkeypatch, capsys, probe):
    monkeypatch.setattr(select, "probe_gl", lambda *a, **k: probe)
    renderer, info = select.select_renderer("auto", say=lambda m: print(m, file=sys.stderr))
    return renderer, info, capsys.readouterr().err


def test_auto_prefers_the_ray_marcher_on_software_opengl(monkeypatch, capsys):
    probe = select.GLProbe(True, "osmesa", {"renderer": "llvmpipe (LLVM 15.0.6, 256 bits)", "software": True})
    renderer, info, err = _auto(monkeypatch, capsys, probe)
    assert renderer.name == info["name"] == "raymarch"
    assert "auto -> raymarch" in err and "llvmpipe" in err and "software" in info["why"]
    gl, gl_info = select.select_renderer("gl")  # still there when asked for by name
    assert gl_info["name"] == "gl" and gl.platform == "osmesa"


def test_auto_picks_gl_on_hardware_opengl(monkeypatch, capsys):
    probe = select.GLProbe(True, "egl", {"renderer": "NVIDIA GeForce RTX 4090/PCIe/SSE2", "software": False})
    renderer, info, err = _auto(monkeypatch, capsys, probe)
    assert renderer.name == info["name"] == "gl" and renderer.platform == "egl"
    assert "auto -> gl" in err and "hardware" in info["why"]


def test_check_is_public_on_both_renderers():
    assert RaymarchRenderer().check()["software"] is True
    probe = select.probe_gl()  # a child process runs GLRenderer(...).check()
    if not probe.ok:
        pytest.skip(f"no OpenGL context here: {probe.reason}")
    assert probe.info["software"] is is_software(probe.info)
    assert callable(GLRenderer.check)
