"""Image renderers built on the accelerators."""

from .effects import RenderResult, RenderStats, render
from .painter import render_painter
from .scene import Material, PointLight, Scene
from .shading import face_normals, shade

__all__ = ["render_painter", "face_normals", "shade", "Scene", "Material", "PointLight", "render",
           "RenderResult", "RenderStats"]
