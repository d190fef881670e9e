"""The browser view: the viewer node over real DDS, the page in a real headless chromium.

The test process publishes what the graph would (the latched cell URDF on /robot_description,
both arms' joint states, the eye pose and angle, controller/status) with the needle arm turning
about its first joint; the viewer node (a real process) serves the page; chromium (selenium,
/usr/bin/chromium) loads it. Checked: no console errors, the page opens on the eye close-up (the
fundus filling the centre of the view; in the replay test, the camera state the browser reports to
the server: looking at c from a few eye radii), one click shows the whole cell with both arms (their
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


@pytest.fixture(autouse=True)
def browser_present():
    """Every test here drives chromium: skipped (with the install line) where it is missing,
    failed instead under OM_REQUIRE_BROWSER=1 (see browser_helpers.require_chromium)."""
    require_chromium()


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

        from orbital_manipulation.ros.msgs import LATCHED, STREAM_PUB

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
        from std_srvs.srv import SetBool, Trigger

        self.calls = []          # the controller's services as the page calls them
        for name, srv in (("hold", Trigger), ("resume", Trigger), ("set_orbital", SetBool)):
            n.create_service(srv, f"/controller/{name}", lambda req, res, name=name: self.serve(name, req, res))
        self.t0 = time.monotonic()
        self.frozen = None
        self.needle_q1 = None
        n.create_timer(1.0 / rate_hz, self.tick)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def serve(self, name, req, res):
        self.calls.append((name, getattr(req, "data", None)))
        res.success, res.message = True, f"{name} done"
        return res

    def _spin(self):
        try:
            self.probe.executor.spin()
        except Exception:   # executor shut down at the end of the test
            pass

    def tick(self):
        from orbital_manipulation.ros.msgs import joint_state_msg, pose_msg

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


def test_rcm_point_is_where_the_shaft_crosses_the_sphere():
    """core.eye.rcm_point (the view's insertion points): on the sphere, behind the tip on the shaft."""
    from orbital_manipulation.core.eye import rcm_point

    r, t = 0.012, np.array([0.002, -0.001, -0.004])
    l = np.array([0.3, -0.2, -0.9]) / np.linalg.norm([0.3, -0.2, -0.9])
    p = rcm_point(t, l, r)
    assert abs(np.linalg.norm(p) - r) < 1e-15 and np.dot(t - p, l) > 0
    assert np.linalg.norm(np.cross(t - p, l)) < 1e-15
    assert rcm_point(np.array([0.02, 0.03, 0.0]), np.array([0.0, 0.0, 1.0]), r) is None   # misses the eye


def close_up(img):
    """The canvas when the eye fills the view (the fundus red over 3 % of it and at its centre), else None."""
    H, W = img.shape[:2]
    red = red_mask(img)
    centre = red[H // 2 - 40:H // 2 + 40, W // 2 - 40:W // 2 + 40]
    return img if red.sum() > 0.03 * H * W and centre.sum() > 400 else None


def whole_cell(img):
    """The canvas when both arms are drawn and the eye is small (under 1 % of it), else None."""
    H, W = img.shape[:2]
    arms = blue_mask(img).sum() > 300 and green_mask(img).sum() > 300
    return img if arms and red_mask(img).sum() < 0.01 * H * W else None


def client_camera(server, timeout=30.0):
    """The camera the first connected browser reports to the viser server (world frame)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        clients = list(server.get_clients().values())
        if clients and clients[0].camera._state.update_timestamp > 0.0:
            return clients[0].camera
        time.sleep(0.1)
    raise AssertionError(f"no browser reported its camera within {timeout} s")


def test_view_in_headless_chromium(tmp_path, cell):
    require_chromium()
    shots = tmp_path / "view_screenshots"
    shots.mkdir()
    print(f"\nscreenshots: {shots}")
    viewer = Viewer(tmp_path, free_port())
    pub = browser = None
    try:
        url = viewer.url()
        # the page is served on 127.0.0.1 only: every listening socket of the node is on loopback
        import psutil

        proc = psutil.Process(viewer.proc.pid)
        conns = proc.net_connections(kind="inet") if hasattr(proc, "net_connections") else proc.connections(kind="inet")
        listening = [c.laddr for c in conns if c.status == psutil.CONN_LISTEN]
        assert listening and all(a.ip == "127.0.0.1" for a in listening), listening
        assert int(url.rsplit(":", 1)[1]) in [a.port for a in listening]
        pub = CellPublisher(cell)
        browser = Browser()
        browser.get(url)
        from selenium.webdriver.common.by import By

        # the page opens on the eye close-up: the fundus fills the centre of the view
        close = browser.wait_for(lambda: close_up(browser.canvas()), 90.0, "the eye close-up (fundus filling the view)")
        save_png(shots / "close_up.png", close)
        (shots / "close_up_page.png").write_bytes(browser.driver.get_screenshot_as_png())
        # the whole cell, one click away: the eye becomes a dot and both arms come into view
        browser.driver.find_element(By.XPATH, "//button[normalize-space(.)='whole cell']").click()
        first = browser.wait_for(lambda: whole_cell(browser.canvas()), 60.0, "both arms drawn in the whole cell")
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
        # camera at c + (1.5, 0, 0.45) looking at c, z up: +y (the needle arm's base) is screen right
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
        # the light-guide arm stood still: its pixels (less a 2-pixel rim, where software WebGL's
        # anti-aliasing flickers from frame to frame, and less where the needle arm passed) did not change
        lg_only = green & ~dilate(~green, 2) & ~dilate(blue, 6)
        assert (changed & lg_only).sum() <= 0.01 * max(lg_only.sum(), 1), "the light-guide arm changed"
        # the controls call the controller's services (asynchronously) and show the reply
        drv = browser.driver
        drv.find_element(By.XPATH, "//button[normalize-space(.)='hold']").click()
        browser.wait_for(lambda: ("hold", None) in pub.calls or None, 30.0, "controller/hold called")
        browser.wait_for(lambda: "hold done" in drv.find_element(By.TAG_NAME, "body").text or None, 30.0,
                         "the hold reply on the page")
        drv.find_element(By.XPATH, "//button[normalize-space(.)='resume']").click()
        browser.wait_for(lambda: ("resume", None) in pub.calls or None, 30.0, "controller/resume called")
        from selenium.webdriver.common.action_chains import ActionChains

        label = drv.find_element(By.XPATH, "//label[contains(., 'orbital manipulation')]")   # Mantine hides the input
        ActionChains(drv).move_to_element(label).click().perform()
        browser.wait_for(lambda: ("set_orbital", False) in pub.calls or None, 30.0, "controller/set_orbital(false)")
        errors = browser.errors()
        assert not errors, f"console errors: {errors}"
        print(f"service calls from the page: {pub.calls}")
        print(f"changed pixels {n_changed}, {near_needle.sum()} of them on the needle arm; canvas {W}x{H}")
    finally:
        if browser is not None:
            browser.close()
        if pub is not None:
            pub.close()
        code = viewer.stop()
    assert code == 0, f"viewer exit code {code}:\n{viewer.output()}"
    assert "redraw failed" not in viewer.output(), viewer.output()


# ------------------------------------------------------------------ report --view BAG
def write_bag(path: Path, cell, params, duration=0.6, every=10):
    """A small rosbag2 bag (the project's BagWriter, rosbags CDR) of a closed-loop simulation: both
    arms' joint states, the eye pose and the controller status, and params.yaml."""
    from rosbags.typesys.stores.ros2_jazzy import builtin_interfaces__msg__Time as Time
    from rosbags.typesys.stores.ros2_jazzy import geometry_msgs__msg__Point as Point
    from rosbags.typesys.stores.ros2_jazzy import geometry_msgs__msg__Pose as Pose
    from rosbags.typesys.stores.ros2_jazzy import geometry_msgs__msg__PoseStamped as PoseStamped
    from rosbags.typesys.stores.ros2_jazzy import geometry_msgs__msg__Quaternion as Quaternion
    from rosbags.typesys.stores.ros2_jazzy import sensor_msgs__msg__JointState as JointState
    from rosbags.typesys.stores.ros2_jazzy import std_msgs__msg__Header as Header
    from rosbags.typesys.stores.ros2_jazzy import std_msgs__msg__String as String

    from orbital_manipulation.bags.io import BagWriter, typestore
    from orbital_manipulation.core.controller import Controller
    from orbital_manipulation.core.eye import eye_rotation
    from orbital_manipulation.core.geometry import quat_from_matrix
    from orbital_manipulation.core.simulation import circle, simulate

    ctl = Controller(cell, params, mode="orbital")
    start = cell.state(cell.q0).arms[0].t + cell.center
    traj = simulate(ctl, circle(start - np.array([2e-3, 0, 0]), 2e-3, 1.2), duration)
    ts = typestore()
    bag = BagWriter(path, params_file=DEFAULT)
    js_type, cp_type, st_type = "sensor_msgs/msg/JointState", "geometry_msgs/msg/PoseStamped", "std_msgs/msg/String"
    for a in cell.names:
        bag.add_topic(f"/{a}/measured_js", js_type)
    bag.add_topic("/eye/measured_cp", cp_type)
    bag.add_topic("/controller/status", st_type)
    init = [traj.rcm[0, 0], traj.rcm[0, 1]]
    t0 = 1_000_000_000
    for k in range(0, len(traj.status), every):
        ns = t0 + int(round(traj.time[k] * 1e9))
        header = Header(stamp=Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), frame_id="")
        for i, sl in enumerate(cell.slices):
            msg = JointState(header=header, name=list(cell.joint_names[sl]), position=np.asarray(traj.q[k, sl], float),
                             velocity=np.zeros(6), effort=np.zeros(0))
            bag.write(f"/{cell.names[i]}/measured_js", ns, ts.serialize_cdr(msg, js_type))
        x, y, z, w = (float(v) for v in quat_from_matrix(eye_rotation(init, [traj.rcm[k, 0], traj.rcm[k, 1]])))
        pose = Pose(position=Point(x=float(cell.center[0]), y=float(cell.center[1]), z=float(cell.center[2])),
                    orientation=Quaternion(x=x, y=y, z=z, w=w))
        bag.write("/eye/measured_cp", ns, ts.serialize_cdr(PoseStamped(header=header, pose=pose), cp_type))
        status = {"mode": "orbital", "ok": True, "held": None, "rate_hz": 1000.0, "target": list(traj.target[k]),
                  "worst": ["C_t", 0.001]}
        bag.write("/controller/status", ns, ts.serialize_cdr(String(data=json.dumps(status)), st_type))
    bag.close()
    return traj


def test_report_view_replays_a_bag_with_a_time_slider(tmp_path, cell, params):
    from orbital_manipulation.view.replay import load_replay, serve_bag

    require_chromium()
    shots = tmp_path / "replay_screenshots"
    shots.mkdir()
    print(f"\nscreenshots: {shots}")
    bag = tmp_path / "bag"
    traj = write_bag(bag, cell, params)
    _, _, rep = load_replay(bag)
    assert len(rep.times) == len(range(0, len(traj.status), 10)) and len(rep.eye_R) == len(rep.times)
    # the replay state at a time is the newest sample at or before it
    k = len(rep.times) // 2
    st = rep.state(rep.times[k] + 1e-4)
    assert np.allclose(st.joints, rep.q[k]) and st.status["mode"] == "orbital" and st.eye_angle is not None
    view = serve_bag(bag, port=free_port(), block=False)
    browser = None
    try:
        browser = Browser()
        browser.get(view.url)
        from selenium.webdriver.common.by import By

        # the page opens on the eye close-up: once drawn, the camera the browser reports to the server
        # looks at c from a few eye radii
        close = browser.wait_for(lambda: close_up(browser.canvas()), 90.0, "the eye close-up (fundus filling the view)")
        save_png(shots / "closeup_start.png", close)
        cam = client_camera(view.server)
        c, r = np.asarray(cell.center, float), cell.radius
        look_at, position = np.asarray(cam.look_at, float), np.asarray(cam.position, float)
        assert np.linalg.norm(look_at - c) < 0.1 * r, (look_at, c)
        assert r < np.linalg.norm(position - c) < 6.0 * r, (position, c, r)
        assert browser.driver.find_elements(By.XPATH, "//*[contains(text(), 'time (s)')]"), "no time slider"
        # the slider to half the bag: the needle moved there
        a = browser.canvas()
        view.slider.value = float(rep.times[-1] / 2)       # half a circle later: the needle 4 mm away
        def moved():
            img = browser.canvas()
            return img if (np.abs(img.astype(int) - a.astype(int)).max(axis=2) > 40).sum() > 100 else None

        b = browser.wait_for(moved, 30.0, "the view following the slider")
        save_png(shots / "closeup_later.png", b)
        page = browser.driver.get_screenshot_as_png()
        (shots / "replay_page.png").write_bytes(page)
        # the whole cell, one click away; the camera moves out to it
        browser.driver.find_element(By.XPATH, "//button[normalize-space(.)='whole cell']").click()
        cell_view = browser.wait_for(lambda: whole_cell(browser.canvas()), 30.0, "both arms drawn in the whole cell")
        save_png(shots / "replay_whole_cell.png", cell_view)
        assert np.linalg.norm(np.asarray(client_camera(view.server).position, float) - c) > 0.5
        text = browser.driver.find_element(By.TAG_NAME, "body").text
        assert "t: " in text and "mode: orbital" in text, text[:500]
        errors = browser.errors()
        assert not errors, f"console errors: {errors}"
    finally:
        if browser is not None:
            browser.close()
        view.stop_player.set()
        view.stop()
