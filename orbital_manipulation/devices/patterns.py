"""Scripted haptic-device motions (ROS-free): what the scripted touch device plays.

A pattern gives the device pose at time ``t`` (device frame, metres, quaternion x y z w) and
whether the clutch (button 0) is held. Device motion is ten times the needle motion at the
default scaling 0.1, so a 30 mm device circle is a 3 mm needle circle. With the default
device -> world rotation (identity) every pattern moves in the device's x-y plane, i.e. parallel
to the microscope image plane, and starts at ``home`` (the device does not jump at t = 0).

- ``circle``: ``home + radius (cos wt - 1, sin wt, 0)``: a circle through home, ``period`` s per turn.
- ``raster``: a boustrophedon over a ``width`` x ``height`` rectangle centred at
  ``home + center_offset``, lines ``spacing`` apart along y, at constant ``speed``, reached from
  home along a straight segment; it then runs back to home and repeats.
- ``csv``: playback of recorded device poses ``t,x,y,z[,qx,qy,qz,qw][,clutch]`` (seconds, metres),
  linearly interpolated, optionally looped.

Clutch schedule: ``[t_on0, t_off0, t_on1, t_off1, ...]`` (seconds), held in [t_on, t_off).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])
NAMES = ("circle", "raster", "csv")


class PatternError(ValueError):
    """A pattern cannot be built from its parameters; ``key`` names the parameter."""

    def __init__(self, key: str, message: str):
        super().__init__(f"parameter '{key}': {message}")
        self.key = key


class ClutchSchedule:
    """Held in every [t_on, t_off) interval of a flat list ``[t_on0, t_off0, ...]``."""

    def __init__(self, flat, key="clutch_schedule"):
        flat = [float(x) for x in flat]
        if len(flat) % 2:
            raise PatternError(key, f"needs pairs [t_on, t_off, ...], got {len(flat)} numbers")
        if any(b <= a for a, b in zip(flat, flat[1:])):
            raise PatternError(key, f"times must increase strictly, got {flat}")
        self.intervals = list(zip(flat[0::2], flat[1::2]))

    def __call__(self, t: float) -> bool:
        return any(a <= t < b for a, b in self.intervals)


class Pattern:
    """Base: ``pose(t) -> (position (3,), quaternion (4,))``, ``clutch(t) -> bool``."""

    def __init__(self, clutch: ClutchSchedule):
        self.clutch_schedule = clutch

    def position(self, t: float) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def pose(self, t: float):
        return self.position(t), IDENTITY.copy()

    def clutch(self, t: float) -> bool:
        return self.clutch_schedule(t)


class Circle(Pattern):
    """A horizontal circle of ``radius`` through ``home`` (centre ``home - (radius, 0, 0)``),
    counter-clockwise seen from above, ``period`` s per turn."""

    def __init__(self, home, radius, period, clutch=None):
        super().__init__(clutch or ClutchSchedule([0.0, 1e12]))
        self.home = np.asarray(home, float)
        self.radius, self.period = float(radius), float(period)
        self.center = self.home - np.array([self.radius, 0.0, 0.0])

    def position(self, t):
        a = 2.0 * math.pi * t / self.period
        return self.center + self.radius * np.array([math.cos(a), math.sin(a), 0.0])


class Polyline(Pattern):
    """Constant-speed motion along waypoints, repeated (the path must end where it starts)."""

    def __init__(self, waypoints, speed, clutch=None):
        super().__init__(clutch or ClutchSchedule([0.0, 1e12]))
        self.points = np.asarray(waypoints, float)
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        self.cum = np.concatenate([[0.0], np.cumsum(seg)]) / float(speed)
        self.period = float(self.cum[-1])

    def position(self, t):
        if self.period <= 0:
            return self.points[0].copy()
        t = t % self.period
        return np.array([np.interp(t, self.cum, self.points[:, k]) for k in range(3)])


def raster_waypoints(home, width, height, spacing, center_offset):
    """Home -> corner -> boustrophedon lines along x, stepping ``spacing`` in y -> back home."""
    home = np.asarray(home, float)
    c = home + np.asarray(center_offset, float)
    n = max(1, int(math.floor(height / spacing + 1e-9)) + 1)
    ys = c[1] - height / 2 + spacing * np.arange(n)
    pts = [home]
    for i, y in enumerate(ys):
        x0, x1 = c[0] - width / 2, c[0] + width / 2
        if i % 2:
            x0, x1 = x1, x0
        pts += [np.array([x0, y, c[2]]), np.array([x1, y, c[2]])]
    pts.append(home)
    return np.array(pts)


class Raster(Polyline):
    def __init__(self, home, width, height, spacing, speed, center_offset=(0.0, 0.0, 0.0), clutch=None):
        super().__init__(raster_waypoints(home, width, height, spacing, center_offset), speed, clutch)
        self.width, self.height, self.spacing = width, height, spacing


class CsvPlayback(Pattern):
    """Device poses from a CSV file with a header naming the columns ``t,x,y,z`` (required) and
    optionally ``qx,qy,qz,qw`` and ``clutch`` (0/1, overrides the schedule)."""

    def __init__(self, path, loop=True, clutch=None, key="csv.file"):
        super().__init__(clutch or ClutchSchedule([0.0, 1e12]))
        path = Path(path)
        try:
            with path.open(newline="") as f:
                reader = csv.DictReader(f)
                rows, lines = [], []
                for r in reader:
                    rows.append(r)
                    lines.append(reader.line_num)
        except OSError as exc:
            raise PatternError(key, f"cannot read {path}: {exc}") from exc
        if not rows:
            raise PatternError(key, f"{path}: no rows")
        cols = set(rows[0])
        missing = {"t", "x", "y", "z"} - cols
        if missing:
            raise PatternError(key, f"{path}: missing columns {sorted(missing)} (need t,x,y,z)")
        header = list(rows[0])
        # line numbers as an editor shows them: the header is line 1 (DictReader's line_num
        # counts physical lines, so quoted multi-line fields still point at the right line)
        columns = [k for k in header if k]
        data = {k: np.empty(len(rows)) for k in columns}
        for i, (line, r) in enumerate(zip(lines, rows)):
            extra = r.get(None)
            if extra:
                raise PatternError(key, f"{path}, line {line}: {len(header) + len(extra)} fields, "
                                        f"the header names {len(header)} ({','.join(header)})")
            for k in columns:
                text = r[k]
                where = f"{path}, line {line}, column {header.index(k) + 1} ({k})"
                if text is None or not text.strip():
                    raise PatternError(key, f"{where}: empty (each row needs a value in every column)")
                try:
                    v = float(text)
                except ValueError:
                    raise PatternError(key, f"{where}: not a number: {text.strip()!r}") from None
                if not math.isfinite(v):
                    raise PatternError(key, f"{where}: {text.strip()} (must be finite)")
                data[k][i] = v
        self.t = data["t"]
        back = np.flatnonzero(np.diff(self.t) <= 0)
        if back.size:
            i = int(back[0]) + 1
            raise PatternError(key, f"{path}, line {lines[i]}, column {header.index('t') + 1} (t): "
                                    f"{self.t[i]:g} s after {self.t[i - 1]:g} s (t must increase strictly)")
        self.xyz = np.stack([data["x"], data["y"], data["z"]], axis=1)
        self.quat = (np.stack([data[k] for k in ("qx", "qy", "qz", "qw")], axis=1)
                     if {"qx", "qy", "qz", "qw"} <= cols else None)
        self.clutch_col = data.get("clutch")
        self.loop = bool(loop)
        self.period = float(self.t[-1] - self.t[0])

    def _time(self, t):
        t = t + self.t[0]
        if self.loop and self.period > 0:
            t = self.t[0] + (t - self.t[0]) % self.period
        return t

    def position(self, t):
        t = self._time(t)
        return np.array([np.interp(t, self.t, self.xyz[:, k]) for k in range(3)])

    def pose(self, t):
        p = self.position(t)
        if self.quat is None:
            return p, IDENTITY.copy()
        tt = self._time(t)
        i = int(np.clip(np.searchsorted(self.t, tt, side="right") - 1, 0, len(self.t) - 1))
        q = self.quat[i]
        return p, q / np.linalg.norm(q)

    def clutch(self, t):
        if self.clutch_col is None:
            return self.clutch_schedule(t)
        tt = self._time(t)
        i = int(np.clip(np.searchsorted(self.t, tt, side="right") - 1, 0, len(self.t) - 1))
        return bool(self.clutch_col[i] > 0.5)


def make_pattern(name: str, params: dict) -> Pattern:
    """Build the pattern ``name`` from the touch_device parameters (core/parameters.py)."""
    clutch = ClutchSchedule(params["clutch_schedule"])
    home = params["home"]
    if name == "circle":
        p = params["circle"]
        return Circle(home, p["radius"], p["period"], clutch)
    if name == "raster":
        p = params["raster"]
        if p["spacing"] > p["height"]:
            raise PatternError("raster.spacing", f"must be <= raster.height, got {p['spacing']}")
        return Raster(home, p["width"], p["height"], p["spacing"], p["speed"], p["center_offset"], clutch)
    if name == "csv":
        p = params["csv"]
        if not p["file"]:
            raise PatternError("csv.file", "pattern 'csv' needs a file")
        return CsvPlayback(p["file"], p["loop"], clutch)
    raise PatternError("pattern", f"must be one of {list(NAMES)}, got {name!r}")
