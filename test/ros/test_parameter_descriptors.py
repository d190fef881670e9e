"""The rclpy descriptors a real node declares from the parameter spec (core/parameters.py):
`ros2 param describe` shows each key's description, unit and range."""

import pytest


@pytest.fixture(scope="module")
def controller_node(tmp_path_factory):
    from node_helpers import NodeProcess, Probe

    node = NodeProcess("vfi_controller", tmp_path_factory.mktemp("param_logs"), ns="/param_test")
    probe = Probe("param_probe")
    yield node, probe
    probe.close()
    assert node.stop() == 0, node.output()


def test_a_node_describes_its_parameters_with_the_spec(controller_node):
    """What `ros2 param describe /vfi_controller controller.rate_hz` shows: the description with
    its unit, the range (an exclusive bound as from_value and "> x"), the choices."""
    from rcl_interfaces.srv import DescribeParameters

    node, probe = controller_node
    names = ["controller.rate_hz", "controller.mode", "controller.qp.max_iter", "step_deadline"]
    response = probe.call(DescribeParameters, "/param_test/vfi_controller/describe_parameters",
                          DescribeParameters.Request(names=names), timeout=60.0)
    d = {x.name: x for x in response.descriptors}
    rate = d["controller.rate_hz"]
    assert "control rate" in rate.description and "[Hz]" in rate.description and "> 0" in rate.description
    assert rate.read_only
    assert len(rate.floating_point_range) == 1
    assert rate.floating_point_range[0].from_value == 0.0 and rate.floating_point_range[0].to_value == 10000.0
    assert d["controller.mode"].description and "orbital" in d["controller.mode"].additional_constraints
    assert d["controller.qp.max_iter"].integer_range[0].from_value == 1
    assert d["step_deadline"].description and d["step_deadline"].floating_point_range[0].to_value == 1000.0
