"""diffhall: a differentiable renderer of the Hall illumination model, in JAX."""

from .display import diverging, image_grid, show, show_derivative, tonemap
from .render import DEFAULT_TILE_SIZE, render, render_terms
from .scene import (
    Camera,
    Lights,
    Materials,
    Medium,
    Planes,
    Scene,
    SceneError,
    Spheres,
    make_camera,
    make_scene,
)
from .trace import TERMS

__all__ = [
    "Camera",
    "DEFAULT_TILE_SIZE",
    "Lights",
    "Materials",
    "Medium",
    "Planes",
    "Scene",
    "SceneError",
    "Spheres",
    "TERMS",
    "diverging",
    "image_grid",
    "make_camera",
    "make_scene",
    "render",
    "render_terms",
    "show",
    "show_derivative",
    "tonemap",
]
