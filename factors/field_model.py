"""The EPMs' world-frame field model, chosen by name.

A field model is any callable (position, epm_position, epm_axis, epm_moment) → (field (..., 3) T,
gradient dB/dp (..., 3, 3) T/m), world frame, with the array conventions of
``factors.dipole.summed_field_world``; every measurement model and factor takes one as
``field_model`` (default: the point dipole).
"""

from factors.cylinder import CylinderField
from factors.dipole import summed_field_world

FIELD_MODELS = ("dipole", "cylinder")


def make_field_model(name, radius=None, length=None, inside="raise"):
    """The field model called ``name``: "dipole" (point dipole at each EPM centre) or
    "cylinder" (exact field of a solid, axially magnetised cylinder of ``radius`` and
    ``length`` in m, centred on the EPM position; ``inside`` as in ``CylinderField``)."""
    if name == "dipole":
        return summed_field_world
    if name == "cylinder":
        if radius is None or length is None:
            raise ValueError("the cylinder field model needs the magnets' radius and length (m)")
        return CylinderField(float(radius), float(length), inside)
    raise ValueError(f"unknown field model {name!r}; choose one of {', '.join(FIELD_MODELS)}")
