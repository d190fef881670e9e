"""orbital_manipulation: two-arm vitreoretinal surgery control with vector-field inequalities.

The ROS-free core (import without rclpy):

* ``cell.load_cell(path)`` -> ``(Cell, controller_params)``: arms, eye, insertion points.
* ``controller.Controller(cell, params, mode)`` with ``step(q, needle_target)`` -> ``StepResult``.
* ``eye``: ``tip_to_rcm_distance``, ``orbital_distance``, ``EyeModel``.
* ``constraints``: one VFI object per constraint of the paper, each with its compiled kernel
  (numba, compiled on first use and cached on disk: docs/reference/compiled_stack.md).
* ``simulation.simulate(controller, target, duration)`` -> ``Trajectory``.
"""

__version__ = "0.1.0"
