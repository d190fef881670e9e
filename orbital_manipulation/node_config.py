"""Parameter schemas of the nodes (ROS-free): ``NODE_SCHEMAS[node] = {key: spec}``.

A node validates the parameters rclpy gives it (the ``/**`` section plus every section that
addresses it, see ``config.node_parameters``) with ``config.validate_node(params,
NODE_SCHEMAS[node])``: the shared ``cell`` + ``controller`` schema plus the node's own keys.
Each entry is a plain dict; each helper adds its nodes' schemas here. Units: SI.
"""

from __future__ import annotations

from .config import Bool, Num, Str, StrList

RATE = Num(gt=0.0, max=10000.0)
SECONDS = Num(gt=0.0, max=3600.0)

NODE_SCHEMAS: dict[str, dict] = {
    # one instance per arm, namespaced: /needle_arm/arm_interface, /light_guide_arm/arm_interface
    "arm_interface": {
        "arm": Str(choices=("needle_arm", "light_guide_arm")),   # which arm of the cell
        "backend": Str(choices=("sim",)),      # the seam where a real driver plugs in (arm_backend.py)
        "rate_hz": RATE,                       # integration + measured_js rate
        "cp_rate_hz": RATE,                    # measured_cp (tip pose) rate
        "command_timeout": SECONDS,            # no servo_jp for this long -> hold still
    },
    "vfi_controller": {
        "state_timeout": SECONDS,              # joint states older than this -> hold still
        "publish_rate_hz": RATE,               # /controller/margins, status, rcm
        "publish_description": Bool(),         # latch /robot_description (the cell URDF)
    },
    "eye_model": {
        "rate_hz": RATE,                       # /eye/measured_cp, /eye/angle, /eye/markers
        "instrument_length": Num(gt=0.0, max=1.0),   # shaft length drawn from the tip (m)
    },
    "recorder": {
        "bag_path": Str(),                     # "" -> bags/om_<UTC date-time> in the working directory
        "topics": StrList(),                   # [] -> every contracted topic (bagging.CONTRACT_TOPICS)
        "config_path": Str(),                  # file copied into the bag as params.yaml ("" -> own parameters)
    },
}
