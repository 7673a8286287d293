"""The status word of a run: one int32 of bits in ``integrate.State.status``, set inside the jitted
loop and never cleared, read by the host after every chunk (``describe``).

Capacity bits (``CAPACITY``) are repaired by the host: it enlarges the capacity and repeats the
chunk (``runner.grow_capacity``). Every other bit stops the run with its cause.
"""
from __future__ import annotations

NONFINITE_VELOCITY = 1  # a velocity is NaN or inf
NONFINITE_STRESS = 2  # a stress is NaN or inf
NEIGHBOR_OVERFLOW = 4  # a rebuilt neighbour row is longer than its capacity K
TRANSPOSE_OVERFLOW = 8  # a particle is the neighbour of more particles than the transpose holds
BROKEN_OVERFLOW = 16  # a particle lost more bonds than the broken-bond list holds
CONTACT_UNRESOLVED = 32  # a particle went deeper into a mesh tool than tool.margin
CONTACT_OVERFLOW = 64  # more particles inside the tool's bounding cylinders than the contact's slots
SEARCH_OVERFLOW = 128  # the search grid no longer fits: a centre outside it, a support wider than a cell, or
                       # a row of three cells with more particles than the search window

NONFINITE_TEMPERATURE = 256  # a temperature is NaN or inf (heat conduction)
ELEMENT_INVERTED = 512  # a live hexahedron's volume reached zero or below (fem parts)
HALO_OVERFLOW = 1024  # a run split over devices: a rebuilt list reads more of another device than its halo holds

NONFINITE = NONFINITE_VELOCITY | NONFINITE_STRESS | NONFINITE_TEMPERATURE
CAPACITY = NEIGHBOR_OVERFLOW | TRANSPOSE_OVERFLOW | BROKEN_OVERFLOW | CONTACT_OVERFLOW | SEARCH_OVERFLOW | HALO_OVERFLOW

CAUSES = {
    NONFINITE_VELOCITY: "non-finite velocity",
    NONFINITE_STRESS: "non-finite stress",
    NONFINITE_TEMPERATURE: "non-finite temperature",
    ELEMENT_INVERTED: ("a hexahedron of a fem part turned inside out (volume <= 0): the step is too large for "
                       "its deformation (time.adaptive, time.safety) or the element should have eroded (fem.EFFEPS)"),
    NEIGHBOR_OVERFLOW: "neighbour-list capacity exceeded",
    TRANSPOSE_OVERFLOW: "transpose (in-degree) capacity exceeded",
    BROKEN_OVERFLOW: "broken-bond list capacity exceeded",
    CONTACT_UNRESOLVED: ("a particle went deeper into the mesh tool than tool.margin, where the contact is not "
                         "evaluated (it would pass through with no force): raise tool.margin, or lower the feed, "
                         "the rpm or the step"),
    CONTACT_OVERFLOW: "tool-contact candidate capacity exceeded (particles inside the tool's bounding cylinders)",
    SEARCH_OVERFLOW: "neighbour-search grid exceeded (a particle outside it, a support wider than a cell, or a cell too full)",
    HALO_OVERFLOW: "halo capacity exceeded (a run split over devices: a rebuilt list reads more particles of another device than the halo holds)",
}


def describe(status: int) -> list[str]:
    """The causes of the bits set in ``status`` (in bit order)."""
    return [text for bit, text in CAUSES.items() if status & bit]
