"""The bounding volume hierarchies: built over every primitive once, boxes that hold
their primitives, and the same hits, crossings, images and derivatives as brute
force, also after primitives have moved."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffhall as dh
from diffhall import bvh, intersect, mesh_shapes, shading
from diffhall.vec import Vec3

MATERIALS = {
    "plastic": dict(k_dr=0.6, k_sr=0.35, n=40.0, F_dr=[0.8, 0.3, 0.2]),
    "glass": dict(k_dr=0.02, k_sr=0.1, k_st=0.85, n=120.0, n_t=80.0, eta=1.5,
                  T=[0.9, 0.95, 0.9]),
    "tinted": dict(k_dr=0.1, k_st=0.5, n_t=30.0, eta=1.0, F_st=[0.9, 0.5, 0.3]),
    "matte": dict(k_dr=0.9, F_dr=[0.3, 0.8, 0.4]),
}


def _junk_triangles(rng) -> tuple[np.ndarray, np.ndarray]:
    """An opaque soup of small triangles: random ones, degenerate ones (a repeated
    corner, three corners on a line) and every tenth one twice (coincident)."""
    centres = rng.uniform([-2.0, -0.9, -2.5], [2.0, 0.6, -0.5], (50, 3))
    corners = centres[:, None, :] + rng.normal(0.0, 0.25, (50, 3, 3))
    corners[3, 2] = corners[3, 0]  # a repeated corner
    corners[7, 2] = 0.5 * (corners[7, 0] + corners[7, 1])  # collinear corners
    corners = np.concatenate([corners, corners[::10]])
    vertices = corners.reshape(-1, 3)
    return vertices, np.arange(len(vertices)).reshape(-1, 3)


def random_scene(seed: int = 0, size: int = 16, n_spheres: int = 60, depth: int = 1) -> dh.Scene:
    """Spheres of four materials (two coincident), a glass icosphere mesh, an opaque
    triangle soup and a floor, one light."""
    rng = np.random.default_rng(seed)
    objects = [dict(type="sphere", center=rng.uniform([-2.5, -0.8, -2.5], [2.5, 0.8, 1.0]).tolist(),
                    radius=float(rng.uniform(0.1, 0.35)),
                    material=("plastic", "glass", "tinted", "matte")[k % 4])
               for k in range(n_spheres)]
    objects.append(dict(objects[5]))  # a coincident sphere
    v, f = mesh_shapes.icosphere(2)
    objects.append(dict(type="mesh", vertices=v, faces=f, material="glass", smooth=True,
                        translate=[0.4, 0.1, 0.3], scale=[0.7, 0.7, 0.7]))
    v, f = _junk_triangles(rng)
    objects.append(dict(type="mesh", vertices=v, faces=f, material="matte"))
    objects.append(dict(type="plane", point=[0.0, -1.0, 0.0], normal=[0.0, 1.0, 0.0],
                        material="matte"))
    return dh.make_scene(
        cameras=dh.make_camera([0.0, 2.0, 6.0], [0.0, -0.3, 0.0], 45.0, size, size),
        materials=MATERIALS, objects=objects,
        lights=[dict(position=[3.0, 5.0, 4.0, 1.0], color=[1.0, 1.0, 1.0])],
        ambient=0.1, background=[0.1, 0.1, 0.15], depth=depth)


def in_jax(scene: dh.Scene) -> dh.Scene:
    """The scene searched by the traversals in JAX, not by diffhall._search's kernels."""
    def off(group):
        h = group.hierarchy
        return group if h is None else dataclasses.replace(
            group, hierarchy=dataclasses.replace(h, native=False))

    return scene.replace(spheres=off(scene.spheres), triangles=off(scene.triangles))


def _edge_distance(o: np.ndarray, d: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Per ray (o, d: (N, 3)), the least distance between its line and an edge of the
    triangles ``v`` (T, 3, 3)."""
    a = v[None, :, :, :]
    e = np.roll(v, -1, axis=1)[None] - a  # (1, T, 3, 3): the edges from each corner
    o, d = o[:, None, None, :], d[:, None, None, :]
    # the closest points of the line o + s d and the segment a + u e
    w = o - a
    dd, de, ee = (d * d).sum(-1), (d * e).sum(-1), (e * e).sum(-1)
    dw, ew = (d * w).sum(-1), (e * w).sum(-1)
    denom = np.maximum(dd * ee - de * de, 1e-30)
    u = np.clip((dd * ew - de * dw) / denom, 0.0, 1.0)
    s = (de * u - dw) / dd
    gap = o + s[..., None] * d - (a + u[..., None] * e)
    return np.linalg.norm(gap, axis=-1).min(axis=(1, 2))


@pytest.fixture(scope="module", params=["kernels", "jax"])
def search(request):
    """Which search the hierarchies take: diffhall._search's kernels (a CPU's) or the
    traversals in JAX (everywhere else)."""
    return request.param


def brute_force(scene: dh.Scene) -> dh.Scene:
    """The scene without its hierarchies: every ray tested against every primitive."""
    return scene.replace(
        spheres=dataclasses.replace(scene.spheres, hierarchy=None),
        triangles=dataclasses.replace(scene.triangles, hierarchy=None))


@pytest.fixture(scope="module")
def scene():
    with pytest.MonkeyPatch.context() as patch:
        # a few hundred primitives of each kind, searched as thousands would be
        patch.setattr(bvh, "MIN_SPHERES", 48)
        patch.setattr(bvh, "MIN_TRIANGLES", 48)
        s = random_scene()
    assert s.spheres.hierarchy is not None and s.triangles.hierarchy is not None
    return s


@pytest.fixture(scope="module")
def render():
    return jax.jit(dh.render)


def test_a_node_splits_where_the_surface_area_heuristic_is_least():
    # two clusters along x, of 2 and 4 unit boxes, in 8 slots: a split at the median
    # (3 | 3) would put a box of the far cluster on the near side; the heuristic
    # splits between the clusters (2 | 4, both halves of 4 slots can hold that), then
    # the cluster of 4 in two
    centres = np.array([[0.0, 0, 0], [1, 0, 0], [10, 0, 0], [11, 0, 0], [12, 0, 0],
                        [13, 0, 0]])[[3, 0, 5, 2, 1, 4]]
    h = bvh.build(centres, centres - 0.5, centres + 0.5)
    x = np.where(h.order >= 0, centres[np.maximum(h.order, 0), 0], np.nan).reshape(2, 4)
    np.testing.assert_array_equal(np.sort(x[0][~np.isnan(x[0])]), [0.0, 1.0])
    np.testing.assert_array_equal(x[1], [10.0, 11.0, 12.0, 13.0])
    assert h.axis[1] == 0 and h.axis[3] == 0  # split along x, where the boxes spread


def test_a_hierarchy_holds_every_primitive_once_and_its_boxes_hold_them():
    rng = np.random.default_rng(1)
    for n in (1, 3, 4, 5, 48, 97, 1000):
        centres = rng.normal(size=(n, 3)) * [5.0, 1.0, 0.1]
        centres[: n // 3] = centres[0]  # many coincident centres
        h = bvh.build(centres, centres - 0.1, centres + 0.2)
        assert sorted(h.order[h.order >= 0].tolist()) == list(range(n))
        assert len(h.order) == h.leaf_size << h.depth and len(h.order) < 2 * max(n, 4)
        again = bvh.build(centres, centres - 0.1, centres + 0.2)
        assert h == again and hash(h) == hash(again)
        lo = jnp.asarray(centres - 0.1)
        hi = jnp.asarray(centres + 0.2)
        box_lo, box_hi = map(np.asarray, bvh.node_boxes(h, lo, hi))
        # every primitive's box lies in its leaf's box and in each of its ancestors'
        slot = np.flatnonzero(h.order >= 0)
        node = h.first_leaf + slot // h.leaf_size
        prim = h.order[slot]
        while (node >= 1).any():
            assert (box_lo[node] <= np.asarray(lo)[prim]).all()
            assert (box_hi[node] >= np.asarray(hi)[prim]).all()
            node = node // 2
            keep = node >= 1
            node, prim = node[keep], prim[keep]
        # a leaf holds at most leaf_size primitives, and one with none has an empty box
        per_leaf = (h.order.reshape(-1, h.leaf_size) >= 0).sum(axis=1)
        assert per_leaf.max() <= h.leaf_size
        empty = h.first_leaf + np.flatnonzero(per_leaf == 0)
        assert (box_lo[empty, 0] > box_hi[empty, 0]).all()


def _rays(scene: dh.Scene, rng) -> tuple[Vec3, Vec3]:
    """Random rays from all around, rays aimed at triangles' corners and edges, and
    rays along triangles' edges (in their planes)."""
    v = np.asarray(scene.triangles.placed_vertices())
    n = 600
    o = rng.uniform(-4.0, 4.0, (n, 3))
    d = rng.normal(size=(n, 3))
    k = rng.integers(0, len(v), 200)
    w = rng.uniform(0.0, 1.0, (200, 1))
    aim = np.concatenate([v[k[:100], 0], w[100:] * v[k[100:], 0] + (1 - w[100:]) * v[k[100:], 1]])
    d[:200] = aim - o[:200]
    e = rng.integers(0, len(v), 100)
    o[200:300] = v[e, 0] - 0.5 * (v[e, 1] - v[e, 0])
    d[200:300] = v[e, 1] - v[e, 0]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return Vec3.of(jnp.asarray(o, jnp.float32)), Vec3.of(jnp.asarray(d, jnp.float32))


def test_nearest_hits_and_shadow_crossings_equal_brute_force(scene, search):
    rng = np.random.default_rng(2)
    o, d = _rays(scene, rng)
    searched = intersect.primitives(scene if search == "kernels" else in_jax(scene))
    brute = intersect.primitives(brute_force(scene))
    mats = shading.object_materials(scene)
    M = len(scene.materials.names)

    @jax.jit
    def find(prims, o, d):
        h = intersect.nearest_hit(prims, o, d)
        t_max = jnp.where(jnp.arange(o.x.shape[0]) % 2 == 0, jnp.inf, 2.0)
        counts = intersect.crossings_by_group(prims, o, d, t_max, mats.material_of, M)
        return h.index, h.t, counts

    index, t, counts = find(searched, o, d)
    index_b, t_b, counts_b = find(brute, o, d)
    hits = np.asarray(index_b) >= 0
    assert 0.3 < hits.mean() < 0.95  # the rays hit and miss
    assert (np.asarray(index_b) >= len(scene.spheres.material) + 1).sum() > 100  # triangles
    index, index_b, t, t_b = map(np.asarray, (index, index_b, t, t_b))
    differ = np.flatnonzero(index != index_b)
    # rays through corners and edges, or along edges through the corners at their
    # ends: which triangle a ray hits there, or whether it grazes past, is decided by
    # rounding, which differs between the two programs. Elsewhere the hits are equal
    assert len(differ) <= 15 and (differ < 300).all()
    v = np.asarray(scene.triangles.placed_vertices(), np.float64)
    first = len(scene.spheres.material) + 1
    o64, d64 = np.asarray(o.array(), np.float64), np.asarray(d.array(), np.float64)
    for k in differ:
        for i, t_i in ((index[k], t[k]), (index_b[k], t_b[k])):
            if i < 0:
                continue
            assert i >= first  # a triangle, not a sphere
            p = o64[k] + d64[k] * t_i
            a, b, c = v[i - first]
            edges = [np.linalg.norm(np.cross(p - x, y - x)) / np.linalg.norm(y - x)
                     for x, y in ((a, b), (b, c), (c, a))]
            assert min(edges) < 1e-4  # on an edge (or at a corner)
    keep = np.setdiff1d(np.arange(len(index)), differ)
    # a grazing ray's root is ill-conditioned: rounding moves it further there
    close = np.isclose(t[keep], t_b[keep], rtol=1e-6, atol=1e-6)
    assert close.mean() > 0.99
    np.testing.assert_allclose(t[keep], t_b[keep], rtol=1e-4, atol=1e-6)
    counts, counts_b = np.asarray(counts), np.asarray(counts_b)
    np.testing.assert_array_equal(counts[:, 300:], counts_b[:, 300:])
    crossed_otherwise = np.flatnonzero((counts != counts_b).any(axis=0))
    if search == "jax":
        assert len(crossed_otherwise) < 30
    # only rays through an edge (or a corner) cross otherwise: whether they cross its
    # two triangles, one or none is rounding, each program's its own
    assert (_edge_distance(o64[crossed_otherwise], d64[crossed_otherwise], v) < 1e-4).all()
    assert np.asarray(counts_b).max() >= 4  # rays cross a material's surfaces many times


def test_a_shadow_ray_stops_after_two_opaque_crossings_and_keeps_the_derivatives(scene):
    # rays from all around through the scene's middle (none aimed at a corner)
    rng = np.random.default_rng(3)
    o = rng.normal(size=(3000, 3))
    o = 6.0 * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = rng.uniform([-2.0, -0.8, -2.5], [2.0, 0.8, 0.5], (3000, 3)) - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o, d = Vec3.of(jnp.asarray(o, jnp.float32)), Vec3.of(jnp.asarray(d, jnp.float32))
    searched, brute = intersect.primitives(scene), intersect.primitives(brute_force(scene))
    mats = shading.object_materials(scene)
    M = len(scene.materials.names)
    names = list(scene.materials.names)
    opaque = jnp.asarray([name in ("matte", "plastic") for name in names])
    x = jnp.asarray([0.0 if name in ("matte", "plastic") else 0.6 + 0.05 * i
                     for i, name in enumerate(names)], jnp.float32)

    def shadow(prims):
        counts = intersect.crossings_by_group(prims, o, d, jnp.full(o.x.shape, jnp.inf),
                                              mats.material_of, M, opaque)

        def S(x):
            return shading.shadow_factor(counts, (x[:, None],))[0]

        return counts, *jax.jvp(S, (x,), (jnp.ones_like(x),))

    counts, S, dS = jax.jit(shadow)(searched)
    counts_b, S_b, dS_b = jax.jit(shadow)(brute)
    counts, counts_b, S, S_b, dS, dS_b = map(np.asarray, (counts, counts_b, S, S_b, dS, dS_b))
    stopped = (counts != counts_b).any(axis=0)
    assert stopped.sum() > 20  # some rays were followed no further
    dark = np.asarray(opaque, float) @ counts
    assert (dark[stopped] >= 2).all()
    np.testing.assert_array_equal(S, S_b)
    np.testing.assert_allclose(dS, dS_b, rtol=1e-6, atol=0)
    assert (dS_b[S_b == 0] != 0).any()  # one opaque crossing


def test_renders_equal_brute_force(scene, render):
    # the derivatives are those of the hit primitive, found either way (the code after
    # the search is the same): forward mode through a hierarchy is the teapot's fit
    # (tests/test_meshes.py, 9,312 triangles searched)
    image, image_b = render(scene), render(brute_force(scene))
    assert float(jnp.std(image_b)) > 0.05
    np.testing.assert_allclose(image, image_b, rtol=1e-5, atol=1e-6)


def test_moved_primitives_are_still_found_without_compiling_again(scene, render):
    rng = np.random.default_rng(4)
    centres = np.asarray(scene.spheres.center)
    moved = scene.replace(spheres=dataclasses.replace(
        scene.spheres, center=jnp.asarray(rng.permutation(centres) + [0.3, 0.0, -0.2],
                                          scene.spheres.center.dtype)))
    moved = moved.set("objects.61.translate", [-1.5, 0.4, 0.6])
    render(scene)
    before = render._cache_size()
    image = render(moved)
    assert render._cache_size() == before
    image_b = render(brute_force(moved))
    np.testing.assert_allclose(image, image_b, rtol=1e-5, atol=1e-6)
    assert np.abs(np.asarray(image) - np.asarray(render(scene))).max() > 0.1


def test_the_kernels_find_the_hits_and_images_the_traversals_in_jax_find(scene, render):
    """On a CPU the searches run as diffhall._search's kernels: the same traversals,
    with the same arithmetic, so the same nearest hits to the bit; shadow rays cross
    otherwise only through edges (XLA rounds its own test of them otherwise in its
    loop), and the images are the same."""
    assert bvh.register_kernels()  # built by the install (setup.py)
    rng = np.random.default_rng(5)
    o, d = _rays(scene, rng)
    mats = shading.object_materials(scene)
    M = len(scene.materials.names)
    opaque = jnp.asarray([name in ("matte", "plastic") for name in scene.materials.names])

    @jax.jit
    def find(prims, o, d):
        h = intersect.nearest_hit(prims, o, d)
        t_max = jnp.where(jnp.arange(o.x.shape[0]) % 2 == 0, jnp.inf, 2.5)
        counts = intersect.crossings_by_group(prims, o, d, t_max, mats.material_of, M, opaque)
        return h.index, h.t, counts

    kernels, in_jax_ = intersect.primitives(scene), intersect.primitives(in_jax(scene))
    assert "diffhall_bvh_nearest" in find.lower(kernels, o, d).as_text()
    assert "diffhall_bvh" not in find.lower(in_jax_, o, d).as_text()
    index, t, counts = map(np.asarray, find(kernels, o, d))
    index_j, t_j, counts_j = map(np.asarray, find(in_jax_, o, d))
    assert (index >= len(scene.spheres.material) + 1).sum() > 100  # triangles hit
    np.testing.assert_array_equal(index, index_j)
    np.testing.assert_array_equal(t, t_j)
    dark, dark_j = (np.asarray(opaque, float) @ c for c in (counts, counts_j))
    # a ray stops after its second opaque crossing, in either at the same one
    np.testing.assert_array_equal(dark >= 2, dark_j >= 2)
    otherwise = np.flatnonzero((counts != counts_j).any(axis=0))
    v = np.asarray(scene.triangles.placed_vertices(), np.float64)
    o64, d64 = np.asarray(o.array(), np.float64), np.asarray(d.array(), np.float64)
    assert (otherwise < 300).all()
    assert (_edge_distance(o64[otherwise], d64[otherwise], v) < 1e-4).all()
    image, image_j = render(scene), render(in_jax(scene))
    assert float(jnp.std(image)) > 0.05
    np.testing.assert_allclose(image, image_j, rtol=1e-6, atol=1e-7)


def test_the_kernels_run_under_vmap_and_in_float64(scene):
    h = scene.spheres.hierarchy
    kernel = intersect._SEARCHED[0][-1]
    prims = intersect.primitives(scene)
    rng = np.random.default_rng(6)
    o = rng.uniform(-4.0, 4.0, (3, 200, 3))
    # aimed near the spheres' centres: most rays hit one
    centres = np.asarray(scene.spheres.center)[rng.integers(0, h.order.max() + 1, (3, 200))]
    d = centres + rng.normal(0.0, 0.2, (3, 200, 3)) - o
    o, d = (jnp.asarray(x, jnp.float32) for x in (o, d / np.linalg.norm(d, axis=-1,
                                                                      keepdims=True)))
    table = intersect._node_table(prims, h, intersect._sphere_rows, np.arange(len(h.order)))

    def nearest(h, table, o, d):
        return bvh.nearest(h, table, 4, intersect._sphere_leaf_roots, o, d, kernel)

    t, i = jax.jit(jax.vmap(lambda o, d: nearest(h, table, o, d)))(o, d)
    t_j, i_j = jax.jit(jax.vmap(lambda o, d: nearest(dataclasses.replace(h, native=False),
                                                     table, o, d)))(o, d)
    assert (np.asarray(i) >= 0).mean() > 0.5
    np.testing.assert_array_equal(i, i_j)
    np.testing.assert_array_equal(t, t_j)
    with jax.enable_x64(True):
        o64, d64, table64 = (jnp.asarray(np.asarray(x), jnp.float64) for x in (o[0], d[0], table))
        t64, i64 = jax.jit(lambda o, d: nearest(h, table64, o, d))(o64, d64)
        t64_j, i64_j = jax.jit(lambda o, d: nearest(dataclasses.replace(h, native=False),
                                                    table64, o, d))(o64, d64)
        assert t64.dtype == jnp.float64
        np.testing.assert_array_equal(i64, i64_j)
        np.testing.assert_array_equal(t64, t64_j)


def test_rays_that_do_not_exist_are_not_searched_and_hit_nothing(scene):
    # the tree's rays below a miss or a total internal reflection: both ways of
    # searching find nothing for them (their nearest hit with live False, their shadow
    # rays' crossings with t_max 0) and what they find for the others is unchanged
    h = scene.spheres.hierarchy
    kernel = intersect._SEARCHED[0][-1]
    prims = intersect.primitives(scene)
    rng = np.random.default_rng(8)
    o = rng.uniform(-4.0, 4.0, (300, 3))
    centres = np.asarray(scene.spheres.center)[rng.integers(0, h.order.max() + 1, 300)]
    d = centres + rng.normal(0.0, 0.2, (300, 3)) - o
    o, d = (jnp.asarray(x, jnp.float32) for x in (o, d / np.linalg.norm(d, axis=-1,
                                                                      keepdims=True)))
    live = jnp.asarray(rng.uniform(size=300) < 0.5)
    t_max = jnp.where(live, 5.0, 0.0).astype(jnp.float32)
    ids = np.arange(len(h.order))
    table = intersect._node_table(prims, h, intersect._sphere_rows, ids)
    groups = intersect._node_table(prims, h, intersect._sphere_rows, ids % 3)
    opaque = jnp.asarray([0.0, 1.0, 0.0], jnp.float32)
    found = {}
    for way in (h, dataclasses.replace(h, native=False)):
        found[way.native] = jax.jit(lambda o, d, live, t_max, way=way: (
            bvh.nearest(way, table, 4, intersect._sphere_leaf_roots, o, d, kernel),
            bvh.nearest(way, table, 4, intersect._sphere_leaf_roots, o, d, kernel, live),
            bvh.crossings(way, groups, 4, intersect._sphere_leaf_crossings, o, d, t_max, 3,
                          opaque, kernel)))(o, d, live, t_max)
    for (t_all, i_all), (t, i), counts in found.values():
        assert (np.asarray(i_all)[np.asarray(live)] >= 0).mean() > 0.5
        np.testing.assert_array_equal(i, np.where(live, i_all, -1))
        np.testing.assert_array_equal(t, np.where(live, t_all, np.inf))
        assert np.all(np.asarray(counts)[~np.asarray(live)] == 0.0)
        assert np.asarray(counts)[np.asarray(live)].sum() > 0
    # the nearest hits are the same to the bit (crossings may differ on grazing rays)
    for a, b in zip(jax.tree.leaves(found[True][:2]), jax.tree.leaves(found[False][:2])):
        np.testing.assert_array_equal(a, b)


def test_loss_and_grad_through_searched_primitives_matches_central_differences(scene):
    """loss_and_grad's reverse pass reads the node tables made once for the render
    (both scans search through them) and differentiates the primitives found: its
    gradient of the materials' k_dr and of the meshes' placement, along a random
    direction, against float64 central differences of the loss."""
    import equinox as eqx

    with jax.enable_x64(True):
        s = jax.tree.map(lambda x: x.astype(jnp.float64)
                         if jnp.issubdtype(x.dtype, jnp.floating) else x, scene)
        assert bvh.native(s.triangles.hierarchy, intersect._SEARCHED[1][-1])
        target = dh.render(s.set("materials.plastic.k_dr", 0.5)) + 0.01
        loss, grad = dh.loss_and_grad(s, target, wrt=lambda s: (s.materials, s.triangles))
        rng = np.random.default_rng(7)
        d_k = jnp.asarray(rng.normal(size=s.materials.k_dr.shape))
        d_t = jnp.asarray(rng.normal(size=s.triangles.translate.shape))

        def loss_at(h_k, h_t):
            moved = eqx.tree_at(lambda s: (s.materials.k_dr, s.triangles.translate), s,
                                (s.materials.k_dr + h_k * d_k,
                                 s.triangles.translate + h_t * d_t))
            return float(jnp.mean((dh.render(moved) - target) ** 2))

        h = 1e-5
        assert float(loss) == pytest.approx(loss_at(0.0, 0.0), rel=1e-12)
        slope_k = float(jnp.sum(grad[0].k_dr * d_k))
        slope_t = float(jnp.sum(grad[1].translate * d_t))
        assert abs(slope_t) > 1e-5  # the placement reaches the loss
        assert slope_k == pytest.approx((loss_at(h, 0.0) - loss_at(-h, 0.0)) / (2 * h), rel=1e-5)
        assert slope_t == pytest.approx((loss_at(0.0, h) - loss_at(0.0, -h)) / (2 * h), rel=1e-4)
