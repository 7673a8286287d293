"""Contact of SPG particles with rigid bodies."""
from .wall import WALL_ALPHA_DEFAULT, wall_force

__all__ = ["WALL_ALPHA_DEFAULT", "wall_force"]
