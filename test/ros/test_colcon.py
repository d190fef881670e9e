"""`colcon build` of the package in a temporary workspace: every node lands in
install/orbital_manipulation/lib/orbital_manipulation/ (where `ros2 run` looks) and one of them
starts from there, joins the graph and shuts down cleanly on SIGINT."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
COLCON = Path(sys.executable).parent / "colcon"
from orbital_manipulation.ros.interfaces import EXECUTABLES as NODES  # noqa: E402  (the nodes + control_host)


@pytest.fixture(scope="module")
def install(tmp_path_factory):
    ws = tmp_path_factory.mktemp("colcon_ws")
    assert COLCON.is_file(), f"colcon not found next to {sys.executable}"
    proc = subprocess.run([str(COLCON), "--log-base", str(ws / "log"), "build", "--paths", str(REPO),
                           "--build-base", str(ws / "build"), "--install-base", str(ws / "install")],
                          cwd=ws, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return ws / "install"


def test_every_node_executable_is_installed_where_ros2_run_looks(install):
    lib = install / "orbital_manipulation" / "lib" / "orbital_manipulation"
    for node in NODES:
        exe = lib / node
        assert exe.is_file() and os.access(exe, os.X_OK), f"{exe} missing or not executable"
    share = install / "orbital_manipulation" / "share"
    assert (share / "orbital_manipulation" / "package.xml").is_file()
    assert (share / "orbital_manipulation" / "config" / "default.yaml").is_file()
    assert (share / "ament_index" / "resource_index" / "packages" / "orbital_manipulation").is_file()


@pytest.mark.parametrize("exe_name, topic, node_name, kind", [
    ("haptic_bridge", "/touch/measured_cp", "haptic_bridge", "subscription"),
    # `ros2 run orbital_manipulation control_host`: the composed host brings the controller up
    ("control_host", "/controller/servo_jp", "vfi_controller", "publisher"),
])
def test_installed_node_starts_and_stops_cleanly(install, exe_name, topic, node_name, kind):
    import rclpy

    prefix = install / "orbital_manipulation"
    site = prefix / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(site)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    ament = [p for p in env.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    env["AMENT_PREFIX_PATH"] = os.pathsep.join([str(prefix)] + ament)
    # the installed copy is the one imported
    where = subprocess.run([sys.executable, "-c", "import orbital_manipulation; print(orbital_manipulation.__file__)"],
                           env=env, cwd=install, capture_output=True, text=True, timeout=60)
    assert where.stdout.strip().startswith(str(site)), where.stdout + where.stderr
    params = prefix / "share" / "orbital_manipulation" / "config" / "default.yaml"
    exe = prefix / "lib" / "orbital_manipulation" / exe_name
    proc = subprocess.Popen([str(exe), "--ros-args", "--params-file", str(params)], env=env, cwd=install,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    rclpy.init()
    node = rclpy.create_node("colcon_probe")
    try:
        deadline = time.monotonic() + 30.0
        seen = False
        while time.monotonic() < deadline and proc.poll() is None:
            rclpy.spin_once(node, timeout_sec=0.1)
            info = (node.get_subscriptions_info_by_topic if kind == "subscription"
                    else node.get_publishers_info_by_topic)(topic)
            if node_name in {i.node_name for i in info}:
                seen = True
                break
        assert seen, f"installed {exe_name}: no {kind} of {node_name} on {topic} (exit {proc.poll()})"
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=20)
        assert proc.returncode == 0, out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        node.destroy_node()
        rclpy.shutdown()
