"""orbital_manipulation: two-arm vitreoretinal surgery control with vector-field inequalities.

The ROS-free core (import without rclpy):

* ``cell.load_cell(path)`` -> ``(Cell, controller_params)``: arms, eye, insertion points.
* ``controller.Controller(cell, params, mode)`` with ``step(q, needle_target)`` -> ``StepResult``.
* ``eye``: ``tip_to_rcm_distance``, ``rcm_point``, ``orbital_distance(_jacobian)``, ``EyeModel``.
* ``constraints``: one VFI object per constraint of the paper.
* ``simulation.simulate(controller, target, duration)`` -> ``Trajectory``.
"""

__version__ = "0.1.0"
