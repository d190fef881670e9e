"""arm_interface: one arm of the cell behind CRTK-style topics (one instance per arm, namespaced).

    ros2 run orbital_manipulation arm_interface --ros-args --params-file config/default.yaml \
        -r __ns:=/needle_arm

Publishes (relative names, so in the node's namespace, e.g. /needle_arm/...):
    measured_js   sensor_msgs/JointState   position + velocity, names = cell.joint_names of the arm
                                           (needle_arm_joint1 ...), at ``rate_hz``
    measured_cp   geometry_msgs/PoseStamped tip pose in "world" (z axis = shaft), at ``cp_rate_hz``
    status        std_msgs/String (latched) JSON {"arm", "state": "following"|"holding", "reason",
                  "fault": a driver guard's hold kind or null}, published on every change (also
                  logged; a command-timeout hold only once it lasts 0.1 s, not the gaps between
                  the steps of a slow controller). A driver arm of the distributed layout adds
                  "restarts" (how often its reference restarted at the measured state: the first
                  state, each resume), "restart_stamp_ns" (ROS time of the last: its measured_js
                  from then on is stamped at or after it; the controller re-registers there) and
                  "period" (the driver's: the controller caps its step period there)
Subscribes:
    servo_jp      sensor_msgs/JointState   position and/or velocity (names optional; if given they
                                           must name every joint, any order). The sim backend moves
                                           at the velocity, never past the position (arm_backend).

In the composed layout the control host (``ros/control_host.py``) holds both arm interfaces
(``hosted=True``, namespace given): the host's loop thread reads and commands the backend
itself, in the same cycle for both arms, so the node has no ``servo_jp`` subscription and no
timers; the host's publisher thread publishes ``measured_js`` / ``measured_cp`` (decimated to
``rate_hz`` / ``cp_rate_hz``) and ``status`` through it.

The arm itself is a ``arm_backend.Backend`` (parameter ``backend``; ``sim`` = kinematic
integration within the URDF/YAML position and velocity limits). A command with the wrong length,
NaN, or unknown names is rejected with a logged reason and the arm holds; no command for
``command_timeout`` seconds -> hold still; commands resume motion as soon as they return.

``backend: ros2_control | sas``: a real arm behind its driver (``ros/drivers/``). ``measured_js`` is
then the guard's joint reference (what the controller plans from; the driver's measured state
supervises it, devices/driver_guard.py), published once the driver's first state came; ``status``
carries the guard's hold and reason. A driver that does not match the configuration (a joint
missing from its state, narrower sas limits) ends the node with exit 2, a driver that never
speaks within ``connect_timeout`` with exit 1. The service ``driver_resume`` (std_srvs/Trigger) leaves
a driver hold: a tracking fault needs it (the operator's decision, see driver_guard). In the
distributed layout the guard is paired with the other arm's through that arm's ``status``
(``driver_guard.RemotePartner``): an arm holds while the other holds for its own fault.
"""

from __future__ import annotations

import json
import time

from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

from orbital_manipulation.core.cell import Cell
from orbital_manipulation.core.spec import ConfigError
from orbital_manipulation.devices.arm_backend import DRIVER_BACKENDS, make_backend
from orbital_manipulation.devices.driver_guard import RemotePartner
from orbital_manipulation.ros.diagnostics import Diagnostics, log_at
from orbital_manipulation.ros.drivers.factory import make_connection
from orbital_manipulation.ros.interfaces import absolute, arm_relative
from orbital_manipulation.ros.msgs import LATCHED, STREAM_PUB, joint_state_msg, pose_msg
from orbital_manipulation.ros.node import OMNode
from orbital_manipulation.ros.realtime import apply_realtime
from orbital_manipulation.ros.runner import main_for

LOG_TIMEOUT_AFTER = 0.1   # s: a command-timeout hold is logged once it lasts this long
GUARD = object()          # set_state: read the hold's kind from the driver guard


NAMESPACE_HINT = ("arm_interface runs once per arm, in the arm's namespace: start it with "
                  "`-r __ns:=/needle_arm` (or `-r __ns:=/light_guide_arm`). The namespace selects its "
                  "section of the parameter file (/needle_arm/arm_interface: arm, rate_hz ...) and puts its "
                  "topics where the controller expects them (/needle_arm/measured_js, servo_jp ...)")


class ArmInterface(OMNode):
    def __init__(self, namespace: str | None = None, hosted: bool = False):
        try:
            super().__init__("arm_interface", **({"namespace": namespace} if namespace else {}))
        except ConfigError as exc:
            if exc.key == "arm" and str(exc).endswith("missing"):
                raise ConfigError("arm", f"missing: {NAMESPACE_HINT}") from exc
            raise
        self.hosted = hosted
        p = self.params
        self.cell = Cell.from_config(p["cell"])
        self.arm_name = p["arm"]
        i = self.cell.names.index(self.arm_name)
        self.arm = self.cell.arms[i]
        sl = self.cell.slices[i]
        self.names = list(self.cell.joint_names[sl])
        self._index = {n: k for k, n in enumerate(self.names)}
        self.period = 1.0 / p["rate_hz"]
        self.driver = None
        limits = dict(lower=self.cell.lower[sl], upper=self.cell.upper[sl], velocity_limit=self.cell.velocity_limit[sl])
        if p["backend"] in DRIVER_BACKENDS:
            self._make_driver(p, limits)
        else:
            self.backend = make_backend(p["backend"], q0=self.cell.q0[sl], command_timeout=p["command_timeout"],
                                        **limits)
        self.max_dt = max(p["command_timeout"], 2.0 * self.period)
        self.pub_js = self.create_publisher(JointState, arm_relative("measured_js"), STREAM_PUB)
        self.pub_cp = self.create_publisher(PoseStamped, arm_relative("measured_cp"), STREAM_PUB)
        self.pub_status = self.create_publisher(String, arm_relative("status"), LATCHED)
        self.cp_period = 1.0 / p["cp_rate_hz"]
        self._rejected = None
        self._state = None
        self._restarts, self._restart_stamp = 0, None
        self._timeout_since, self._timeout_logged = 0.0, False
        self._last = time.monotonic()
        if not hosted:
            # reliable: a dropped command would let the other arm make its half of a coordinated step alone
            self.create_subscription(JointState, arm_relative("servo_jp"), self.on_servo_jp, STREAM_PUB)
            self.create_timer(self.period, self.tick)
            self.create_timer(self.cp_period, self.publish_cp)
        if self.driver is not None:
            if not hosted:
                # the state callbacks (this executor thread) and the sender thread (started from it,
                # inheriting it) at real-time priority, as a driver's own: at normal priority beside
                # other load the states were taken late and read as a tracking fault
                # (docs/notebook/drivers_measured.md); refused without the right: one warning
                for w in apply_realtime(int(p["sched_priority"]), []):
                    self.get_logger().warning(w.replace("the loop", f"{self.arm_name}'s driver connection"))
            self.driver.start(sender=not hosted)     # hosted: the host's loop thread sends
        self.diagnostics = Diagnostics(self, hardware_id=f"{self.arm_name} ({p['backend']} backend)")
        self.set_state("holding", "no command yet")
        self.get_logger().info(f"{self.arm_name}: {p['backend']} backend, {len(self.names)} joints, "
                               + ("in the control host, " if hosted else "")
                               + f"{p['rate_hz']:.0f} Hz, command timeout {1e3 * p['command_timeout']:.0f} ms"
                               + (f", driver {self.driver.command_topic} every {1e3 * self.backend.guard.period:g} ms"
                                  if self.driver is not None else ""))

    def _make_driver(self, p, limits) -> None:
        """A GuardedBackend and its driver connection (ros/drivers/)."""
        kind = p["backend"]
        section = p[kind]
        source = section["state_topic"] if kind == "ros2_control" else f"{section['prefix']}/get/joint_states"
        self.backend = make_backend(kind, period=section["period"], state_timeout=p["state_timeout"],
                                    tracking_tolerance=p["tracking_tolerance"], tracking_timeout=p["tracking_timeout"],
                                    name=self.arm_name, source=source, plan_period=section["period"], **limits)
        self.driver = make_connection(kind, self, self.backend, section, self.names, p["connect_timeout"],
                                      on_error=self.on_driver_error, hosted=self.hosted)
        self.create_service(Trigger, arm_relative("driver_resume"), self.on_driver_resume)
        if not self.hosted:     # the host pairs its two guards itself (driver_guard.pair)
            other = next(a for a in self.cell.names if a != self.arm_name)
            self.partner = RemotePartner(other)
            self.backend.guard.partners = [self.partner]
            self.create_subscription(String, absolute(f"/{other}/status"), self.on_partner_status, LATCHED)

    def on_partner_status(self, msg: String) -> None:
        try:
            status = json.loads(msg.data)
            if not isinstance(status, dict):
                raise ValueError("not a JSON object")
        except ValueError as exc:
            self.log_state("partner", f"ignored {self.partner.name}/status: {exc}", "warn")
            return
        self.partner.update(status)

    def on_driver_error(self, code: int, message: str) -> None:
        self.get_logger().error(message)
        self.exit_code = code

    def on_driver_resume(self, req, res):
        """``driver_resume`` (std_srvs/Trigger): leave the guard's hold (a tracking fault needs it)."""
        why = self.backend.guard.resume(time.monotonic())
        res.success, res.message = why is None, why or "resumed"
        return res

    def cleanup(self) -> None:
        if self.driver is not None:
            self.driver.stop()

    def _q(self):
        """The backend's joints, or None (a driver backend before its first state)."""
        if self.driver is not None and not self.driver.connected:
            return None
        return self.backend.read()

    # ------------------------------------------------------------ state reporting
    def set_state(self, state: str, reason: str, fault=GUARD, restarted: bool = False) -> None:
        """Publish every change (and every restart of a driver guard's reference: ``restarted``) on
        ``status``, with the guard's hold kind (``fault``, taken with the state; by default read from
        the guard); log it, except the short command-timeout holds
        between the steps of a controller slower than ``command_timeout`` (logged only when they
        last ``LOG_TIMEOUT_AFTER`` s: see ``log_long_timeout``)."""
        if self._state == (state, reason) and not restarted:
            return
        was = self._state
        self._state = (state, reason)
        status = {"arm": self.arm_name, "state": state, "reason": reason}
        if self.driver is not None:
            if fault is GUARD:
                hold = self.backend.guard.hold
                fault = None if hold is None else hold[0]
            status["fault"] = fault
            if not self.hosted:
                if restarted:
                    self._restarts += 1
                    self._restart_stamp = self.get_clock().now().nanoseconds
                status.update(restarts=self._restarts, restart_stamp_ns=self._restart_stamp,
                              period=self.backend.guard.period)
        msg = String()
        msg.data = json.dumps(status)
        self.pub_status.publish(msg)
        # /diagnostics: a hold is WARN, except before the first command and the short
        # command-timeout gaps between a slow controller's steps (WARN once they last 0.1 s)
        short = reason == "command timeout"
        level = Diagnostics.OK if state == "following" or short or reason == "no command yet" else Diagnostics.WARN
        self.diagnostics.update(level, "following" if short else f"{state}" + (f": {reason}" if reason else ""),
                                lambda: {"state": self._state[0], "reason": self._state[1],
                                         "configured rate (Hz)": 1.0 / self.period})
        if short:
            self._timeout_since, self._timeout_logged = time.monotonic(), False
            return
        if was == ("holding", "command timeout") and not self._timeout_logged:
            return                      # a short gap between two commands: nothing to tell
        self._log_state(state, reason)

    def _log_state(self, state: str, reason: str) -> None:
        text = f"{self.arm_name}: {state}" + (f" ({reason})" if reason else "")
        if self.throttle(text, text):   # each distinct line at most every 2 s
            # the hold before the first command is expected at start-up: INFO; every other hold WARN
            expected = state == "following" or reason == "no command yet"
            log_at(self.get_logger(), "info" if expected else "warn", text)

    def log_long_timeout(self) -> None:
        if self._state == ("holding", "command timeout") and not self._timeout_logged and \
                time.monotonic() - self._timeout_since >= LOG_TIMEOUT_AFTER:
            self._timeout_logged = True
            self._log_state("holding", f"command timeout: no servo_jp for {LOG_TIMEOUT_AFTER:.1f} s")
            self.diagnostics.update(Diagnostics.WARN, f"holding: command timeout (no servo_jp for "
                                                      f"{LOG_TIMEOUT_AFTER:.1f} s)")

    # ------------------------------------------------------------ commands
    def on_servo_jp(self, msg: JointState) -> None:
        pos, vel = list(msg.position), list(msg.velocity)
        if msg.name and list(msg.name) != self.names:
            missing = [n for n in self.names if n not in msg.name]
            if missing or len(msg.name) != len(self.names):
                return self.reject(f"servo_jp names {list(msg.name)} do not match {self.names}")
            order = [list(msg.name).index(n) for n in self.names]
            try:
                pos = [pos[k] for k in order] if pos else pos
                vel = [vel[k] for k in order] if vel else vel
            except IndexError:
                return self.reject("servo_jp has fewer values than names")
        reason = self.backend.command(pos, vel)
        if reason is not None:
            return self.reject(f"servo_jp rejected: {reason}")
        self._rejected = None
        q = self._q() if pos else None
        if q is not None:   # the sim made the step at once: report it now (the controller waits for it)
            self.pub_js.publish(joint_state_msg(self.names, q, self.backend.qdot,
                                                stamp=self.get_clock().now().to_msg()))

    def reject(self, reason: str) -> None:
        self._rejected = reason
        self.log_state("reject", reason, "warn")

    # ------------------------------------------------------------ the loop
    def tick(self) -> None:
        now = time.monotonic()
        dt = min(now - self._last, self.max_dt)
        self._last = now
        self.backend.step(dt)
        if self.driver is not None and self._rejected is None:
            state, reason, fault, restarted = self.backend.guard.take_status()
            self.set_state("following" if state == "following" else "holding", reason, fault, restarted)
        else:
            self.set_state(*self.arm_state(self.backend.holding, self._rejected))
        self.log_long_timeout()
        q = self._q()
        if q is not None:
            self.pub_js.publish(joint_state_msg(self.names, q, self.backend.qdot,
                                                stamp=self.get_clock().now().to_msg()))

    def arm_state(self, holding: bool, rejected: str | None) -> tuple[str, str]:
        """("holding", reason) or ("following", "") from the backend's state."""
        if self.driver is not None and (rejected is None or self.backend.guard.hold is not None):
            state, reason = self.backend.status
            return ("following", "") if state == "following" else ("holding", reason)
        if not holding:
            return "following", ""
        if rejected:
            return "holding", rejected
        if self._state and self._state[1] == "no command yet":
            return "holding", "no command yet"
        return "holding", "command timeout"

    def publish_cp(self, q=None, stamp=None):
        """measured_cp at ``q`` (default: the backend's); returns the tip pose (p, R)."""
        q = self._q() if q is None else q
        if q is None:
            return None
        p, R = self.arm.tip_pose(q)
        self.pub_cp.publish(pose_msg(p, R, stamp=stamp or self.get_clock().now().to_msg()))
        return p, R


main = main_for(ArmInterface, "arm_interface")
