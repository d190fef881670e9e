"""The browser view (issue 14): the viewer node over real DDS, the page in a real headless chromium.

The test process publishes what the graph would (the latched cell URDF on /robot_description,
both arms' joint states, the eye pose and angle, controller/status) with the needle arm turning
about its first joint; the viewer node (a real process) serves the page; chromium (selenium,
/usr/bin/chromium) loads it. Checked: no console errors, the 3D scene shows both arms (their
colours, each on its side of the cell) and the eye (at the centre of the view, where the camera
looks), and two screenshots a second apart differ where the needle arm moved and not where the
light-guide arm stands. The screenshots are kept under the test's tmp dir (path printed).
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from browser_helpers import Browser, blue_mask, dilate, green_mask, red_mask, require_chromium, save_png
from node_helpers import DEFAULT, Probe, write_params

VIEW_CMD = "import sys; from orbital_manipulation.ros.nodes.viewer import main; sys.exit(main())"


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Viewer:
    """The viewer node as a process (``python -c``: a new entry point is no console script yet)."""

    def __init__(self, tmp: Path, port: int):
        params = write_params(tmp / "viewer.yaml", {"/**/viewer": {"port": port}})
        self.log_path = tmp / "viewer.log"
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen([sys.executable, "-c", VIEW_CMD, "--ros-args", "--params-file", str(DEFAULT),
                                      "--params-file", str(params)], stdout=self._log, stderr=subprocess.STDOUT,
                                     env=dict(os.environ))

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text()

    def url(self, timeout=60.0) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = re.search(r"viewer: open (http://127\.0\.0\.1:\d+)", self.output())
            if m:
                return m.group(1)
            if self.proc.poll() is not None:
                raise AssertionError(f"viewer exited with {self.proc.returncode}:\n{self.output()}")
            time.sleep(0.1)
        raise AssertionError(f"viewer printed no URL within {timeout} s:\n{self.output()}")

    def stop(self) -> int:
        import signal

        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()
        return self.proc.returncode


class CellPublisher:
    """The graph's view-relevant topics from the test process; the needle arm turns at ``speed`` rad/s
    about its first joint, the light-guide arm stands still."""

    def __init__(self, cell, speed=0.12, rate_hz=50.0):
        from geometry_msgs.msg import PoseStamped
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64, String

        from orbital_manipulation.ros.nodes.common import LATCHED, STREAM_PUB

        self.cell, self.speed = cell, speed
        self.probe = Probe("view_test_publisher")
        n = self.probe.node
        self.pub_desc = n.create_publisher(String, "/robot_description", LATCHED)
        self.pub_desc.publish(String(data=cell.urdf()))
        self.pub_js = [n.create_publisher(JointState, f"/{a}/measured_js", STREAM_PUB) for a in cell.names]
        self.pub_eye = n.create_publisher(PoseStamped, "/eye/measured_cp", STREAM_PUB)
        self.pub_angle = n.create_publisher(Float64, "/eye/angle", STREAM_PUB)
        self.pub_status = n.create_publisher(String, "/controller/status", STREAM_PUB)
        self.JointState, self.PoseStamped, self.Float64, self.String = JointState, PoseStamped, Float64, String
        self.t0 = time.monotonic()
        self.frozen = None
        self.needle_q1 = None
        n.create_timer(1.0 / rate_hz, self.tick)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self):
        try:
            self.probe.executor.spin()
        except Exception:   # executor shut down at the end of the test
            pass

    def tick(self):
        from orbital_manipulation.ros.nodes.common import joint_state_msg, pose_msg

        t = time.monotonic() - self.t0
        q = self.cell.q0.copy()
        q[0] += self.speed * t
        self.needle_q1 = q[0]
        stamp = self.probe.node.get_clock().now().to_msg()
        for i, pub in enumerate(self.pub_js):
            sl = self.cell.slices[i]
            pub.publish(joint_state_msg(self.cell.joint_names[sl], q[sl], np.zeros(6), stamp=stamp))
        a = math.radians(3.0)
        R = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
        self.pub_eye.publish(pose_msg(self.cell.center, R, stamp=stamp))
        self.pub_angle.publish(self.Float64(data=a))
        tip = self.cell.tips(self.cell.q0)[0][0]
        self.pub_status.publish(self.String(data=json.dumps(
            {"mode": "orbital", "ok": True, "held": None, "rate_hz": 987.0, "worst": ["tip", 0.0042],
             "target": [float(v) for v in tip]})))

    def close(self):
        self.probe.close()


def test_view_in_headless_chromium(tmp_path, cell):
    require_chromium()
    shots = tmp_path / "view_screenshots"
    shots.mkdir()
    print(f"\nscreenshots: {shots}")
    viewer = Viewer(tmp_path, free_port())
    pub = browser = None
    try:
        url = viewer.url()
        pub = CellPublisher(cell)
        browser = Browser()
        browser.get(url)

        def scene_ready():
            img = browser.canvas()
            return img if blue_mask(img).sum() > 300 and green_mask(img).sum() > 300 else None

        first = browser.wait_for(scene_ready, 90.0, "both arms drawn in the 3D canvas")
        page = browser.driver.get_screenshot_as_png()
        (shots / "page.png").write_bytes(page)
        # two canvas screenshots a second apart (the needle arm keeps turning)
        a = browser.canvas()
        q_a, t_a = pub.needle_q1, time.monotonic()
        browser.wait_for(lambda: time.monotonic() - t_a >= 1.0, 5.0, "one second")
        b = browser.canvas()
        q_b = pub.needle_q1
        save_png(shots / "first.png", first)
        save_png(shots / "a.png", a)
        save_png(shots / "b.png", b)
        assert q_b - q_a > 0.05, "the published needle arm did not move between the screenshots"

        H, W = a.shape[:2]
        blue, green = blue_mask(a) | blue_mask(b), green_mask(a)
        ys, xs = np.nonzero(blue_mask(a))
        yg, xg = np.nonzero(green)
        # camera at c + (1.15, 0, 0.35) looking at c, z up: +y (the needle arm's base) is screen right
        assert xs.mean() > W / 2 > xg.mean(), (xs.mean(), xg.mean(), W)
        # the eye (fundus red through the sclera) where the camera looks: the centre of the canvas
        centre = red_mask(a)[H // 2 - 20:H // 2 + 20, W // 2 - 20:W // 2 + 20]
        assert centre.sum() >= 10, f"no eye at the centre of the view ({centre.sum()} red pixels)"

        changed = np.abs(a.astype(int) - b.astype(int)).max(axis=2) > 40
        save_png(shots / "diff.png", (changed[..., None] * np.array([255, 0, 255])).astype(np.uint8))
        n_changed = int(changed.sum())
        assert n_changed >= 200, f"only {n_changed} pixels changed in a second"
        near_needle = changed & dilate(blue, 6)
        assert near_needle.sum() >= 0.8 * n_changed, (int(near_needle.sum()), n_changed)
        lg_only = green & ~dilate(blue, 6)
        assert (changed & lg_only).sum() <= 0.01 * max(lg_only.sum(), 1), "the light-guide arm changed"
        errors = browser.errors()
        assert not errors, f"console errors: {errors}"
        print(f"changed pixels {n_changed}, {near_needle.sum()} of them on the needle arm; canvas {W}x{H}")
    finally:
        if browser is not None:
            browser.close()
        if pub is not None:
            pub.close()
        code = viewer.stop()
    assert code == 0, f"viewer exit code {code}:\n{viewer.output()}"
    assert "redraw failed" not in viewer.output(), viewer.output()
