"""Objects are data: the compiled program does not grow with the number of objects,
and many objects render and differentiate as a few do."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffhall as dh
from diffhall import bvh, intersect, ray_tree
from diffhall.vec import Vec3

MATERIALS = {
    "red": dict(k_dr=0.7, k_sr=0.3, n=20.0, F_dr=[0.9, 0.2, 0.1]),
    "glass": dict(k_dr=0.05, k_sr=0.1, k_st=0.8, n=50.0, n_t=30.0, eta=1.5,
                  T=[0.9, 0.95, 0.9]),
    "mirror": dict(k_dr=0.05, k_sr=0.9, n=200.0, F_sr=[0.9, 0.85, 0.7]),
    "floor": dict(k_dr=0.8, F_dr={"checker": {"colors": [[0.9, 0.9, 0.9], [0.2, 0.2, 0.3]],
                                             "size": 0.7}}),
}


def spheres_scene(n_spheres: int, size: int = 16, seed: int = 0) -> dh.Scene:
    """n small spheres of three materials (some glass) in a grid over a checker floor."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n_spheres)))
    objects = []
    for k in range(n_spheres):
        i, j = divmod(k, side)
        centre = [(j - (side - 1) / 2) * 0.9, -0.6 + rng.uniform(0, 0.5),
                  (i - (side - 1) / 2) * 0.9]
        objects.append(dict(type="sphere", center=centre, radius=0.3 + 0.1 * rng.uniform(),
                            material=("red", "glass", "mirror")[k % 3]))
    objects.append(dict(type="plane", point=[0.0, -1.0, 0.0], normal=[0.0, 1.0, 0.0],
                        material="floor"))
    return dh.make_scene(
        cameras=dh.make_camera([0.0, 3.0, 5.5], [0.0, -0.5, 0.0], 45.0, size, size),
        materials=MATERIALS, objects=objects,
        lights=[dict(position=[3.0, 5.0, 4.0, 1.0], color=[1.0, 1.0, 1.0]),
                dict(position=[-0.3, 1.0, 0.2, 0.0], color=[0.3, 0.3, 0.4])],
        ambient=0.1, background=[0.1, 0.1, 0.15], depth=2)


def _equations(scene: dh.Scene) -> int:
    def subjaxprs(value):
        if hasattr(value, "eqns"):
            yield value
        elif hasattr(value, "jaxpr") and hasattr(value.jaxpr, "eqns"):
            yield value.jaxpr
        elif isinstance(value, (tuple, list)):
            for v in value:
                yield from subjaxprs(v)

    def count(jaxpr):
        n = len(jaxpr.eqns)
        for eqn in jaxpr.eqns:
            for value in eqn.params.values():
                n += sum(count(sub) for sub in subjaxprs(value))
        return n

    zero = jnp.zeros(64)
    closed = jax.make_jaxpr(lambda s: ray_tree.trace_rays(
        s, Vec3(zero, zero, zero + 5.0), Vec3(zero, zero, zero - 1.0), split=False))(scene)
    return count(closed.jaxpr)


def test_the_traced_program_is_the_same_for_any_number_of_objects():
    """Beyond a handful of objects (intersect.FEW_OBJECTS) the traced ray tree has the
    same operations for 9 and 40 spheres, tested by brute force, and for 60 and 200
    searched through a hierarchy (at a lowered bvh.MIN_SPHERES): objects are
    arrays, not unrolled code."""
    assert intersect.FEW_OBJECTS < 9
    counts = {n: _equations(spheres_scene(n)) for n in (9, 40)}
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(bvh, "MIN_SPHERES", 48)
        patch.setattr(bvh, "MIN_TRIANGLES", 48)
        counts.update({n: _equations(spheres_scene(n)) for n in (60, 200)})
    assert counts[9] == counts[40] and counts[60] == counts[200], counts
    # a handful of objects is selected by a short chain instead: a bounded program
    assert _equations(spheres_scene(intersect.FEW_OBJECTS - 1)) < 2 * counts[9]


@pytest.fixture(scope="module")
def many() -> dh.Scene:
    return spheres_scene(10, size=12)


def test_the_gathered_and_the_chained_lookups_render_the_same_image(many, monkeypatch):
    """The same 11 objects through the gather (the default for so many) and through the
    chain of selects (forced): the same image, value for value."""
    gathered = np.asarray(dh.render(many))
    monkeypatch.setattr(intersect, "FEW_OBJECTS", 100)
    # another tile size: a program the render has not compiled yet, traced anew
    chained = np.asarray(dh.render(many, tile_size=128))
    assert np.isfinite(gathered).all() and gathered.std() > 0.05
    np.testing.assert_array_equal(chained, gathered)


@functools.partial(jax.jit, compiler_options=dh.COMPILER_OPTIONS or None)
def _plain_value_and_grad(scene, materials, target):
    """jax.value_and_grad of the mean squared error of the render with ``materials``,
    with the image: one program (eagerly, the render's linearisation and its
    transpose compile apart)."""
    def plain(materials):
        image = dh.render(scene.replace(materials=materials))
        return jnp.mean((image - target) ** 2), image

    return jax.value_and_grad(plain, has_aux=True)(materials)


def test_many_objects_gradient_matches_jax_grad(many):
    """loss_and_grad's hand-written reverse pass (materials summed per object through
    probes, shadow factors per object) equals jax.grad of the same loss, with 11
    objects, some of them glass between the floor and the lights."""
    with jax.enable_x64(True):
        scene = jax.tree.map(lambda x: x.astype(jnp.float64)
                             if jnp.issubdtype(x.dtype, jnp.floating) else x, many)
        # the target is the primal of the same compiled program that gives jax.grad
        moved = scene.set("materials.glass.k_st", 0.6).materials
        c = scene.cameras[0]
        zero = jnp.zeros((c.height, c.width, scene.n_channels), scene.ambient.dtype)
        (_, image), _ = _plain_value_and_grad(scene, moved, zero)
        target = image + 0.01
        loss, grad = dh.loss_and_grad(scene, target, wrt=lambda s: s.materials)
        (want_loss, _), want = _plain_value_and_grad(scene, scene.materials, target)
        np.testing.assert_allclose(loss, want_loss, rtol=1e-10)
        for a, b in zip(jax.tree.leaves(grad), jax.tree.leaves(want)):
            np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-10)
        assert float(jnp.abs(grad.k_st).max()) > 1e-4  # the shadows' k_st F_st reached
