"""The ROS 2 nodes: thin rclpy wrappers that translate topics to and from the ROS-free core.

Every node is a console script (``ros2 run orbital_manipulation <node>``) configured only by its
ROS 2 parameter file; the helpers they share are one level up (``ros/node.py``, ``ros/runner.py``,
``ros/msgs.py``, ``ros/diagnostics.py``).
"""
