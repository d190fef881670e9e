"""Loading of ROS 2 parameter files, layered and validated against the spec.

The project's configuration is one ROS 2 parameter file (``config/default.yaml``): a ``/**``
section shared by every node (the cell and the controller) plus one section per node. The
core reads the same file without ROS, so a simulation, a study and the node graph all run on
exactly the same numbers. Every key is required (a file that omits one is refused with the
key's name); ``merge`` layers a user's partial file over the defaults first. The spec of every
key (type, range, unit, meaning) is ``core/parameters.py`` (which also validates a loaded file:
``load_shared``, ``recorded_shared``, ``validate_node``), its vocabulary ``core/spec.py``.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import yaml

from orbital_manipulation.core.resources import share_path
from orbital_manipulation.core.spec import ConfigError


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
