"""The value and reverse-mode gradient of a loss that sums over pixels, tile by tile.

``jax.grad`` of a loss of :func:`diffhall.render` works and is exact, but it renders
the image once for the loss and again, tile by tile, for the gradient, and
transposes the tracer's scan as JAX does for any scan. When the loss is a mean over
pixels of a per-pixel function — a mean squared error, a robust error —
each tile's share of the loss and of the gradient can be computed together:
:func:`loss_and_grad` renders each tile once, takes its loss and runs the tree
backwards at once (:func:`diffhall.reverse_pass.trace_image_vjp`), and sums the tiles'
gradients. Memory is one tile's, whatever the image size.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from . import compiler
from .camera import pixel_spread, primary_directions
from .ray_tree import primitives_once
from .render import DEFAULT_TILE_SIZE, _tile_points, tile_pixels
from .reverse_pass import trace_image_vjp
from .scene import Scene, SceneError, leaf_indices, moves_rays
from .vec import Vec3


def squared_error(image: Float[Array, "N C"], target: Float[Array, "N C"]) -> Float[Array, " N"]:
    """The per-pixel loss of the mean squared error: the mean over channels of
    (image - target)², so that the mean over pixels is ``jnp.mean((I - target)**2)``."""
    return jnp.mean((image - target) ** 2, axis=-1)


def _whole_scene(scene: Scene) -> Scene:
    return scene


def _moves_rays_in(scene: Scene, wrt: Callable) -> bool:
    """Whether the part ``wrt(scene)`` holds a leaf that can move rays
    (:func:`diffhall.scene.moves_rays`), found by applying ``wrt`` to the scene with
    each leaf replaced by its index (True when that cannot tell)."""
    try:
        picked = jax.tree.leaves(wrt(leaf_indices(scene)))
    except Exception:  # a wrt that does more than pick parts of the scene
        return True
    moves = jax.tree.leaves(moves_rays(scene))
    return not all(type(i) is int for i in picked) or any(moves[i] for i in picked)


@functools.partial(compiler.jit, static_argnames=("pixel_loss", "wrt", "camera", "tile_size"))
def _loss_and_grad(scene: Scene, target: Array, pixel_loss: Callable, wrt: Callable,
                   camera: int, tile_size: int) -> tuple[Array, Any]:
    cam = scene.cameras[camera]
    n_pixels = cam.width * cam.height
    tile_size = tile_pixels(n_pixels, tile_size)
    n_tiles = -(-n_pixels // tile_size)
    spp = scene.spp
    part = wrt(scene)
    # rays that do not depend on part: their cotangents are left out (see trace_image_vjp)
    geometry = _moves_rays_in(scene, wrt)

    def build(p):
        return p if wrt is _whole_scene else eqx.tree_at(wrt, scene, p)

    # the searches' node tables, made once for every tile (none where nothing is searched)
    searched = primitives_once(scene)
    flat_target = target.reshape(n_pixels, -1)
    # the last tile's padding pixels wrap around (as in render) and are weighted 0
    flat_target = jnp.resize(flat_target, (n_tiles * tile_size, flat_target.shape[1]))

    def one_tile(carry, tile):
        loss, grad = carry

        def rays(p):
            c = build(p).cameras[camera]
            d = primary_directions(c, *_tile_points(c, spp, tile, tile_size))
            o = Vec3(*(jnp.broadcast_to(a, d.x.shape) for a in Vec3.of(c.eye)))
            return o, d, jnp.broadcast_to(pixel_spread(c, spp), d.x.shape)

        (o, d, spread), rays_pullback = jax.vjp(rays, part)
        image, trace_pullback = trace_image_vjp(build, part, o, d, geometry, spread, searched)
        pixel = tile * tile_size + jnp.arange(tile_size)
        weight = jnp.where(pixel < n_pixels, 1.0 / n_pixels, 0.0).astype(target.dtype)
        tile_target = jax.lax.dynamic_slice_in_dim(flat_target, tile * tile_size, tile_size)

        def tile_loss(colours):
            # each channel (spp * tile,) -> (tile,): the mean over a pixel's samples
            pixels = jnp.stack([c.reshape(spp, tile_size).mean(axis=0) for c in colours], -1)
            per_pixel = pixel_loss(pixels, tile_target)
            if jnp.shape(per_pixel) != (tile_size,):
                # a scalar would be summed with the pixels' weights: a wrong loss, silently
                raise ValueError(
                    f"pixel_loss must map (N, C) pixels and targets to (N,) per-pixel "
                    f"losses; for N = {tile_size} it returned shape {jnp.shape(per_pixel)}")
            return jnp.sum(weight * per_pixel)

        value, loss_pullback = jax.vjp(tile_loss, image)
        (ct_image,) = loss_pullback(jnp.ones_like(value))
        ct_part, ct_o, ct_d, ct_spread = trace_pullback(ct_image)
        (ct_rays,) = (rays_pullback((ct_o, ct_d, ct_spread)) if geometry
                      else (jax.tree.map(jnp.zeros_like, part),))
        grad = jax.tree.map(lambda a, b, c: a + b + c, grad, ct_part, ct_rays)
        return (loss + value, grad), None

    start = (jnp.zeros((), target.dtype), jax.tree.map(jnp.zeros_like, part))
    (loss, grad), _ = jax.lax.scan(one_tile, start, jnp.arange(n_tiles))
    return loss, grad


def loss_and_grad(
    scene: Scene,
    target: ArrayLike,
    *,
    pixel_loss: Callable[[Array, Array], Array] = squared_error,
    wrt: Callable[[Scene], Any] | None = None,
    camera: str | int | None = None,
    tile_size: int = DEFAULT_TILE_SIZE,
) -> tuple[Array, Any]:
    """The loss ``mean over pixels of pixel_loss(I, target)`` of the render I of
    ``scene`` through ``camera``, and its gradient, by reverse mode, tile by tile.

    ``target`` has the image's shape (H, W, C). ``pixel_loss(image, target)`` maps
    (N, C) pixels to (N,) per-pixel losses (default :func:`squared_error`, so the loss
    is ``jnp.mean((render(scene) - target) ** 2)``). ``wrt(scene)`` picks the part of
    the scene to differentiate (default: the whole scene), e.g.
    ``lambda s: s.materials``; the gradient has that part's structure, as
    ``jax.grad`` of the same loss would give it (equal to rounding). A part that only
    shades (no camera, sphere, plane or index of refraction in it: the rays do not
    depend on it) is differentiated without the reverse pass through the rays'
    geometry, which is faster. ``pixel_loss`` and ``wrt`` are static: pass the same
    function objects to reuse a compilation.
    Raises ``SceneError`` for a target of the wrong shape and ``ValueError`` for a
    ``pixel_loss`` that does not return one loss per pixel.
    """
    cam = scene.camera_index(camera)
    c = scene.cameras[cam]
    target = jnp.asarray(target, dtype=scene.background.dtype)
    if target.ndim == 2:
        target = target[..., None]
    if target.shape != (c.height, c.width, scene.n_channels):
        raise SceneError(
            f"target: expected shape {(c.height, c.width, scene.n_channels)} (the image "
            f"of camera {c.name!r}), got {target.shape}")
    return _loss_and_grad(scene, target, pixel_loss, wrt or _whole_scene, cam, int(tile_size))


__all__ = ["loss_and_grad", "squared_error"]
