"""``fresnel = "conductor"``: metals by their complex index n + iκ per channel
(SPEC.md §5.3, docs/model.md's Fresnel modes).

The reflectance against the Fresnel equations in complex numbers at 0°, 45°, 80° and
89.9° for the named metals, R -> 1 at grazing, κ = 0 as the dielectric R; the scene
file (named metals, kappa, what is refused); derivatives of eta and kappa per channel
against central differences, finite at the rim; and a fit of n and κ of a metal
sphere from one view.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffhall as dh
import fitting
from diffhall import hall
from diffhall.metals import METALS
from diffhall.safe import fresnel_reflectance
from diffhall.vec import Vec3


def complex_fresnel(cos_i: float, n: float, k: float, eta_i: float = 1.0) -> float:
    """Unpolarised reflectance into n + ik from amplitude coefficients in complex numbers."""
    m = complex(n, k) / eta_i
    sin2 = 1.0 - cos_i**2
    root = np.sqrt(m * m - sin2 + 0j)
    rs = (cos_i - root) / (cos_i + root)
    rp = (m * m * cos_i - root) / (m * m * cos_i + root)
    return 0.5 * (abs(rs) ** 2 + abs(rp) ** 2)


def reflectance(cos_i, n, k, eta_i=1.0):
    with jax.enable_x64(True):
        N = Vec3(jnp.zeros(()), jnp.ones(()), jnp.zeros(()))
        sin_i = float(np.sqrt(max(0.0, 1.0 - cos_i**2)))
        V = Vec3(jnp.asarray(sin_i), jnp.asarray(cos_i), jnp.zeros(()))
        return float(hall.conductor_reflectance(N, V, jnp.asarray(eta_i), jnp.asarray(n),
                                                jnp.asarray(k)))


@pytest.mark.parametrize("metal", list(METALS))
def test_reflectance_is_the_complex_fresnel_equations(metal):
    ns, ks = METALS[metal]
    for n, k in zip(ns, ks):
        normal = ((n - 1) ** 2 + k**2) / ((n + 1) ** 2 + k**2)
        assert reflectance(1.0, n, k) == pytest.approx(normal, rel=1e-12)
        for degrees in (0.0, 45.0, 80.0, 89.9):
            c = float(np.cos(np.deg2rad(degrees)))
            assert reflectance(c, n, k) == pytest.approx(complex_fresnel(c, n, k), rel=1e-10)
        assert reflectance(0.0, n, k) == 1.0
        assert reflectance(1e-4, n, k) > 0.99
        # from water, the metal reflects less head on
        assert reflectance(1.0, n, k, 1.33) == pytest.approx(
            complex_fresnel(1.0, n, k, 1.33), rel=1e-10)


def test_the_metals_colours_at_normal_incidence():
    R = {m: [reflectance(1.0, n, k) for n, k in zip(*METALS[m])] for m in METALS}
    gold, copper, silver, aluminium = R["gold"], R["copper"], R["silver"], R["aluminium"]
    assert gold[0] > gold[1] > gold[2] and gold[2] < 0.5  # yellow: blue absorbed
    assert copper[0] > 0.9 and copper[2] < 0.7
    assert min(silver) > 0.9 and min(aluminium) > 0.9  # white metals


def test_without_extinction_a_conductor_is_a_dielectric():
    for c in (1.0, 0.8, 0.4, 0.05):
        with jax.enable_x64(True):
            want = float(fresnel_reflectance(jnp.asarray(c, jnp.float64), 1.0, 1.7))
        assert reflectance(c, 1.7, 0.0) == pytest.approx(want, rel=1e-9, abs=1e-15)


GOLD = """
[render]
depth = 1
background = [0.8, 0.8, 0.8]
[camera]
eye = [0.0, 0.0, 4.0]
look_at = [0.0, 0.0, 0.0]
fov = 32.0
width = 16
height = 16
[[lights]]
position = [1.0, 1.0, 1.0, 0.0]
color = [1.0, 1.0, 1.0]
[materials.metal]
k_sr = 1.0
n = 30.0
eta = "gold"
fresnel = "conductor"
[[objects]]
type = "sphere"
center = [0.0, 0.0, 0.0]
radius = 1.0
material = "metal"
"""


def test_the_scene_file(tmp_path):
    scene = dh.loads_scene(GOLD)
    np.testing.assert_allclose(np.asarray(scene.get("materials.metal.eta")), METALS["gold"][0])
    np.testing.assert_allclose(np.asarray(scene.get("materials.metal.kappa")),
                               METALS["gold"][1])
    assert "materials.metal.kappa" in scene.paths()
    dh.save_scene(scene, tmp_path / "gold.toml")
    again = dh.load_scene(tmp_path / "gold.toml")
    assert again.materials.fresnel(0) == "conductor"
    np.testing.assert_array_equal(np.asarray(dh.render(again)), np.asarray(dh.render(scene)))
    given = dh.loads_scene(GOLD.replace('eta = "gold"', 'eta = [0.2, 0.9, 1.1]\nkappa = 3.0'))
    np.testing.assert_allclose(np.asarray(given.get("materials.metal.kappa")), 3.0)
    refused = {
        'eta = "gold"\nk_st = 0.5': "transmits nothing",
        'eta = "tin"': "unknown metal 'tin'",
        'eta = "gold"\nkappa = 1.0': "sets it",
        'eta = [0.2, -0.1, 1.0]': "materials.metal.eta",
    }
    for edit, words in refused.items():
        with pytest.raises(dh.SceneError, match=words):
            dh.loads_scene(GOLD.replace('eta = "gold"', edit))
    with pytest.raises(dh.SceneError, match="only a conductor"):
        dh.loads_scene(GOLD.replace('eta = "gold"\nfresnel = "conductor"', 'kappa = 1.0'))


def test_derivatives_of_eta_and_kappa_equal_central_differences():
    with jax.enable_x64(True):
        scene = dh.loads_scene(GOLD)
        paths = ["materials.metal.eta", "materials.metal.kappa"]
        images = dh.derivative_images(scene, paths)
        target = dh.render(scene.set(paths[1], jnp.asarray([3.0, 2.0, 2.0])))
        _, grad = dh.loss_and_grad(scene, target)
        h = 1e-6

        def loss(s):
            return float(jnp.mean((dh.render(s) - target) ** 2))

        for path, leaf in zip(paths, (grad.materials.eta_channels, grad.materials.kappa)):
            value = np.asarray(scene.get(path), float)
            got = np.asarray(images[path])
            assert np.all(np.isfinite(got)) and np.all(np.isfinite(np.asarray(leaf)))
            for i in range(3):
                step = np.zeros(3)
                step[i] = h
                plus, minus = scene.set(path, value + step), scene.set(path, value - step)
                difference = (np.asarray(dh.render(plus)) - np.asarray(dh.render(minus))) / (2 * h)
                assert np.max(np.abs(difference)) > 1e-3
                np.testing.assert_allclose(got[i], difference, rtol=1e-5, atol=1e-7)
                want = (loss(plus) - loss(minus)) / (2 * h)
                np.testing.assert_allclose(float(leaf[0, i]), want, rtol=1e-5)


def test_a_fit_recovers_n_and_kappa_of_a_metal_sphere():
    # GOLD's 16 x 16 pixels: the target is test_the_scene_file's render (one compile)
    truth = dh.loads_scene(GOLD)
    target = dh.render(truth)
    free = ["materials.metal.eta", "materials.metal.kappa"]
    n, k = (np.asarray(truth.get(p)) for p in free)
    start = truth.set(free[0], n * 1.03).set(free[1], k * 0.97)
    result = fitting.fit(start, target, free, progress=False)
    assert result.converged, result.message
    for path, want in zip(free, (n, k)):
        got = np.asarray(result.params[path])
        assert np.all(np.abs(got - want) <= 1e-3 * want), (path, got, want)
