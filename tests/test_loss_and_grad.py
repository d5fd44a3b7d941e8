"""``dh.loss_and_grad`` against ``jax.value_and_grad`` of the same loss of ``render``.

The two compute the same derivative by different routes (a hand-written reverse pass
over the tree, tile by tile, against JAX's transpose of the whole render), so in
float64 they agree to rounding: every leaf of the scene, several tiles with padding,
several samples per pixel, a pixel loss other than the squared error, a part of the
scene picked by ``wrt`` (one that moves rays and one that only shades, whose reverse
pass leaves the ray geometry out), a scene with nothing to hit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import small_scene
from test_gradients import gradient_scene

import diffhall as dh

RTOL = 1e-9  # float64: the two routes differ by rounding only


def charbonnier(image, target):
    """A robust per-pixel loss: sqrt(|I - target|² + 1e-3)."""
    return jnp.sqrt(jnp.sum((image - target) ** 2, axis=-1) + 1e-3)


def materials(scene):
    return scene.materials


def _reference(scene, target, pixel_loss, wrt):
    """jax.value_and_grad of the same loss of one untiled render, with respect to the
    whole scene, then the part of that gradient that ``wrt`` picks: ``wrt`` picks
    leaves of the scene, so the derivative with respect to them is their part of the
    whole gradient, and the float64 tests share one linearised and transposed render
    per scene structure (JAX caches them by the render's jaxpr and which of its inputs
    are differentiated)."""
    C = target.shape[-1]

    def loss(s):
        image = dh.render(s, tile_size=10_000)
        return jnp.mean(pixel_loss(image.reshape(-1, C), target.reshape(-1, C)))

    value, grad = jax.value_and_grad(loss)(scene)
    return value, grad if wrt is None else wrt(grad)


def _assert_same(grad, reference):
    leaves = jax.tree_util.tree_leaves_with_path(reference)
    got = jax.tree.leaves(grad)
    assert len(got) == len(leaves)
    scale = max(float(jnp.max(jnp.abs(x))) for _, x in leaves)
    assert scale > 0
    for (path, want), have in zip(leaves, got):
        np.testing.assert_allclose(np.asarray(have), np.asarray(want), rtol=RTOL,
                                   atol=RTOL * scale, err_msg=jax.tree_util.keystr(path))


def _target(scene):
    # a different scene's image: every parameter kind gets a non-zero gradient
    return dh.render(scene.set("materials.red.k_dr", 0.3).set("materials.glass.eta", 1.4)
                     .set("lights.0.position", jnp.array([1.5, 3.5, 4.0, 1.0])))


def _scene():
    """gradient_scene at 4 samples per pixel, whose sample-major tiles the reverse pass
    must undo: the tests below share its structure, so that its target's render and
    the reference's linearised and transposed render compile once (one sample per pixel
    is the same code with a sample axis of one, checked against central differences
    for the whole scene by test_fresnel_hall.py and test_fresnel_conductor.py)."""
    return gradient_scene().replace(spp=4)  # 8 x 8: tiles of 48 leave padding


def test_every_leaf_matches_jax_grad():
    with jax.enable_x64(True), jax.debug_nans(True):
        scene = _scene()
        target = _target(scene)
        loss, grad = dh.loss_and_grad(scene, target, tile_size=48)
        want_loss, want_grad = _reference(scene, target, dh.squared_error, None)
        np.testing.assert_allclose(float(loss), float(want_loss), rtol=RTOL)
        np.testing.assert_allclose(float(loss), float(jnp.mean((dh.render(scene) - target) ** 2)),
                                   rtol=RTOL)
        _assert_same(grad, want_grad)
        # not trivially equal: the geometry, camera and light gradients are non-zero too
        for part in (grad.cameras[0].eye, grad.spheres.center, grad.lights.position[0, :3],
                     grad.materials.eta, grad.medium.T):
            assert float(jnp.max(jnp.abs(part))) > 1e-8


def test_wrt_and_a_robust_pixel_loss():
    with jax.enable_x64(True):
        scene = _scene()
        target = _target(scene)
        loss, grad = dh.loss_and_grad(scene, target, pixel_loss=charbonnier, wrt=materials,
                                      tile_size=40)
        want_loss, want_grad = _reference(scene, target, charbonnier, materials)
        assert isinstance(grad, dh.Materials)
        np.testing.assert_allclose(float(loss), float(want_loss), rtol=RTOL)
        _assert_same(grad, want_grad)


def shading(scene):
    """Parameters that only shade: no ray moves when they change."""
    m = scene.materials
    return m.k_dr, m.k_sr, m.k_st, m.n, m.F_dr, m.F_st, m.T, scene.lights, scene.medium.T


def test_a_shading_only_wrt_leaves_the_ray_geometry_out():
    from diffhall.gradient import _moves_rays_in, _whole_scene

    with jax.enable_x64(True), jax.debug_nans(True):
        scene = _scene()
        # the reverse pass leaves out the rays' cotangents for this part, not for others
        assert not _moves_rays_in(scene, shading)
        for moving in (_whole_scene, materials, lambda s: s.spheres, lambda s: s.cameras,
                       lambda s: (s.lights, s.medium.eta), lambda s: jnp.zeros(3)):
            assert _moves_rays_in(scene, moving)
        target = _target(scene)
        loss, grad = dh.loss_and_grad(scene, target, wrt=shading, tile_size=48)
        want_loss, want_grad = _reference(scene, target, dh.squared_error, shading)
        np.testing.assert_allclose(float(loss), float(want_loss), rtol=RTOL)
        _assert_same(grad, want_grad)
        assert float(jnp.max(jnp.abs(grad[-2].position))) > 1e-8  # the lights' too


def test_float32_default_is_finite_and_close():
    # against the float64 gradient of the same scene and target: the float64 tests'
    # programs render the target and the reference (float32 ones would be programs of
    # their own); the target is the float64 image rounded to float32
    with jax.enable_x64(True):
        scene = _scene()
        target = dh.render(scene.set("materials.red.k_dr", 0.5))
        want_loss, want_grad = _reference(scene, target, dh.squared_error, materials)
    scene = _scene()
    loss, grad = dh.loss_and_grad(scene, jnp.asarray(target, jnp.float32), wrt=materials,
                                  tile_size=100)
    assert grad.k_dr.dtype == jnp.float32
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(grad))
    np.testing.assert_allclose(float(loss), float(want_loss), rtol=1e-4)
    # red's k_dr is what differs from the target: its gradient dominates and matches
    np.testing.assert_allclose(float(grad.k_dr[0]), float(want_grad.k_dr[0]), rtol=1e-3)
    assert float(grad.k_dr[0]) > 0


def test_nothing_to_hit():
    with jax.enable_x64(True):
        scene = dh.make_scene(cameras=dh.make_camera([0, 0, 5], [0, 0, 0], 40.0, 6, 5),
                              materials={}, objects=[], background=[0.2, 0.3, 0.4])
        target = jnp.full((5, 6, 3), 0.25)
        loss, grad = dh.loss_and_grad(scene, target)
        want_loss, want_grad = _reference(scene, target, dh.squared_error, None)
        np.testing.assert_allclose(float(loss), float(want_loss), rtol=RTOL)
        np.testing.assert_allclose(np.asarray(grad.background),
                                   np.asarray(want_grad.background), rtol=RTOL)
        # d/db mean((b - 0.25)²) = 2 (b - 0.25) / 3 per channel
        np.testing.assert_allclose(np.asarray(grad.background),
                                   2 * (np.array([0.2, 0.3, 0.4]) - 0.25) / 3, rtol=RTOL)


def test_target_of_the_wrong_shape_is_refused():
    scene = small_scene(8, 6, depth=0)
    with pytest.raises(dh.SceneError, match=r"target: expected shape \(6, 8, 3\)"):
        dh.loss_and_grad(scene, jnp.zeros((8, 6, 3)))


def test_a_pixel_loss_that_is_not_per_pixel_is_refused():
    scene = small_scene(8, 6, depth=0)
    target = jnp.zeros((6, 8, 3))  # refused while tracing: its values play no part
    whole_mean = lambda image, target: jnp.mean((image - target) ** 2)  # noqa: E731
    with pytest.raises(ValueError, match=r"pixel_loss must map .* returned shape \(\)"):
        dh.loss_and_grad(scene, target, pixel_loss=whole_mean)
