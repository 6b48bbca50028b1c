"""Parameter declarations: one declaration per parameter, read by presets, ``--set``,
``flame params`` and the plugins alike.

A :class:`Param` carries name, unit, default, allowed range (or choices) and a
description.  A :class:`ParamSpace` is an ordered collection of them that validates
and coerces values, refusing unknown keys and out-of-range values with a message that
names the key and the allowed range.
"""
from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping


class BadInput(ValueError):
    """A user error: unknown key, out-of-range value, malformed preset.  Exit code 2."""


@dataclass(frozen=True)
class Param:
    name: str
    default: Any
    description: str
    unit: str = ""
    low: float | None = None
    high: float | None = None
    kind: type = float
    choices: tuple[str, ...] | None = None
    group: str = "physics"
    open_low: bool = False  # the range is (low, high]: low itself is refused

    def range_text(self) -> str:
        if self.choices is not None:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.kind is bool:
            return "true or false"
        if self.kind is str:
            return "text"
        lo = "-inf" if self.low is None else _fmt(self.low)
        hi = "inf" if self.high is None else _fmt(self.high)
        return f"{'(' if self.open_low else '['}{lo}, {hi}]"

    def coerce(self, value: Any, where: str | None = None) -> Any:
        """Convert ``value`` (possibly a string from the command line) and check its range.
        ``where`` names the value in messages (default ``parameter 'NAME'``; an option's
        ``--NAME``)."""
        shown = value if (where is not None and isinstance(value, str)) else repr(value)  # as typed
        if len(shown) > 60:
            shown = shown[:40] + f"... ({len(shown)} characters)"
        where = where or f"parameter '{self.name}'"
        if self.kind is str and self.choices is None:
            if not isinstance(value, str):
                raise BadInput(f"{where} = {shown} is not text")
            return value
        if self.choices is not None:
            text = str(value)
            if text not in self.choices:
                raise BadInput(f"{where} = {shown} is not allowed: expected {self.range_text()}")
            return text
        if self.kind is bool:
            if isinstance(value, bool):
                return value
            text = str(value).strip().lower()
            if text in ("1", "true", "yes", "on"):
                return True
            if text in ("0", "false", "no", "off"):
                return False
            raise BadInput(f"{where} = {shown} is not a boolean: expected {self.range_text()}")
        unit = f" {self.unit}" if self.unit else ""
        try:
            if self.kind is int:
                number = value
                if isinstance(value, str):  # "100000" or "1e5"
                    text = value.strip()
                    number = int(text) if text.lstrip("+-").isdigit() else float(text)
                if isinstance(number, float) and not math.isfinite(number):
                    raise BadInput(f"{where} = {shown} is {'NaN' if math.isnan(number) else 'infinite'}, "
                                   f"not an integer in the allowed range {self.range_text()}{unit}")
                if isinstance(number, bool) or (isinstance(number, float) and not number.is_integer()):
                    raise ValueError
                number = int(number)
            else:
                if isinstance(value, bool):
                    raise ValueError
                number = float(value)
        except BadInput:
            raise
        except (TypeError, ValueError, OverflowError):
            raise BadInput(
                f"{where} = {shown} is not {'an integer' if self.kind is int else 'a number'}"
                f" (allowed range {self.range_text()}{' ' + self.unit if self.unit else ''})"
            ) from None
        if isinstance(number, float) and not math.isfinite(number):
            what = "NaN" if math.isnan(number) else "infinite"
            raise BadInput(f"{where} = {shown} is {what}, not a number in the allowed range "
                           f"{self.range_text()}{unit}")
        if not self.in_range(number):
            raise BadInput(f"{where} = {shown} is out of range: allowed {self.range_text()}{unit}")
        return number

    def in_range(self, number: float) -> bool:
        if self.low is not None and (number <= self.low if self.open_low else number < self.low):
            return False
        return self.high is None or number <= self.high

    def check_type(self, value: Any, where: str) -> None:
        """Refuse a value of the wrong type from a typed file (TOML, JSON): a string where a
        number or a boolean is declared is not converted, e.g. ``dt = "0.001"``."""
        if self.choices is not None or self.kind is str:
            ok = isinstance(value, str)
            expected = "text"
        elif self.kind is bool:
            ok = isinstance(value, bool)
            expected = "true or false"
        else:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            expected = "an integer" if self.kind is int else "a number"
        if not ok:
            raise BadInput(f"{where} = {value!r} is a {_type_name(value)}, expected {expected}"
                           f" ({self.range_text()}{' ' + self.unit if self.unit else ''})")

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "default": self.default,
            "unit": self.unit,
            "range": self.range_text(),
            "group": self.group,
            "description": self.description,
        }


def _fmt(x: float) -> str:
    return f"{x:g}"


def _type_name(value: Any) -> str:
    return {str: "string", bool: "boolean", int: "integer", float: "number", list: "list",
            dict: "table"}.get(type(value), type(value).__name__)


@dataclass
class ParamSpace:
    """An ordered set of declarations, addressed by name (``cg.rtol`` for plugin keys)."""

    params: dict[str, Param] = field(default_factory=dict)

    @classmethod
    def of(cls, params: Iterable[Param], prefix: str = "") -> "ParamSpace":
        space = cls()
        for p in params:
            space.add(p if not prefix else _prefixed(p, prefix))
        return space

    def add(self, param: Param) -> None:
        if param.name in self.params:
            raise ValueError(f"parameter {param.name!r} declared twice")
        # validate the default against its own declaration
        param.coerce(param.default)
        self.params[param.name] = param

    def merge(self, other: "ParamSpace") -> "ParamSpace":
        merged = ParamSpace(dict(self.params))
        for p in other.params.values():
            merged.add(p)
        return merged

    def __contains__(self, name: str) -> bool:
        return name in self.params

    def __getitem__(self, name: str) -> Param:
        try:
            return self.params[name]
        except KeyError:
            raise BadInput(self.unknown_message(name)) from None

    def __iter__(self):
        return iter(self.params.values())

    def defaults(self) -> dict[str, Any]:
        return {name: p.default for name, p in self.params.items()}

    def unknown_message(self, name: str) -> str:
        close = difflib.get_close_matches(name, list(self.params), n=3)
        hint = f"; did you mean {', '.join(repr(c) for c in close)}?" if close else ""
        return f"unknown parameter {name!r}{hint} (see `flame params` for the list)"

    def validate(self, values: Mapping[str, Any]) -> dict[str, Any]:
        """Coerce every entry of ``values``; unknown keys and bad values raise :class:`BadInput`."""
        return {name: self[name].coerce(value) for name, value in values.items()}


def _prefixed(p: Param, prefix: str) -> Param:
    return Param(
        name=f"{prefix}.{p.name}",
        default=p.default,
        description=p.description,
        unit=p.unit,
        low=p.low,
        high=p.high,
        kind=p.kind,
        choices=p.choices,
        group=prefix,
        open_low=p.open_low,
    )


def settings_of(owner: str, params: Iterable[Param], settings: Mapping[str, Any]) -> dict[str, Any]:
    """A plugin's settings: every declared ``Param``'s default, overridden by ``settings``,
    each coerced and checked against its declaration.  An unknown key is refused with the
    same error for every plugin, naming the plugin and the keys it has."""
    declared = {p.name: p for p in params}
    for key in settings:
        if key not in declared:
            allowed = ", ".join(declared) or "none"
            raise BadInput(f"unknown setting {key!r} for {owner}; allowed: {allowed} (see `flame plugins`)")
    return {name: p.coerce(settings[name], f"{owner}.{name}") if name in settings else p.default
            for name, p in declared.items()}
