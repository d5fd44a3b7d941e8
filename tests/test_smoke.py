import jax.numpy as jnp
import numpy as np

import diffhall as dh


def test_render_shape_dtype_finite(scene):
    img = dh.render(scene)
    assert img.shape == (16, 16, 3)
    assert img.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(img))) and float(img.min()) >= 0.0


def test_terms_sum_to_render(scene):
    terms = dh.render_terms(scene)
    assert set(terms) == {*dh.TERMS, "background"}
    np.testing.assert_allclose(sum(terms.values()), dh.render(scene), rtol=1e-5, atol=1e-6)


def test_get_set_roundtrip(scene):
    s2 = scene.set("materials.glass.eta", 1.33)
    assert float(s2.get("materials.glass.eta")) == np.float32(1.33)
    assert float(scene.get("materials.glass.eta")) == np.float32(1.52)
    s3 = scene.set("materials.floor.F_dr", [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    assert s3.get("materials.floor.F_dr").shape == (2, 3)
    assert scene.get("materials.red.F_dr").shape == (3,)


def test_empty_scenes_render():
    """No objects: every pixel is the background. No lights: only ambient light."""
    cam = dh.make_camera([0.0, 0.0, 5.0], [0.0, 0.0, 0.0], 40.0, 4, 3)
    empty = dh.make_scene(cameras=cam, materials={}, objects=[], background=[0.1, 0.2, 0.3])
    img = np.asarray(dh.render(empty))
    np.testing.assert_array_equal(img, np.broadcast_to(np.float32([0.1, 0.2, 0.3]), (3, 4, 3)))
    dark = dh.make_scene(
        cameras=cam, materials={"grey": dict(k_dr=0.5)}, ambient=0.2,
        objects=[dict(type="sphere", center=[0.0, 0.0, 0.0], radius=10.0, material="grey")],
    )
    np.testing.assert_allclose(np.asarray(dh.render(dark)), 0.1, rtol=1e-6)
