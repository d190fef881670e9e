"""The distributed layout's real arms, on the controller's side (mixed into ``VFIController``).

In the composed layout the control host holds both driver guards and supervises them itself
(ros/host_drivers.py). In the distributed layout each guard lives in its arm_interface process;
what the controller knows of it is the arm's latched ``/<arm>/status`` JSON (``"fault"``, the hold's
kind; ``"restarts"``, ``"restart_stamp_ns"``, ``"period"``: ros/nodes/arm_interface.py). From it:

* the loop's step period is capped at the shortest driver period, so that a plan never asks more
  than the guard admits in one period (``velocity_limit`` x period: its ``plan_period``);

* an arm whose guard holds (its own fault or its partner's) is a rejected state for the loop, so the
  controller holds both arms in that tick and ``/controller/status`` names the arm and the reason,
  as in the composed layout (the guards themselves already hold each other: driver_guard.RemotePartner);
* once neither holds and an arm's reference restarted (a resume), the RCMs are re-registered at the
  first full read stamped after the restart, after the start-up check there
  (``ControlLoop.reregister``); a configuration that fails it holds both arms (a rejected state
  naming the constraint, logged) until the arms are moved clear and ``/controller/resume`` is called;
* ``/controller/resume`` also asks each arm's ``driver_resume`` (asynchronously: the service runs on
  the node's executor, which must not wait on another service; a refusal is logged). A partner
  that holds only for the other arm resumes on its own once that arm's status says it does.
"""

from __future__ import annotations

import json

import numpy as np
from std_msgs.msg import String
from std_srvs.srv import Trigger

from orbital_manipulation.core.controller import StartupError
from orbital_manipulation.ros.interfaces import relative
from orbital_manipulation.ros.msgs import LATCHED


class ControllerDrivers:
    """Mixed into ``VFIController`` (distributed layout only): uses its ``loop``, ``cell``, ``registered``."""

    def _watch_drivers(self) -> None:
        n = len(self.cell.names)
        self.driver_hold = [None] * n          # the arm's guard hold reason, or None
        self._restarts = [None] * n            # the arm's restart count last seen
        self._reregister_after = [None] * n    # a restart's stamp (ns) the next registration waits for
        self.unsafe = None                     # why a re-registration was refused, until a resume
        for i, a in enumerate(self.cell.names):
            self.create_subscription(String, relative(f"/{a}/status"),
                                     lambda msg, i=i: self.on_arm_status(i, msg), LATCHED)
        self.driver_resume = [self.create_client(Trigger, relative(f"/{a}/driver_resume"))
                              for a in self.cell.names]

    def on_arm_status(self, i: int, msg: String) -> None:
        try:
            st = json.loads(msg.data)
            fault, restarts = st.get("fault"), st.get("restarts")
        except (ValueError, AttributeError) as exc:
            self.log_state(f"status{i}", f"ignored {self.cell.names[i]}/status: {exc}")
            return
        self.driver_hold[i] = str(st.get("reason", "driver hold")) if fault else None
        period = st.get("period")
        if isinstance(period, (int, float)) and period > 0:
            # a plan covers at most one driver period, as in the composed host (ros/host_drivers.py)
            self.loop.max_step = min(self.loop.max_step, max(float(period), self.loop.period))
        if fault:
            self.loop.reject_state(i, self.driver_hold[i])
        if isinstance(restarts, int):
            seen, self._restarts[i] = self._restarts[i], restarts
            # the first restart is the first state (the controller's construction registers there)
            if seen is not None and restarts > seen and self.loop.controller is not None:
                self._reregister_after[i] = int(st.get("restart_stamp_ns") or 0)

    def hold_for_drivers(self, i: int) -> None:
        """After arm ``i``'s joint state was taken: still a rejected state while its guard holds, or
        while a re-registration was refused (until /controller/resume)."""
        reason = self.driver_hold[i] or self.unsafe
        if reason is not None:
            self.loop.reject_state(i, reason)

    def supervise_drivers(self) -> None:
        """Before each tick: the re-registration after a restart (see the module docstring)."""
        loop = self.loop
        pending = self._reregister_after
        if all(s is None for s in pending) or any(self.driver_hold) or loop.controller is None:
            return
        if loop.q[0] is None or loop.q[1] is None or \
                any(s is not None and qs < s for s, qs in zip(pending, loop.q_stamp)):
            return          # not yet the joint states published after the restart
        self._reregister_after = [None] * len(pending)
        q = np.concatenate(loop.q)
        try:
            loop.reregister(q)
        except StartupError as exc:
            self.unsafe = f"not resumed: {exc} at the measured joints; move the arms clear, then resume"
            for i in range(len(pending)):
                loop.reject_state(i, self.unsafe)
            self.get_logger().error(self.unsafe)
            return
        self.registered(loop.controller.mode, q, max(loop.q_stamp),
                        note="re-registered the RCMs at the measured joints after a driver resume")

    def resume_drivers(self) -> str:
        """/controller/resume: ask each arm's driver_resume; the message part of the response."""
        if self.unsafe is not None:         # check the configuration again where the arms now stand
            self.unsafe = None
            self._reregister_after = [int(s) for s in self.loop.q_stamp]
        asked = []
        for a, client, hold in zip(self.cell.names, self.driver_resume, self.driver_hold):
            if hold is None or not client.service_is_ready():
                continue
            client.call_async(Trigger.Request()).add_done_callback(
                lambda f, a=a: self._driver_resumed(a, f))
            asked.append(a)
        return f"; driver_resume asked of {', '.join(asked)}" if asked else ""

    def _driver_resumed(self, arm: str, future) -> None:
        res = future.result()
        if res is not None and not res.success:
            self.get_logger().warning(f"{arm}/driver_resume refused: {res.message}")
