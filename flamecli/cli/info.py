"""``flame params``, ``flame plugins``, ``flame presets``: what is declared and installed."""
from __future__ import annotations

import click

from .exits import handle_errors, print_json


# --------------------------------------------------------------------------- params / plugins / presets
@click.command()
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@handle_errors
def params(as_json: bool) -> None:
    """List every declared parameter: name, unit, default, allowed range, description.

    Plugin parameters are listed as PLUGIN.KEY. Set any of them with --set KEY=VALUE or in
    a preset's [params] table.
    """
    from ..plugins import registry
    from ..config.scene import KNOB_SPACE, full_space

    space = full_space(registry())
    entries = [p.as_dict() for p in KNOB_SPACE] + [p.as_dict() for p in space]
    if as_json:
        print_json({"params": entries})
        return
    group = None
    for e in entries:
        if e["group"] != group:
            click.echo(f"{'' if group is None else chr(10)}[{e['group']}]")  # no blank first line
            group = e["group"]
        unit = f" {e['unit']}" if e["unit"] else ""
        click.echo(f"  {e['name']:<24} {e['default']!s:<10}{unit:<10} {e['range']}")
        click.echo(f"      {e['description']}")


@click.command()
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@handle_errors
def plugins(as_json: bool) -> None:
    """List every plugin by kind, with the package that registered it and its parameters.

    Plugins are found through the entry-point groups flamecli.neighbours, flamecli.thermal,
    flamecli.mapper and flamecli.renderer; a plugin that fails to load is listed with its
    error and the others still work.
    """
    from ..plugins import KINDS, registry

    reg = registry()
    out = {kind: [] for kind in KINDS}
    for e in reg.all():
        out[e.kind].append({
            "name": e.name, "origin": e.origin, "version": e.version, "ok": e.ok, "error": e.error,
            "params": [dict(p.as_dict(), name=f"{e.name}.{p.name}") for p in getattr(e.cls, "params", ())],
            "description": (e.cls.__doc__ or "").strip().splitlines()[0] if e.ok and e.cls.__doc__ else "",
        })
    if as_json:
        print_json({"plugins": out})
        return
    for kind in KINDS:
        click.echo(f"{kind}:")
        for e in out[kind]:
            status = "" if e["ok"] else f"  FAILED TO LOAD: {e['error']}"
            click.echo(f"  {e['name']:<10} ({e['origin']} {e['version']}){status}")
            if e["description"]:
                click.echo(f"      {e['description']}")
            for p in e["params"]:
                click.echo(f"      {p['name']:<22} {p['default']!s:<10} {p['range']}  {p['description']}")


@click.command()
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@handle_errors
def presets(as_json: bool) -> None:
    """List the built-in presets with their descriptions (use with --preset NAME)."""
    from ..config.presets import list_presets

    items = list_presets()
    if as_json:
        print_json({"presets": items})
        return
    width = max(len(i["name"]) for i in items)
    for i in items:
        click.echo(f"{i['name']:<{width}}  {i['description']}")
