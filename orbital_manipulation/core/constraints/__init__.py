"""One vector-field inequality per object; the controller stacks them (see ``controller.py``)."""

from orbital_manipulation.core.constraints.base import RESTRICTED, SAFE, VFI, Registration
from orbital_manipulation.core.constraints.light_guide import ForwardConeConstraint, IlluminationConstraint, TipDistanceConstraint
from orbital_manipulation.core.constraints.orbital import OrbitalDistance, OrbitalTrocarConstraint, RotationLimit
from orbital_manipulation.core.constraints.safety import (PlanePointConstraint, RCMConstraint, RetinaConstraint, ShaftConstraint,
                     TrocarConstraint, microscope_constraint, robots_constraint)

__all__ = [
    "SAFE", "RESTRICTED", "VFI", "Registration",
    "RCMConstraint", "RetinaConstraint", "ShaftConstraint", "TrocarConstraint", "PlanePointConstraint",
    "microscope_constraint", "robots_constraint",
    "TipDistanceConstraint", "IlluminationConstraint", "ForwardConeConstraint",
    "OrbitalDistance", "RotationLimit", "OrbitalTrocarConstraint",
]
