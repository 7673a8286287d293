"""Contact of SPG particles with rigid bodies."""
from .drill import FrictionDrill
from .tool import (ContactParams, ContactResult, ToolMotion, ToolPose, frame_from_axis,
                   friction_coefficient, swept_candidates, tool_contact)
from .trimesh import TriangleSurface, brute_force_signed_distance
from .wall import WallParams, wall_force, wall_projection

__all__ = [
    "WallParams", "wall_force", "wall_projection",
    "FrictionDrill", "TriangleSurface", "brute_force_signed_distance",
    "ToolMotion", "ToolPose", "ContactParams", "ContactResult", "frame_from_axis",
    "friction_coefficient", "swept_candidates", "tool_contact",
]
