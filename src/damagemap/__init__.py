"""damagemap: georeferenced flood-damage polygons from sparse oblique aerial photos."""

__version__ = "0.1.0"
