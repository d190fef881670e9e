"""The vocabulary of the parameter spec (ROS-free): value specs (``Num``, ``NumList``, ``Str``,
``StrList``, ``Bool``: type, range or choices, unit, one-line description) and validation of a
nested mapping against a schema, with errors that name the dotted key. The spec itself, every
key of every node, is ``core/parameters.py``; parameter files are read by ``core/config.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


class ConfigError(ValueError):
    """A parameter is missing, unknown, of the wrong type or out of range; ``key`` names it."""

    def __init__(self, key: str, message: str):
        super().__init__(f"parameter '{key}': {message}")
        self.key = key


# ---------------------------------------------------------------- value specs
# Each spec checks a value and documents it: ``unit`` and ``doc`` (one line) feed the parameter
# reference (core/parameters.py, docs/reference/parameters.md) and the nodes' ParameterDescriptors.
def _bounds(min=None, max=None, gt=None) -> str:
    parts = [f"> {gt:g}"] if gt is not None else []
    parts += [f">= {min:g}"] if min is not None else []
    parts += [f"<= {max:g}"] if max is not None else []
    return ", ".join(parts)


@dataclass(frozen=True)
class Num:
    """A real number with optional bounds (``min``/``max`` inclusive, ``gt`` exclusive)."""

    min: float | None = None
    max: float | None = None
    gt: float | None = None
    integer: bool = False
    unit: str = ""
    doc: str = ""

    kind = property(lambda self: "integer" if self.integer else "real")
    constraint = property(lambda self: _bounds(self.min, self.max, self.gt))

    def check(self, key, v):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(key, f"expected a number, got {type(v).__name__} {v!r}")
        if self.integer and not float(v).is_integer():
            raise ConfigError(key, f"expected an integer, got {v!r}")
        v = int(v) if self.integer else float(v)
        if not math.isfinite(v):
            raise ConfigError(key, f"must be finite, got {v!r}")
        if self.gt is not None and not v > self.gt:
            raise ConfigError(key, f"must be > {self.gt}, got {v}")
        if self.min is not None and v < self.min:
            raise ConfigError(key, f"must be >= {self.min}, got {v}")
        if self.max is not None and v > self.max:
            raise ConfigError(key, f"must be <= {self.max}, got {v}")
        return v


@dataclass(frozen=True)
class NumList:
    """A list of finite numbers; ``length`` fixes its size (None = any, 0 allowed)."""

    length: int | None = None
    min: float | None = None
    gt: float | None = None
    unit: str = ""
    doc: str = ""

    kind = property(lambda self: f"real[{self.length if self.length is not None else ''}]")
    constraint = property(lambda self: ("each " + _bounds(self.min, None, self.gt)) if _bounds(self.min, None, self.gt)
                          else "")

    def check(self, key, v):
        if not isinstance(v, (list, tuple)):
            raise ConfigError(key, f"expected a list of numbers, got {type(v).__name__} {v!r}")
        if self.length is not None and len(v) != self.length:
            raise ConfigError(key, f"expected {self.length} numbers, got {len(v)}")
        item = Num(min=self.min, gt=self.gt)
        return [item.check(f"{key}[{i}]", x) for i, x in enumerate(v)]


@dataclass(frozen=True)
class Str:
    choices: tuple[str, ...] | None = None
    allow_empty: bool = True
    unit: str = ""
    doc: str = ""

    kind = "string"
    constraint = property(lambda self: " | ".join(self.choices) if self.choices else
                          ("" if self.allow_empty else "not empty"))

    def check(self, key, v):
        if not isinstance(v, str):
            raise ConfigError(key, f"expected a string, got {type(v).__name__} {v!r}")
        if self.choices is not None and v not in self.choices:
            raise ConfigError(key, f"must be one of {list(self.choices)}, got {v!r}")
        if not self.allow_empty and not v:
            raise ConfigError(key, "must not be empty")
        return v


@dataclass(frozen=True)
class StrList:
    unit: str = ""
    doc: str = ""

    kind = "string[]"
    constraint = ""

    def check(self, key, v):
        if not isinstance(v, (list, tuple)) or not all(isinstance(x, str) for x in v):
            raise ConfigError(key, f"expected a list of strings, got {v!r}")
        return list(v)


@dataclass(frozen=True)
class Bool:
    unit: str = ""
    doc: str = ""

    kind = "bool"
    constraint = ""

    def check(self, key, v):
        if not isinstance(v, bool):
            raise ConfigError(key, f"expected true or false, got {v!r}")
        return v


def validate(params: dict, schema: dict, prefix: str = "") -> dict:
    """Check ``params`` against ``schema``; return a normalised deep copy.

    Missing keys, unknown keys, wrong types and out-of-range values raise ``ConfigError``
    naming the dotted key (``cell.eye.radius``).
    """
    if not isinstance(params, dict):
        raise ConfigError(prefix.rstrip(".") or "<root>", f"expected a mapping, got {params!r}")
    out = {}
    for key, spec in schema.items():
        full = prefix + key
        if key not in params:
            raise ConfigError(full, "missing")
        if isinstance(spec, dict):
            out[key] = validate(params[key], spec, full + ".")
        else:
            out[key] = spec.check(full, params[key])
    for key in params:
        if key not in schema:
            raise ConfigError(prefix + key, "unknown parameter" + suggestion(prefix + key, schema, prefix))
    return out


def schema_keys(schema: dict, prefix: str = "") -> list[str]:
    """Every dotted key of a schema (``controller.constraints.rcm.gain`` ...)."""
    out = []
    for key, spec in schema.items():
        out += schema_keys(spec, prefix + key + ".") if isinstance(spec, dict) else [prefix + key]
    return out


def suggestion(key: str, schema: dict, prefix: str = "") -> str:
    """``"; did you mean 'controller.eta'?"`` (difflib) for an unknown dotted ``key``, or ""."""
    import difflib

    candidates = schema_keys(schema, prefix) + [prefix + k for k, v in schema.items() if isinstance(v, dict)]
    close = difflib.get_close_matches(key, candidates, n=1, cutoff=0.6)
    return f"; did you mean '{close[0]}'?" if close else ""


def cli_number(spec: "Num", what: str = ""):
    """An argparse ``type=`` for a number checked by ``spec`` (finite, in range): a bad value is
    refused by argparse (message naming the option, exit 2) before anything starts."""
    import argparse

    def parse(text: str):
        try:
            value = int(text) if spec.integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if spec.integer else 'a number'}, "
                                             f"got {text!r}{what}") from None
        try:
            return spec.check("value", value)
        except ConfigError as exc:
            reason = str(exc).split(": ", 1)[1].rsplit(", got ", 1)[0]
            raise argparse.ArgumentTypeError(f"{reason}, got {text}{what}") from None

    parse.__name__ = "integer" if spec.integer else "number"     # argparse names the type in errors
    return parse
