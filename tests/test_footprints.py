"""Pixel footprints (docs/model.md): ray cones carried down the tree, the checker
box-filtered over them, and what that does for a glass sphere resting on a checker
floor: antialiasing, a loss continuous in eta, and exact derivatives of the filtered
image.

The scene is data/scenes/glass_on_checker.toml at 32 x 24 pixels: the floor runs to
the horizon, and the sphere, resting on it, shows it refracted.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffhall as dh

SCENE = Path(__file__).resolve().parents[1] / "data" / "scenes" / "glass_on_checker.toml"
ETA = "materials.glass.eta"


def resting(*, filtered: bool = True, spp: int = 1, width: int = 32, height: int = 24,
            cell: float | None = None, camera: int = 0):
    """The resting-sphere scene at a small size, seen from its first camera (the floor
    to the horizon) or its second (from above), its checker filtered or point-sampled,
    of cell size ``cell``."""
    scene = dh.load_scene(SCENE)
    c = scene.cameras[camera]
    camera = dh.make_camera(np.asarray(c.eye), np.asarray(c.look_at), float(c.fov), width,
                            height, up=np.asarray(c.up))
    m = scene.materials
    m = dataclasses.replace(m, checker_box=tuple(filtered and box for box in m.checker))
    if cell is not None:
        m = dataclasses.replace(m, checker_size=jnp.where(jnp.asarray(m.checker), cell,
                                                          m.checker_size))
    return scene.replace(cameras=(camera,), spp=spp, materials=m)


@pytest.fixture(scope="module")
def render_jit():
    return jax.jit(dh.render)


def test_the_filtered_render_at_one_sample_is_close_to_many_samples(render_jit):
    # cells of 0.3: a pixel near the horizon spans many (the scene's own are 0.8)
    reference = np.asarray(render_jit(resting(filtered=False, spp=64, cell=0.3)))
    point = np.asarray(render_jit(resting(filtered=False, cell=0.3)))
    box = np.asarray(render_jit(resting(filtered=True, cell=0.3)))
    point_error = np.mean(np.abs(point - reference))
    box_error = np.mean(np.abs(box - reference))
    assert point_error > 0.01  # the floor to the horizon aliases at one sample
    assert box_error <= 0.25 * point_error, (box_error, point_error)


def _loss_curve(filtered: bool, etas: np.ndarray) -> np.ndarray:
    scene = resting(filtered=filtered, camera=1)

    @jax.jit
    def loss(eta, target):
        image = dh.render(scene.set(ETA, eta))
        return jnp.mean((image - target) ** 2), image

    # the target, the image at the scene's eta (1.52), from the same program: a render
    # of its own would be a compilation of its own
    _, target = loss(scene.get(ETA), jnp.zeros((24, 32, 3)))
    return np.asarray([float(loss(eta, target)[0]) for eta in etas])


def test_the_loss_is_continuous_in_eta():
    # seen from above, the glass shows the floor, not the horizon (from the first
    # camera the filtered loss has no step left either, but its steepest slope, at
    # eta = 1.3, moves it by 1e-4 a sample: that is not a jump)
    etas = np.linspace(1.3, 1.6, 200)
    jumps = {f: np.abs(np.diff(_loss_curve(f, etas))) for f in (True, False)}
    # a checker edge crossing a pixel, point-sampled, moves the loss by up to ~3e-4
    # here: with the filter those steps are gone; what still steps is the sphere's
    # shadow seen through the glass, an edge that no texture filter smooths
    big = {f: int(np.sum(j > 1e-4)) for f, j in jumps.items()}
    assert big[True] * 10 <= big[False], big
    p90 = {f: np.percentile(j, 90) for f, j in jumps.items()}
    assert p90[True] * 10 <= p90[False], p90
    largest = {f: np.max(j) for f, j in jumps.items()}
    assert largest[True] * 10 <= largest[False], largest


def test_eta_derivatives_of_the_filtered_image_equal_central_differences():
    with jax.enable_x64(True):
        scene = resting(width=16, height=12)
        h = 1e-6
        eta = float(scene.get(ETA))
        difference = (np.asarray(dh.render(scene.set(ETA, eta + h)))
                      - np.asarray(dh.render(scene.set(ETA, eta - h)))) / (2 * h)
        forward = np.asarray(dh.derivative_images(scene, [ETA])[ETA])
        reverse = np.asarray(jax.jacrev(lambda e: dh.render(scene.set(ETA, e)))(
            jnp.asarray(eta)))
        changed = np.abs(difference) > 1e-6
        assert changed.sum() > 50
        for name, derivative in (("forward", forward), ("reverse", reverse)):
            close = np.abs(derivative - difference) <= 1e-4 + 1e-3 * np.abs(difference)
            share = close[changed].mean()
            assert share >= 0.95, f"{name} mode agrees at {share:.1%} of the pixels"
        assert np.all(np.isfinite(forward)) and np.all(np.isfinite(reverse))


def test_cones_widen_with_distance_and_with_a_convex_mirror():
    from diffhall import shading
    from diffhall.vec import Vec3

    zero = jnp.zeros(3)
    one = jnp.ones(3)
    assert np.allclose(shading.cone_width((zero, 0.01 * one), jnp.asarray([1.0, 2.0, 4.0])),
                       [0.01, 0.02, 0.04])
    # past a focus (a negative spread) the cone opens again
    assert np.allclose(shading.cone_width((0.02 * one, -0.01 * one),
                                          jnp.asarray([1.0, 2.0, 3.0])), [0.01, 0.0, 0.01])
    # at normal incidence on a convex mirror of radius r a parallel beam of width w
    # reflects into a cone of spread 2 w / r; a plane leaves it parallel
    N = Vec3(zero, one, zero)
    s = dataclasses.make_dataclass("S", ["eta_near", "eta_far", "N", "V", "curvature",
                                         "width"])(
        one, 1.5 * one, N, N, jnp.asarray([1.0, 0.5, 0.0]), 0.1 * one)
    reflected, transmitted = shading.child_cones(s, jnp.zeros(3), -N)
    np.testing.assert_allclose(reflected, [0.2, 0.1, 0.0], rtol=1e-6)
    # entering glass through a convex surface converges: (1/1.5 - 1) w / r
    np.testing.assert_allclose(transmitted, (1 / 1.5 - 1) * np.array([0.1, 0.05, 0.0]),
                               rtol=1e-5, atol=1e-9)


def test_the_checker_box_spans_the_footprint_ellipse():
    from diffhall import shading
    from diffhall.vec import Vec3

    width = jnp.asarray([0.1, 0.1])
    up = Vec3(jnp.zeros(2), jnp.ones(2), jnp.zeros(2))
    # seen straight down: width across x and z, 1 % of it along the normal
    ext = shading.footprint_extents(width, up, up)
    thick = lambda side: np.hypot(side, 1e-3)  # 1 % of the width, in quadrature
    np.testing.assert_allclose([ext.x, ext.y, ext.z],
                               [[thick(0.1)] * 2, [1e-3] * 2, [thick(0.1)] * 2], rtol=1e-6)
    # seen along -z at 60 degrees from the normal: the ellipse is width / cos long in z
    c, s = np.cos(np.pi / 3), np.sin(np.pi / 3)
    V = Vec3(jnp.zeros(2), jnp.full(2, c), jnp.full(2, s))
    ext = shading.footprint_extents(width, up, V)
    np.testing.assert_allclose([ext.x, ext.y, ext.z],
                               [[thick(0.1)] * 2, [1e-3] * 2, [thick(0.2)] * 2], rtol=1e-5)
    # a tilted surface: the extents are the bounding box of the projected disc
    rng = np.random.default_rng(3)
    N = rng.normal(size=3)
    N /= np.linalg.norm(N)
    V = N + 0.6 * rng.normal(size=3)
    V /= np.linalg.norm(V)
    d = -V
    # the disc of radius width / 2 across the ray, projected along d onto the plane
    angles = np.linspace(0, 2 * np.pi, 4001)
    a = np.cross(d, N)
    a /= np.linalg.norm(a)
    b = np.cross(d, a)
    disc = 0.05 * (np.cos(angles)[:, None] * a + np.sin(angles)[:, None] * b)
    on_plane = disc - np.outer(disc @ N / (d @ N), d)
    box = on_plane.max(axis=0) - on_plane.min(axis=0)
    ext = shading.footprint_extents(jnp.asarray(0.1), Vec3(*map(jnp.asarray, N)),
                                    Vec3(*map(jnp.asarray, V)))
    got = np.array([ext.x, ext.y, ext.z])
    np.testing.assert_allclose(got, np.sqrt(box**2 + 1e-3**2), rtol=1e-4)
