"""diffhall: a differentiable renderer of the Hall illumination model, in JAX."""

# first: in the diffhall command, signal handlers go in before JAX is imported
from . import process  # noqa: F401
from .compiler import COMPILER_OPTIONS
from .derivatives import derivative_image, derivative_images
from .display import diverging, image_grid, show, show_derivative, tonemap
from .gradient import loss_and_grad, squared_error
from .images import load_image, load_stored, save_image, srgb_decode, srgb_encode
from .ray_tree import TERMS
from .render import DEFAULT_TILE_SIZE, render, render_terms
from .scene import (
    Camera,
    InputError,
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
from .scene_reader import ETA_NAMES, load_scene, loads_scene
from .scene_writer import dumps_scene, save_scene

__all__ = [
    "COMPILER_OPTIONS",
    "Camera",
    "DEFAULT_TILE_SIZE",
    "ETA_NAMES",
    "InputError",
    "Lights",
    "Materials",
    "Medium",
    "Planes",
    "Scene",
    "SceneError",
    "Spheres",
    "TERMS",
    "derivative_image",
    "derivative_images",
    "diverging",
    "dumps_scene",
    "image_grid",
    "load_image",
    "load_scene",
    "load_stored",
    "loss_and_grad",
    "loads_scene",
    "make_camera",
    "make_scene",
    "render",
    "render_terms",
    "save_image",
    "save_scene",
    "show",
    "show_derivative",
    "srgb_decode",
    "squared_error",
    "srgb_encode",
    "tonemap",
]
