"""vfi_controller: the two-arm VFI controller of the paper (core: controller.Controller) as a node.

    ros2 run orbital_manipulation vfi_controller --ros-args --params-file config/default.yaml

The node only translates between topics and ``core.control_loop.ControlLoop``, which owns the
controller and everything between two steps (lockstep, holds and their reasons, resends, mode
switches at a step boundary, step overrun). Alone (the distributed layout) it drives the loop
from its timer and the arms' joint states; inside the composed control host
(``ros/control_host.py``, ``hosted=True``) the host's loop thread ticks the same ControlLoop
and this node only publishes (from the host's publisher thread) and serves.

Every ``1 / controller.rate_hz`` s (default 1 kHz, T = 1 ms) it takes the newest joint states of
both arms and the desired needle tip, solves the QP (paper eq. 4) in the active mode and sends
``servo_jp`` (position = q + T qdot, velocity = qdot) to both arms. Lockstep: a tick is skipped
(counted in ``lockstep_waits``) until both arms have published joint states stamped after the
last command and at its set-point (an arm that has not after ``step_timeout`` is sent the same
set-points again), so each coordinated step is executed in full by both arms before the next is
planned (see ``step_done``); a step a hold interrupted is finished first when the arms return.
The next step is planned as soon as the second arm's joint state for the last one arrives
(event-driven, at most every T; the timer catches the rest: holds, stale inputs). The achieved rate
(``rate_hz`` in the status, steps per second) is therefore below 1 / (T + round trip); each step
integrates the time since the previous one (``step_period_ms`` in the status, between T and
``MAX_STEP_PERIOD``), so a slow loop does not slow the arms down, and the step check of the
core verifies each step at that period.

Subscribes (relative names; root namespace -> /needle_arm/...):
    needle_arm/measured_js, light_guide_arm/measured_js   sensor_msgs/JointState
    needle_arm/servo_cp      geometry_msgs/PoseStamped   desired needle tip (world; orientation ignored)
Publishes:
    needle_arm/servo_jp, light_guide_arm/servo_jp         sensor_msgs/JointState (position + velocity;
                             while holding: velocity 0 and no position = stop where you are)
    controller/status        std_msgs/String JSON, at ``publish_rate_hz`` and on every change:
        {"mode", "ok", "status" (solver status or why the arms hold), "held": reason or null,
         "solve_time_us", "iterations", "rows", "rate_hz" (control steps over the last second),
         "steps", "lockstep_waits", "resends", "overruns", "step_time_us", "max_step_us" (wall-clock
         time of the last / the longest Controller.step), "target_uses": [[servo_cp stamp, stamp
         of the first command planned with it], ...] since the last status (ns; the latency from
         a device sample to the arms' command), "target": [x, y, z] world,
         "worst": [constraint, margin], and the step budget's counters (docs/reference/reach.md):
         "retries", "retries_solved", "budget_overruns" (steps held with "step overrun" because
         the extra solves' budget ran out), "max_extra_iterations"}
    controller/margins       std_msgs/Float64MultiArray, at ``publish_rate_hz``: one margin per
                             constraint (m or rad; >= 0 holds) in the fixed order of
                             controller/margin_names (the union of both modes' stacks); NaN =
                             not in the active mode's stack
    controller/margin_names  std_msgs/String (latched) JSON list of constraint names
    controller/mode          std_msgs/String (latched) "orbital" | "fixed"
    controller/registration  sensor_msgs/JointState (latched) the joint states the RCMs were last
                             registered at (start, mode switch), stamped; header.frame_id = mode
    controller/rcm           geometry_msgs/PoseArray ("world"), at ``publish_rate_hz``: the RCM
                             points p_1, p_2 (arm order of the cell), identity orientations
    robot_description        std_msgs/String (latched) the cell URDF (``publish_description``)
Services:
    controller/set_orbital   std_srvs/SetBool  true: orbital manipulation, false: fixed RCMs;
                             switches at the next lockstep boundary (both arms at their set-points;
                             Controller.set_mode re-registers the RCMs there)
    controller/hold          std_srvs/Trigger  hold still (zero velocity) until controller/resume
    controller/resume        std_srvs/Trigger  release a hold

Holding still (zero velocity to both arms, reason in controller/status and the log, once per
change): joint states missing or older than ``state_timeout``; a rejected joint state (NaN, wrong
length, outside the joint limits); a failed solve; a step that took longer than ``step_deadline``
x T of wall-clock time (``step overrun``: its result is dropped, the next cycle plans again); a
hold request. A rejected target is logged and the previous one kept. Before the first servo_cp the target is the
needle tip where the controller started. Inputs returning -> motion resumes. The controller is
built at the first joint states of both arms; if that configuration violates a constraint
(StartupError) the node logs the constraint and exits with code 3.

Real arms (``backend: ros2_control | sas``) in the distributed layout: an arm whose driver guard
holds (``/<arm>/status`` "fault") holds both arms here too, named in controller/status; after a
resume the RCMs are re-registered at the measured joints; controller/resume also asks each arm's
``driver_resume`` (ros/controller_drivers.py).
"""

from __future__ import annotations

import json
import math
import time

import numpy as np
from geometry_msgs.msg import Pose, PoseArray, PoseStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String
from std_srvs.srv import SetBool, Trigger

from orbital_manipulation.bags.io import stamp_ns
from orbital_manipulation.core.cell import Cell
from orbital_manipulation.core.control_loop import MAX_STEP_PERIOD, ControlLoop  # noqa: F401
from orbital_manipulation.core.controller import StartupError, margin_names
from orbital_manipulation.core.parameters import check_vfi_controller
from orbital_manipulation.ros.controller_drivers import ControllerDrivers
from orbital_manipulation.ros.diagnostics import Diagnostics, log_at
from orbital_manipulation.ros.interfaces import relative
from orbital_manipulation.ros.msgs import (
    LATCHED,
    STREAM_PUB,
    STREAM_SUB,
    joint_positions,
    joint_state_msg,
    pose_from_msg,
    time_msg,
)
from orbital_manipulation.ros.node import OMNode
from orbital_manipulation.ros.runner import EXIT_STARTUP, main_for

__all__ = ["VFIController", "margin_names", "main"]

OVERRUN_LOG_PERIOD = 10.0   # s: step overruns are logged as one summary line at most this often


class VFIController(ControllerDrivers, OMNode):
    def __init__(self, hosted: bool = False, subscribe_target: bool = True):
        """``hosted``: in the control host (its loop thread ticks the loop and reads the arms);
        ``subscribe_target``: read the needle target from ``servo_cp`` (False when the host's own
        haptic bridge hands it over)."""
        super().__init__("vfi_controller")
        p = self.params
        check_vfi_controller(p)
        self.hosted = hosted
        self.cell = Cell.from_config(p["cell"])
        self.cparams = p["controller"]
        self.period = 1.0 / self.cparams["rate_hz"]
        self.publish_period = 1.0 / p["publish_rate_hz"]
        # composed: holds are commanded every cycle (no queue to flood); distributed: at 10 Hz
        self.loop = ControlLoop(self.cell, self.cparams, state_timeout=p["state_timeout"],
                                step_timeout=p["step_timeout"], step_deadline=p["step_deadline"] * self.period,
                                hold_repeat=0.0 if hosted else 0.1,
                                # the host stamps everything with the system clock (= ROS time
                                # without use_sim_time) without an rclpy call in its loop thread
                                stamp_clock=time.time_ns if hosted else lambda: self.get_clock().now().nanoseconds)
        self.names = self.loop.names
        self.loop.warm_up()      # the one-time costs of a first controller here, not in the first tick
        self.margin_names = None
        self._last_key = None
        self._before_overrun = None
        self._overrun_logged, self._overruns_logged = -OVERRUN_LOG_PERIOD, 0
        self._last_publish = 0.0
        #: called with (status dict, margins by name or None) after each status published: the
        #: control host feeds its own haptic bridge's force feedback in-process
        self.report_sink = None

        self.pub_servo = [self.create_publisher(JointState, relative(f"/{a}/servo_jp"), STREAM_PUB)
                          for a in self.cell.names]
        self.pub_status = self.create_publisher(String, relative("/controller/status"), STREAM_PUB)
        self.pub_margins = self.create_publisher(Float64MultiArray, relative("/controller/margins"), STREAM_PUB)
        self.pub_names = self.create_publisher(String, relative("/controller/margin_names"), LATCHED)
        self.pub_mode = self.create_publisher(String, relative("/controller/mode"), LATCHED)
        self.pub_rcm = self.create_publisher(PoseArray, relative("/controller/rcm"), STREAM_PUB)
        self.diagnostics = Diagnostics(self)
        self.pub_registration = self.create_publisher(JointState, relative("/controller/registration"), LATCHED)
        if p["publish_description"]:
            self.pub_description = self.create_publisher(String, relative("/robot_description"), LATCHED)
            self.pub_description.publish(String(data=self.cell.urdf()))
        if not hosted:      # the host reads the arm backends itself
            for i, a in enumerate(self.cell.names):
                self.create_subscription(JointState, relative(f"/{a}/measured_js"),
                                         lambda msg, i=i: self.on_joint_state(i, msg), STREAM_SUB)
            self._watch_drivers()   # real arms: their guards' holds and restarts (ros/controller_drivers.py)
        if subscribe_target:    # the host's own haptic bridge hands its targets to the loop directly
            self.create_subscription(PoseStamped, relative("/needle_arm/servo_cp"), self.on_target, STREAM_SUB)
        self.create_service(SetBool, relative("/controller/set_orbital"), self.on_set_orbital)
        self.create_service(Trigger, relative("/controller/hold"), self.on_hold)
        self.create_service(Trigger, relative("/controller/resume"), self.on_resume)
        if not hosted:
            self.create_timer(self.period, self.tick)
        self.get_logger().info(f"VFI controller: {self.cparams['mode']} mode at {self.cparams['rate_hz']:.0f} Hz"
                               + (" (in the control host)" if hosted else "") + "; waiting for joint states")

    # ------------------------------------------------------------ inputs
    def on_joint_state(self, i: int, msg: JointState) -> None:
        now = time.monotonic()
        try:
            q = joint_positions(msg, self.names[i])
        except ValueError as exc:
            self.loop.reject_state(i, str(exc))
            self.log_state(f"js{i}", f"rejected {self.cell.names[i]}/measured_js: {exc}")
            return
        reason = self.loop.joint_state(i, q, stamp_ns(msg.header.stamp), now)
        if reason is not None:
            self.log_state(f"js{i}", f"rejected {self.cell.names[i]}/measured_js: {reason}")
            return
        self.hold_for_drivers(i)
        # event-driven: plan the next step as soon as both arms have made the last one (the timer
        # would add up to one period of latency), never more often than rate_hz
        if self.loop.ready(now):
            self.tick()

    def on_target(self, msg: PoseStamped) -> None:
        try:
            p, _ = pose_from_msg(msg)
        except ValueError as exc:
            self.log_state("target", f"rejected {self.cell.names[0]}/servo_cp: {exc}; keeping the previous target")
            return
        if msg.header.frame_id not in ("", "world"):
            self.log_state("target", f"rejected servo_cp in frame {msg.header.frame_id!r} (expected 'world')")
            return
        self.loop.set_target(p, stamp_ns(msg.header.stamp))

    # ------------------------------------------------------------ services
    def on_set_orbital(self, req, res):
        # applied at the next lockstep boundary, where both arms stand at their set-points:
        # registering the RCMs at a half-made step would register a deformed eye
        res.success, res.message = self.loop.request_mode("orbital" if req.data else "fixed")
        return res

    def on_hold(self, req, res):
        self.loop.hold()
        res.success, res.message = True, "holding until controller/resume"
        return res

    def on_resume(self, req, res):
        was = self.loop.resume()
        res.success, res.message = True, "resumed" if was else "was not held"
        if not self.hosted:
            res.message += self.resume_drivers()
        return res

    # ------------------------------------------------------------ the loop (distributed layout)
    def tick(self) -> None:
        self.supervise_drivers()
        try:
            t = self.loop.tick(time.monotonic())
        except StartupError as exc:
            self.get_logger().error(f"start-up check failed at the measured joint states: {exc}")
            self.exit_code = EXIT_STARTUP
            return
        self.handle_tick(t, status=self.loop.status() if not t.waited else None)

    # ------------------------------------------------------------ outputs
    def handle_tick(self, t, status: dict | None, publish_command: bool = True) -> None:
        """Everything one tick has to tell: the command (unless the host commands the backends),
        a registration, the status. ``status`` (``ControlLoop.status()`` taken right after the tick)
        is None for a lockstep wait."""
        if t.registered:
            self.registered(t.registered, t.registration_q, t.registration_stamp_ns)
        if t.command is not None:
            if t.command.kind == "resend":
                dist = self.loop.resend_distance()
                self.log_state("resend", "lockstep: re-sending the step's set-points, distance from them (rad): "
                               + ", ".join(f"{a} {d:.2e}" for a, d in dist.items()))
            if publish_command:
                self.publish_command(t.command)
        if t.traceback and self.throttle("step-exception", t.status):
            self.get_logger().error("controller step raised:\n" + t.traceback)
        if status is not None:
            self.report(t, status)

    def publish_command(self, cmd, arms=(0, 1)) -> None:
        """servo_jp of ``arms``: set-points + velocity, or (a hold) velocity 0 and no position."""
        stamp = time_msg(cmd.stamp_ns)
        for i in arms:
            self.pub_servo[i].publish(joint_state_msg(self.names[i], [] if cmd.q_des is None else cmd.q_des[i],
                                                      cmd.qdot[i], stamp=stamp))

    def registered(self, mode: str, q, stamp_ns: int | None = None, note: str | None = None) -> None:
        """The controller (re-)registered the RCMs at ``q``: latch the mode, the margin names (once)
        and controller/registration (stamped, mode in frame_id), so a bag replay registers exactly
        where the controller did."""
        if self.margin_names is None:
            self.margin_names = margin_names(self.loop.controller)
            self.pub_names.publish(String(data=json.dumps(self.margin_names)))
            self.get_logger().info("controller registered the RCMs at the measured joint states")
        else:
            self.get_logger().info(note or f"switched to {mode} mode")
        self.pub_mode.publish(String(data=mode))
        stamp = time_msg(stamp_ns) if stamp_ns is not None else self.get_clock().now().to_msg()
        msg = joint_state_msg(self.cell.joint_names, q, np.zeros(self.cell.n), stamp=stamp)
        msg.header.frame_id = mode
        self.pub_registration.publish(msg)

    def report(self, t, st) -> None:
        """Log on change (one-cycle ``step overrun`` holds as a summary line at most every
        ``OVERRUN_LOG_PERIOD`` s, the recovery after them not at all);
        publish status/margins/rcm at publish_rate_hz and on every change. ``st``: the status dict,
        or a function that builds it (the host calls it only on a change or when one is due)."""
        key = t.key
        self.diagnostics.update(diagnostic_level(t.ok, key, t.status), t.status, self.diagnostic_values)
        changed = key != self._last_key
        now = time.monotonic()
        if not changed and now - self._last_publish < self.publish_period:
            return
        if callable(st):
            st = st()
        if changed:
            was, self._last_key = self._last_key, key
            if key == "overrun":
                if was != "overrun":
                    self._before_overrun = was
                now = time.monotonic()
                if now - self._overrun_logged >= OVERRUN_LOG_PERIOD:   # a summary, not a line per cycle
                    n = st.get("overruns", 0)
                    self.get_logger().warning(f"{t.status} ({n - self._overruns_logged} overrun(s) since the last "
                                              f"such line, {n} in all; longest step {st.get('max_step_us', 0):.0f} us)")
                    self._overrun_logged, self._overruns_logged = now, n
            elif was == "overrun" and key == self._before_overrun:
                pass        # back to what it did before a one-cycle overrun: nothing new to tell
            elif t.ok and key is None:
                self.get_logger().info(f"tracking ({st['mode']} mode)")
            else:
                log_at(self.get_logger(), "info" if t.ok or key == "waiting" else "warn", t.status)
        self._last_publish = now
        st["target_uses"] = self.loop.take_target_uses()
        self.pub_status.publish(String(data=json.dumps(st)))
        res = self.loop.last_result
        margins = None
        if res is not None and res.margins and self.margin_names:
            margins = {n: float(res.margins.get(n, math.nan)) for n in self.margin_names}
            msg = Float64MultiArray()
            msg.layout.dim = [MultiArrayDimension(label="constraint", size=len(self.margin_names),
                                                  stride=len(self.margin_names))]
            msg.data = list(margins.values())
            self.pub_margins.publish(msg)
        if self.report_sink is not None:
            self.report_sink(st, margins)
        if res is not None and res.state is not None:
            pa = PoseArray()
            pa.header.frame_id = "world"
            pa.header.stamp = self.get_clock().now().to_msg()
            for arm in res.state.arms:
                pose = Pose()
                pose.position.x, pose.position.y, pose.position.z = (float(v) for v in arm.p + self.cell.center)
                pose.orientation.w = 1.0
                pa.poses.append(pose)
            self.pub_rcm.publish(pa)

    def diagnostic_values(self) -> dict:
        """/diagnostics key-values (evaluated at the diagnostics rate only)."""
        from orbital_manipulation.core.units import format_margin

        loop = self.loop
        out = {"mode": loop.mode, "rate (Hz)": loop.rate(), "steps": loop.steps,
               "hold reason": loop.hold_reason or "", "longest step (us)": 1e6 * loop.max_step_time}
        res = loop.last_result
        if res is not None:
            out["solve time (us)"] = 1e6 * res.solve_time
            if res.margins:
                name, m = min(res.margins.items(), key=lambda kv: kv[1])
                out["worst margin constraint"] = name
                out["worst margin"] = format_margin(name, m)
        return out


def diagnostic_level(ok: bool, key, status: str) -> int:
    """OK while solving (and before the arms appear); WARN while holding (a request, stale joint
    states, a rejected input); ERROR when the solver or the core failed (the arms hold)."""
    if ok or key in ("waiting", "finishing"):
        return Diagnostics.OK
    if status.startswith(("solver:", "controller error")):
        return Diagnostics.ERROR
    return Diagnostics.WARN


main = main_for(VFIController, "vfi_controller")
