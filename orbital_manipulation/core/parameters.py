"""The parameter spec: type, range or choices, unit and meaning of every key (ROS-free).

``SHARED`` is the ``/**`` section every node reads (the cell and the controller), ``NODE_SCHEMAS[node]``
each node's own keys. The values live in ``config/default.yaml`` (the ROS 2 parameter file the
nodes load); ``config.py`` loads and validates against this spec, the nodes' ParameterDescriptors
carry it, and ``markdown_table`` renders docs/reference/parameters.md from it and the defaults
(``python -m orbital_manipulation.core.parameters`` prints it). Units: SI unless the key says _deg.
"""

from __future__ import annotations

import json
from pathlib import Path

from orbital_manipulation.core.config import (
    deep_merge,
    default_config_path,
    merge_files,
    node_parameters,
    read_parameter_file,
    to_ros_overrides,
)
from orbital_manipulation.core.spec import Bool, ConfigError, Num, NumList, Str, StrList, schema_keys, validate


def arm(which: str) -> dict:
    """The keys of one arm (``which``: R1, the needle, or R2, the light guide)."""
    return {
        "urdf": Str(allow_empty=False, doc=f"{which}: URDF, relative to the package share folder or absolute"),
        "tip_frame": Str(allow_empty=False, doc="URDF frame of the instrument tip"),
        "tip_offset": Num(min=0.0, max=1.0, unit="m", doc="extra shaft length along the tip frame's z axis"),
        "joint_prefix": Str(doc="JointState names = prefix + URDF joint names"),
        "base_xyz": NumList(length=3, unit="m", doc="robot base position in the world"),
        "base_rpy_deg": NumList(length=3, unit="deg", doc="robot base orientation (roll, pitch, yaw)"),
        "insertion_polar_deg": Num(gt=0.0, max=90.0, unit="deg", doc="insertion point on the eye: polar angle from "
                                                                     "the top"),
        "insertion_azimuth_deg": Num(min=-360.0, max=360.0, unit="deg", doc="insertion point: azimuth about the "
                                                                            "vertical from +x"),
        "initial_joints_deg": NumList(unit="deg", doc="initial joint positions q0"),
        "joint_lower_deg": NumList(unit="deg", doc="lower joint limits; [] = the URDF's"),
        "joint_upper_deg": NumList(unit="deg", doc="upper joint limits; [] = the URDF's"),
        "velocity_limit": NumList(gt=0.0, unit="rad/s", doc="joint velocity limits (far below the VS050's own)"),
        "microscope_points": StrList(doc="links kept below the microscope (C_m), e.g. joint5, flange"),
        "robot_points": StrList(doc="links kept on this arm's side of the robots plane (C_ro)"),
    }


def gain_distance(vfi: str) -> dict:
    """``safe_distance`` and ``gain`` of a distance VFI."""
    return {"safe_distance": Num(gt=0.0, max=1.0, unit="m", doc=f"{vfi}: safe distance"),
            "gain": Num(gt=0.0, unit="1/s", doc=f"{vfi}: VFI gain eta"), }


def gain(vfi: str) -> Num:
    return Num(gt=0.0, unit="1/s", doc=f"{vfi}: VFI gain eta")


RATE = dict(gt=0.0, max=10000.0, unit="Hz")
SECONDS = dict(gt=0.0, max=3600.0, unit="s")

SHARED = {
    "cell": {
        "eye": {"center": NumList(length=3, unit="m", doc="eye centre c in the world"),
                "radius": Num(gt=0.0, max=0.1, unit="m", doc="eye radius r")},
        "microscope": {
            "objective_height": Num(gt=0.0, unit="m", doc="objective plane above c (optical axis vertical through c)"),
            "pupil_radius": Num(gt=0.0, unit="m", doc="fov study: radius of the eye-fixed pupil opening"),
            "view_half_angle_deg": Num(gt=0.0, max=89.0, unit="deg", doc="fov study: cone of rays the objective "
                                                                         "accepts"),
        },
        "needle_arm": arm("R1, the needle arm"),
        "light_guide_arm": arm("R2, the light-guide arm"),
    },
    "controller": {
        "mode": Str(choices=("orbital", "fixed"), doc="orbital manipulation, or conventional fixed RCMs"),
        "rate_hz": Num(gt=0.0, max=10000.0, unit="Hz",
                       doc="control rate 1/T (docs/reference/math.md sec. 2: VFIs leak at 4 ms)"),
        "beta": Num(min=0.0, max=1.0, doc="priority of the needle task (paper eq. 4)"),
        "eta": Num(gt=0.0, unit="1/s", doc="task gain"),
        "damping": Num(min=0.0, doc="lambda, joint-velocity damping"),
        "joint_limit_gain": Num(gt=0.0, unit="1/s", doc="eta_j of C_j (joint limits, written into the QP box)"),
        "light_guide_task": Str(choices=("damp", "hold"), doc="damp: t2d = t2 (constraints move it); hold: keep its "
                                                              "initial tip"),
        "rcm_velocity_cost": Num(min=0.0, doc="extension: extra cost on RCM velocity (0 = the paper)"),
        "step_check": Bool(doc="discrete-time step check (core/step_check.py); false only to study the VFIs' leak, "
                               "never on a robot"),
        "constraints": {
            "rcm": gain_distance("C_R (fixed mode)"),
            "retina": {"margin": Num(gt=0.0, max=1.0, unit="m", doc="C_r: |t2| <= r - margin"),
                       "gain": gain("C_r")},
            "eye_wall": {"enabled": Bool(doc="C_w (extension, docs/reference/reach.md); "
                                             "false: exactly the paper's stacks"),
                         "margin": Num(min=0.0, max=1.0, unit="m", doc="C_w: needle |t1| <= r - margin (0: fundus "
                                                                       "targets on the retina)"),
                         "gain": gain("C_w")},
            "shaft": gain_distance("C_s"),
            "trocar": gain_distance("C_tr (fixed mode)"),
            "microscope": gain_distance("C_m"),
            "robots": gain_distance("C_ro"),
            "tip": gain_distance("C_t: |t1 - t2| <= safe distance"),
            "illumination": {"half_angle_deg": Num(gt=0.0, max=89.0, unit="deg", doc="C_i: illumination cone "
                                                                                     "half-angle"),
                             "gain": gain("C_i and the forward cone")},
            "orbital": {"safe_squared_distance": Num(gt=0.0, unit="m^2", doc="D_OM band half-width D_safe"),
                        "gain": gain("D_OM band")},
            "rotation": {"gain": gain("C_rot1, C_rot2"),
                         "height_fraction": Num(min=-1.0, max=1.0, doc="pi_rot2 this fraction of r above c"),
                         "min_start_margin": Num(min=0.0, unit="m", doc="least RCM distance from the planes at start")},
            "orbital_trocar": gain_distance("C'_tr (orbital mode)"),
        },
        "qp": {"eps_abs": Num(gt=0.0, doc="ProxSuite absolute tolerance (docs/reference/reach.md sec. 3)"),
               "max_iter": Num(integer=True, gt=0, doc="outer (ALM) iterations of the main solve; beyond: retried"),
               "max_iter_in": Num(integer=True, gt=0, doc="inner (Newton) iterations of each outer one"),
               "rho": Num(gt=0.0, doc="proximal rho (docs/notebook/proxsuite.md)"),
               "backend": Str(choices=("primal_dual_ldlt", "primal_ldlt", "automatic"),
                              doc="ProxSuite's dense factorisation (docs/reference/reach.md sec. 3)")},
        "step_budget": {
            "max_iter": Num(integer=True, min=0, doc="ProxSuite iterations of all of a step's extra solves "
                                                     "(retry, re-solves) together"),
            "time_fraction": Num(min=0.0, max=100.0, unit="T", doc="wall time of the step before an extra solve "
                                                                   "may start (with a clock: the nodes)"),
            # below half a period a retry's slices are too thin to converge (docs/reference/reach.md sec. 3)
            "retry_fraction": Num(min=0.5, max=100.0, unit="T", doc="the retry of a failed solve may run until this "
                                                                    "long after the step began"),
        },
    },
}

NODE_SCHEMAS: dict[str, dict] = {
    # one instance per arm, namespaced: /needle_arm/arm_interface, /light_guide_arm/arm_interface
    "arm_interface": {
        "arm": Str(choices=("needle_arm", "light_guide_arm"), doc="which arm of the cell"),
        "backend": Str(choices=("sim", "ros2_control", "sas"),
                       doc="sim: kinematic integration; ros2_control | sas: a real arm behind its driver "
                           "(ros/drivers/, with the safety of devices/driver_guard.py)"),
        "rate_hz": Num(**RATE, doc="measured_js and integration rate (also at once after every servo_jp)"),
        "cp_rate_hz": Num(**RATE, doc="measured_cp (tip pose) rate"),
        "command_timeout": Num(**SECONDS, doc="no servo_jp for this long -> hold still"),
        # a real backend (docs/reference/drivers.md): the safety on our side
        "state_timeout": Num(**SECONDS, doc="real backend: no fresh, finite driver state for this long -> hold"),
        "tracking_tolerance": Num(gt=0.0, max=1.0, unit="rad",
                                  doc="real backend: measured state vs the reference the sent set-points define, "
                                      "any joint ..."),
        "tracking_timeout": Num(**SECONDS, doc="... beyond the tolerance for this long -> hold (not following)"),
        "connect_timeout": Num(min=0.0, max=3600.0, unit="s",
                               doc="real backend: wait this long for the driver's first state (0 = for ever)"),
        "sched_priority": Num(integer=True, min=0, max=99,
                              doc="real backend, distributed layout: SCHED_FIFO priority of its executor and "
                                  "sender threads (the composed host schedules its own); 0 = normal"),
        "ros2_control": {
            "command_topic": Str(allow_empty=False, doc="the JointGroupPositionController's commands topic "
                                                        "(Float64MultiArray; relative: in the arm's namespace)"),
            "state_topic": Str(allow_empty=False, doc="joint_state_broadcaster's JointState topic"),
            "joints": StrList(doc="the driver's joint names, in its controller's order"),
            "period": Num(gt=0.0, max=1.0, unit="s", doc="the driver's update period (one set-point each)"),
        },
        "sas": {
            "prefix": Str(allow_empty=False, doc="sas_robot_driver topic prefix (<prefix>/set/..., <prefix>/get/...)"),
            "period": Num(gt=0.0, max=1.0, unit="s", doc="the driver's thread sampling time (one set-point each)"),
        },
    },
    "vfi_controller": {
        "state_timeout": Num(**SECONDS, doc="older joint states -> hold still"),
        "step_timeout": Num(**SECONDS, doc="lockstep: wait at most this for an arm to reach its set-point"),
        "publish_rate_hz": Num(**RATE, doc="/controller/margins, /controller/status, /controller/rcm"),
        "step_deadline": Num(gt=0.0, max=1000.0, unit="T", doc="a step that took longer (wall clock) is dropped: "
                                                               "hold \"step overrun\""),
        "publish_description": Bool(doc="latch /robot_description (the cell URDF)"),
    },
    # the composed layout's control host (ros/control_host.py, docs/reference/control_host.md)
    "control_host": {
        "sched_priority": Num(integer=True, min=0, max=99, doc="SCHED_FIFO priority of the loop thread; 0 = normal"),
        "cpu_affinity": NumList(min=0.0, doc="CPUs of the loop thread ([] = any); the host's other threads avoid "
                                             "them"),
        "publisher_cpus": Str(choices=("loop", "others"), doc="the publisher thread on the loop's CPUs or off them"),
        "cpu_dma_latency_us": Num(integer=True, min=-1, max=1000000, unit="us", doc="PM QoS request while running; "
                                                                                    "-1 = none"),
        "gil_reserve_us": Num(min=0.0, max=100000.0, unit="us", doc="the loop takes the GIL this long before each "
                                                                    "deadline; 0 = off"),
        "publish_queue": Num(integer=True, min=8, max=100000, doc="cycles the publisher thread may lag behind"),
        "record_full_rate": Bool(doc="/controller/servo_jp and /controller/measured_js every cycle"),
        "record_batch": Num(integer=True, min=1, max=1000, doc="cycles per full-rate record message"),
        "hosted_bridge": Bool(doc="the haptic bridge in the host (its target without a topic hop)"),
    },
    "eye_model": {
        "rate_hz": Num(**RATE, doc="/eye/measured_cp, /eye/angle, /eye/tilt"),
        "markers_rate_hz": Num(**RATE, doc="/eye/markers (at most rate_hz)"),
        "instrument_length": Num(gt=0.0, max=1.0, unit="m", doc="shaft length drawn from each tip"),
    },
    "recorder": {
        "bag_path": Str(doc="\"\" -> bags/om_<UTC date-time> in the working directory"),
        "topics": StrList(doc="[] -> every contracted topic (interfaces.CONTRACT_TOPICS)"),
        "config_path": Str(doc="file copied into the bag as params.yaml (\"\" -> own parameters)"),
    },
    # desired needle tip from the haptic device (devices.haptic)
    "haptic_bridge": {
        "scale": Num(gt=0.0, max=10.0, doc="needle motion / device motion"),
        "rotation_rpy_deg": NumList(length=3, unit="deg", doc="device frame -> world; a Geomagic Touch (y up): "
                                                              "[90, 0, 0]"),
        "cutoff_hz": Num(gt=0.0, max=10000.0, unit="Hz", doc="first-order tremor low-pass (tremor: 8-12 Hz)"),
        "max_speed": Num(gt=0.0, max=1.0, unit="m/s", doc="speed limit of the needle target"),
        "clamp_margin": Num(min=0.0, max=0.1, unit="m", doc="target kept in the ball |x - c| <= r - margin"),
        "timeout": Num(**SECONDS, doc="without a good device sample -> hold"),
        "max_jump": Num(gt=0.0, max=10.0, unit="m", doc="device motion between two samples -> reject"),
        "max_age": Num(**SECONDS, doc="older device stamps are stale -> reject"),
        "clutch_button": Num(integer=True, min=0, max=63, doc="Joy button index of the clutch (held = engaged)"),
        "watchdog_rate_hz": Num(**RATE, doc="silence check and hold output rate"),
        "frame_id": Str(allow_empty=False, doc="frame of /needle_arm/servo_cp (world)"),
        "input": Str(choices=("pose", "spacenav"), doc="pose: /touch/* (a Touch, remapped for CRTK); "
                                                      "spacenav: rate control from /spacenav/joy"),
        # rate control from a SpaceMouse (devices.spacenav; input: spacenav)
        "spacenav": {
            "max_speed": Num(gt=0.0, max=1.0, unit="m/s", doc="needle target speed at full deflection of one axis"),
            "deadband": Num(min=0.0, max=0.9, doc="|axis| at or below this reads as 0 (axes unitless, about [-1, 1])"),
        },
        # force feedback on /touch/servo_cf (devices.haptic.ForceFeedback)
        "force": {
            "enabled": Bool(doc="push the hand back when a constraint holds the needle"),
            "max_force": Num(min=0.0, max=20.0, unit="N", doc="saturation (a Geomagic Touch's peak force: 3.3)"),
            "rate_limit": Num(gt=0.0, max=10000.0, unit="N/s", doc="largest change of the force"),
            "onset": Num(gt=0.0, max=0.1, unit="m", doc="binding margin where the force begins (full at 0)"),
            "onset_rad": Num(gt=0.0, max=3.2, unit="rad", doc="the same for angular margins (C_i)"),
            "deadband": Num(min=0.0, max=0.1, unit="m", doc="hand-to-needle error of free motion (filter and lag)"),
            "full": Num(gt=0.0, max=0.1, unit="m", doc="hand-to-needle error of full force (> deadband)"),
            "cutoff_hz": Num(gt=0.0, max=1000.0, unit="Hz", doc="low-pass of the force (no buzz from QP chatter)"),
            "timeout": Num(**SECONDS, doc="older controller status/margins or needle tip -> zero force"),
            "ignore": StrList(doc="margin name prefixes that never bind the needle"),
        },
    },
    # the scripted haptic device (devices.patterns)
    "touch_device": {
        "pattern": Str(choices=("circle", "raster", "csv"), doc="the scripted motion"),
        "rate_hz": Num(**RATE, doc="/touch/measured_cp rate (a real Touch: up to 1 kHz)"),
        "buttons_rate_hz": Num(**RATE, doc="/touch/buttons rate (and at once on every change)"),
        "home": NumList(length=3, unit="m", doc="device position at t = 0 (device frame)"),
        "clutch_schedule": NumList(min=0.0, unit="s", doc="[t_on, t_off, ...], clutch held in between"),
        "frame_id": Str(allow_empty=False, doc="frame of /touch/measured_cp"),
        "wait_for_subscriber": Bool(doc="the pattern clock starts when the bridge listens"),
        "wait_for": {"measured_cp": StrList(doc="nodes that must subscribe to measured_cp first"),
                     "buttons": StrList(doc="nodes that must subscribe to buttons first")},
        "sched_priority": Num(integer=True, min=0, max=99, doc="SCHED_FIFO priority of its sampling thread; "
                                                               "0 = normal"),
        "circle": {"radius": Num(gt=0.0, max=1.0, unit="m", doc="circle radius (device)"),
                   "period": Num(gt=0.0, max=3600.0, unit="s", doc="one revolution")},
        "raster": {"width": Num(gt=0.0, max=1.0, unit="m", doc="raster width"),
                   "height": Num(gt=0.0, max=1.0, unit="m", doc="raster height"),
                   "spacing": Num(gt=0.0, max=1.0, unit="m", doc="line spacing"),
                   "speed": Num(gt=0.0, max=1.0, unit="m/s", doc="speed along the lines"),
                   "center_offset": NumList(length=3, unit="m", doc="raster centre from home")},
        "csv": {"file": Str(doc="t,x,y,z[,qx,qy,qz,qw][,clutch] in s and m"),
                "loop": Bool(doc="start again at the end")},
    },
    # the browser view (view/scene.py), served on 127.0.0.1 only
    "viewer": {
        "port": Num(integer=True, min=1024, max=65535, doc="http://127.0.0.1:<port> (the next free one if taken)"),
        "rate_hz": Num(min=1.0, max=60.0, unit="Hz", doc="redraw rate (the 3D scene and the numbers)"),
        "image_rate_hz": Num(min=0.5, max=30.0, unit="Hz", doc="microscope panel redraw rate"),
        "panel_pixels": Num(integer=True, min=32, max=512, doc="microscope panel size (pixels a side)"),
        "needle_js_topic": Str(allow_empty=False, doc="joint states of the needle arm"),
        "light_guide_js_topic": Str(allow_empty=False, doc="joint states of the light-guide arm"),
        "eye_topic": Str(allow_empty=False, doc="eye pose (rotation R_e)"),
        "eye_angle_topic": Str(allow_empty=False, doc="eye rotation angle"),
        "status_topic": Str(allow_empty=False, doc="controller/status JSON"),
        "description_topic": Str(allow_empty=False, doc="the cell URDF (latched)"),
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


def spec_of(schema: dict, dotted: str):
    """The spec of a dotted key in a nested schema (None if it has none)."""
    node = schema
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return None if isinstance(node, dict) else node


def section_schema(section: str) -> dict:
    """The spec of a parameter-file section: ``/**`` -> SHARED, ``/**/name`` or ``/ns/name`` -> its node's."""
    name = section.strip("/").rsplit("/", 1)[-1]
    return SHARED if name == "**" else NODE_SCHEMAS[name]


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|")


def markdown_table(path=None) -> str:
    """docs/reference/parameters.md: a table per section of the parameter file (default:
    config/default.yaml) with each key's type, default, range or choices, unit and meaning."""
    data = read_parameter_file(path or default_config_path())
    out = ["# Parameters", "",
           "Generated by `python -m orbital_manipulation.core.parameters` from the spec",
           "(`orbital_manipulation/core/parameters.py`) and the defaults (`config/default.yaml`); do not edit.",
           "`/**` is read by every node; units are SI unless the key says `_deg`; `T` is the control period.", ""]
    for section, body in data.items():
        schema = section_schema(section)
        out += [f"## `{section}`", "", "| key | type | default | range / choices | unit | description |",
                "|---|---|---|---|---|---|"]
        for key, value in to_ros_overrides(body["ros__parameters"]).items():
            spec = spec_of(schema, key)
            out.append(f"| `{key}` | {spec.kind} | `{_cell(json.dumps(value))}` | {_cell(spec.constraint)} | "
                       f"{spec.unit} | {_cell(spec.doc)} |")
        out.append("")
    return "\n".join(out).rstrip("\n") + "\n"


def missing_docs() -> list[str]:
    """Dotted keys of the spec without a description (a test keeps this empty)."""
    specs = [("", SHARED)] + [(f"{n}:", s) for n, s in NODE_SCHEMAS.items()]
    return [p + k for p, s in specs for k in schema_keys(s) if not spec_of(s, k).doc]


if __name__ == "__main__":
    print(markdown_table(), end="")


# ---------------------------------------------------------------- a loaded file against the spec
def load_shared(path: str | Path | None = None) -> dict:
    """Validated ``cell`` + ``controller`` parameters of a (possibly partial) parameter file
    layered over ``config/default.yaml`` (``merge_files``: as ``launch --config`` does)."""
    data = merge_files(path)
    shared = node_parameters(data, None)
    return validate(shared, SHARED)


def recorded_shared(path: str | Path) -> tuple[dict, list[str]]:
    """(validated ``cell`` + ``controller`` parameters, keys filled in) of a recorded parameter
    file (a bag's ``params.yaml``): a key this version has and the recording lacks (a bag recorded
    before the key existed) takes ``config/default.yaml``'s value and is named in the list; a
    wrong or unknown key still raises ``ConfigError``."""
    recorded = node_parameters(read_parameter_file(path), None)
    defaults = node_parameters(read_parameter_file(default_config_path()), None)
    present = to_ros_overrides(recorded)          # its dotted leaf keys
    filled = [k for k in schema_keys(SHARED) if k not in present]
    return validate(deep_merge(defaults, recorded) if filled else recorded, SHARED), filled


def validate_node(params: dict, node_schema: dict) -> dict:
    """Validate a node's full parameter set: the shared schema plus the node's own keys."""
    return validate(params, {**SHARED, **node_schema})
