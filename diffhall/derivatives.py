"""Derivative images: what one parameter does to the picture, dI/dp, by forward mode.

A derivative image has the render's shape (H, W, C): pixel (r, c) channel k holds
dI[r, c, k]/dp, the change of that pixel's radiance per unit change of the
parameter at ``path`` (a path of docs/cli.md, as ``scene.get`` takes it). It is
computed exactly by forward-mode differentiation (``jax.jvp``): one pass through
the renderer carries a tangent per parameter component, no finite differences and no
reverse-mode memory.

A parameter with several components (a colour ``(C,)``, a checker ``(2, C)``, a
light position ``(4,)``) gives either

- with ``direction`` (an array of the parameter's shape): the one image of the
  derivative along that direction, sum_i direction[i] dI/dp[i]; or
- without it: one image per component, stacked in front, shape
  ``(*p.shape, H, W, C)``, so ``out[i]`` is dI/dp[i] (for ``F_sr`` of an RGB scene,
  ``out[0]`` is what the red channel of F_sr does).

The derivatives follow the renderer's conventions where the true derivative is
undefined (docs/model.md, :mod:`diffhall.safe`): edges of objects, shadows and
checker cells do not move, and the w of a light's position has derivative 0.

:func:`derivative_images` takes several paths at once: the images of all their
components come from one pass through the renderer (a Jacobian in forward mode).

Only the arrays that hold the paths are differentiated, and in two nested
``jax.jvp``s: the outer one for the parameters that move rays (cameras, spheres,
planes, indices of refraction), the inner one for those that only shade. A ray's
origin and direction, its hit, normal and distance then carry tangents only for
the first kind: ``jax.jacfwd`` of the render gives every tangent a place in them
(docs/performance.md compares the two).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from . import compiler
from .fusion_barrier import forward_mode_only
from .render import DEFAULT_TILE_SIZE, render
from .scene import Scene, SceneError, _locate, leaf_indices, moves_rays


def _leaf_of(scene: Scene, path: str) -> int:
    """The index, in ``jax.tree.leaves(scene)``, of the array that holds ``path``."""
    return _locate(scene, path)[0](leaf_indices(scene))


@functools.partial(compiler.jit, static_argnames=("shading_leaves", "moving_leaves",
                                                  "camera", "tile_size"))
def _along_tangents(scene: Scene, shading: tuple, moving: tuple,
                    shading_leaves: tuple[int, ...], moving_leaves: tuple[int, ...],
                    camera: int, tile_size: int) -> tuple[Array, Array]:
    """The render's derivatives along two batches of tangents of some of the scene's
    leaves: ``shading`` (per leaf of ``shading_leaves``, tangents (K_s, *leaf.shape)),
    which do not move rays, and ``moving`` (likewise, K_m, leaves that do). Returns
    images (K_s, H, W, C) and (K_m, H, W, C).

    Only those leaves are differentiated: the outer ``jvp`` with respect to the
    ``moving`` ones, the inner one (inside it) with respect to the ``shading`` ones,
    so the inner tangents never enter the ray geometry and only the K_m outer ones
    do. The outer derivative of the inner tangents (second order) is not used, and
    XLA does not compute it (dead code)."""
    leaves, treedef = jax.tree.flatten(scene)
    rays0 = tuple(leaves[i] for i in moving_leaves)
    rest0 = tuple(leaves[i] for i in shading_leaves)

    def image(rays: tuple, rest: tuple) -> Array:
        new = list(leaves)
        for i, x in zip(moving_leaves + shading_leaves, rays + rest):
            new[i] = x
        return render(jax.tree.unflatten(treedef, new), camera, tile_size=tile_size)

    def shaded(rays: tuple) -> tuple[Array, Array]:
        """The image and its derivatives along the shading tangents."""
        if not shading_leaves:
            value = image(rays, rest0)
            return value, jnp.zeros((0, *value.shape), value.dtype)

        def along(t):
            return jax.jvp(lambda rest: image(rays, rest), (rest0,), (t,))

        return jax.vmap(along, out_axes=(None, 0))(shading)

    def along_rays(t):
        (_, d_shading), (d_moving, _) = jax.jvp(shaded, (rays0,), (t,))
        return d_shading, d_moving

    # traced for forward mode alone: tangents are stored the faster, forward-only way
    with forward_mode_only():
        if not moving_leaves:
            _, d_shading = shaded(rays0)
            return d_shading, jnp.zeros((0, *d_shading.shape[1:]), d_shading.dtype)
        return jax.vmap(along_rays, out_axes=(None, 0))(moving)


def _components(scene: Scene, path: str, direction: ArrayLike | None) -> Array:
    """The tangent directions for ``path``: its unit components (K, *p.shape), or the
    one ``direction`` (1, *p.shape)."""
    p = scene.get(path)
    if direction is None:
        return jnp.eye(p.size, dtype=p.dtype).reshape(p.size, *p.shape)
    direction = jnp.asarray(direction, dtype=p.dtype)
    try:
        direction = jnp.broadcast_to(direction, p.shape)
    except ValueError:
        raise SceneError(
            f"{path}: direction of shape {direction.shape} does not fit the "
            f"parameter's shape {p.shape}"
        ) from None
    return direction[None]


def _images(scene: Scene, paths: Sequence[str], directions: Sequence[Array],
            camera: str | int | None, tile_size: int) -> list[Array]:
    """The derivative images (K_i, H, W, C) along each path's directions (K_i, *p.shape)."""
    leaves = jax.tree.leaves(scene)
    moves = jax.tree.leaves(moves_rays(scene))  # per leaf: its group (moves rays or not)
    zero = jax.tree.map(jnp.zeros_like, scene)
    leaf_of = [_leaf_of(scene, p) for p in paths]
    touched = {i: [] for i in sorted(set(leaf_of))}  # per leaf: (first row, tangents)
    rows = []  # per path: (group, first row, number of rows)
    n_rows = {False: 0, True: 0}
    for path, d, i in zip(paths, directions, leaf_of):
        # the path's directions as tangents of its whole leaf (zero elsewhere in it)
        tangents = jax.vmap(lambda t, path=path: jax.tree.leaves(zero.set(path, t))[i])(d)
        rows.append((moves[i], n_rows[moves[i]], len(d)))
        touched[i].append((n_rows[moves[i]], tangents))
        n_rows[moves[i]] += len(d)
    batches = {False: [], True: []}  # per group: (leaf, its tangents for all the rows)
    for i, parts in touched.items():
        group = moves[i]
        batch = jnp.zeros((n_rows[group], *leaves[i].shape), leaves[i].dtype)
        for first, t in parts:
            batch = batch.at[first:first + len(t)].set(t)
        batches[group].append((i, batch))
    shading, moving = batches[False], batches[True]
    images = dict(zip((False, True), _along_tangents(
        scene, tuple(b for _, b in shading), tuple(b for _, b in moving),
        tuple(i for i, _ in shading), tuple(i for i, _ in moving),
        scene.camera_index(camera), int(tile_size))))
    return [images[group][first:first + k] for group, first, k in rows]


def _per_component(images: Array, p: Array) -> Array:
    """One image per component of the parameter ``p`` (K = p.size of them): (H, W, C)
    for a scalar, else (*p.shape, H, W, C)."""
    return images[0] if p.ndim == 0 else images.reshape(*p.shape, *images.shape[1:])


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

    Compiled once per scene structure, number of images and array the path lives in,
    not per path: ``materials.red.k_dr`` and ``materials.glass.k_dr`` (both in the
    materials' k_dr) share one compilation, picked by a tangent that is zero in the
    other materials.
    """
    (images,) = _images(scene, [path], [_components(scene, path, direction)], camera,
                        tile_size)
    return images[0] if direction is not None else _per_component(images, scene.get(path))


def derivative_images(
    scene: Scene,
    paths: Sequence[str],
    camera: str | int | None = None,
    *,
    tile_size: int = DEFAULT_TILE_SIZE,
) -> dict[str, Float[Array, "... H W C"]]:
    """:func:`derivative_image` of every path in ``paths``, all from one forward-mode
    pass through the renderer: ``{path: images}``, each of the shape
    :func:`derivative_image` gives it (a Jacobian of the image, grouped by parameter).

    Compiled once per scene structure, number of components and set of arrays the
    paths live in, as :func:`derivative_image`. A path given twice is refused.
    """
    paths = list(paths)
    if len(set(paths)) != len(paths):
        raise SceneError(f"derivative_images: a path is given twice in {paths}")
    images = _images(scene, paths, [_components(scene, p, None) for p in paths], camera,
                     tile_size)
    return {path: _per_component(x, scene.get(path)) for path, x in zip(paths, images)}


__all__ = ["derivative_image", "derivative_images"]
