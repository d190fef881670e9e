"""The driver connection an arm_interface's ``backend`` names (ros2_control or sas)."""

from __future__ import annotations

from orbital_manipulation.ros.drivers.ros2_control import Ros2ControlConnection
from orbital_manipulation.ros.drivers.sas import SasConnection


def make_connection(kind: str, node, backend, settings: dict, joint_names, connect_timeout=0.0, on_error=None,
                    hosted: bool = False):
    """The connection for an arm_interface ``backend`` (``settings``: its ``ros2_control`` or ``sas`` section)."""
    if kind == "ros2_control":
        return Ros2ControlConnection(node, backend, settings["command_topic"], settings["state_topic"],
                                     settings["joints"], connect_timeout, on_error, hosted)
    if kind == "sas":
        return SasConnection(node, backend, settings["prefix"], joint_names, connect_timeout, on_error, hosted)
    raise ValueError(f"no driver connection for backend {kind!r}")
