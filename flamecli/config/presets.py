"""Presets: scenes as TOML data, installed with the package (``flamecli_presets``) and found
through importlib.resources, or loaded from a path.

Format::

    name = "default"
    description = "one line"
    seed = 0                       # optional
    [knobs]                        # volume, height, spread, turbulence, each 0..1
    height = 0.5
    [plugins]                      # optional: mapper, thermal, neighbours, renderer
    thermal = "cg"
    [params]                       # optional: any declared key, "PLUGIN.KEY" quoted
    "cg.rtol" = 1e-8

Optional top-level keys: ``control = true`` (feedback control) and ``ramp`` (a colour
ramp name, a PNG strip path relative to the preset, or ``[[t, r, g, b], ...]`` stops).
"""
from __future__ import annotations

import importlib.resources as resources
import tomllib
from pathlib import Path
from typing import Any, Mapping

from .params import BadInput
from .scene import KNOB_SPACE, KNOBS, PLUGIN_DEFAULTS, Scene

_TOP_KEYS = {"name", "description", "seed", "control", "ramp", "knobs", "plugins", "params"}


def normalise(name: str) -> str:
    """Preset names are case, space and hyphen insensitive: 'Wide-Spreading' == 'wide spreading'."""
    return "_".join(name.strip().lower().replace("-", " ").replace("_", " ").split())


def builtin() -> dict[str, Any]:
    """Built-in preset files by normalised name."""
    files = {}
    for entry in resources.files("flamecli_presets").iterdir():
        if entry.name.endswith(".toml"):
            files[normalise(entry.name[: -len(".toml")])] = entry
    return dict(sorted(files.items()))


def list_presets() -> list[dict[str, str]]:
    out = []
    for key, entry in builtin().items():
        scene = preset_from_dict(_parse(entry.read_text(encoding="utf-8"), entry.name), entry.name)
        out.append({"name": scene.name, "key": key, "description": scene.description})
    return out


def load_preset(name_or_path: str | Path) -> Scene:
    """Load a built-in preset by name, or a preset file by path."""
    from ..io import read_text

    text_name = str(name_or_path)
    path = Path(text_name)
    if text_name.endswith(".toml") or path.exists():
        return preset_from_dict(_parse(read_text(path, "preset file"), str(path)), str(path))
    presets = builtin()
    key = normalise(text_name)
    if key not in presets:
        raise BadInput(
            f"unknown preset {text_name!r}; available: {', '.join(presets)} (or give a .toml path)"
        )
    entry = presets[key]
    return preset_from_dict(_parse(entry.read_text(encoding="utf-8"), entry.name), entry.name)


def _parse(text: str, where: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise BadInput(f"preset {where}: not valid TOML: {exc}") from None


def preset_from_dict(data: Mapping[str, Any], where: str = "<preset>") -> Scene:
    """Build a Scene from preset data; every problem names the file, the key and the reason.

    Parameter *values* are checked against their declarations when the scene is resolved
    (plugins' keys are known only then); structure, knobs and plugin kinds are checked here.
    """
    if not data:
        raise BadInput(f"preset {where}: empty (a preset needs at least a name, a description or "
                       "[knobs]; see `flame presets`)")
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise BadInput(f"preset {where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(_TOP_KEYS)}")
    for table in ("knobs", "plugins", "params"):
        if table in data and not isinstance(data[table], dict):
            raise BadInput(f"preset {where}: '{table}' must be a table")
    for key in ("name", "description"):
        if key in data and not isinstance(data[key], str):
            raise BadInput(f"preset {where}: '{key}' must be text (in quotes), got {data[key]!r}")
    knobs = dict(data.get("knobs", {}))
    bad = set(knobs) - set(KNOBS)
    if bad:
        raise BadInput(f"preset {where}: unknown knob(s) {sorted(bad)}; knobs are {', '.join(KNOBS)}")
    try:
        for key, value in knobs.items():
            KNOB_SPACE[key].check_type(value, f"knob '{key}'")
        knobs = KNOB_SPACE.validate(knobs)
    except BadInput as exc:
        raise BadInput(f"preset {where}: knobs: {exc}") from None
    plugins = dict(data.get("plugins", {}))
    bad = set(plugins) - set(PLUGIN_DEFAULTS)
    if bad:
        raise BadInput(f"preset {where}: plugins: unknown kind(s) {sorted(bad)}; kinds are {', '.join(PLUGIN_DEFAULTS)}")
    for kind, plugin in plugins.items():
        if not isinstance(plugin, str):
            raise BadInput(f"preset {where}: plugins: '{kind}' must be a plugin name (text), got {plugin!r}")
    _check_param_types(data.get("params", {}), where)
    seed = data.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2 ** 63:
        raise BadInput(f"preset {where}: 'seed' must be an integer in [0, 2^63 - 1] (as --seed), got {seed!r}")
    control = data.get("control", False)
    if not isinstance(control, bool):
        raise BadInput(f"preset {where}: 'control' must be true or false, got {control!r}")
    ramp = data.get("ramp")
    if ramp is not None:
        from ..render.colour import parse_ramp

        try:
            parse_ramp(ramp, base_dir=Path(where).parent if Path(where).exists() else None)
        except BadInput as exc:
            raise BadInput(f"preset {where}: ramp: {exc}") from None
    name = data.get("name") or Path(where).stem
    return Scene(
        name=str(name),
        description=str(data.get("description", "")),
        knobs={**KNOB_SPACE.defaults(), **knobs},
        overrides=dict(data.get("params", {})),
        plugins={**PLUGIN_DEFAULTS, **plugins},
        seed=seed,
        control=control,
        ramp=ramp,
    )


def _check_param_types(params: Mapping[str, Any], where: str) -> None:
    """Every [params] entry checked here, so the message names the file: unknown keys, values
    out of range, and values of the wrong type, which are refused, not converted (``dt =
    "0.001"`` is a string where a number is declared).  Knobs in [params] are pointed to [knobs]."""
    from ..plugins import registry
    from .scene import full_space

    space = full_space(registry())
    for key, value in params.items():
        if key in KNOBS:
            raise BadInput(f"preset {where}: params: '{key}' is a visual knob: put it in [knobs]")
        try:
            space[key].check_type(value, f"'{key}'")  # unknown keys: BadInput with suggestions
            space[key].coerce(value)
        except BadInput as exc:
            raise BadInput(f"preset {where}: params: {exc}") from None


def to_toml(scene_dict: Mapping[str, Any]) -> str:
    """Write preset data as TOML (flat tables of numbers, strings and booleans only)."""

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        raise TypeError(f"cannot write {type(v).__name__} to a preset")

    lines = [f"{k} = {value(scene_dict[k])}" for k in ("name", "description", "seed", "control", "ramp")
             if k in scene_dict]
    for table in ("knobs", "plugins", "params"):
        entries = scene_dict.get(table) or {}
        if entries:
            lines.append(f"\n[{table}]")
            lines += [f'"{k}" = {value(v)}' for k, v in entries.items()]
    return "\n".join(lines) + "\n"
