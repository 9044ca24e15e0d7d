"""Image renderers built on the accelerators."""

from .effects import RenderResult, RenderStats, render
from .painter import render_painter
from .scene import Material, PointLight, Scene

__all__ = ["render_painter", "Scene", "Material", "PointLight", "render",
           "RenderResult", "RenderStats"]
