"""orbital_manipulation: an ament_python ROS 2 package that also pip-installs on its own.

``pip install .`` pulls ROS 2 Jazzy's rclpy and message packages as wheels (``ros-jazzy-*``).
Inside a sourced ROS 2 installation (``ROS_DISTRO`` set) those come from the distribution
instead, so they are not required here, and ``colcon build`` uses package.xml's dependencies.
"""

import os
import runpy
from glob import glob

from setuptools import find_namespace_packages, setup

PACKAGE = "orbital_manipulation"

requires = [
    "numpy>=1.24",
    "scipy>=1.10",
    "pyyaml>=6",
    "pin>=3.0",            # Pinocchio
    "proxsuite>=0.6",
    "rosbags>=0.10",
    "matplotlib>=3.7",
    "numba>=0.59",         # the compiled constraint stack (docs/reference/compiled_stack.md)
    "dask[distributed]>=2024.1",   # campaign and studies fan out on a Dask cluster (tools/distributed.py)
    "viser>=1.0",          # the browser view (ros/nodes/viewer.py, view/)
]
if not os.environ.get("ROS_DISTRO"):
    requires += [
        "ros-jazzy-rclpy[fastrtps]",
        "ros-jazzy-common-interfaces",
        "ros-jazzy-std-srvs",
    ]

# the node list lives in the contract module (read as a file: setup.py must not import the package)
_contract = runpy.run_path(os.path.join(os.path.dirname(os.path.abspath(__file__)), PACKAGE, "ros", "interfaces.py"))
NODES, HOST = list(_contract["NODES"]), _contract["HOST"]

setup(
    name=PACKAGE,
    version="0.1.0",
    # core/, devices/, ros/, tools/ have no __init__.py: namespace packages, which find_packages skips
    packages=find_namespace_packages(include=[PACKAGE, f"{PACKAGE}.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/urdf", glob("urdf/*.urdf")),
    ],
    install_requires=requires,
    extras_require={"test": ["pytest>=7", "hypothesis>=6", "example-robot-data>=4", "colcon-common-extensions",
                             # selenium drives Debian's chromium (test_view); ruff: test_lint
                             "psutil>=5", "selenium>=4", "ruff>=0.5"]},
    python_requires=">=3.11",
    zip_safe=False,
    maintainer="orbital_manipulation developers",
    maintainer_email="maintainers@orbital-manipulation.example.org",
    description="Two-arm vitreoretinal surgery control with vector-field inequalities and orbital manipulation",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [f"{PACKAGE} = {PACKAGE}.cli:main"]
        + [f"{n} = {PACKAGE}.ros.nodes.{n}:main" for n in NODES]
        + [f"{HOST} = {PACKAGE}.ros.control_host:main"],
    },
)
