"""The parameter spec (core/parameters.py) against config/default.yaml and the generated reference
docs/reference/parameters.md (the descriptors a real node declares from it: test/ros/test_parameter_descriptors.py)."""

from pathlib import Path

from orbital_manipulation.core.config import default_config_path, read_parameter_file, to_ros_overrides
from orbital_manipulation.core.parameters import NODE_SCHEMAS, markdown_table, missing_docs, section_schema
from orbital_manipulation.core.spec import schema_keys, validate

REPO = Path(__file__).resolve().parents[2]


def test_every_section_of_default_yaml_has_exactly_the_keys_of_its_spec_and_its_defaults_validate():
    data = read_parameter_file(default_config_path())
    nodes = set()
    for section, body in data.items():
        schema = section_schema(section)
        params = body["ros__parameters"]
        assert sorted(to_ros_overrides(params)) == sorted(schema_keys(schema)), section
        validate(params, schema)
        nodes.add(section.strip("/").rsplit("/", 1)[-1])
    assert nodes == {"**", *NODE_SCHEMAS}


def test_every_key_of_the_spec_has_a_description():
    assert missing_docs() == []


def test_the_parameter_reference_is_the_generated_one():
    """docs/reference/parameters.md is generated: `python -m orbital_manipulation.core.parameters`."""
    committed = (REPO / "docs/reference/parameters.md").read_text()
    regenerate = "python -m orbital_manipulation.core.parameters > docs/reference/parameters.md"
    assert committed == markdown_table(), f"regenerate: {regenerate}"
