"""Tiles: ``render(..., tile_size=k)`` traces the pixels k at a time (``lax.map`` over
tiles, each under ``jax.checkpoint``). Cutting the image must change nothing: the
image, its reverse-mode gradient and its forward-mode derivatives (also through
:func:`diffhall.derivative_image`) equal the untiled ones.

8 x 8 = 64 pixels in tiles of 48: two tiles, the last one padded with 32 pixels that
wrap around and are cropped. The default tile size holds the whole image (one tile,
no ``lax.map``). Tile sizes are rounded up to whole vectors (``LANES`` pixels).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import small_scene

import diffhall as dh

TILE = 48


@pytest.fixture(scope="module")
def scene() -> dh.Scene:
    """conftest's red and glass spheres on a checker floor at 8 x 8, depth 1."""
    return small_scene(8, 8, depth=1)


@pytest.fixture(autouse=True)
def _debug_nans():
    with jax.debug_nans(True):
        yield


def _derivatives_impl(scene, tangent, tile_size):
    """The image, its forward derivative along ``tangent`` and the reverse-mode gradient
    of sum(I²), from one linearisation of ``render`` (transposed for reverse mode)."""
    image_of = lambda s: dh.render(s, tile_size=tile_size)
    image, forward = jax.linearize(image_of, scene)
    (gradient,) = jax.linear_transpose(forward, scene)(2 * image)
    return image, forward(tangent), gradient


_derivatives = jax.jit(_derivatives_impl, static_argnames="tile_size")


def _ones(scene):
    return jax.tree.map(jnp.ones_like, scene)


def _only(scene, path, value):
    """A tangent scene that is ``value`` at ``path`` and 0 everywhere else."""
    return jax.tree.map(jnp.zeros_like, scene).set(path, value)


def test_tiled_render_equals_untiled(scene):
    untiled = np.asarray(dh.render(scene))
    tiled = np.asarray(dh.render(scene, tile_size=TILE))
    assert tiled.shape == untiled.shape == (8, 8, 3)
    np.testing.assert_allclose(tiled, untiled, rtol=1e-6, atol=1e-7)
    assert np.ptp(untiled) > 0.1  # an image with something in it


def test_tile_sizes_round_up_to_whole_vectors(scene):
    from diffhall.render import LANES, tile_pixels

    assert LANES == 16
    assert tile_pixels(64, 24) == 32 and tile_pixels(64, 48) == 48
    assert tile_pixels(9, 4096) == 16 and tile_pixels(64, 1) == 16
    # a pixel's value does not depend on where in its tile it falls: without the
    # rounding, tiles of 24 differed by ~1e-5 with 512-bit vectors
    untiled = np.asarray(dh.render(scene))
    for tile_size in (1, 24, 40):
        np.testing.assert_allclose(dh.render(scene, tile_size=tile_size), untiled,
                                   rtol=1e-6, atol=1e-7)


def test_tiled_derivatives_equal_untiled(scene):
    """Both modes with respect to every leaf (materials, lights, geometry, camera)."""
    ones = _ones(scene)
    # the results in NumPy: the comparisons below are no compilations of their own
    image_u, forward_u, grad_u = jax.tree.map(
        np.asarray, _derivatives(scene, ones, tile_size=dh.DEFAULT_TILE_SIZE))
    image_t, forward_t, grad_t = jax.tree.map(np.asarray,
                                              _derivatives(scene, ones, tile_size=TILE))
    np.testing.assert_allclose(image_t, image_u, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(forward_t, forward_u, rtol=1e-5,
                               atol=1e-6 * float(np.abs(forward_u).max()))
    for (path, u), t in zip(jax.tree_util.tree_leaves_with_path(grad_u),
                            jax.tree.leaves(grad_t), strict=True):
        scale = float(np.abs(u).max()) if u.size else 0.0
        np.testing.assert_allclose(t, u, rtol=1e-5, atol=1e-6 * max(scale, 1.0),
                                   err_msg=jax.tree_util.keystr(path))
    assert float(np.abs(grad_u.materials.k_dr).min()) > 0.0  # gradients are not all 0


def test_derivative_image_of_a_scalar(scene):
    """dI/deta of the glass through tiles equals the untiled forward derivative."""
    path = "materials.glass.eta"
    image = dh.derivative_image(scene, path, tile_size=TILE)
    assert image.shape == (8, 8, 3) and image.dtype == jnp.float32
    _, expected, _ = _derivatives(scene, _only(scene, path, 1.0),
                                  tile_size=dh.DEFAULT_TILE_SIZE)
    np.testing.assert_allclose(image, expected, rtol=1e-5,
                               atol=1e-6 * float(jnp.abs(expected).max()))
    assert float(jnp.abs(image).max()) > 1e-3


def test_derivative_image_per_component_and_along_a_direction(scene):
    """A colour path: one image per channel, each the forward derivative along that
    channel; along a direction, their weighted sum. F_dr of the red sphere enters the
    image linearly, so central differences of any step are exact up to rounding."""
    path = "materials.red.F_dr"
    images = np.asarray(dh.derivative_image(scene, path, tile_size=TILE))
    assert images.shape == (3, 8, 8, 3)
    value = np.asarray(scene.get(path))
    h = 0.05
    for c in range(3):
        step = np.eye(3)[c] * h
        _, expected, _ = _derivatives(scene, _only(scene, path, np.eye(3)[c]),
                                      tile_size=dh.DEFAULT_TILE_SIZE)
        np.testing.assert_allclose(images[c], expected, rtol=1e-5, atol=1e-6)
        up = np.asarray(dh.render(scene.set(path, value + step), tile_size=TILE))
        down = np.asarray(dh.render(scene.set(path, value - step), tile_size=TILE))
        np.testing.assert_allclose(images[c], (up - down) / (2 * h), rtol=1e-4, atol=1e-5)
        assert images[c].max() > 0.1  # the red sphere is in view
    direction = np.array([0.5, -1.0, 2.0])
    along = dh.derivative_image(scene, path, direction=direction, tile_size=TILE)
    np.testing.assert_allclose(along, np.tensordot(direction, images, axes=1),
                               rtol=1e-5, atol=1e-6)


def test_derivative_image_refuses_a_direction_of_the_wrong_shape(scene):
    with pytest.raises(dh.SceneError, match="direction"):
        dh.derivative_image(scene, "materials.red.F_dr", direction=[1.0, 2.0])
