"""Value specs, loading of ROS 2 parameter files, validation with errors that name the key.

The project's configuration is one ROS 2 parameter file (``config/default.yaml``): a ``/**``
section shared by every node (the cell and the controller) plus one section per node. The
core reads the same file without ROS, so a simulation, a study and the node graph all run on
exactly the same numbers. Every key is required (a file that omits one is refused with the
key's name); ``merge`` layers a user's partial file over the defaults first. The spec of every
key (type, range, unit, meaning) is ``core/parameters.py``.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from orbital_manipulation.core.resources import share_path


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


# ------------------------------------------------------------- parameter files
def default_config_path() -> Path:
    return share_path("config", "default.yaml")


def read_parameter_file(path: str | Path) -> dict:
    """Read a ROS 2 parameter file: ``{node_name: {"ros__parameters": {...}}}``."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(str(path), f"cannot read parameter file: {exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(str(path), "a ROS 2 parameter file maps node names to ros__parameters")
    for node, section in data.items():
        if not isinstance(section, dict) or "ros__parameters" not in section:
            raise ConfigError(f"{node}", "each top-level entry needs a 'ros__parameters' mapping")
    return data


def section_matches(key: str, node_name: str, namespace: str = "") -> bool:
    """Does a parameter-file key address node ``namespace/node_name``? (rcl's rules: ``/**``,
    ``/**/name``, ``/ns/name``, and a bare ``name`` for a node in the root namespace.)"""
    full = "/".join(p for p in (namespace.strip("/"), node_name) if p)
    key = key.strip("/")
    if key == "**":
        return True
    if key.startswith("**/"):
        return key[3:] == node_name or full.endswith("/" + key[3:]) or full == key[3:]
    return key == full


def node_parameters(data: dict, node_name: str | None, namespace: str = "") -> dict:
    """The parameters node ``namespace/node_name`` sees: ``/**`` first, then every section that
    addresses it (``/**/name``, then ``/ns/name``), later sections overriding earlier ones."""
    params = copy.deepcopy(data.get("/**", {}).get("ros__parameters", {}))
    if node_name is not None:
        keys = [k for k in data if k.strip("/") != "**" and section_matches(k, node_name, namespace)]
        keys.sort(key=lambda k: k.strip("/").startswith("**"), reverse=True)  # wildcards first
        for key in keys:
            params = deep_merge(params, data[key].get("ros__parameters", {}))
    return params


def deep_merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def merge_files(user_path: str | Path | None) -> dict:
    """Defaults with a user's (possibly partial) parameter file layered on top."""
    data = read_parameter_file(default_config_path())
    if user_path is not None:
        data = deep_merge(data, read_parameter_file(user_path))
    return data


def load_shared(path: str | Path | None = None) -> dict:
    """Validated ``cell`` + ``controller`` parameters of a (possibly partial) parameter file
    layered over ``config/default.yaml`` (``merge_files``: as ``launch --config`` does)."""
    from orbital_manipulation.core.parameters import SHARED  # the spec (it imports the value specs here)

    data = merge_files(path)
    shared = node_parameters(data, None)
    return validate(shared, SHARED)


def recorded_shared(path: str | Path) -> tuple[dict, list[str]]:
    """(validated ``cell`` + ``controller`` parameters, keys filled in) of a recorded parameter
    file (a bag's ``params.yaml``): a key this version has and the recording lacks (a bag recorded
    before the key existed) takes ``config/default.yaml``'s value and is named in the list; a
    wrong or unknown key still raises ``ConfigError``."""
    from orbital_manipulation.core.parameters import SHARED

    recorded = node_parameters(read_parameter_file(path), None)
    defaults = node_parameters(read_parameter_file(default_config_path()), None)
    present = to_ros_overrides(recorded)          # its dotted leaf keys
    filled = [k for k in schema_keys(SHARED) if k not in present]
    return validate(deep_merge(defaults, recorded) if filled else recorded, SHARED), filled


def validate_node(params: dict, node_schema: dict) -> dict:
    """Validate a node's full parameter set: the shared schema plus the node's own keys."""
    from orbital_manipulation.core.parameters import SHARED

    return validate(params, {**SHARED, **node_schema})


def to_ros_overrides(params: dict, prefix: str = "") -> dict[str, Any]:
    """Flatten nested parameters to ROS 2 dotted names (what rclpy sees)."""
    flat = {}
    for key, value in params.items():
        name = prefix + key
        if isinstance(value, dict):
            flat.update(to_ros_overrides(value, name + "."))
        else:
            flat[name] = value
    return flat


def from_ros_overrides(flat: dict[str, Any]) -> dict:
    """Inverse of ``to_ros_overrides``: dotted names back to a nested mapping."""
    nested: dict = {}
    for name, value in flat.items():
        node = nested
        parts = name.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return nested
