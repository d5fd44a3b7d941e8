"""``fresnel = "hall"``: Hall and Greenberg's approximation of the Fresnel reflectance
from a colour at normal incidence (SPEC.md §5.3, docs/model.md's Fresnel modes).

Fr against the formula written out in NumPy, its limits (F0 at normal incidence, 1 at
grazing and under total internal reflection, clamped to [0, 1]), the hits' F_sr and
F_st (Fr and F_st (1 - Fr)), an opaque sphere rendered as the dielectric mode renders
it where the two agree, derivatives against central differences, and the scene file.
"""

from __future__ import annotations

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffhall as dh
from diffhall import hall, intersect, shading
from diffhall.vec import Vec3


def dielectric_np(cos_i, n1, n2):
    """The unpolarised dielectric reflectance, NumPy."""
    sin_t2 = (n1 / n2) ** 2 * (1 - cos_i**2)
    if sin_t2 >= 1:
        return 1.0
    cos_t = np.sqrt(1 - sin_t2)
    rs = (n1 * cos_i - n2 * cos_t) / (n1 * cos_i + n2 * cos_t)
    rp = (n1 * cos_t - n2 * cos_i) / (n1 * cos_t + n2 * cos_i)
    return 0.5 * (rs**2 + rp**2)


def hall_np(F0, cos_i, eta_near=1.0, eta_far=1.5):
    """Fr per channel, written from the formula (SPEC.md §5.3)."""
    F0 = np.asarray(F0, float)
    R0 = F0.mean()
    n_bar = (1 + np.sqrt(R0)) / (1 - np.sqrt(R0))
    F_bar = dielectric_np(cos_i, 1.0, n_bar)
    Fr = np.clip(F0 + (1 - F0) * (F_bar - R0) / (1 - R0), 0, 1)
    if (eta_near / eta_far) ** 2 * (1 - cos_i**2) >= 1:
        return np.ones_like(F0)
    return Fr


def fr(F0, cos_i, eta_near=1.0, eta_far=1.5):
    """diffhall's Fr for the colour F0 at cos_i = N·V, one value per channel."""
    with jax.enable_x64(True):
        N = Vec3(jnp.zeros(()), jnp.ones(()), jnp.zeros(()))
        sin_i = np.sqrt(max(0.0, 1 - cos_i**2))
        V = Vec3(jnp.asarray(sin_i), jnp.asarray(cos_i), jnp.zeros(()))
        F0 = jnp.asarray(F0, jnp.float64)
        R0 = jnp.mean(F0)
        return np.asarray([hall.hall_reflectance(F, R0, N, V, jnp.asarray(eta_near),
                                                 jnp.asarray(eta_far)) for F in F0])


GOLD_LIKE = [1.0, 0.78, 0.34]  # a metal's colour at normal incidence


@pytest.mark.parametrize("degrees", [0.0, 30.0, 45.0, 60.0, 80.0, 89.0])
def test_fr_is_the_formula(degrees):
    cos_i = np.cos(np.deg2rad(degrees))
    np.testing.assert_allclose(fr(GOLD_LIKE, cos_i), hall_np(GOLD_LIKE, cos_i), rtol=1e-12,
                               atol=1e-14)


def test_fr_limits():
    # at normal incidence: F0 itself, per channel
    np.testing.assert_allclose(fr(GOLD_LIKE, 1.0), GOLD_LIKE, rtol=1e-12)
    np.testing.assert_allclose(fr([0.04, 0.05, 0.06], 1.0), [0.04, 0.05, 0.06], rtol=1e-12)
    # towards grazing every channel goes to 1
    np.testing.assert_allclose(fr(GOLD_LIKE, 0.0), 1.0, atol=1e-12)
    assert np.all(fr(GOLD_LIKE, 1e-6) > 0.999)
    # (not monotonic: n̄ of a bright F0 is high, and F̄ dips below R0 before grazing)
    # a grey F0 of a dielectric's R0 is that dielectric's reflectance at every angle
    R0 = ((1.5 - 1) / (1.5 + 1)) ** 2
    for c in (1.0, 0.7, 0.3, 0.01):
        np.testing.assert_allclose(fr([R0] * 3, c), dielectric_np(c, 1.0, 1.5), rtol=1e-10)
    # clamped: a channel far below the mean would go negative near normal incidence
    F0, cos_i = np.array([0.0, 0.9, 0.9]), 0.95
    R0 = F0.mean()
    F_bar = dielectric_np(cos_i, 1.0, (1 + np.sqrt(R0)) / (1 - np.sqrt(R0)))
    assert (F_bar - R0) / (1 - R0) < 0  # unclamped, channel 0 would be below 0
    low = fr(F0, cos_i)
    assert low[0] == 0.0 and np.all(low <= 1.0)
    # total internal reflection, decided by eta_near and eta_far: 1 in every channel
    np.testing.assert_array_equal(fr(GOLD_LIKE, 0.3, eta_near=1.5, eta_far=1.0), 1.0)
    assert np.all(fr(GOLD_LIKE, 0.9, eta_near=1.5, eta_far=1.0)[1:] < 1.0)
    # R0 = 1 (a perfect mirror) and R0 = 0 stay finite
    assert np.all(np.isfinite(fr([1.0, 1.0, 1.0], 0.5)))
    np.testing.assert_allclose(fr([0.0, 0.0, 0.0], 0.5), 0.0)


def glass_scene(fresnel: str, F_sr, eta: float = 1.5, k_st: float = 0.9) -> dh.Scene:
    return dh.make_scene(
        cameras=dh.make_camera([0.0, 0.6, 4.0], [0.0, 0.0, 0.0], 35.0, 16, 12),
        materials={
            "ball": dict(k_dr=0.1, k_sr=1.0, k_st=k_st, n=60.0, n_t=30.0, eta=eta,
                         F_dr=[0.9, 0.8, 0.7], F_sr=F_sr, F_st=[0.9, 0.95, 1.0],
                         fresnel=fresnel),
            "floor": dict(k_dr=0.8, F_dr={"checker": {"colors": [[0.9, 0.9, 0.9],
                                                                [0.2, 0.3, 0.4]],
                                                     "size": 0.7}}),
        },
        objects=[dict(type="sphere", center=[0.0, 0.0, 0.0], radius=1.0, material="ball"),
                 dict(type="plane", point=[0.0, -1.05, 0.0], normal=[0.0, 1.0, 0.0],
                      material="floor")],
        lights=[dict(position=[3.0, 4.0, 4.0, 1.0], color=[1.0, 1.0, 1.0])],
        ambient=0.15, background=[0.3, 0.35, 0.5], depth=3,
    )


@jax.jit
def _hits(scene, o, d):
    """The fields of shading.surface_at's hits that the test reads (one program: op by
    op, the hits compile some hundred small ones)."""
    zero = jnp.zeros_like(o.x)
    s = shading.surface_at(scene, intersect.primitives(scene), shading.object_materials(scene),
                           o, d, (zero, zero))
    return dict(hit=s.hit, N=s.N, V=s.V, eta_near=s.eta_near, eta_far=s.eta_far, F_sr=s.F_sr,
                F_st=s.F_st)


def test_hits_read_fr_and_f_st_times_one_minus_fr():
    with jax.enable_x64(True):
        scene = glass_scene("hall", GOLD_LIKE)
        # from outside at three angles, and from inside: steep (TIR) and near the normal
        o = Vec3(*map(jnp.asarray, ([0.0, 0.5, 0.9, 0.0, 0.0],
                                    [0.0, 0.0, 0.0, 0.0, 0.0],
                                    [3.0, 3.0, 3.0, 0.0, 0.0])))
        d_in = [np.array([0.0, 0.0, -1.0])] * 3
        steep = np.array([0.0, 0.0, -1.0])  # from the centre: along the normal
        d = np.stack(d_in + [np.array([0.0, 0.0, -1.0]), steep])
        # the fourth ray starts inside off the centre, so it meets the surface obliquely
        o = Vec3(o.x.at[3].set(0.0), o.y.at[3].set(0.8), o.z.at[3].set(0.0))
        d[3] = [0.0, 0.0, -1.0]
        d = Vec3(*map(jnp.asarray, d.T))
        s = types.SimpleNamespace(**jax.tree.map(np.asarray, _hits(scene, o, d)))
        assert bool(np.all(s.hit))
        for k in range(5):
            N = np.array([float(s.N.x[k]), float(s.N.y[k]), float(s.N.z[k])])
            V = np.array([float(s.V.x[k]), float(s.V.y[k]), float(s.V.z[k])])
            cos_i = float(N @ V)
            want = hall_np(GOLD_LIKE, cos_i, float(s.eta_near[k]), float(s.eta_far[k]))
            got_sr = np.array([float(c[k]) for c in s.F_sr])
            got_st = np.array([float(c[k]) for c in s.F_st])
            np.testing.assert_allclose(got_sr, want, rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(got_st, np.array([0.9, 0.95, 1.0]) * (1 - want),
                                       rtol=1e-10, atol=1e-12)
        # the fourth ray, inside at sin = 0.8 > 1 / 1.5: total internal reflection
        np.testing.assert_array_equal([float(c[3]) for c in s.F_sr], 1.0)
        np.testing.assert_array_equal([float(c[3]) for c in s.F_st], 0.0)


@pytest.fixture(scope="module")
def render_jit():
    return jax.jit(dh.render)


def test_an_opaque_sphere_renders_as_the_dielectric_mode_does(render_jit):
    # a grey F0 equal to R0 of eta: Fr is the dielectric R, for hits from outside
    R0 = ((1.5 - 1) / (1.5 + 1)) ** 2
    hall_image = render_jit(glass_scene("hall", [R0] * 3, k_st=0.0))
    dielectric_image = render_jit(glass_scene("dielectric", [1.0] * 3, k_st=0.0))
    np.testing.assert_allclose(np.asarray(hall_image), np.asarray(dielectric_image),
                               rtol=1e-5, atol=1e-6)
    # and a coloured F0 is not the constant mode's image
    coloured = np.asarray(render_jit(glass_scene("hall", GOLD_LIKE, k_st=0.0)))
    constant = np.asarray(render_jit(glass_scene("constant", GOLD_LIKE, k_st=0.0)))
    assert np.max(np.abs(coloured - constant)) > 0.02


def test_derivatives_of_f0_and_eta_equal_central_differences():
    with jax.enable_x64(True):
        scene = glass_scene("hall", GOLD_LIKE)
        paths = ["materials.ball.F_sr", "materials.ball.eta"]
        images = dh.derivative_images(scene, paths)
        h = 1e-6
        for path in paths:
            value = np.asarray(scene.get(path), float)
            for i in range(value.size):
                step = np.zeros_like(value)
                step.flat[i] = h
                plus = np.asarray(dh.render(scene.set(path, jnp.asarray(value + step))))
                minus = np.asarray(dh.render(scene.set(path, jnp.asarray(value - step))))
                difference = (plus - minus) / (2 * h)
                got = np.asarray(images[path])
                got = got[i] if value.size > 1 else got  # one image per component
                assert np.all(np.isfinite(got))
                # edges (total internal reflection's onset) have no derivative
                close = np.abs(got - difference) <= 1e-6 + 1e-4 * np.abs(difference)
                assert close.mean() >= 0.97, (path, i, close.mean())
                assert np.max(np.abs(difference)) > 1e-3


def test_the_scene_file_reads_and_writes_the_mode(tmp_path):
    text = """
[render]
depth = 1
[camera]
eye = [0.0, 0.0, 4.0]
look_at = [0.0, 0.0, 0.0]
fov = 40.0
width = 8
height = 8
[[lights]]
position = [1.0, 1.0, 1.0, 0.0]
color = [1.0, 1.0, 1.0]
[materials.gold]
k_sr = 1.0
F_sr = [1.0, 0.78, 0.34]
fresnel = "hall"
[[objects]]
type = "sphere"
center = [0.0, 0.0, 0.0]
radius = 1.0
material = "gold"
"""
    scene = dh.loads_scene(text)
    assert scene.materials.fresnel(0) == "hall"
    dh.save_scene(scene, tmp_path / "gold.toml")
    again = dh.load_scene(tmp_path / "gold.toml")
    assert again.materials.fresnel(0) == "hall"
    np.testing.assert_array_equal(np.asarray(dh.render(again)), np.asarray(dh.render(scene)))
    with pytest.raises(dh.SceneError, match="'hall'"):
        dh.loads_scene(text.replace('"hall"', '"halll"'))


def test_the_reverse_pass_equals_central_differences_of_the_loss():
    with jax.enable_x64(True):
        scene = glass_scene("hall", GOLD_LIKE)
        target = dh.render(scene.set("materials.ball.F_sr", jnp.asarray([0.9, 0.6, 0.5])))
        _, grad = dh.loss_and_grad(scene, target)
        m = scene.materials.index("ball")

        def loss(path, value):
            return float(jnp.mean((dh.render(scene.set(path, jnp.asarray(value))) - target)
                                  ** 2))

        h = 1e-6
        for path, got in (("materials.ball.F_sr", grad.materials.F_sr[m]),
                          ("materials.ball.eta", grad.materials.eta[m])):
            value = np.asarray(scene.get(path), float)
            got = np.atleast_1d(np.asarray(got))
            for i in range(value.size):
                step = np.zeros_like(value)
                step.flat[i] = h
                want = (loss(path, value + step) - loss(path, value - step)) / (2 * h)
                assert abs(want) > 1e-6
                np.testing.assert_allclose(got[i], want, rtol=1e-5)
