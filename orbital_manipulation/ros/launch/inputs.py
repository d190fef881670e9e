"""The launcher's external input devices (``--input topic|crtk|spacenav``): which topic the launcher
waits on before anything starts, and the remap rules that put a CRTK device onto /touch/*
(docs/reference/drivers.md)."""

from __future__ import annotations

import re
import sys
import time
from dataclasses import dataclass, replace

from orbital_manipulation.ros.launch.config import NodeSpec

#: s: how often the launcher repeats that it waits for the device
DEVICE_WAIT_REPEAT = 10.0


@dataclass(frozen=True)
class DeviceInput:
    """An external input device (``--input topic|crtk|spacenav``): the topic whose first sample the
    launcher waits for, its message kind ("pose" or "joy"), and the remap rules for the processes
    that read /touch/* (the bridge's and the recorder's: the bag keeps the contract's names)."""
    topic: str
    kind: str
    remaps: tuple = ()


def device_name(text: str) -> str:
    """``--device``: an absolute ROS namespace such as /arm (the CRTK device's topics live under it)."""
    name = "/" + text.strip("/")
    if not re.fullmatch(r"(/[A-Za-z][A-Za-z0-9_]*)+", name):
        raise ValueError(f"not a ROS namespace: {text!r} (e.g. /arm)")
    return name


def device_input(args) -> DeviceInput | None:
    """The external device of ``args.input`` (None: the scripted touch_device). crtk: the Touch's
    ``measured_cp``, ``button1`` (the clutch, held) and ``servo_cf`` under ``--device``, remapped onto
    /touch/measured_cp, /touch/buttons and /touch/servo_cf (docs/reference/drivers.md)."""
    if args.input == "topic":
        return DeviceInput("/touch/measured_cp", "pose")
    if args.input == "crtk":
        dev = device_name(getattr(args, "device", "/arm"))
        return DeviceInput(f"{dev}/measured_cp", "pose", (f"/touch/measured_cp:={dev}/measured_cp",
                                                          f"/touch/buttons:={dev}/button1",
                                                          f"/touch/servo_cf:={dev}/servo_cf"))
    if args.input == "spacenav":
        return DeviceInput("/spacenav/joy", "joy")
    return None


def with_device(specs: list[NodeSpec], device: DeviceInput | None) -> list[NodeSpec]:
    """``specs`` with the device's remap rules given to the recorder and the bridge's process."""
    if device is None or not device.remaps:
        return specs
    return [replace(s, remaps=device.remaps)
            if s.name in ("recorder", "haptic_bridge") or "haptic_bridge" in {n.name for n in s.hosted} else s
            for s in specs]


def device_argument(text: str) -> str:
    """argparse type of ``--device``."""
    import argparse

    try:
        return device_name(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def wait_for_device(monitor, device: DeviceInput | None, timeout: float) -> bool:
    """Until the device's first sample (True; at once without an external device); False past
    ``timeout`` s (0: until Ctrl-C), naming the topic. Says once that it waits, then at most every
    DEVICE_WAIT_REPEAT s."""
    if device is None:
        return True
    t0 = said = time.monotonic()
    print(f"waiting for the input device on {device.topic} ("
          + (f"up to {timeout:g} s" if timeout > 0 else "Ctrl-C to stop") + ") ...", flush=True)
    while not monitor.device_spoke():
        monitor.spin(0.05)
        now = time.monotonic()
        if timeout > 0 and now - t0 > timeout:
            print(f"error: no sample on {device.topic} within --connect-timeout {timeout:g} s "
                  f"(is the device's driver running?)", file=sys.stderr, flush=True)
            return False
        if now - said >= DEVICE_WAIT_REPEAT:
            said = now
            print(f"still waiting for the input device on {device.topic} ({now - t0:.0f} s) ...", flush=True)
    print(f"input device on {device.topic} after {time.monotonic() - t0:.1f} s", flush=True)
    return True
