"""The renderer's internal layout: ``Vec3`` arithmetic, ``fusion_barrier`` (exact in
value and in both derivative modes) and the depth-first schedule of the ray tree."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffhall.fusion_barrier import fusion_barrier
from diffhall.ray_tree import TERMS, tree_schedule
from diffhall.safe import dot, safe_normalize
from diffhall.vec import Vec3, cross, select

RNG = np.random.default_rng(7)


def test_vec3_matches_array_arithmetic():
    a, b = RNG.normal(size=(5, 3)).astype(np.float32), RNG.normal(size=(5, 3))
    b = b.astype(np.float32)
    k = RNG.normal(size=5).astype(np.float32)
    va, vb = Vec3.of(a), Vec3.of(b)
    np.testing.assert_allclose((va + vb).array(), a + b)
    np.testing.assert_allclose((va - vb).array(), a - b)
    np.testing.assert_allclose((-va).array(), -a)
    np.testing.assert_allclose((va * k).array(), a * k[:, None], rtol=1e-6)
    np.testing.assert_allclose((k * va).array(), a * k[:, None], rtol=1e-6)
    np.testing.assert_allclose((va / 2.0).array(), a / 2.0)
    np.testing.assert_allclose(dot(va, vb), np.sum(a * b, axis=-1), rtol=1e-5)
    np.testing.assert_allclose(dot(jnp.asarray(a), jnp.asarray(b))[:, 0],
                               np.sum(a * b, axis=-1), rtol=1e-5)
    np.testing.assert_allclose(cross(va, vb).array(), np.cross(a, b), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(safe_normalize(va).array(),
                               a / np.linalg.norm(a, axis=-1, keepdims=True), rtol=1e-5)
    pick = np.array([True, False, True, False, True])
    np.testing.assert_array_equal(select(pick, va, vb).array(), np.where(pick[:, None], a, b))
    # broadcasting a per-object constant against per-ray components
    c = Vec3.of(jnp.asarray([1.0, 2.0, 3.0]))
    np.testing.assert_allclose((va - c).array(), a - np.array([1.0, 2.0, 3.0]), rtol=1e-6)


def _f(x, y, tangents=True):
    a, b = fusion_barrier((jnp.sin(x) * y, jnp.where(x > 0, jnp.inf, x)), x, tangents)
    return a + jnp.where(jnp.isfinite(b), b, 0.0)


@pytest.mark.parametrize("tangents", [True, False])
def test_fusion_barrier_is_exact_in_value_and_derivatives(tangents):
    """Values stored with their tangents, or with tangents passed through."""
    f = functools.partial(_f, tangents=tangents)
    x = jnp.asarray(RNG.normal(size=8), jnp.float32)
    y = jnp.asarray(RNG.normal(size=8), jnp.float32)
    plain = jnp.sin(x) * y + jnp.where(x > 0, 0.0, x)
    np.testing.assert_array_equal(f(x, y), plain)
    stored = fusion_barrier({"v": x * y, "mask": x > 0}, y, tangents)
    np.testing.assert_array_equal(stored["v"], x * y)
    np.testing.assert_array_equal(stored["mask"], x > 0)

    def loss(f):
        return lambda x, y: jnp.sum(f(x, y) ** 2)

    reference = lambda x, y: jnp.sin(x) * y + jnp.where(x > 0, 0.0, x)  # noqa: E731
    for argnum in (0, 1):
        g = jax.grad(loss(f), argnum)(x, y)
        assert np.all(np.isfinite(g))  # the inf inside fusion_barrier gives no NaN
        np.testing.assert_allclose(g, jax.grad(loss(reference), argnum)(x, y), rtol=1e-6)
    # forward mode batched over several directions, as jacfwd does
    J = jax.jacfwd(f, argnums=(0, 1))(x, y)
    J_ref = jax.jacfwd(reference, argnums=(0, 1))(x, y)
    for a, b in zip(J, J_ref):
        assert np.all(np.isfinite(a))
        np.testing.assert_allclose(a, b, rtol=1e-6)
    # a leaf without a derivative (a symbolic zero tangent) next to one with
    def partly(x):
        a, b = fusion_barrier((jax.lax.stop_gradient(x) * 2.0, x * 3.0), x, tangents)
        return a + b

    np.testing.assert_allclose(jax.jacfwd(partly)(x), 3.0 * np.eye(8), rtol=1e-6)
    np.testing.assert_allclose(jax.grad(lambda x: jnp.sum(partly(x)))(x), 3.0, rtol=1e-6)
    # and reverse over forward (a Hessian-vector product) still transposes
    hvp = jax.grad(lambda x: jnp.vdot(jax.jvp(lambda x: f(x, y), (x,), (y,))[1], y))(x)
    hvp_ref = jax.grad(lambda x: jnp.vdot(jax.jvp(lambda x: reference(x, y), (x,), (y,))[1],
                                          y))(x)
    np.testing.assert_allclose(hvp, hvp_ref, rtol=1e-5, atol=1e-6)


def test_fusion_barrier_forward_mode_only_is_exact_in_forward_mode_and_refuses_reverse():
    """Traced inside fusion_barrier.forward_mode_only(), tangents are stored by a division that is
    not linear in them: jvp and jacfwd (also nested) are exact, and reverse mode fails
    to transpose rather than giving a wrong gradient."""
    from diffhall.fusion_barrier import forward_mode_only, is_forward_mode_only

    x = jnp.asarray(RNG.normal(size=8), jnp.float32)
    y = jnp.asarray(RNG.normal(size=8), jnp.float32)
    reference = lambda x, y: jnp.sin(x) * y + jnp.where(x > 0, 0.0, x)  # noqa: E731
    assert not is_forward_mode_only()
    with forward_mode_only():
        assert is_forward_mode_only()
        np.testing.assert_array_equal(_f(x, y), reference(x, y))
        for a, b in zip(jax.jacfwd(_f, argnums=(0, 1))(x, y),
                        jax.jacfwd(reference, argnums=(0, 1))(x, y)):
            np.testing.assert_allclose(a, b, rtol=1e-6)
        second = jax.jvp(lambda x: jax.jvp(lambda x: _f(x, y), (x,), (y,))[1], (x,), (y,))[1]
        want = jax.jvp(lambda x: jax.jvp(lambda x: reference(x, y), (x,), (y,))[1], (x,),
                       (y,))[1]
        np.testing.assert_allclose(second, want, rtol=1e-5, atol=1e-6)
        with pytest.raises(Exception, match="transposed"):
            jax.grad(lambda x: jnp.sum(_f(x, y)))(x)
    assert not is_forward_mode_only()
    g = jax.grad(lambda x: jnp.sum(_f(x, y)))(x)  # outside, reverse mode works again
    np.testing.assert_allclose(g, jax.grad(lambda x: jnp.sum(reference(x, y)))(x), rtol=1e-6)


@pytest.mark.parametrize("depth", [0, 1, 2, 3, 5])
def test_schedule_traces_every_node_once_from_its_parents_record(depth):
    """Play the schedule on a stack of labels: every node of the full tree is traced
    once, after its parent, reading the record its parent wrote, in pre-order."""
    sched = tree_schedule(depth)
    n_nodes = 2 ** (depth + 1) - 1
    assert len(sched["kind"]) == n_nodes
    stack = [None] * (depth + 2)
    stack_top = ("root", 0)  # (path from the root, level)
    seen = []
    current = stack_top
    for q in range(n_nodes):
        path, level = current
        seen.append(path)
        expected_kind = 0 if q == 0 else (1 if path.endswith("r") else 2)
        assert sched["kind"][q] == expected_kind
        # the node's whole colour goes to the first-hit term of its root child
        row = sched["to_term"][q]
        if q == 0:
            assert row[:4].sum() == 4 and row[6].sum() == 1
        else:
            term = TERMS.index("reflection_from_surfaces" if path[4] == "r"
                               else "transmission_from_surfaces")
            assert np.all(row[term] == 1) and row.sum() == row.shape[1]
        slot_r, slot_t = sched["slots"][q]
        if level < depth:
            stack[slot_r] = (path + "r", level + 1)
            stack[slot_t] = (path + "t", level + 1)
        else:
            assert slot_r == slot_t == depth + 1  # the dummy slot, never read
        current = stack[sched["next"][q]]
    assert len(set(seen)) == n_nodes
    # pre-order: each node comes after its parent, the reflected subtree first
    assert seen == sorted(seen, key=lambda p: p.replace("r", "0").replace("t", "1"))
    # the slots of reverse_pass.trace_image_vjp, one per node: a node's children are the nodes its
    # reflected and transmitted rays are traced at, a leaf's the slot after the nodes
    children = sched["children"]
    assert children.shape == (n_nodes, 2)
    for q, path in enumerate(seen):
        if len(path) - len("root") < depth:
            assert [seen[c] for c in children[q]] == [path + "r", path + "t"]
        else:
            assert list(children[q]) == [n_nodes, n_nodes]


def _specular_points(n_random: int = 400):
    """Random points plus the degenerate ones: L + V = 0, beta = 1, N·H <= 0, grazing
    N·L = 0, huge and zero exponents, beta below and above 1."""
    rng = np.random.default_rng(11)
    unit = lambda a: a / np.linalg.norm(a, axis=-1, keepdims=True)  # noqa: E731
    N = unit(rng.normal(size=(n_random, 3)))
    L = unit(rng.normal(size=(n_random, 3)))
    V = unit(rng.normal(size=(n_random, 3)))
    n = rng.uniform(0.0, 300.0, n_random)
    n_t = rng.uniform(0.0, 300.0, n_random)
    beta = rng.uniform(0.5, 2.0, n_random)
    z = np.array([0.0, 0.0, 1.0])
    extra = [  # N, L, V, n, n_t, beta
        (z, [0.0, 0.6, 0.8], [0.0, -0.6, -0.8], 10.0, 10.0, 1.5),  # L + V = 0
        (z, [0.0, 0.6, -0.8], [0.0, 0.3, 0.9539392], 10.0, 10.0, 1.0),  # beta = 1
        (z, [1.0, 0.0, 0.0], [0.0, 0.6, 0.8], 10.0, 10.0, 1.3),  # grazing N·L = 0
        (z, [0.6, 0.0, 0.8], [0.6, 0.0, 0.8], 0.0, 0.0, 0.7),  # n = 0, on the mirror
        (z, [0.6, 0.0, 0.8], [-0.6, 0.0, 0.8], 1e9, 1e9, 1.2),  # huge exponents
        (z, [0.0, 0.6, -0.8], [0.0, -0.6, 0.8], 40.0, 40.0, 0.8),  # D = V, beta < 1
        (z, [0.0, 0.28, -0.96], [0.0, -0.2, 0.9797959], 40.0, 5.0, 1.5),  # through
    ]
    cols = [np.concatenate([a, np.asarray([e[i] for e in extra], float).reshape(
        len(extra), *a.shape[1:])]) for i, a in enumerate((N, L, V, n, n_t, beta))]
    return cols


def _plain_specular_factors(N, L, V, n, n_t, beta):
    from diffhall import hall

    return (hall.specular_reflection(1.0, 1.0, 1.0, 1.0, N, L, V, n),
            hall.specular_transmission(1.0, 1.0, 1.0, 1.0, N, L, V, n_t, beta))


def test_specular_factors_hand_written_jvp_equals_jax():
    """shading.specular_factors' JVP is derived by hand: in float64 it equals JAX's own
    derivative of the hall functions, in value, forward and reverse mode, at random
    and at degenerate points (every one finite)."""
    from diffhall.shading import specular_factors

    with jax.enable_x64(True), jax.debug_nans(True):
        N, L, V, n, n_t, beta = (jnp.asarray(c) for c in _specular_points())
        args = (Vec3.of(N), Vec3.of(L), Vec3.of(V), n, n_t, beta)
        rng = np.random.default_rng(3)
        tangents = tuple(jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape)), a)
                         for a in args)
        mine, d_mine = jax.jvp(specular_factors, args, tangents)
        want, d_want = jax.jvp(_plain_specular_factors, args, tangents)
        for a, b in zip((*mine, *d_mine), (*want, *d_want)):
            assert bool(jnp.all(jnp.isfinite(a)))
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(b))))
        assert float(jnp.max(jnp.abs(d_want[0]))) > 1 and float(jnp.max(jnp.abs(d_want[1]))) > 1
        ct = (jnp.asarray(rng.normal(size=n.shape)), jnp.asarray(rng.normal(size=n.shape)))
        grads = jax.vjp(specular_factors, *args)[1](ct)
        want_grads = jax.vjp(_plain_specular_factors, *args)[1](ct)
        for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(want_grads)):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(b))))
        more = tuple(jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape)), a)
                     for a in args)

        def second(f):  # nested jvp: the second directional derivative
            return jax.jvp(lambda *a: jax.jvp(f, a, tangents)[1], args, more)[1]

        for a, b in zip(second(specular_factors), second(_plain_specular_factors)):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(b))))


def _plain_nearest_hit(prims, o, d):
    """intersect.nearest_hit as JAX would differentiate it unaided: every object's root
    and normal differentiated, then selected."""
    from diffhall.intersect import first_roots

    t_all = first_roots(prims, o, d)
    t_best = jnp.full(o.x.shape, jnp.inf)
    index = jnp.full(t_best.shape, -1)
    for k in range(prims.n_objects):
        t = t_all[..., k]
        closer = t < t_best
        t_best, index = jnp.where(closer, t, t_best), jnp.where(closer, k, index)
    t = jnp.where(index >= 0, t_best, 0.0)
    P = o + d * t
    N_out = Vec3(*(jnp.zeros_like(t),) * 3)
    for k in range(prims.n_objects):
        if k < prims.n_spheres:
            normal = safe_normalize(P - Vec3(*(c[k] for c in prims.center)))
        else:
            normal = Vec3(*(n[k - prims.n_spheres] for n in prims.normal))
        N_out = select(index == k, normal, N_out)
    return index, t, P, N_out


def test_nearest_hit_derivative_is_the_hit_objects_alone():
    """nearest_hit differentiates only the hit object's root (a custom JVP from stored
    per-ray partials) and forms the normal once: in float64 its values and both
    derivative modes equal JAX's derivative of the plain where-chain over every object,
    for rays that hit spheres from outside and inside, the plane, and nothing."""
    from diffhall.intersect import make_primitives, nearest_hit

    def prims_of(g):
        return make_primitives(jnp.stack([g["c0"], g["c1"]]), jnp.stack([g["r0"], g["r1"]]),
                               g["p"][None], g["n"][None])

    def outputs(hit_fn):
        def f(o, d, g):
            h = hit_fn(prims_of(g), Vec3.of(o), safe_normalize(Vec3.of(d)))
            index, t, P, N = h if type(h) is tuple else (h.index, h.t, h.P, h.N_out)
            return index.astype(t.dtype), t, P.array(), N.array()
        return f

    with jax.enable_x64(True), jax.debug_nans(True):
        rng = np.random.default_rng(11)
        n_rays = 400
        o = jnp.asarray(rng.uniform(-3, 3, size=(n_rays, 3)))
        o = o.at[:40].set(jnp.asarray([0.2, 0.1, -0.1]))  # inside sphere 0
        d = jnp.asarray(rng.normal(size=(n_rays, 3)))
        g = {k: jnp.asarray(v) for k, v in dict(
            c0=[0.0, 0.0, 0.0], r0=1.0, c1=[1.5, 1.0, 0.5], r1=0.7, p=[0.0, -1.2, 0.0],
            n=[0.1, 1.0, 0.05]).items()}
        args = (o, d, g)
        tangents = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=jnp.shape(a))), args)
        mine, d_mine = jax.jvp(outputs(nearest_hit), args, tangents)
        want, d_want = jax.jvp(outputs(_plain_nearest_hit), args, tangents)
        index = np.asarray(want[0])
        assert {-1, 0, 1, 2} <= set(index.tolist())  # misses, both spheres and the plane
        for a, b in zip((*mine, *d_mine), (*want, *d_want)):
            assert bool(jnp.all(jnp.isfinite(a)))
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(b))))
        assert float(jnp.max(jnp.abs(d_want[1]))) > 1
        ct = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape)), want)
        grads = jax.vjp(outputs(nearest_hit), *args)[1](ct)
        want_grads = jax.vjp(outputs(_plain_nearest_hit), *args)[1](ct)
        for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(want_grads)):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(b))))
        # second order (nested jvp, as in Hessians): the outer derivative must reach the
        # custom rule's primal too
        more = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=jnp.shape(a))), args)

        def second(hit_fn):
            return jax.jvp(lambda *a: jax.jvp(outputs(hit_fn), a, tangents)[1], args, more)[1]

        mine, want = second(nearest_hit), second(_plain_nearest_hit)
        assert float(jnp.max(jnp.abs(want[1]))) > 1
        for a, b in zip(mine[1:], want[1:]):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(b))))
