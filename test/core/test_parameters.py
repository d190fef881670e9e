"""The parameter spec (core/parameters.py) against config/default.yaml and the generated reference
docs/reference/parameters.md (the descriptors a real node declares from it: test/ros/test_parameter_descriptors.py)."""

from pathlib import Path

from orbital_manipulation.core.config import default_config_path, node_parameters, read_parameter_file, to_ros_overrides
from orbital_manipulation.core.parameters import (
    NODE_SCHEMAS,
    SHARED,
    markdown_table,
    missing_docs,
    section_schema,
    validate_node,
)
from orbital_manipulation.core.spec import schema_keys

REPO = Path(__file__).resolve().parents[2]


def test_every_node_of_default_yaml_gets_exactly_the_keys_of_its_spec_and_its_defaults_validate():
    """Each section holds only keys of its node's spec; what a node sees (``/**`` and every section
    that addresses it, as rcl merges them) is exactly its spec's keys, and validates."""
    data = read_parameter_file(default_config_path())
    nodes = set()
    for section, body in data.items():
        own = set(to_ros_overrides(body["ros__parameters"])) - set(schema_keys(SHARED))
        allowed = set(schema_keys(section_schema(section)))
        assert own <= allowed, (section, own - allowed)
        name = section.strip("/").rsplit("/", 1)
        nodes.add(name[-1])
        concrete = [k for k in data if k.strip("/").endswith(name[-1]) and not k.strip("/").startswith("**")]
        if name[-1] == "**" or (name[0] == "**" and concrete):
            continue           # a wildcard section: checked through the concrete nodes it reaches
        namespace = "/" + name[0] if len(name) == 2 and name[0] != "**" else ""
        seen = node_parameters(data, name[-1], namespace)
        assert sorted(to_ros_overrides(seen)) == sorted(schema_keys({**SHARED, **NODE_SCHEMAS[name[-1]]})), section
        validate_node(seen, NODE_SCHEMAS[name[-1]])
    assert nodes == {"**", *NODE_SCHEMAS}


def test_every_key_of_the_spec_has_a_description():
    assert missing_docs() == []


def test_the_parameter_reference_is_the_generated_one():
    """docs/reference/parameters.md is generated: `python -m orbital_manipulation.core.parameters`."""
    committed = (REPO / "docs/reference/parameters.md").read_text()
    regenerate = "python -m orbital_manipulation.core.parameters > docs/reference/parameters.md"
    assert committed == markdown_table(), f"regenerate: {regenerate}"
