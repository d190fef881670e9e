"""What one ``ControlLoop.tick`` returns (core/control_loop.py): the command for both arms and the
tick's outcome (status, hold kind, registration)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Command:
    """What both arms are sent this tick: per-arm set-points (None = hold: stop where you are)."""

    kind: str                       # "step" | "hold" | "resend" | "finish"
    q_des: list | None              # per arm (None for a hold)
    qdot: list                      # per arm
    stamp_ns: int                   # one stamp for both arms' halves of the step


@dataclass
class Tick:
    """The outcome of one ``ControlLoop.tick``."""

    command: Command | None         # None: nothing to send this tick
    ok: bool                        # True: tracking (a step was planned and sent)
    status: str                     # "solved ..." or why the arms hold
    key: str | None                 # kind of hold (see the module docstring); None while tracking
    result: object = None           # the StepResult of this tick's Controller.step, if one ran
    registered: str | None = None   # mode the RCMs were (re-)registered in this tick, if any
    registration_q: np.ndarray | None = None
    registration_stamp_ns: int | None = None   # when it registered: before this tick's command
    waited: bool = False            # a lockstep wait (no status change to report)
    traceback: str | None = None    # the controller raised: where
