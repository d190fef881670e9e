"""`orbital_manipulation bag info BAG`: what a bag holds, from rosbags alone (no ``ros2`` CLI).

Prints the duration, start time, size, whether ``params.yaml`` is there, and every topic with
its message type and count (``ros2 bag info`` on a ROS 2 installation says the same). BAG may
be a folder of bags: the newest is taken (and named).
"""

from __future__ import annotations

import datetime as _dt
from pathlib import Path

from orbital_manipulation.bags.io import PARAMS_NAME, bag_bytes, find_bag


def bag_info(path) -> dict:
    """{path, start (UTC ISO), start_ns, duration_s, bytes, params (bool), topics: {topic: [type, count]}}."""
    from rosbags.highlevel import AnyReader

    from orbital_manipulation.bags.io import typestore

    path = Path(path)
    with AnyReader([path], default_typestore=typestore()) as reader:
        start, end = reader.start_time, reader.end_time
        topics = {c.topic: [c.msgtype, c.msgcount] for c in reader.connections}
        count = reader.message_count
    start_utc = _dt.datetime.fromtimestamp(start * 1e-9, _dt.timezone.utc) if count else None
    return {"path": str(path), "start": start_utc.isoformat() if start_utc else None,
            "start_ns": start if count else None,
            "duration_s": (end - start) * 1e-9 if count else 0.0, "messages": count, "bytes": bag_bytes(path),
            "params": (path / PARAMS_NAME).is_file(), "topics": dict(sorted(topics.items()))}


def info_lines(info: dict) -> list[str]:
    out = [f"bag        {info['path']}",
           f"start      {info['start'] or '(no messages)'}",
           f"duration   {info['duration_s']:.3f} s",
           f"size       {info['bytes'] / 1e6:.2f} MB ({info['messages']} messages)",
           f"params     {PARAMS_NAME} " + ("present" if info["params"] else "missing (recorded without it)"),
           f"topics     {len(info['topics'])}"]
    width = max((len(t) for t in info["topics"]), default=0)
    out += [f"  {t:{width}s}  {typ:40s} {n:8d}" for t, (typ, n) in info["topics"].items()]
    return out


def add_arguments(parser) -> None:
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    sub.required = True
    p = sub.add_parser("info", help="duration, start, size, topics (type, count), params.yaml",
                       description="what a bag holds, read with rosbags")
    p.add_argument("bag", metavar="BAG", help="a rosbag2 folder, or a folder of bags (the newest)")


def main(args) -> int:
    try:
        bag, note = find_bag(args.bag)
    except FileNotFoundError as exc:
        print(f"bag info: {exc}")
        return 2
    if note:
        print(f"bag info: {note}")
    try:
        info = bag_info(bag)
    except Exception as exc:  # noqa: BLE001 - an unreadable bag: say so in one line
        print(f"bag info: {bag}: cannot read the bag: {type(exc).__name__}: {exc}")
        return 2
    print("\n".join(info_lines(info)))
    return 0
