"""vfi_controller: the two-arm VFI controller of the paper (core: controller.Controller) as a node.

    ros2 run orbital_manipulation vfi_controller --ros-args --params-file config/default.yaml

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
         "steps", "lockstep_waits", "target": [x, y, z] world, "worst": [constraint, margin]}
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
change): joint states missing or older than ``state_timeout``; a rejected joint state or target
(NaN, wrong length); a failed solve; a hold request. Before the first servo_cp the target is the
needle tip where the controller started. Inputs returning -> motion resumes. The controller is
built at the first joint states of both arms; if that configuration violates a constraint
(StartupError) the node logs the constraint and exits with code 3.
"""

from __future__ import annotations

import json
import math
import time
import traceback

import numpy as np
from geometry_msgs.msg import Pose, PoseArray, PoseStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String
from std_srvs.srv import SetBool, Trigger

from orbital_manipulation.core.cell import Cell
from orbital_manipulation.core.controller import Controller, StartupError, margin_names
from orbital_manipulation.ros.nodes.common import (EXIT_STARTUP, LATCHED, STREAM_PUB, STREAM_SUB, OMNode, joint_positions,
                     joint_state_msg, log_at, main_for, pose_from_msg, stamp_ns)


MAX_STEP_PERIOD = 0.01   # s: the longest step integrated at once (= the arms' default command_timeout)


class VFIController(OMNode):
    def __init__(self):
        super().__init__("vfi_controller")
        p = self.params
        self.cell = Cell.from_config(p["cell"])
        self.cparams = p["controller"]
        self.period = 1.0 / self.cparams["rate_hz"]
        # a step integrates the time since the last planned step (the loop may run slower than
        # rate_hz on a loaded machine), at most MAX_STEP_PERIOD: what a sim arm makes in one go
        self.max_step = max(self.period, MAX_STEP_PERIOD)
        self.last_plan = None
        self.step_period = self.period
        self.state_timeout = p["state_timeout"]
        self.publish_period = 1.0 / p["publish_rate_hz"]
        # the start-up check (Controller.check_start) runs at the first measured joint states
        self.controller: Controller | None = None
        self.names = [list(self.cell.joint_names[s]) for s in self.cell.slices]
        self.q = [None, None]             # newest joint positions per arm
        self.q_time = [None, None]        # monotonic receipt time
        self.q_stamp = [0, 0]             # header stamps (ns) of the newest joint states
        self.sent_ns = None               # stamp of the last command sent (lockstep, see tick)
        self.sent_q = None                # its set-points per arm (None for a hold)
        self.sent_time = 0.0
        self.sent_qdot = None
        self.unfinished = None            # set-points of a coordinated step a hold interrupted
        self.resends = 0                  # set-points sent again (an arm did not report its half in time)
        self._hold_reason = None
        self.step_timeout = p["step_timeout"]
        self.lockstep_waits = 0
        self.target = None                # newest desired needle tip (world)
        self.hold_target = None
        self.hold_request = False
        self.status = {}
        self._last_key = None
        self._last_publish = 0.0
        self._ticks = []
        self.steps = 0

        self.pub_servo = [self.create_publisher(JointState, f"{a}/servo_jp", STREAM_PUB) for a in self.cell.names]
        self.pub_status = self.create_publisher(String, "controller/status", STREAM_PUB)
        self.pub_margins = self.create_publisher(Float64MultiArray, "controller/margins", STREAM_PUB)
        self.pub_names = self.create_publisher(String, "controller/margin_names", LATCHED)
        self.pub_mode = self.create_publisher(String, "controller/mode", LATCHED)
        self.pub_rcm = self.create_publisher(PoseArray, "controller/rcm", STREAM_PUB)
        self.pub_registration = self.create_publisher(JointState, "controller/registration", LATCHED)
        self.pending_mode = None
        if p["publish_description"]:
            self.pub_description = self.create_publisher(String, "robot_description", LATCHED)
            self.pub_description.publish(String(data=self.cell.urdf()))
        for i, a in enumerate(self.cell.names):
            self.create_subscription(JointState, f"{a}/measured_js",
                                     lambda msg, i=i: self.on_joint_state(i, msg), STREAM_SUB)
        self.create_subscription(PoseStamped, f"{self.cell.names[0]}/servo_cp", self.on_target, STREAM_SUB)
        self.create_service(SetBool, "controller/set_orbital", self.on_set_orbital)
        self.create_service(Trigger, "controller/hold", self.on_hold)
        self.create_service(Trigger, "controller/resume", self.on_resume)
        self.create_timer(self.period, self.tick)
        self.get_logger().info(f"VFI controller: {self.cparams['mode']} mode at {self.cparams['rate_hz']:.0f} Hz; "
                               f"waiting for joint states")

    # ------------------------------------------------------------ inputs
    def on_joint_state(self, i: int, msg: JointState) -> None:
        try:
            q = joint_positions(msg, self.names[i])
            sl = self.cell.slices[i]
            out = np.flatnonzero((q < self.cell.lower[sl] - 1e-9) | (q > self.cell.upper[sl] + 1e-9))
            if out.size:   # never act on a configuration outside the joint limits (issue 4)
                j = int(out[0])
                raise ValueError(f"{self.names[i][j]} = {q[j]:.4f} rad outside its joint limits "
                                 f"[{self.cell.lower[sl][j]:.4f}, {self.cell.upper[sl][j]:.4f}]")
        except ValueError as exc:
            self.log_state(f"js{i}", f"rejected {self.cell.names[i]}/measured_js: {exc}")
            return
        self.q[i] = q
        self.q_time[i] = time.monotonic()
        self.q_stamp[i] = stamp_ns(msg.header.stamp)
        # event-driven: plan the next step as soon as both arms have made the last one (the timer
        # would add up to one period of latency), never more often than rate_hz
        if self.controller is not None and self.sent_ns is not None and self.arms_done() and \
                self.last_plan is not None and self.q_time[i] - self.last_plan >= self.period:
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
        self.target = p

    # ------------------------------------------------------------ services
    def on_set_orbital(self, req, res):
        mode = "orbital" if req.data else "fixed"
        q = self.current_q()
        if self.controller is None or q is None:
            res.success, res.message = False, "no joint states yet"
            return res
        # applied in tick() at the next lockstep boundary, where both arms stand at their set-points:
        # registering the RCMs at a half-made step would register a deformed eye
        self.pending_mode = mode
        res.success, res.message = True, f"mode {mode} from the next control step"
        return res

    def apply_mode(self, mode: str, q) -> None:
        self.controller.set_mode(mode, q)
        self.pub_mode.publish(String(data=mode))
        self.publish_registration(q)
        self.get_logger().info(f"switched to {mode} mode")

    def publish_registration(self, q) -> None:
        """controller/registration: the joint states the RCMs were registered at (stamped, mode in
        frame_id), so a bag replay registers exactly where the controller did."""
        msg = joint_state_msg(self.cell.joint_names, q, np.zeros(self.cell.n), stamp=self.get_clock().now().to_msg())
        msg.header.frame_id = self.controller.mode
        self.pub_registration.publish(msg)

    def on_hold(self, req, res):
        self.hold_request = True
        res.success, res.message = True, "holding until controller/resume"
        return res

    def on_resume(self, req, res):
        was = self.hold_request
        self.hold_request = False
        res.success, res.message = True, "resumed" if was else "was not held"
        return res

    # ------------------------------------------------------------ the loop
    def current_q(self):
        if self.q[0] is None or self.q[1] is None:
            return None
        return np.concatenate(self.q)

    def hold(self, reason: str) -> None:
        """Both arms stop where they are: zero velocity and no position set-point (a position would
        send an arm back to its last measured joint state, which may be older than where it is)."""
        mono = time.monotonic()
        if self.sent_q is None and reason == self._hold_reason and mono - self.sent_time < 0.1:
            # already holding for this reason: repeat at 10 Hz only, so an arm that lags (the
            # reason we may hold) does not find its queue of commands flooded with holds and
            # lose the last step (its other half was made by the other arm)
            return self.report(False, reason, reason)
        now = self.get_clock().now()
        stamp = now.to_msg()
        for i, pub in enumerate(self.pub_servo):
            pub.publish(joint_state_msg(self.names[i], [], np.zeros(len(self.names[i])), stamp=stamp))
        if self.sent_q is not None:       # a coordinated step was under way: finish it before the next
            self.unfinished = self.sent_q
        self.sent_ns, self.sent_q, self.sent_time = now.nanoseconds, None, mono
        self._hold_reason = reason
        self.report(False, reason, reason)

    def step_done(self, now: float) -> bool:
        """Lockstep: has each arm finished the last step (joint states stamped after the command,
        at its set-point)? Planning only then makes both arms execute every coordinated step in
        full, as in the simulation: planning from one arm's step k and the other's step k - 1
        (an arm that got its command late) breaks the orbital-manipulation constraints, which
        need both RCMs to move together. An arm that has not reported its set-point after
        ``step_timeout`` is sent the same set-points again (absolute positions: repeating them
        is harmless) until it does, or until its joint states go stale and the arms hold."""
        if self.arms_done():
            return True
        if min(self.q_stamp) >= self.sent_ns and now - self.sent_time > self.step_timeout:
            off = {a: float(np.max(np.abs(q - qd))) for a, q, qd in zip(self.cell.names, self.q, self.sent_q)}
            self.log_state("resend", "lockstep: re-sending the step's set-points, distance from them (rad): "
                           + ", ".join(f"{a} {d:.2e}" for a, d in off.items()))
            self.send(self.sent_q, self.sent_qdot, resend=True)
        return False

    def arms_done(self) -> bool:
        """Both arms reported joint states stamped after the last command, at its set-points."""
        if min(self.q_stamp) < self.sent_ns:
            return False
        return self.sent_q is None or all(np.max(np.abs(q - qd)) < 1e-9 for q, qd in zip(self.q, self.sent_q))

    def send(self, q_des, qdot, resend=False) -> None:
        """Set-points of one coordinated step (per arm) to both arms, one stamp."""
        now = self.get_clock().now()
        stamp = now.to_msg()
        for i, pub in enumerate(self.pub_servo):
            pub.publish(joint_state_msg(self.names[i], q_des[i], qdot[i], stamp=stamp))
        if resend:
            self.resends += 1
        else:
            self.sent_ns = now.nanoseconds
        self.sent_time = time.monotonic()
        self.sent_q, self.sent_qdot = [np.asarray(v, float) for v in q_des], [np.asarray(v, float) for v in qdot]

    def finish_interrupted_step(self, q) -> bool:
        """After a hold: if the arms stand between the set-points a hold interrupted and where they
        were (each arm at most one step from them), send those set-points again so both halves
        of that step are made; True if it did (the next plan waits for them)."""
        pending, self.unfinished = self.unfinished, None
        if pending is None:
            return False
        if all(np.max(np.abs(qa - qd)) < 1e-9 for qa, qd in zip(self.q, pending)):
            return False
        reach = [np.all(np.abs(qa - qd) <= self.cell.velocity_limit[sl] * self.max_step + 1e-9)
                 for qa, qd, sl in zip(self.q, pending, self.cell.slices)]
        if not all(reach):   # an arm is elsewhere (e.g. restarted): plan from where the arms are
            return False
        self.send(pending, [np.zeros(len(n)) for n in self.names])
        return True

    def tick(self) -> None:
        now = time.monotonic()
        missing = [a for a, t in zip(self.cell.names, self.q_time) if t is None]
        if missing:
            return self.report(False, f"waiting for joint states of {missing}", "waiting")
        q = np.concatenate(self.q)
        if self.controller is None:
            try:
                self.controller = Controller(self.cell, self.cparams, q=q)
            except StartupError as exc:
                self.get_logger().error(f"start-up check failed at the measured joint states: {exc}")
                self.exit_code = EXIT_STARTUP
                return
            self.pub_names.publish(String(data=json.dumps(margin_names(self.controller))))
            self.pub_mode.publish(String(data=self.controller.mode))
            self.margin_names = margin_names(self.controller)
            self.hold_target = self.cell.tips(q)[0][0]
            self.publish_registration(q)
            self.get_logger().info("controller registered the RCMs at the measured joint states")
        stale = [a for a, t in zip(self.cell.names, self.q_time) if now - t > self.state_timeout]
        if not stale and self.sent_ns is not None and not self.step_done(now):
            self.lockstep_waits += 1
            return
        self._ticks.append(now)          # a step (command or hold) is sent: the achieved rate
        if now - self._ticks[0] > 1.0:
            cut = 0
            while now - self._ticks[cut] > 1.0:
                cut += 1
            del self._ticks[:cut]
        if stale:
            return self.hold(f"stale joint states of {stale} (older than {1e3 * self.state_timeout:.0f} ms)")
        if self.hold_request:
            return self.hold("hold requested (controller/resume releases it)")
        if self.finish_interrupted_step(q):
            return self.report(False, "finishing the coordinated step a hold interrupted", "finishing")
        if self.pending_mode is not None:
            mode, self.pending_mode = self.pending_mode, None
            if mode != self.controller.mode:
                self.apply_mode(mode, q)
        target = self.target if self.target is not None else self.hold_target
        mono = time.monotonic()
        elapsed = self.period if self.last_plan is None else mono - self.last_plan
        self.step_period = min(max(elapsed, self.period), self.max_step)
        self.controller.period = self.step_period   # the step check verifies q + T qdot at this T
        self.last_plan = mono
        try:
            result = self.controller.step(q, target)
        except Exception as exc:  # a bug in the core must not leave the arms moving: hold, say why
            if self.throttle("step-exception", type(exc).__name__):
                self.get_logger().error("controller step raised:\n" + traceback.format_exc())
            return self.hold(f"controller error: {type(exc).__name__}: {exc}")
        self.steps += 1
        self.last_result, self.last_target = result, target
        if not result.ok:
            return self.hold(f"solver: {result.status}")
        qdot = result.qdot
        q_des = q + self.step_period * qdot
        self.send([q_des[sl] for sl in self.cell.slices], [qdot[sl] for sl in self.cell.slices])
        self.report(True, "solved" if self.target is not None else "solved (holding the start tip: no servo_cp yet)",
                    None if self.target is not None else "no target")

    # ------------------------------------------------------------ outputs
    def report(self, ok: bool, status: str, key) -> None:
        """Log on change; publish status/margins/rcm at publish_rate_hz and on every change."""
        changed = key != self._last_key
        if changed:
            self._last_key = key
            if ok and key is None:
                self.get_logger().info(f"tracking ({self.controller.mode} mode)")
            else:
                log_at(self.get_logger(), "info" if ok or key == "waiting" else "warn", status)
        now = time.monotonic()
        if not changed and now - self._last_publish < self.publish_period:
            return
        self._last_publish = now
        res = getattr(self, "last_result", None) if self.controller is not None else None
        rate = (len(self._ticks) - 1) / (self._ticks[-1] - self._ticks[0]) if len(self._ticks) > 1 and \
            self._ticks[-1] > self._ticks[0] else 0.0
        st = {"mode": self.controller.mode if self.controller else self.cparams["mode"], "ok": ok,
              "status": status, "held": None if ok else status, "rate_hz": round(rate, 1), "steps": self.steps,
              "lockstep_waits": self.lockstep_waits, "resends": self.resends,
              "step_period_ms": round(1e3 * self.step_period, 3)}
        if res is not None:
            worst = min(res.margins.items(), key=lambda kv: kv[1]) if res.margins else (None, None)
            st.update(solve_time_us=round(1e6 * res.solve_time, 1), iterations=res.iterations, rows=res.rows,
                      target=[float(v) for v in self.last_target], worst=[worst[0], worst[1]])
        self.pub_status.publish(String(data=json.dumps(st)))
        if res is not None and res.margins:
            msg = Float64MultiArray()
            msg.layout.dim = [MultiArrayDimension(label="constraint", size=len(self.margin_names),
                                                  stride=len(self.margin_names))]
            msg.data = [float(res.margins.get(n, math.nan)) for n in self.margin_names]
            self.pub_margins.publish(msg)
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


main = main_for(VFIController, "vfi_controller")
