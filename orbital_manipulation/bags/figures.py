"""The figures of one recorded run, each defined once (ROS-free); ``bags/summary.py`` gathers them.

Every time is a header stamp (ns, ``bags/io.py``: the one time base); ``window`` is an optional
(start, end) in ns on that clock (the stamps are wall-clock), the stretch a figure covers.

* ``tracking_errors``: |tip - target| of each tip against the target *in force at its stamp*
  (the newest target stamped at or before it);
* ``period_stats``: rate and period statistics of a stream of stamps;
* ``command_latency``: device sample -> first arm command planned with it, from the
  controller's own stamp pairs (``/controller/status`` ``target_uses``: one clock);
* ``transport_latency``: device sample -> its ``servo_cp`` received by the recorder (receive
  time minus stamp: transport to the recorder, not a control latency);
* ``rcm_chords``: |p1 - p2| of the RCMs where each shaft crosses the eye sphere;
* ``eye_range``: the eye rotation angle and tilt (``core.eye.rotation_angle`` / ``tilt_angle``).
"""

from __future__ import annotations

import math

import numpy as np

from orbital_manipulation.bags.io import position, quaternion, sample_stamps, stamp_ns
from orbital_manipulation.bags.topics import TIP_TOPICS
from orbital_manipulation.core.eye import rcm_point, rotation_angle, tilt_angle
from orbital_manipulation.core.geometry import matrix_from_quat

TIP_TOPIC = TIP_TOPICS[0]        # the needle tip
EVERYTHING = (-1, 2 ** 62)      # a window holding every stamp
PAIR_TOLERANCE_NS = 5_000_000   # the chord's pose pairs: nearest stamps within 5 ms (distributed arms)


def in_window(stamps, window) -> np.ndarray:
    """Mask of the stamps (ns) inside ``window`` ((start, end) ns or None: all)."""
    lo, hi = window if window and None not in window else EVERYTHING
    st = np.asarray(stamps, dtype=np.int64)
    return (st >= lo) & (st <= hi)


def percentiles(values, *which) -> dict:
    """{"median"|"p<k>": ..., "max": ...} of the finite values (NaN when there are none)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    out = {}
    for p in which:
        out["median" if p == 50 else f"p{p:g}".replace(".", "")] = float(np.percentile(v, p)) if v.size else math.nan
    out["max"] = float(v.max()) if v.size else math.nan
    return out


# ------------------------------------------------------------------ tracking
def tracking_errors(target_stamps, target_positions, tip_stamps, tip_positions) -> np.ndarray:
    """|tip - target| (m) of each tip against the latest target stamped at or before it (header
    stamps, ns; the target in force when the tip was measured), for the tips that have one."""
    ts = np.asarray(target_stamps, dtype=np.int64)
    order = np.argsort(ts, kind="stable")
    ts = ts[order]
    targets = np.asarray(target_positions, float).reshape(-1, 3)[order]
    k = np.searchsorted(ts, np.asarray(tip_stamps, dtype=np.int64), side="right") - 1
    ok = k >= 0
    tips = np.asarray(tip_positions, float).reshape(-1, 3)
    return np.linalg.norm(tips[ok] - targets[k[ok]], axis=1)


def needle_tips(data: dict, samples=None) -> tuple[np.ndarray, np.ndarray, str]:
    """(stamps ns, world tip positions (N, 3), source): the recorded /needle_arm/measured_cp
    poses when present, else the tip of each joint sample by forward kinematics."""
    d = data.get(TIP_TOPIC)
    if d is not None and len(d):
        return np.asarray(d.stamps, dtype=np.int64), np.array([position(m) for m in d.messages]), TIP_TOPIC
    if samples is None or not len(samples.stamps):
        return np.zeros(0, np.int64), np.zeros((0, 3)), ""
    cell = samples.cell
    tips = np.array([cell.state(q).arms[0].t + cell.center for q in samples.q])
    return np.asarray(samples.stamps, dtype=np.int64), tips, "joint states (forward kinematics)"


# ------------------------------------------------------------------ rates
def period_stats(stamps_ns, rate_hz: float | None = None, window=None) -> dict:
    """Rate and periods of a stream of stamps (ns): ``rate_hz`` (samples - 1 over the span),
    ``period_ms`` (median, p99, p99.9, max), ``cycles`` (periods), and with the configured
    ``rate_hz`` the ``on_time_fraction`` (periods <= 1.5 T). Empty with fewer than 2 stamps."""
    st = np.sort(np.asarray(stamps_ns, dtype=np.int64))
    st = st[in_window(st, window)]
    if st.size < 2 or st[-1] <= st[0]:
        return {}
    dt = np.diff(st) * 1e-9
    out = {"rate_hz": float((st.size - 1) / ((st[-1] - st[0]) * 1e-9)),
           "period_ms": percentiles(1e3 * dt, 50, 99, 99.9), "cycles": int(dt.size)}
    if rate_hz and math.isfinite(rate_hz) and rate_hz > 0:
        out["on_time_fraction"] = float(np.mean(dt <= 1.5 / rate_hz))
    return out


def stream_stamps(data: dict, packed: str, per_arm: str) -> tuple[np.ndarray, str]:
    """(every sample's stamp, topic): the host's full-rate ``packed`` stream when recorded (the
    per-arm one is decimated in the composed layout), else ``per_arm``."""
    for topic in (packed, per_arm):
        d = data.get(topic)
        if d is not None and len(d):
            return sample_stamps(d), topic
    return np.zeros(0, np.int64), ""


# ------------------------------------------------------------------ latency
def command_latency(statuses: list, device_stamps, window=None) -> np.ndarray:
    """Device sample -> first arm command planned with it (ms), from the controller's
    ``target_uses`` pairs [servo_cp stamp, command stamp] of each /controller/status, for the
    targets stamped with a device sample (the bridge stamps servo_cp with it)."""
    device = set(int(s) for s in device_stamps)
    lo, hi = window if window and None not in window else EVERYTHING
    out = [(int(c) - int(t)) * 1e-6 for st in statuses if isinstance(st, dict)
           for t, c in st.get("target_uses", ()) if int(t) in device and lo <= int(c) <= hi]
    return np.asarray(out, float)


def transport_latency(target, device_stamps, window=None) -> np.ndarray:
    """Device sample -> its servo_cp received by the recorder (ms): receive time minus stamp of
    each target stamped with a device sample. Transport to the recorder (its scheduling
    included), not a control latency."""
    device = set(int(s) for s in device_stamps)
    stamps = np.asarray(target.stamps, dtype=np.int64)
    recv = np.asarray(target.times, dtype=np.int64)
    keep = np.array([int(s) in device for s in stamps], bool) & in_window(stamps, window)
    return (recv[keep] - stamps[keep]) * 1e-6


# ------------------------------------------------------------------ RCM chord
def rcm_chords(cell, needle_poses, light_poses) -> np.ndarray:
    """|p1 - p2| (m) of pose pairs ((position, quaternion xyzw) world): each RCM where the shaft
    (the pose's z axis through the tip) crosses the eye sphere (``core.eye.rcm_point``)."""
    def rcm(pose):
        p, o = pose
        return rcm_point(p - cell.center, matrix_from_quat(o)[:, 2], cell.radius)

    out = []
    for a, b in zip(needle_poses, light_poses):
        p1, p2 = rcm(a), rcm(b)
        if p1 is not None and p2 is not None:
            out.append(float(np.linalg.norm(p1 - p2)))
    return np.asarray(out)


def chord_figures(cell, needle, light, window=None) -> dict:
    """The RCM chord from both arms' measured_cp (``TopicData``), paired by stamp (the host
    stamps both alike; distributed arms publish on their own timers: nearest stamp within
    5 ms): ``spread_um`` (max - min), ``min_um``, ``max_um``, ``pairs``, ``exact_stamp_pairs``."""
    def poses(d):
        keep = [k for k, s in enumerate(d.stamps) if in_window([s], window)[0]]
        st = np.array([stamp_ns(d.messages[k].header.stamp) for k in keep], dtype=np.int64)
        ps = [(position(d.messages[k]), quaternion(d.messages[k])) for k in keep]
        order = np.argsort(st, kind="stable")
        return st[order], [ps[k] for k in order]

    (ta, pa), (tb, pb) = poses(needle), poses(light)
    if not (ta.size and tb.size):
        return {}
    k = np.clip(np.searchsorted(tb, ta), 0, tb.size - 1)
    k = np.where((k > 0) & (np.abs(tb[np.maximum(k - 1, 0)] - ta) < np.abs(tb[k] - ta)), k - 1, k)
    near = np.abs(tb[k] - ta) <= PAIR_TOLERANCE_NS
    chords = rcm_chords(cell, [pa[j] for j in np.flatnonzero(near)], [pb[j] for j in k[near]])
    if not chords.size:
        return {}
    return {"spread_um": float((chords.max() - chords.min()) * 1e6), "min_um": float(chords.min() * 1e6),
            "max_um": float(chords.max() * 1e6), "pairs": int(chords.size),
            "exact_stamp_pairs": int(np.sum(tb[k[near]] == ta[near]))}


# ------------------------------------------------------------------ eye
def eye_range(data: dict) -> tuple[tuple, tuple, str]:
    """((angle min, max), (tilt min, max)) in degrees and the source: the /eye/measured_cp poses
    (``core.eye.rotation_angle`` / ``tilt_angle``), else the eye model's /eye/angle and /eye/tilt;
    NaN and "" without either."""
    eye = data.get("/eye/measured_cp")
    if eye is not None and len(eye):
        Rs = [matrix_from_quat(quaternion(m)) for m in eye.messages]
        a = np.degrees([rotation_angle(R) for R in Rs])
        t = np.degrees([tilt_angle(R) for R in Rs])
        source = "/eye/measured_cp"
    elif data.get("/eye/angle") and data.get("/eye/tilt") and len(data["/eye/angle"]) and len(data["/eye/tilt"]):
        a = np.degrees([float(m.data) for m in data["/eye/angle"].messages])
        t = np.degrees([float(m.data) for m in data["/eye/tilt"].messages])
        source = "/eye/angle, /eye/tilt"
    else:
        return (math.nan, math.nan), (math.nan, math.nan), ""
    return (float(a.min()), float(a.max())), (float(t.min()), float(t.max())), source
