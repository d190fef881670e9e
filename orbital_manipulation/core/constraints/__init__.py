"""One vector-field inequality per object, each with its compiled kernel; ``stack`` evaluates the
active stack in one compiled call (see ``controller.py`` and docs/reference/compiled_stack.md)."""

from orbital_manipulation.core.constraints.base import RESTRICTED, SAFE, VFI, Evaluation, Registration
from orbital_manipulation.core.constraints.light_guide import (
                     ForwardConeConstraint,
                     IlluminationConstraint,
                     TipDistanceConstraint,
)
from orbital_manipulation.core.constraints.orbital import OrbitalDistance, OrbitalTrocarConstraint, RotationLimit
from orbital_manipulation.core.constraints.safety import (
                     PlanePointConstraint,
                     RCMConstraint,
                     RetinaConstraint,
                     ShaftConstraint,
                     TrocarConstraint,
                     microscope_constraint,
                     robots_constraint,
)
from orbital_manipulation.core.constraints.stack import CompiledStack, StackRows

__all__ = [
    "SAFE", "RESTRICTED", "VFI", "Evaluation", "Registration", "CompiledStack", "StackRows",
    "RCMConstraint", "RetinaConstraint", "ShaftConstraint", "TrocarConstraint", "PlanePointConstraint",
    "microscope_constraint", "robots_constraint",
    "TipDistanceConstraint", "IlluminationConstraint", "ForwardConeConstraint",
    "OrbitalDistance", "RotationLimit", "OrbitalTrocarConstraint",
]
