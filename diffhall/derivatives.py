"""Derivative images: what one parameter does to the picture, dI/dp, by forward mode.

A derivative image has the render's shape (H, W, C): pixel (r, c) channel k holds
dI[r, c, k]/dp, the change of that pixel's radiance per unit change of the
parameter at ``path`` (a path of SPEC.md §4, as ``scene.get`` takes it). It is
computed exactly by forward-mode differentiation (``jax.jvp``): one pass through
the renderer per parameter component, no finite differences and no reverse-mode
memory.

A parameter with several components (a colour ``(C,)``, a checker ``(2, C)``, a
light position ``(4,)``) gives either

- with ``direction`` (an array of the parameter's shape): the one image of the
  derivative along that direction, sum_i direction[i] dI/dp[i]; or
- without it: one image per component, stacked in front, shape
  ``(*p.shape, H, W, C)``, so ``out[i]`` is dI/dp[i] (for ``F_sr`` of an RGB scene,
  ``out[0]`` is what the red channel of F_sr does).

The derivatives follow the renderer's conventions where the true derivative is
undefined (README "Gradients", :mod:`diffhall.safe`): edges of objects, shadows and
checker cells do not move, and the w of a light's position has derivative 0.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .render import DEFAULT_TILE_SIZE, render
from .scene import Scene, SceneError


@functools.partial(jax.jit, static_argnames=("camera", "tile_size"))
def _along_tangents(scene: Scene, tangents: Scene, camera: int, tile_size: int) -> Array:
    """The render's derivative along each of a batch of tangent scenes: (K, H, W, C)."""

    def along(tangent):
        image = lambda s: render(s, camera, tile_size=tile_size)
        return jax.jvp(image, (scene,), (tangent,))[1]

    return jax.vmap(along)(tangents)


def derivative_image(
    scene: Scene,
    path: str,
    camera: str | int | None = None,
    *,
    direction: ArrayLike | None = None,
    tile_size: int = DEFAULT_TILE_SIZE,
) -> Float[Array, "... H W C"]:
    """dI/dp for the parameter at ``path``, as an image (forward mode, exact).

    A scalar parameter (``materials.red.k_dr``) gives one image (H, W, C). A
    parameter with components gives one image per component, shape
    ``(*p.shape, H, W, C)``, or, with ``direction`` of p's shape, the single image
    of the directional derivative along it. ``camera`` and ``tile_size`` are as for
    :func:`diffhall.render`.

    Compiled once per scene structure and number of images, not per path: the
    parameter is picked by a tangent that is zero everywhere else in the scene.
    """
    p = scene.get(path)
    cam = scene.camera_index(camera)
    if direction is None:
        directions = jnp.eye(p.size, dtype=p.dtype).reshape(p.size, *p.shape)
    else:
        direction = jnp.asarray(direction, dtype=p.dtype)
        try:
            direction = jnp.broadcast_to(direction, p.shape)
        except ValueError:
            raise SceneError(
                f"{path}: direction of shape {direction.shape} does not fit the "
                f"parameter's shape {p.shape}"
            ) from None
        directions = direction[None]
    zero = jax.tree.map(jnp.zeros_like, scene)
    tangents = jax.vmap(lambda t: zero.set(path, t))(directions)
    images = _along_tangents(scene, tangents, cam, int(tile_size))
    if direction is not None or p.ndim == 0:
        return images[0]
    return images.reshape(*p.shape, *images.shape[1:])


__all__ = ["derivative_image"]
