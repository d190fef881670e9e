"""Parameter schemas of the nodes (ROS-free): ``NODE_SCHEMAS[node] = {key: spec}``.

A node validates the parameters rclpy gives it (the ``/**`` section plus every section that
addresses it, see ``config.node_parameters``) with ``config.validate_node(params,
NODE_SCHEMAS[node])``: the shared ``cell`` + ``controller`` schema plus the node's own keys.
Each entry is a plain dict; each helper adds its nodes' schemas here. Units: SI.
"""

from __future__ import annotations

from orbital_manipulation.core.config import Bool, ConfigError, Num, NumList, Str, StrList

RATE = Num(gt=0.0, max=10000.0)
SECONDS = Num(gt=0.0, max=3600.0)

NODE_SCHEMAS: dict[str, dict] = {
    # one instance per arm, namespaced: /needle_arm/arm_interface, /light_guide_arm/arm_interface
    "arm_interface": {
        "arm": Str(choices=("needle_arm", "light_guide_arm")),   # which arm of the cell
        "backend": Str(choices=("sim", "ros2_control", "sas")),   # sim, or a real arm's driver (ros/drivers/)
        "rate_hz": RATE,                       # integration + measured_js rate
        "cp_rate_hz": RATE,                    # measured_cp (tip pose) rate
        "command_timeout": SECONDS,            # no servo_jp for this long -> hold still
        # real backends (devices/driver_guard.py): the safety on our side
        "state_timeout": SECONDS,              # s without a fresh, finite driver state -> hold
        "tracking_tolerance": Num(gt=0.0, max=1.0),   # rad: measured vs the reference, any joint ...
        "tracking_timeout": SECONDS,           # ... for this long -> hold (the arm is not following)
        "connect_timeout": Num(min=0.0, max=3600.0),  # s for the driver's first state (0 = for ever)
        "ros2_control": {"command_topic": Str(allow_empty=False), "state_topic": Str(allow_empty=False),
                         "joints": StrList(), "period": Num(gt=0.0, max=1.0)},
        "sas": {"prefix": Str(allow_empty=False), "period": Num(gt=0.0, max=1.0)},
    },
    "vfi_controller": {
        "state_timeout": SECONDS,              # joint states older than this -> hold still
        "step_timeout": SECONDS,               # lockstep: wait at most this for both arms to finish a step
        "publish_rate_hz": RATE,               # /controller/margins, status, rcm
        "step_deadline": Num(gt=0.0, max=1000.0),   # x T: a longer step (wall clock) is dropped -> hold "step overrun"
        "publish_description": Bool(),         # latch /robot_description (the cell URDF)
    },
    # the composed layout's control host (ros/control_host.py): vfi_controller + both arm_interface
    # nodes in one process, one loop thread; these are its own parameters (section /**/control_host)
    "control_host": {
        "sched_priority": Num(integer=True, min=0, max=99),   # SCHED_FIFO priority of the loop thread; 0 = normal
        "cpu_affinity": NumList(min=0.0),      # CPUs the loop thread may run on; [] = any
        "publisher_cpus": Str(choices=("loop", "others")),   # the publisher thread: on the loop's CPUs, or off them
        "cpu_dma_latency_us": Num(integer=True, min=-1, max=1000000),   # PM QoS request while running; -1 = none
        "gil_reserve_us": Num(min=0.0, max=100000.0),   # the loop holds the GIL this long before each deadline; 0 = off
        "publish_queue": Num(integer=True, min=8, max=100000),   # cycles the publisher thread may lag behind
        "record_full_rate": Bool(),            # /controller/servo_jp + /controller/measured_js every cycle
        "record_batch": Num(integer=True, min=1, max=1000),   # cycles per full-rate record message
        "hosted_bridge": Bool(),               # the haptic bridge in the host (its target without a topic hop)
    },
    "eye_model": {
        "rate_hz": RATE,                       # /eye/measured_cp, /eye/angle, /eye/tilt
        "markers_rate_hz": RATE,               # /eye/markers (at most rate_hz)
        "instrument_length": Num(gt=0.0, max=1.0),   # shaft length drawn from the tip (m)
    },
    "recorder": {
        "bag_path": Str(),                     # "" -> bags/om_<UTC date-time> in the working directory
        "topics": StrList(),                   # [] -> every contracted topic (interfaces.CONTRACT_TOPICS)
        "config_path": Str(),                  # file copied into the bag as params.yaml ("" -> own parameters)
    },
    # desired needle tip from the haptic device (orbital_manipulation.devices.haptic, node haptic_bridge)
    "haptic_bridge": {
        "scale": Num(gt=0.0, max=10.0),        # needle motion / device motion (0.1: 100 mm -> 10 mm)
        "rotation_rpy_deg": NumList(length=3),  # device frame -> world (microscope) frame
        "cutoff_hz": Num(gt=0.0, max=10000.0),  # tremor low-pass, first order
        "max_speed": Num(gt=0.0, max=1.0),      # m/s of the needle target
        "clamp_margin": Num(min=0.0, max=0.1),  # target kept in the ball |x - c| <= r - margin
        "timeout": SECONDS,                     # s without a good device sample -> hold
        "max_jump": Num(gt=0.0, max=10.0),      # m of device motion between two samples -> reject
        "max_age": SECONDS,                     # s: older device stamps are stale -> reject
        "clutch_button": Num(integer=True, min=0, max=63),   # Joy button index of the clutch
        "watchdog_rate_hz": RATE,               # silence check + hold output rate
        "frame_id": Str(allow_empty=False),     # frame of /needle_arm/servo_cp (world)
        # force feedback on /touch/servo_cf (devices.haptic.ForceFeedback)
        "force": {
            "enabled": Bool(),
            "max_force": Num(min=0.0, max=20.0),        # N, saturation (Geomagic Touch: 3.3)
            "rate_limit": Num(gt=0.0, max=10000.0),     # N/s, largest change of the force
            "onset": Num(gt=0.0, max=0.1),              # m: margin where the force begins
            "onset_rad": Num(gt=0.0, max=3.2),          # rad: the same for angular margins (C_i)
            "deadband": Num(min=0.0, max=0.1),          # m: hand-to-needle error ignored
            "full": Num(gt=0.0, max=0.1),               # m: hand-to-needle error of full force (> deadband)
            "cutoff_hz": Num(gt=0.0, max=1000.0),       # low-pass of the force (no buzz from QP chatter)
            "timeout": SECONDS,                         # s: older controller status/margins/tip -> zero
            "ignore": StrList(),                        # margin name prefixes that never bind the needle
        },
    },
    # the scripted haptic device (orbital_manipulation.devices.patterns, node touch_device)
    "touch_device": {
        "pattern": Str(choices=("circle", "raster", "csv")),
        "rate_hz": RATE,                        # /touch/measured_cp rate (a real Touch: up to 1 kHz)
        "buttons_rate_hz": RATE,                # /touch/buttons rate
        "home": NumList(length=3),              # device position at t = 0 (m, device frame)
        "clutch_schedule": NumList(min=0.0),    # [t_on, t_off, ...] s, clutch held in between
        "frame_id": Str(allow_empty=False),
        "wait_for_subscriber": Bool(),          # pattern clock starts when the bridge listens
        "wait_for": {"measured_cp": StrList(), "buttons": StrList()},   # ... and these nodes subscribe (launch: recorder, bridge)
        "sched_priority": Num(integer=True, min=0, max=99),   # SCHED_FIFO priority of its thread (0 = normal)
        "circle": {"radius": Num(gt=0.0, max=1.0), "period": Num(gt=0.0, max=3600.0)},
        "raster": {"width": Num(gt=0.0, max=1.0), "height": Num(gt=0.0, max=1.0),
                   "spacing": Num(gt=0.0, max=1.0), "speed": Num(gt=0.0, max=1.0),
                   "center_offset": NumList(length=3)},
        "csv": {"file": Str(), "loop": Bool()},   # t,x,y,z[,qx,qy,qz,qw][,clutch] (s, m)
    },
    # the browser view (orbital_manipulation.tools.view_scene, node viewer), served on 127.0.0.1 only
    "viewer": {
        "port": Num(integer=True, min=1024, max=65535),   # http://127.0.0.1:<port> (the next free one if taken)
        "rate_hz": Num(min=1.0, max=60.0),              # redraw rate (the 3D scene and the numbers)
        "image_rate_hz": Num(min=0.5, max=30.0),        # microscope panel redraw rate
        "panel_pixels": Num(integer=True, min=32, max=512),   # microscope panel size (pixels a side)
        "needle_js_topic": Str(allow_empty=False),      # joint states of the needle arm
        "light_guide_js_topic": Str(allow_empty=False),  # ... and of the light-guide arm
        "eye_topic": Str(allow_empty=False),            # eye pose (rotation R_e)
        "eye_angle_topic": Str(allow_empty=False),      # eye rotation angle
        "status_topic": Str(allow_empty=False),         # controller/status JSON
        "description_topic": Str(allow_empty=False),    # the cell URDF (latched)
    },
}


def check_vfi_controller(params: dict) -> None:
    """What ``NODE_SCHEMAS["vfi_controller"]`` cannot say key by key: the controller's retry may
    run until ``controller.step_budget.retry_fraction`` T into a step, and a step that took longer
    than ``step_deadline`` T is dropped, so the first must be below the second (ConfigError)."""
    retry, deadline = params["controller"]["step_budget"]["retry_fraction"], params["step_deadline"]
    if retry >= deadline:
        raise ConfigError("controller.step_budget.retry_fraction",
                          f"must be below vfi_controller step_deadline ({deadline} T): a step that took longer is "
                          f"dropped, so a retry run to {retry} T would never be used")
