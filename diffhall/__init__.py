"""diffhall: a differentiable renderer of the Hall illumination model, in JAX.

The names below are imported when first used, so that ``import diffhall`` (and
``diffhall --help``) loads neither JAX nor matplotlib until something needs them.
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import TYPE_CHECKING

# first: in the diffhall command, signal handlers go in before JAX is imported
from . import process  # noqa: F401

_WHERE = {
    "COMPILER_OPTIONS": "compiler",
    "derivative_image": "derivatives",
    "derivative_images": "derivatives",
    "diverging": "display",
    "image_grid": "display",
    "show": "display",
    "show_derivative": "display",
    "tonemap": "display",
    "loss_and_grad": "gradient",
    "squared_error": "gradient",
    "load_image": "images",
    "load_stored": "images",
    "save_image": "images",
    "srgb_decode": "images",
    "srgb_encode": "images",
    "ETA_NAMES": "scene_reader",
    "dumps_scene": "scene_writer",
    "load_scene": "scene_reader",
    "loads_scene": "scene_reader",
    "save_scene": "scene_writer",
    "DEFAULT_TILE_SIZE": "render",
    "render": "render",
    "render_terms": "render",
    "Camera": "scene",
    "InputError": "scene",
    "Lights": "scene",
    "Materials": "scene",
    "Medium": "scene",
    "Planes": "scene",
    "Scene": "scene",
    "SceneError": "scene",
    "Spheres": "scene",
    "make_camera": "scene",
    "make_scene": "scene",
    "TERMS": "ray_tree",
}


def __getattr__(name: str):
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'diffhall' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # found directly from now on
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


class _Package(types.ModuleType):
    """The package, whose ``render`` stays the function when the submodule
    ``diffhall.render`` is imported (the import system sets the package's attribute to
    the submodule; the function is what ``diffhall.render`` has always been)."""

    def __setattr__(self, name, value):
        if isinstance(value, types.ModuleType) and _WHERE.get(name) == name:
            value = getattr(value, name)
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package


if TYPE_CHECKING:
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
    "load_stored",
    "load_scene",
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
