"""Derivatives of ``render`` against float64 central finite differences, in both AD modes.

One scene, in which every parameter kind of docs/model.md changes the image, supplies
all the derivatives: one ``jacfwd`` and one reverse-mode Jacobian over a dict of
every material, light, ambient, medium and background path, so that two compiles
serve every parameter. The reverse Jacobian carries one extra cotangent row of
ones: that row is ``jax.grad`` of the summed loss sum(I).

Finite differences step every scalar component by ±h with h = 1e-6 max(1, |p|):
far too small to move any ray across a silhouette, shadow or checker edge, so they
see the same smooth branch the derivative does.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffhall as dh

RTOL = 1e-4  # the bound on the relative error against finite differences
# A derivative smaller than this is "zero": float64 finite differences of an
# 8 x 8 image resolve about 1e-9, so such a path must be zero in AD too.
ZERO = 1e-7

# Parameter kind -> one path where it changes the image in gradient_scene(). Every
# component of each (all channels, both checker colours, x y z of a light) must matter.
MATTERS = {
    "k_dr": "materials.red.k_dr",
    "k_sr": "materials.floor.k_sr",
    "k_st": "materials.glass.k_st",
    "k_st (constant Fresnel)": "materials.red.k_st",
    "n": "materials.red.n",
    "n (dielectric)": "materials.glass.n",
    "n_t": "materials.glass.n_t",
    "n_t (constant Fresnel)": "materials.red.n_t",
    "eta": "materials.glass.eta",
    "eta (constant Fresnel)": "materials.red.eta",
    "F_dr": "materials.red.F_dr",
    "F_dr checker colours": "materials.floor.F_dr",
    "F_sr": "materials.red.F_sr",
    "F_sr (dielectric)": "materials.glass.F_sr",
    "F_st": "materials.glass.F_st",
    "T": "materials.glass.T",
    "point light colour": "lights.0.color",
    "point light position": "lights.0.position",
    "directional light colour": "lights.1.color",
    "directional light direction": "lights.1.position",
    "ambient I_a": "ambient.color",
    "medium eta": "medium.eta",
    "medium T": "medium.T",
    "background": "background",
}


def gradient_scene() -> dh.Scene:
    """A red sphere (constant Fresnel, a little translucent), a dielectric glass sphere
    and a checker floor, under a point light and a directional light from behind the
    glass (so specular transmission from lights shows), in a medium of eta 1.05 and
    T < 1, with the background visible above the horizon. Depth 2: rays refract into
    the glass and out again."""
    return dh.make_scene(
        cameras=dh.make_camera([0.0, 0.6, 5.0], [0.0, 0.0, 0.0], 42.0, 8, 8),
        materials={
            "red": dict(k_dr=0.6, k_sr=0.4, k_st=0.2, n=12.0, n_t=6.0, eta=1.2,
                        F_dr=[0.9, 0.3, 0.2], F_sr=[0.8, 0.9, 1.0], F_st=[0.7, 0.6, 0.5],
                        T=[0.8, 0.7, 0.6]),
            "glass": dict(k_dr=0.1, k_sr=0.3, k_st=0.8, n=40.0, n_t=8.0, eta=1.5,
                          F_dr=[0.5, 0.6, 0.7], F_sr=[0.9, 0.9, 1.0], F_st=[0.9, 0.95, 1.0],
                          T=[0.7, 0.8, 0.9], fresnel="dielectric"),
            "floor": dict(k_dr=0.7, k_sr=0.2, n=5.0,
                          F_dr={"checker": {"colors": [[0.9, 0.8, 0.7], [0.2, 0.3, 0.4]],
                                            "size": 0.6}}),
        },
        objects=[
            dict(type="sphere", center=[-0.7, 0.0, 0.0], radius=0.6, material="red"),
            dict(type="sphere", center=[0.6, 0.1, 0.3], radius=0.6, material="glass"),
            dict(type="plane", point=[0.0, -0.63, 0.0], normal=[0.0, 1.0, 0.0],
                 material="floor"),
        ],
        lights=[dict(position=[2.0, 3.0, 4.0, 1.0], color=[1.0, 0.9, 0.8]),
                dict(position=[0.1, 0.3, -1.0, 0.0], color=[0.6, 0.7, 0.8])],
        ambient=[0.1, 0.12, 0.08],
        background=[0.2, 0.3, 0.4],
        medium_eta=1.05,
        medium_T=[0.95, 0.9, 0.97],
        depth=2,
    )


def parameter_paths(scene: dh.Scene) -> list[str]:
    """Every material, light, ambient, medium and background path of the scene."""
    return [p for p in scene.paths() if not p.startswith(("objects.", "cameras."))]


def with_params(scene: dh.Scene, params: dict) -> dh.Scene:
    for path, value in params.items():
        scene = scene.set(path, value)
    return scene


@dataclasses.dataclass
class Derivatives:
    """Every path's image Jacobian, (H, W, C, *p.shape), by each method, in float64."""

    image: np.ndarray
    forward: dict[str, np.ndarray]  # jax.jacfwd
    reverse: dict[str, np.ndarray]  # vmapped jax.vjp over every output
    grad_sum: dict[str, np.ndarray]  # jax.vjp with a cotangent of ones: grad of sum(I)
    finite_difference: dict[str, np.ndarray]  # central, float64; 0 for a light's w


def _central_differences(scene: dh.Scene, path: str) -> np.ndarray:
    value = np.asarray(scene.get(path))
    flat = value.reshape(-1)
    columns = []
    for i in range(flat.size):
        if path.startswith("lights.") and path.endswith(".position") and i == 3:
            # w is structure (exactly 0 or 1), not a parameter: its derivative is 0
            columns.append(np.zeros(np.shape(dh.render(scene))))
            continue
        h = 1e-6 * max(1.0, abs(float(flat[i])))
        step = np.zeros_like(flat)
        step[i] = h
        # check=False: a step from a bound (k_st = 0) leaves the file's range
        up = dh.render(scene.set(path, (flat + step).reshape(value.shape), check=False))
        down = dh.render(scene.set(path, (flat - step).reshape(value.shape), check=False))
        columns.append((np.asarray(up) - np.asarray(down)) / (2 * h))
    jac = np.stack(columns, axis=-1)
    return jac.reshape(*jac.shape[:-1], *value.shape)


@pytest.fixture(scope="module")
def derivatives() -> Derivatives:
    with jax.enable_x64(True), jax.debug_nans(True):
        scene = gradient_scene()
        paths = parameter_paths(scene)
        params = {p: scene.get(p) for p in paths}
        image_of = lambda q: dh.render(with_params(scene, q))

        forward = jax.jit(jax.jacfwd(image_of))(params)

        @jax.jit
        def reverse(q):
            image, vjp = jax.vjp(image_of, q)
            n = image.size
            rows = jnp.concatenate([jnp.eye(n, dtype=image.dtype),
                                    jnp.ones((1, n), dtype=image.dtype)])
            return jax.vmap(vjp)(rows.reshape(n + 1, *image.shape))[0]

        rows = reverse(params)
        image = np.asarray(dh.render(scene))
        assert image.dtype == np.float64
        n = image.size
        return Derivatives(
            image=image,
            forward={p: np.asarray(forward[p]) for p in paths},
            reverse={p: np.asarray(rows[p][:n]).reshape(*image.shape, *np.shape(params[p]))
                     for p in paths},
            grad_sum={p: np.asarray(rows[p][n]) for p in paths},
            finite_difference={p: _central_differences(scene, p) for p in paths},
        )


def _pixel_matrix(jac: np.ndarray) -> np.ndarray:
    """(H, W, C, *shape) -> (H * W, C * size): one row per pixel."""
    h, w = jac.shape[:2]
    return jac.reshape(h * w, -1)


PATHS = parameter_paths(gradient_scene())


def test_every_parameter_kind_matters(derivatives):
    """Each kind changes the summed loss in every component, and changes some pixels:
    otherwise the agreement tests below would prove nothing for it."""
    for kind, path in MATTERS.items():
        dL = derivatives.finite_difference[path].sum(axis=(0, 1, 2)).reshape(-1)
        if path.endswith(".position"):
            dL = dL[:3]  # w is structure
        assert np.all(np.abs(dL) > 10 * ZERO), (kind, path, dL)
        pixels = np.linalg.norm(_pixel_matrix(derivatives.finite_difference[path]), axis=1)
        assert np.sum(pixels > 10 * ZERO) >= 4, (kind, path)


@pytest.mark.parametrize("path", PATHS)
def test_summed_loss_matches_finite_differences(derivatives, path):
    """d sum(I)/dp, reverse (grad) and forward (jacfwd summed), per component."""
    fd = derivatives.finite_difference[path].sum(axis=(0, 1, 2)).reshape(-1)
    for ad in (derivatives.grad_sum[path].reshape(-1),
               derivatives.forward[path].sum(axis=(0, 1, 2)).reshape(-1)):
        zero = np.abs(fd) < ZERO
        np.testing.assert_array_less(np.abs(ad[zero]), ZERO)
        rel = np.abs(ad[~zero] - fd[~zero]) / np.abs(fd[~zero])
        assert np.all(rel <= RTOL), (path, rel.max())


@pytest.mark.parametrize("path", PATHS)
def test_pixels_match_finite_differences(derivatives, path):
    """dI/dp at the five pixels where the parameter does the most, both modes:
    relative error of each pixel's derivative (all channels and components)."""
    fd = _pixel_matrix(derivatives.finite_difference[path])
    size = np.linalg.norm(fd, axis=1)
    if size.max() < ZERO:
        for ad in (derivatives.forward[path], derivatives.reverse[path]):
            assert np.abs(ad).max() < ZERO, path
        return
    chosen = np.argsort(size)[-5:]
    chosen = chosen[size[chosen] >= ZERO]
    for ad in (_pixel_matrix(derivatives.forward[path]),
               _pixel_matrix(derivatives.reverse[path])):
        rel = np.linalg.norm(ad[chosen] - fd[chosen], axis=1) / size[chosen]
        assert np.all(rel <= RTOL), (path, rel.max())


def test_image_derivatives_match_finite_differences(derivatives):
    """Every pixel of every path: the Jacobians agree with finite differences to
    1e-4 of each path's largest pixel derivative (no pixel sits on an edge)."""
    for path in PATHS:
        fd = derivatives.finite_difference[path]
        scale = max(np.abs(fd).max(), ZERO)
        for ad in (derivatives.forward[path], derivatives.reverse[path]):
            assert np.abs(ad - fd).max() <= RTOL * scale, path


def test_jacfwd_equals_jacrev(derivatives):
    for path in PATHS:
        fwd, rev = derivatives.forward[path], derivatives.reverse[path]
        np.testing.assert_allclose(fwd, rev, rtol=1e-9, atol=1e-12, err_msg=path)


def test_light_w_has_zero_derivative(derivatives):
    """w is structure (0 point, 1 directional): by convention it is not differentiated."""
    for i in range(2):
        path = f"lights.{i}.position"
        for jac in (derivatives.forward[path], derivatives.reverse[path]):
            assert np.all(jac[..., 3] == 0.0)
        assert derivatives.grad_sum[path][3] == 0.0


def test_derivatives_are_float64_and_finite(derivatives):
    for jacs in (derivatives.forward, derivatives.reverse, derivatives.grad_sum):
        for path, jac in jacs.items():
            assert jac.dtype == np.float64, path
            assert np.all(np.isfinite(jac)), path
