"""Test session set-up: the safe ROS environment before anything imports rclpy."""

import os
import tempfile
from pathlib import Path

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"   # never discover beyond this machine
os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="om_roslog_"))

import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels():
    """The compiled kernels (numba, cached on disk) once per session, before any test starts a node:
    after a change of a kernel module they compile here, not inside a node under a start-up timeout."""
    from orbital_manipulation.core.cell import load_cell
    from orbital_manipulation.core.controller import MODES, Controller

    cell, params = load_cell()
    for mode in MODES:
        ctl = Controller(cell, params, mode=mode)
        state = cell.state(cell.q0)
        for c in ctl.stack:
            c.evaluate(state)


@pytest.fixture(scope="session")
def cell_and_params():
    from orbital_manipulation.core.cell import load_cell

    return load_cell()


@pytest.fixture
def cell(cell_and_params):
    return cell_and_params[0]


@pytest.fixture
def params(cell_and_params):
    import copy

    return copy.deepcopy(cell_and_params[1])


@pytest.fixture
def rng():
    return np.random.default_rng(20230529)


#: the ROS-free, fast tests of the core: the folder test/core/ (``pytest -m core`` or ``pytest test/core``;
#: colcon test runs them in CI). The other folders follow the package's layers: devices, bags, ros, tools.
CORE_DIR = Path(__file__).resolve().parent / "core"


def pytest_collection_modifyitems(config, items):
    for item in items:
        if CORE_DIR in Path(str(item.path)).resolve().parents:
            item.add_marker(pytest.mark.core)


_DOMAINS_TAKEN = []


@pytest.fixture(scope="module", autouse=True)
def own_ros_domain():
    """A DDS domain of each test module's own (many of them SIGKILL node processes).

    Fast DDS's shared-memory transport (which rmw_fastrtps adds itself in LOCALHOST discovery)
    keeps a lock per port in /dev/shm; a process killed while it holds one leaves it held, and the
    next participant of the same domain that takes the dead one's participant index (so its
    port) spins forever in its constructor (seen here: a node hung in rcl_node_init after the
    control host was killed). In a domain of its own, what a kill leaves behind cannot reach the
    rest of the suite (a starved scripted device, silent for 12 s, was seen as well). The
    processes and probes the module starts inherit it; every module gets another one.
    """
    session = int(os.environ["ROS_DOMAIN_ID"])
    if session not in _DOMAINS_TAKEN:
        _DOMAINS_TAKEN.append(session)
    domain = (session + 7 * len(_DOMAINS_TAKEN)) % 100 + 1
    while domain in _DOMAINS_TAKEN:
        domain = domain % 100 + 1
    _DOMAINS_TAKEN.append(domain)
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    yield domain
    os.environ["ROS_DOMAIN_ID"] = str(session)
