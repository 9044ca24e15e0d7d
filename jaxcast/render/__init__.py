"""Image renderers built on the accelerators."""

from .painter import render_painter
from .shading import face_normals, shade

__all__ = ["render_painter", "face_normals", "shade"]
