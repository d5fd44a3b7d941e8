"""Degenerate cases (docs/model.md, last paragraph): every value and every gradient is
finite, and equals the known limit where there is one.

Everything here runs with ``jax_debug_nans`` on. The renders share one scene
structure (a dielectric sphere over a checker plane, a point and a directional light,
3 x 3 pixels, depth 1) and differ only in values, so one compile of the render, its
reverse-mode gradient and its forward-mode derivative serves every case. The
gradient is taken with respect to *every* leaf of the scene (materials, lights,
medium, ambient, background, geometry and camera) and the forward derivative along
a tangent of ones on every leaf, so a NaN or Inf in any partial derivative shows.
The functions of ``safe`` and ``hall`` are checked at the exact degenerate inputs,
op by op (eagerly).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffhall as dh
from diffhall import hall
from diffhall.safe import (
    fresnel_reflectance,
    refract,
    safe_div,
    safe_normalize,
    safe_pow,
    safe_sqrt,
)


@pytest.fixture(autouse=True)
def _debug_nans():
    with jax.debug_nans(True):
        yield


@pytest.fixture(params=["float32", "float64"])
def x64(request):
    """Run the test in float32 (the default) and in float64; build its inputs inside.
    The whole renders run in float32 only (each dtype is a compile of its own): their
    float64 derivatives are checked in test_gradients.py."""
    with jax.enable_x64(request.param == "float64"):
        yield request.param == "float64"


def base_scene(depth: int = 1) -> dh.Scene:
    """A dielectric glass sphere over a translucent checker plane, lit by a point light
    and a directional light from behind; sky above the horizon."""
    return dh.make_scene(
        cameras=dh.make_camera([0.0, 0.5, 4.0], [0.0, 0.0, 0.0], 50.0, 3, 3),
        materials={
            "glass": dict(k_dr=0.2, k_sr=0.3, k_st=0.7, n=20.0, n_t=10.0, eta=1.5,
                          F_sr=[0.9, 0.9, 1.0], F_st=[0.9, 0.95, 1.0], T=[0.8, 0.9, 0.7],
                          fresnel="dielectric"),
            "floor": dict(k_dr=0.6, k_sr=0.2, k_st=0.3, n=5.0, n_t=3.0, eta=1.2, T=0.9,
                          F_dr={"checker": {"colors": [[0.9, 0.8, 0.7], [0.2, 0.3, 0.4]],
                                            "size": 0.7}}),
        },
        objects=[
            dict(type="sphere", center=[0.0, 0.0, 0.0], radius=1.0, material="glass"),
            dict(type="plane", point=[0.0, -1.0, 0.0], normal=[0.0, 1.0, 0.0],
                 material="floor"),
        ],
        lights=[dict(position=[3.0, 4.0, 5.0, 1.0], color=1.0),
                dict(position=[0.2, 0.3, -1.0, 0.0], color=0.5)],
        ambient=0.1,
        background=[0.2, 0.3, 0.4],
        medium_T=0.95,
        depth=depth,
    )


def degenerate(sets: dict, depth: int = 1) -> dh.Scene:
    """The base scene with the values at some paths replaced (same structure)."""
    scene = base_scene(depth)
    for path, value in sets.items():
        scene = scene.set(path, value)
    return scene


@jax.jit
def _derivatives(scene, tangent):
    """The image, its forward-mode derivative along ``tangent`` and the reverse-mode
    gradient of sum(I²): one linearisation, transposed, so one compile gives both modes."""
    image, forward = jax.linearize(dh.render, scene)
    (gradient,) = jax.linear_transpose(forward, scene)(2 * image)
    return image, forward(tangent), gradient


def _floats(tree):
    return [x for x in jax.tree.leaves(tree) if jnp.issubdtype(jnp.result_type(x), jnp.floating)]


def _assert_tree_finite(tree, what):
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        if jnp.issubdtype(jnp.result_type(leaf), jnp.floating):
            assert bool(jnp.all(jnp.isfinite(leaf))), f"{what}: {jax.tree_util.keystr(path)}"


def check(scene: dh.Scene):
    """Render, reverse-mode gradient and forward-mode derivative, all finite."""
    image, tangent, grad = _derivatives(scene, jax.tree.map(jnp.ones_like, scene))
    assert image.dtype == scene.ambient.dtype
    _assert_tree_finite(image, "image")
    _assert_tree_finite(grad, "reverse-mode gradient")
    _assert_tree_finite(tangent, "forward-mode derivative")
    return np.asarray(image), grad, np.asarray(tangent)


def terms(scene: dh.Scene) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in dh.render_terms(scene).items()}


def _camera_rays(eye, look_at, fov, width, height):
    """docs/model.md's primary rays, in NumPy: (height, width, 3) unit directions."""
    eye, look_at = np.asarray(eye, float), np.asarray(look_at, float)
    forward = (look_at - eye) / np.linalg.norm(look_at - eye)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    t = np.tan(np.deg2rad(fov) / 2)
    r, c = np.meshgrid(np.arange(height) + 0.5, np.arange(width) + 0.5, indexing="ij")
    sx = (2 * c / width - 1) * t * width / height
    sy = (1 - 2 * r / height) * t
    d = forward + sx[..., None] * right + sy[..., None] * up
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


# ------------------------------------------------------------------ whole renders


def test_ordinary_scene():
    """The base case itself: secondary rays that miss, shadows, TIR inside the sphere."""
    image, _, _ = check(degenerate({}))
    assert np.all(image[0] == np.asarray(base_scene().background))  # the sky row
    # with beta = 1.5 light from behind is transmitted: beta = 1 below must turn it off
    assert terms(degenerate({}))["specular_transmission"].max() > 1e-5


@pytest.mark.parametrize("eta", [1.0, 1.33])
def test_beta_one(eta):
    """Material eta equal to the medium's: no specular transmission from lights (its
    limit at beta -> 1), and in the dielectric mode R = 0, so no reflection at all."""
    scene = degenerate({"medium.eta": eta, "materials.glass.eta": eta,
                        "materials.floor.eta": eta, "materials.floor.k_sr": 0.0})
    check(scene)
    t = terms(scene)
    assert np.all(t["specular_transmission"] == 0.0)
    assert np.all(t["specular_reflection"] == 0.0)
    assert np.all(t["reflection_from_surfaces"] == 0.0)
    assert t["transmission_from_surfaces"].max() > 1e-3


def test_beta_one_light_straight_behind():
    """beta = 1 with the light exactly behind the sphere on the centre ray: D = V, so
    beta D - V = 0 (H' undefined)."""
    scene = degenerate({"materials.glass.eta": 1.0, "cameras.default.eye": [0.0, 0.0, 4.0],
                        "lights.1.position": [0.0, 0.0, -1.0, 0.0]})
    check(scene)
    assert np.all(terms(scene)["specular_transmission"] == 0.0)


def test_total_internal_reflection():
    """The eye inside the glass sphere, looking level: camera rays hit the surface from
    inside, the middle row's beyond the critical angle (total internal reflection)."""
    eye, look_at = [0.0, 0.68, 0.0], [0.0, 0.68, -1.0]
    scene = degenerate({"cameras.default.eye": eye, "cameras.default.look_at": look_at})
    check(scene)
    # where each camera ray meets the unit sphere from inside, and whether it is TIR
    d = _camera_rays(eye, look_at, 50.0, 3, 3)
    o = np.asarray(eye)
    b = d @ o
    t = -b + np.sqrt(b**2 - (o @ o - 1.0))
    cos_i = np.sum(d * (o + t[..., None] * d), axis=-1)  # N·V, N = -P faces the ray
    tir = 1.0 - 1.5**2 * (1.0 - cos_i**2) < 0
    assert 0 < tir.sum() < tir.size
    split = terms(scene)
    # R = 1 there: no transmitted ray and, with F_st (1 - R), no transmission from lights
    assert np.all(split["transmission_from_surfaces"][tir] == 0.0)
    assert np.all(split["specular_transmission"][tir] == 0.0)
    assert np.all(split["transmission_from_surfaces"][~tir] > 0.0)


def test_grazing_rays():
    """The eye 1e-3 above the plane, looking level: the middle row's rays are parallel
    to the plane up to rounding (hitting it, if at all, some 1e4 away with N·V ~ 1e-7),
    the bottom row meets it at grazing angles and the centre ray skims the bottom of the
    sphere (N·V ~ 0.05)."""
    y = -1.0 + 1e-3
    check(degenerate({"cameras.default.eye": [0.0, y, 4.0],
                      "cameras.default.look_at": [0.0, y, 0.0]}))


def test_tangent_hit_with_light_on_the_tangent_plane():
    """The centre camera ray touches the sphere exactly (discriminant 0) at its top, where
    N·V = 0, and the point light lies on the tangent plane there (N·L = 0)."""
    scene = degenerate({"cameras.default.eye": [0.0, 1.0, 5.0],
                        "cameras.default.look_at": [0.0, 1.0, 0.0],
                        "lights.0.position": [3.0, 1.0, 0.0, 1.0]})
    check(scene)


def test_lights_on_the_planes_tangent_plane():
    """A directional light parallel to the plane and a point light at its height: N·L = 0
    (up to rounding for the point light), so the plane gets no diffuse light."""
    scene = degenerate({"objects.0.center": [40.0, 0.0, 0.0],  # out of view
                        "lights.0.position": [3.0, -1.0, 0.0, 1.0],
                        "lights.1.position": [1.0, 0.0, 0.0, 0.0]})
    check(scene)
    split = terms(scene)
    assert np.abs(split["diffuse"]).max() <= 1e-6
    assert split["ambient"][2].min() > 0.0  # the bottom row does see the plane


@pytest.mark.parametrize("n", [0.0, 1000.0, 1e5, 1e9])
def test_exponents(n):
    scene = degenerate({"materials.glass.n": n, "materials.glass.n_t": n,
                        "materials.floor.n": n, "materials.floor.n_t": n})
    check(scene)


def test_zero_colours_and_coefficients():
    """Every k, F, T (material and medium), light colour and ambient at 0: pow(0, dist)
    everywhere. Pixels whose camera ray hits are black, the others the background."""
    zero = {f"materials.{m}.{f}": 0.0 for m in ("glass", "floor")
            for f in ("k_dr", "k_sr", "k_st", "F_dr", "F_sr", "F_st", "T")}
    scene = degenerate({**zero, "medium.T": 0.0, "ambient.color": 0.0,
                        "lights.0.color": 0.0, "lights.1.color": 0.0})
    image, _, _ = check(scene)
    background = np.asarray(scene.background)
    is_background = np.all(image == background, axis=-1)
    assert np.all(is_background | np.all(image == 0.0, axis=-1))
    assert 0 < is_background.sum() < is_background.size


def test_zero_transmittance():
    """T = 0 inside and outside: T^dist = 0 with dist < 1 and > 1 on different rays."""
    check(degenerate({"materials.glass.T": 0.0, "materials.floor.T": 0.0, "medium.T": 0.0}))


def test_transmittance_above_one_over_long_rays():
    """T > 1 (allowed by docs/model.md) over a long ray would overflow T^dist to inf: a
    mirror floor reflects the camera rays up to a ceiling some 1000 to 1150 away through
    a medium with T = 1.17 (1.17^1000 ~ 1e68). The capped power keeps everything finite.
    The ceiling is the base scene's sphere, grown to radius 400 and centred 1400 along
    the centre ray's reflection, so that every reflected ray meets it (they spread some
    14 degrees about that one, under the 16.6 the sphere subtends): the shared
    structure, so no compile of a render of its own."""
    reflected = np.array([0.0, 1.0, -3.0]) / np.sqrt(10.0)  # the centre ray's, off (0, 0, 0)
    scene = degenerate({
        "cameras.default.eye": [0.0, 1.0, 3.0], "cameras.default.look_at": [0.0, 0.0, 0.0],
        "cameras.default.fov": 30.0,
        "objects.0.center": (1400.0 * reflected).tolist(), "objects.0.radius": 400.0,
        "objects.1.point": [0.0, 0.0, 0.0],
        "materials.glass.k_dr": 1.0, "materials.glass.k_sr": 0.0,  # the ceiling
        "materials.glass.k_st": 0.0,
        "materials.floor.k_dr": 0.5, "materials.floor.k_sr": 0.5,  # the mirror
        "materials.floor.k_st": 0.0, "materials.floor.F_dr": 1.0,
        "lights.0.position": [0.0, 10.0, 0.0, 1.0], "lights.1.color": 0.0,
        "medium.T": 1.17})
    image, _, _ = check(scene)
    # the reflected ceiling is amplified up to the cap, not to inf
    assert float(image.max()) > 1e10


def test_large_powers_are_capped_finitely():
    """x^n with x > 1 and n log x far above the cap: finite value, derivatives 0."""
    value, (dx, dn), _ = _value_and_derivatives(safe_pow, _array(1.17), _array(2000.0))
    assert np.isfinite(np.asarray(value)) and float(value) == pytest.approx(np.exp(40.0),
                                                                             rel=1e-5)
    assert float(dx) == 0.0 and float(dn) == 0.0


def test_every_ray_misses():
    """Looking up at the sky: the image is the background and only the background has a
    derivative (1 per pixel and channel)."""
    scene = degenerate({"cameras.default.eye": [0.0, 2.0, 8.0],
                        "cameras.default.look_at": [0.0, 10.0, 0.0]})
    image, grad, tangent = check(scene)
    background = np.asarray(scene.background)
    assert np.all(image == background)
    assert np.all(tangent == 1.0)
    np.testing.assert_allclose(grad.background, 2 * background * 9, rtol=1e-6)
    for leaf in jax.tree.leaves(grad.materials):
        assert np.all(np.asarray(leaf) == 0.0)


def test_depth_zero():
    """depth = 0 renders the local terms only: the depth-1 render's local terms."""
    image, _, _ = check(base_scene(depth=0))
    split = terms(base_scene(depth=1))
    local = sum(split[k] for k in ("ambient", "diffuse", "specular_reflection",
                                   "specular_transmission", "background"))
    np.testing.assert_allclose(image, local, rtol=1e-6, atol=1e-7)


# ------------------------------------------------------------------ the safe functions


def _value_and_derivatives(f, *args):
    """f's value, its reverse-mode gradient of sum(f) and its forward derivative along
    ones, with respect to every argument; all asserted finite."""
    value = f(*args)
    loss = lambda *a: sum(jnp.sum(x) for x in _floats(f(*a)))
    grads = jax.grad(loss, argnums=tuple(range(len(args))))(*args)
    tangent = jax.jvp(f, args, tuple(jnp.ones_like(a) for a in args))[1]
    for what, tree in (("value", value), ("gradient", grads), ("tangent", tangent)):
        _assert_tree_finite(tree, what)
    return value, grads, tangent


def _array(x):
    return jnp.asarray(x, dtype=jnp.result_type(float))


def test_pow_of_zero(x64):
    """max(0, x)^n at x <= 0 is 0 for every n >= 0, with derivative 0 in x and in n
    (the function is 0 there); at n = 0 and x > 0 it is 1."""
    xs = [-1.0, 0.0, 1e-37, 1e-30, 1e-8, 0.5, 1.0]
    # 1e9 at x = 1e-30: the chain rule's (dx / x) * n overflows float32 before x^n = 0
    ns = [0.0, 0.5, 1.0, 2.0, 1000.0, 1e5, 1e9]
    x, n = (_array(a) for a in np.meshgrid(xs, ns, indexing="ij"))
    value, (dx, dn), _ = _value_and_derivatives(jax.vmap(jax.vmap(safe_pow)), x, n)
    nonpositive = np.asarray(x) <= 0
    assert np.all(np.asarray(value)[nonpositive] == 0.0)
    assert np.all(np.asarray(dx)[nonpositive] == 0.0)
    assert np.all(np.asarray(dn)[nonpositive] == 0.0)
    np.testing.assert_array_equal(np.asarray(value)[~nonpositive & (np.asarray(n) == 0)], 1.0)
    # d/dn x^n = x^n log x: 0 at x = 1
    assert np.all(np.asarray(dn)[np.asarray(x) == 1.0] == 0.0)


def test_sqrt_normalize_div_at_zero(x64):
    zero = _array(0.0)
    value, (d,), _ = _value_and_derivatives(safe_sqrt, zero)
    assert value == 0.0 and d == 0.0
    value, (d,), _ = _value_and_derivatives(safe_normalize, jnp.zeros(3, zero.dtype))
    assert np.all(np.asarray(value) == 0.0) and np.all(np.asarray(d) == 0.0)
    value, (da, db), _ = _value_and_derivatives(safe_div, _array(1.0), zero)
    assert value == 0.0 and da == 0.0 and db == 0.0


def _cosines_around(c: float, ulps: int):
    """The 2 * ulps + 1 floats nearest c in the current dtype, in order."""
    dtype = jnp.result_type(float)
    below, above = [np.asarray(c, dtype)], [np.asarray(c, dtype)]
    for _ in range(ulps):
        below.append(np.nextafter(below[-1], np.asarray(0.0, dtype)))
        above.append(np.nextafter(above[-1], np.asarray(1.0, dtype)))
    return _array(np.array(below[:0:-1] + above, dtype=dtype))


def test_refraction_at_the_critical_angle(x64):
    """eta_r = 1.25 (from inside): cos_c = 0.6. On a sweep of the floats around it, the
    critical angle itself included: no transmitted ray beyond it, R = 1 at and beyond it,
    R -> 1 from the transmitting side, all derivatives finite."""
    cos_i = _cosines_around(0.6, 60)
    eta_r = _array(1.25)
    sin_i = jnp.sqrt(1.0 - cos_i**2)
    N = jnp.broadcast_to(_array([0.0, 0.0, 1.0]), (cos_i.size, 3))

    def transmitted(cos_i):
        V = jnp.stack([jnp.sqrt(1.0 - cos_i**2), jnp.zeros_like(cos_i), cos_i], axis=-1)
        return refract(V, N, eta_r)[0]

    _value_and_derivatives(transmitted, cos_i)
    V = jnp.stack([sin_i, jnp.zeros_like(cos_i), cos_i], axis=-1)
    _, exists = refract(V, N, eta_r)
    exists = np.asarray(exists)
    assert not exists[0] and exists[-1] and np.all(np.diff(exists.astype(int)) >= 0)
    R, (dcos, dnear, dfar), _ = _value_and_derivatives(
        fresnel_reflectance, cos_i, eta_r, _array(1.0))
    R = np.asarray(R)
    assert np.all(R[~exists] == 1.0)
    first = np.argmax(exists)  # the critical angle, as the floats see it
    eps = np.finfo(R.dtype).eps
    assert 1.0 - R[first + 1] <= 100 * np.sqrt(eps)
    # the TIR side is constant: its one-sided derivative, 0
    assert np.all(np.asarray(dcos)[~exists] == 0.0)


def test_fresnel_at_beta_one_and_grazing(x64):
    """R = 0 at matched indices (every angle, grazing included); R -> 1 at grazing."""
    cos_i = _array(np.linspace(0.0, 1.0, 11))
    eta = _array(1.33)
    R, _, _ = _value_and_derivatives(fresnel_reflectance, cos_i, eta, eta)
    assert np.all(np.asarray(R) == 0.0)
    for near, far in ((1.0, 1.5), (1.5, 1.0), (1.0, 1.0)):
        R, _, _ = _value_and_derivatives(fresnel_reflectance, _array(0.0), _array(near),
                                         _array(far))
        # grazing: R = 1 at an interface; none at matched indices, R = 0 (docs/model.md)
        assert R == (0.0 if near == far else 1.0)
        R_near_grazing = fresnel_reflectance(_array(1e-4), _array(near), _array(far))
        assert near == far or 1.0 - R_near_grazing < 1e-2


def _unit(v):
    v = _array(v)
    return v / jnp.linalg.norm(v)


@pytest.mark.parametrize("n_t", [0.0, 0.5, 1000.0])
def test_specular_transmission_degenerate(x64, n_t):
    """Specular transmission from a light at beta = 1 (also with D = V, where
    beta D - V = 0) and where N·H' < 0 though the critical-angle test passes: the
    term is 0 there, with derivative 0 in n_t."""
    C = jnp.ones(3, dtype=jnp.result_type(float))
    N = _unit([0.0, 0.0, 1.0])
    V = _unit([0.0, 0.0, 1.0])
    # beta = 1: the light straight behind (L = -V, so D = V), and obliquely behind
    # beta = 0.9 < 1, V grazing, D nearly along V (D·V ~ 0.995 >= beta) but steeper
    # into N than V is: N·H' = N·(V - beta D)/|·| < 0
    cases = [(V * -1.0, V, 1.0), (_unit([0.3, 0.0, -1.0]), V, 1.0),
             (_unit([-1.0, 0.0, -0.1]), _unit([1.0, 0.0, 1e-3]), 0.9)]
    for L, V_, beta in cases:
        beta = _array(beta)
        H_t = hall.transmission_halfway(-L, V_, beta)
        assert float(jnp.dot(N, H_t)) <= 0.0 or beta == 1.0
        args = (_array(0.8), C, C, C, N, L, V_, _array(n_t), beta)
        value, grads, _ = _value_and_derivatives(hall.specular_transmission, *args)
        assert np.all(np.asarray(value) == 0.0)
        assert grads[7] == 0.0


@pytest.mark.parametrize("n", [0.0, 1.0, 1000.0])
def test_specular_reflection_degenerate(x64, n):
    """Light on the tangent plane (N·L = 0, and L = -V so H is undefined): 0 with finite
    derivatives; at N·H = 1 exactly the term is S k I F for every n, derivative 0 in n."""
    C = jnp.ones(3, dtype=jnp.result_type(float))
    N = _unit([0.0, 0.0, 1.0])
    for L, V in ((_unit([1.0, 0.0, 0.0]), _unit([-1.0, 0.0, 0.0])),
                 (_unit([1.0, 0.0, 0.0]), _unit([0.0, 0.0, 1.0]))):
        value, _, _ = _value_and_derivatives(
            hall.specular_reflection, _array(0.5), C, C, C, N, L, V, _array(n))
        assert np.all(np.asarray(value) == 0.0)
        value, _, _ = _value_and_derivatives(hall.diffuse, _array(0.5), C, C, C, N, L)
        assert np.all(np.asarray(value) == 0.0)
    value, grads, _ = _value_and_derivatives(
        hall.specular_reflection, _array(0.5), C, C, C, N, N, N, _array(n))
    np.testing.assert_allclose(value, 0.5, rtol=1e-6)
    assert grads[7] == 0.0


@pytest.mark.parametrize("T", [0.0, 1e-45, 0.5])
def test_attenuation_of_zero_transmittance(x64, T):
    """T^dist at T = 0 over dist < 1, = 1 and > 1: value 0; derivative in T is 0 by
    convention (unbounded for dist < 1), in dist 0."""
    dist = _array([0.0, 0.5, 1.0, 2.0])
    T = jnp.full((4, 3), T, dtype=dist.dtype)
    hit = jnp.ones((4, 1), dtype=bool)
    value, (dT, ddist), _ = _value_and_derivatives(
        lambda T, d: hall.attenuation(T, d[:, None], hit), T, dist)
    if float(T[0, 0]) == 0.0:
        assert np.all(np.asarray(value)[1:] == 0.0)
        assert np.all(np.asarray(dT)[1:] == 0.0) and np.all(np.asarray(ddist) == 0.0)


def test_parallel_and_tangent_rays_meet_primitives_finitely(x64):
    """A ray parallel to a plane (denominator 0) and one tangent to a sphere
    (discriminant exactly 0): finite roots and derivatives; the tangent root t = 5."""
    from diffhall.intersect import plane_root, sphere_roots

    o, d = _array([[0.0, 1.0, 5.0]]), _array([[0.0, 0.0, -1.0]])
    point, normal = _array([[0.0, -1.0, 0.0]]), _array([[0.0, 1.0, 0.0]])
    (t, ok), _, _ = _value_and_derivatives(plane_root, o, d, point, normal)
    assert not bool(ok[0, 0])
    center, radius = _array([[0.0, 0.0, 0.0]]), _array([1.0])
    (t0, t1, ok), grads, _ = _value_and_derivatives(sphere_roots, o, d, center, radius)
    assert bool(ok[0, 0]) and float(t0[0, 0]) == float(t1[0, 0]) == 5.0
