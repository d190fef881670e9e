"""The paper's studies (section VI), on the ROS-free core.

* ``manipulability``: section VI-B, Fig. 7 (Yoshikawa's measure of J_without / J_with at the
  149 fundus targets, plus a null-space tip manipulability for both modes); its CSV, plot and
  command in ``manipulability_cli``;
* ``field_of_view``: section VI-C, Fig. 8 (fundus area seen through the pupil by a vertical
  microscope, fixed RCMs vs orbital manipulation; also from a recorded bag; the optics are
  ``core.microscope``);
* ``cli``: ``orbital_manipulation study {manipulability, fov}``.

Nothing here imports rclpy: bags are read with ``rosbags``.
"""
