"""``dh.derivative_images`` (and ``dh.derivative_image``) against ``jax.jacfwd``.

``derivative_images`` differentiates the parameters that move rays and the others in
two nested forward-mode passes (see :mod:`diffhall.derivatives`); ``jax.jacfwd`` of
the render differentiates all of them at once. In float64 the two agree to rounding,
for every parameter path of a scene that refracts, in one call.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_gradients import gradient_scene

import diffhall as dh
from diffhall.derivatives import _along_tangents

RTOL = 1e-9


@pytest.fixture(scope="module")
def reference():
    """The scene (float64) and jax.jacfwd of its render, each leaf's Jacobian laid out
    as (*leaf.shape, H, W, C) in a scene of the same structure (so ``.get`` works)."""
    with jax.enable_x64(True):
        scene = gradient_scene()
        J = jax.jit(jax.jacfwd(lambda s: dh.render(s)))(scene)
        # NumPy leaves: their moves and each path's lookup are no compilations
        J = jax.tree.map(lambda x: np.moveaxis(np.asarray(x), (0, 1, 2), (-3, -2, -1)), J)
        return scene, J


def _assert_close(have, want, path):
    # in NumPy: each jnp reduction of a new shape would be a compilation of its own
    have, want = np.asarray(have), np.asarray(want)
    scale = float(np.max(np.abs(want)))
    assert have.shape == want.shape, path
    assert bool(np.all(np.isfinite(have))), path
    np.testing.assert_allclose(have, want, rtol=RTOL, atol=RTOL * max(scale, 1e-3),
                               err_msg=path)


def test_every_path_at_once_equals_jacfwd(reference):
    scene, J = reference
    paths = scene.paths()
    with jax.enable_x64(True), jax.debug_nans(True):
        images = dh.derivative_images(scene, paths)
        assert list(images) == paths
        for path in paths:
            _assert_close(images[path], J.get(path), path)
        # not trivially equal: both kinds of parameter move the image
        for path in ("materials.glass.eta", "objects.0.center", "cameras.default.eye",
                     "materials.red.k_dr", "lights.1.position", "medium.T"):
            assert float(np.max(np.abs(images[path]))) > 1e-3, path


def test_one_kind_of_parameter_only(reference):
    """Paths that only shade, and paths that only move rays (one of the two nested
    passes is then empty); two paths of the same array (the materials' k_dr)."""
    scene, J = reference
    with jax.enable_x64(True):
        for paths in (["materials.red.k_dr", "materials.glass.k_dr", "lights.0.color"],
                      ["materials.glass.eta", "objects.2.normal"]):
            images = dh.derivative_images(scene, paths)
            for path in paths:
                _assert_close(images[path], J.get(path), path)


def _six_by_five():
    """gradient_scene at 6 x 5 pixels (call in float64): a structure that the fixture's
    and the tests' renders above do not share, and whose render only the forward mode
    of derivative_image(s) traces before the last test."""
    scene = gradient_scene()
    return scene.replace(cameras=(dataclasses.replace(scene.cameras[0], width=6, height=5),))


def test_same_array_shares_one_compilation():
    with jax.enable_x64(True):
        # red's k_dr: the program the last test's derivative_images then finds compiled
        scene = _six_by_five()
        dh.derivative_image(scene, "materials.red.k_dr")
        compiled = _along_tangents._cache_size()
        dh.derivative_image(scene, "materials.glass.k_dr")
        assert _along_tangents._cache_size() == compiled


def test_bad_paths_are_refused():
    scene = gradient_scene()
    with pytest.raises(dh.SceneError, match="twice"):
        dh.derivative_images(scene, ["materials.red.k_dr", "materials.red.k_dr"])
    with pytest.raises(dh.SceneError, match="unknown material"):
        dh.derivative_images(scene, ["materials.blue.k_dr"])


def test_reverse_mode_still_works_after_a_forward_only_trace():
    """derivative_images traces the render for forward mode alone (tangents stored in a
    way reverse mode cannot transpose); the render traced for reverse mode afterwards
    is a compilation of its own, and both modes agree: the sum over pixels of a
    derivative image is the gradient of the image's sum."""
    with jax.enable_x64(True):
        # a structure of its own: no render of it was traced for reverse mode before
        scene = _six_by_five()
        d_image = dh.derivative_images(scene, ["materials.red.k_dr"])
        grad = jax.grad(lambda s: jnp.sum(dh.render(s)))(scene)
        for path, x in d_image.items():
            np.testing.assert_allclose(float(grad.get(path)), float(jnp.sum(x)), rtol=RTOL)
