"""Skipped nodes: where no ray of a batch exists at a node of the tree (every one is
below a miss or a total internal reflection), the scans skip that node
(``ray_tree.any_exists``). That must change nothing: the colours, the terms, and the
derivatives in both modes (JAX's own and the hand-written reverse pass of
``reverse_pass.trace_image_vjp``) equal those of the same trace with no node skipped.

The batches: the top rows of conftest's scene (background only, so every node below
the root is skipped), the bottom rows (the floor, whose transmitted rays leave the
scene: their children are skipped) and the whole image (nothing skipped)."""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import small_scene

from diffhall import ray_tree
from diffhall.camera import primary_directions
from diffhall.render import _tile_points
from diffhall.reverse_pass import trace_image_vjp
from diffhall.vec import Vec3

WIDTH, HEIGHT, ROWS = 16, 16, 4


@pytest.fixture(scope="module")
def scene():
    return small_scene(WIDTH, HEIGHT, depth=2)


def _rays(scene, first_row: int, rows: int) -> tuple[Vec3, Vec3]:
    camera = scene.cameras[0]
    px, py = _tile_points(camera, 1, jnp.asarray(0), WIDTH * HEIGHT)
    keep = slice(first_row * WIDTH, (first_row + rows) * WIDTH)
    d = primary_directions(camera, px[keep], py[keep])
    return Vec3(*(jnp.broadcast_to(a, d.x.shape) for a in Vec3.of(camera.eye))), d


BATCHES = {"top": (0, ROWS), "bottom": (HEIGHT - ROWS, ROWS), "image": (0, HEIGHT)}
"""Batches of conftest's scene at depth 2 (first row, rows)."""


# one program per batch shape: run op by op, a node compiles a few hundred small ones
_trace_node = jax.jit(ray_tree.trace_node)


def _existing_nodes(scene, o, d) -> list[bool]:
    """Per node in depth-first order, whether any ray of the batch exists there."""
    out = []

    def visit(record, level, kind):
        out.append(bool(np.any(np.asarray(record["exists"]) > 0.5)))
        _, (reflected, transmitted), _, _ = _trace_node(scene, record, jnp.asarray(kind))
        if level < scene.depth:
            visit(reflected, level + 1, 1)
            visit(transmitted, level + 1, 2)

    visit(ray_tree.root_record(o, d, scene.n_channels), 0, 0)
    return out


def test_the_batches_skip_nodes(scene):
    # the premise of the tests below: some nodes are skipped, and not only leaves
    existing = {k: _existing_nodes(scene, *_rays(scene, *rows)) for k, rows in BATCHES.items()}
    assert existing["top"] == [True] + [False] * 6
    assert existing["bottom"][0] and not all(existing["bottom"])
    assert all(existing["image"])


def test_rays_below_a_miss_or_tir_do_not_exist(scene):
    o, d = _rays(scene, 0, HEIGHT)
    root = ray_tree.root_record(o, d, scene.n_channels)
    _, (reflected, transmitted), _, index = _trace_node(scene, root, jnp.asarray(0))
    hit = np.asarray(index) >= 0
    assert hit.any() and not hit.all()
    np.testing.assert_array_equal(np.asarray(reflected["exists"]), hit.astype(float))
    # no ray is spawned below a ray that does not exist, even where it hits
    dead = {**root, "exists": jnp.zeros_like(root["exists"])}
    _, children, _, _ = _trace_node(scene, dead, jnp.asarray(0))
    for child in children:
        assert not np.asarray(child["exists"]).any()


def _never_skipped(monkeypatch) -> set[str]:
    """Make every node traced; returns the set of modules that then call the
    replacement (filled in as they are traced)."""
    callers = set()

    def any_exists(r):
        callers.add(sys._getframe(1).f_globals["__name__"])
        return jnp.asarray(True)

    # where both scans (ray_tree's and reverse_pass's) look it up
    monkeypatch.setattr(ray_tree, "any_exists", any_exists)
    return callers


def _all_ways(scene, o, d):
    """Terms, image, JAX's reverse- and forward-mode derivatives of the image, and the
    hand-written VJP, for one batch of rays."""

    def image(s, o, d):
        return ray_tree.trace_rays(s, o, d, split=False)["image"]

    weights = tuple(jnp.linspace(0.5, 1.5, o.x.shape[0]) * (c + 1) for c in range(3))

    def loss(s, o, d):
        return sum(jnp.sum(w * c) for w, c in zip(weights, image(s, o, d)))

    value, vjp = trace_image_vjp(lambda m: scene.replace(materials=m), scene.materials, o, d)
    tangent = jax.tree.map(jnp.ones_like, scene)
    return dict(
        terms=ray_tree.trace_rays(scene, o, d),
        image=image(scene, o, d),
        grad=jax.grad(loss, argnums=(0, 1, 2))(scene, o, d),
        jvp=jax.jvp(lambda s: image(s, o, d), (scene,), (tangent,))[1],
        hand_written=(value, vjp(weights)),
    )


def test_skipping_changes_no_value_or_derivative(monkeypatch):
    # depth 3, the image in batches of ROWS rows: nodes are skipped in some of them,
    # after nodes whose cotangents used the same slots of the stack. In float64: the
    # node compiles to other loops inside a conditional, whose float32 roundings
    # differ (by up to ~5e-6 relative in a derivative in a ray's direction)
    with jax.enable_x64(True):
        scene = small_scene(WIDTH, HEIGHT, depth=3)
        batches = [_rays(scene, row, ROWS) for row in range(0, HEIGHT, ROWS)]
        skipping = jax.jit(lambda *args: _all_ways(*args))
        skipped = [skipping(scene, o, d) for o, d in batches]
        callers = _never_skipped(monkeypatch)
        tracing_all = jax.jit(lambda *args: _all_ways(*args))  # a new function: traced anew
        expected = [tracing_all(scene, o, d) for o, d in batches]
    # the replacement took effect in the forward render's scan and in both of the
    # hand-written reverse pass's
    assert callers == {"diffhall.ray_tree", "diffhall.reverse_pass"}
    for result, reference in zip(skipped, expected):
        reference = dict(jax.tree_util.tree_leaves_with_path(reference))
        for path, value in jax.tree_util.tree_leaves_with_path(result):
            assert value.dtype == np.float64 and np.all(np.isfinite(value))
            np.testing.assert_allclose(value, reference[path], rtol=1e-12, atol=1e-14,
                                       err_msg=jax.tree_util.keystr(path))
