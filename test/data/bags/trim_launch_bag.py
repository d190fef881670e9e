"""Trim the launch bag to the stored test bag: latched topics whole, the rest from 0.2 s before
the registration to HI s after it (the eye model registers ~2 s in), the two full-rate streams
(most of the bytes) to PACKED s after it."""
import shutil
import sys
from pathlib import Path

from rosbags.highlevel import AnyReader

from orbital_manipulation.bags.io import BagWriter
from orbital_manipulation.ros.interfaces import LATCHED_TOPICS

src, dst, hi_s, packed_s = Path(sys.argv[1]), Path(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
PACKED = ("/controller/servo_jp", "/controller/measured_js")
if dst.exists():
    shutil.rmtree(dst)
with AnyReader([src]) as r:
    reg_conns = [c for c in r.connections if c.topic == '/controller/registration']
    reg = [t for c, t, raw in r.messages(connections=reg_conns)][0]
    lo, hi = reg - int(0.2e9), reg + int(hi_s * 1e9)
    w = BagWriter(dst, params_file=src / 'params.yaml')
    for c in r.connections:
        w.add_topic(c.topic, c.msgtype, latched=c.topic in LATCHED_TOPICS)
    for c, t, raw in r.messages():
        if c.topic in PACKED and t > reg + int(packed_s * 1e9):
            continue
        if c.topic in LATCHED_TOPICS or (c.topic == '/diagnostics' and t <= hi) or lo <= t <= hi:
            w.write(c.topic, t, raw)
    w.close()
print(sum(f.stat().st_size for f in dst.iterdir()))
