"""The control host's real arms (``backend: ros2_control | sas``): its driver guards
(devices/driver_guard.py) paired, their holds fed to the loop, the re-registration after a resume,
/controller/resume for the guards too (the module docstring of ros/control_host.py)."""

from __future__ import annotations

import time

import numpy as np
from std_srvs.srv import Trigger

from orbital_manipulation.core.controller import StartupError
from orbital_manipulation.devices.driver_guard import pair
from orbital_manipulation.ros.interfaces import relative


class HostDrivers:
    """Mixed into ``ControlHost``: uses its ``guards``, ``_guarded``, ``arms``, ``loop``, ``controller``, ``log``."""

    def _connect_guards(self) -> None:
        """Real backends: both arms hold together (``driver_guard.pair``), and /controller/resume
        also leaves the guards' holds (a tracking fault needs it), reporting a refusal."""
        pair(*self.guards)
        # a plan covers at most one driver period (the loop's step period is capped there), and the
        # guard bounds each plan's step by velocity_limit x period (its plan_period: arm_interface),
        # not by its own measure of the time since the last plan: that one counts the loop's
        # resends, and cut short a step the loop timed from its last plan, leaving r short of the
        # set-point and the lockstep waiting for it (step_timeout) again and again. What is sent
        # stays bounded per period (DriverGuard.due). The distributed layout: ros/controller_drivers.py.
        loop = self.controller.loop
        loop.max_step = min(loop.max_step, min(g.period for g in self.guards))
        for srv in list(self.controller.services):
            if srv.srv_name == "/controller/resume":
                self.controller.destroy_service(srv)
        self.controller.create_service(Trigger, relative("/controller/resume"), self._on_resume)

    def _on_resume(self, req, res):
        res = self.controller.on_resume(req, res)
        now = time.monotonic()
        for g in self.guards:          # a partner resumes once the arm with the fault did: ask twice
            g.resume(now)
        refused = [why for g in self.guards if (why := g.resume(now)) is not None]
        if refused:
            res.success = False
            res.message = f"{res.message}; driver hold kept: {'; '.join(refused)}"
            self.log.warning(res.message)
        return res

    def _supervise_drivers(self, q_read):
        """Real backends: an arm whose guard holds is a rejected state for the loop (both arms hold;
        the status names the arm and the reason). Once no guard holds, a guard that restarted (a
        resume) has the RCMs re-registered at the full read q, and nothing planned before the hold
        is replayed. Returns the q registered at, or None."""
        loop = self.loop
        held = False
        for i, arm in enumerate(self.arms):
            if self._guarded[i] and arm.backend.guard.hold is not None:
                held = True
                loop.reject_state(i, arm.backend.guard.hold[1])
        if held or q_read[0] is None or q_read[1] is None or \
                not any(g.needs_reregistration for g in self.guards):
            return None
        for g in self.guards:
            g.acknowledge_registration()
        if loop.controller is None:
            return None                 # the first tick builds the controller, registering at this q
        q = np.concatenate(q_read)
        try:
            # a fault can leave the arms where no plan put them (a frozen arm and its partner at its
            # last set-point): motion resumes only from a configuration every constraint admits
            loop.reregister(q)
        except StartupError as exc:
            reason = f"not resumed: {exc} at the measured joints; move the arms clear, then resume"
            now = time.monotonic()
            for g in self.guards:
                g.unsafe(now, reason)
            self.log.error(reason)
            return None
        return q

    @staticmethod
    def driver_status(g) -> list:
        """[state, reason, when its last hold began, when its last tracking fault became detectable,
        set-points sent, now, the last state's arrival when that hold began, when the hold's first
        set-point was sent] (``time.monotonic()``, one clock for every process of the machine:
        tools/bench/drivers.py)."""
        return [*g.status, g.holds[-1][0] if g.holds else None, g.tracking_detectable, g.sent, time.monotonic(),
                g.hold_state_time, g.hold_sent]
