"""Ray–primitive intersection: nearest hits and shadow-ray crossings.

Rays are a batch of ``Vec3`` (one array per component, see :mod:`diffhall.vec`);
primitives are few and their number static, so each ray is tested against each
of them in an unrolled loop (brute force) that XLA fuses into one pass over the
rays. A miss is ``inf`` in the comparisons, never a Python ``if``; the values
that flow on are guarded so that misses stay finite.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, Bool, Float, Int

from .fusion_barrier import fusion_barrier
from .safe import dot, safe_div, safe_normalize, safe_sqrt
from .vec import Vec3, select

# Secondary and shadow rays start this far off the surface (docs/model.md).
RAY_OFFSET = 1e-4


@dataclasses.dataclass
class Primitive:
    """One sphere (``center``, ``radius``) or plane (``point``, unit outward ``normal``)."""

    is_sphere: bool
    center: Vec3 | None = None  # a sphere's centre (scalar components)
    radius: Array | None = None  # a sphere's radius
    point: Vec3 | None = None  # a point on a plane
    normal: Vec3 | None = None  # a plane's unit outward normal


def primitives(scene) -> list[Primitive]:
    """The scene's primitives in object order: spheres first, then planes."""
    out = [Primitive(True, center=Vec3.of(c), radius=r)
           for c, r in zip(scene.spheres.center, scene.spheres.radius)]
    out += [Primitive(False, point=Vec3.of(p), normal=safe_normalize(Vec3.of(n)))
            for p, n in zip(scene.planes.point, scene.planes.normal)]
    return out


def sphere_roots(o: Vec3, d: Vec3, center: Vec3, radius: Array) -> tuple[Array, Array, Array]:
    """Both roots t0 <= t1 of |o + t d - c| = r for unit d, and whether they exist."""
    oc = o - center
    b = dot(oc, d)
    c = dot(oc, oc) - radius**2
    disc = b * b - c
    s = safe_sqrt(disc)
    return -b - s, -b + s, disc >= 0


def plane_root(o: Vec3, d: Vec3, point: Vec3, normal: Vec3) -> tuple[Array, Array]:
    """The root t of (o + t d - p)·n = 0, and whether it exists (d not parallel)."""
    denom = dot(d, normal)
    return safe_div(dot(point - o, normal), denom), denom != 0


def first_root(prim: Primitive, o: Vec3, d: Vec3) -> tuple[Array, Array]:
    """The nearest root at t > 0 of one primitive (a sphere's far side from inside)."""
    if prim.is_sphere:
        t0, t1, ok = sphere_roots(o, d, prim.center, prim.radius)
        # the near root if it lies ahead, else the far one (a ray inside the sphere)
        t = jnp.where(t0 > 0, t0, t1)
    else:
        t, ok = plane_root(o, d, prim.point, prim.normal)
    return t, ok & (t > 0)


@dataclasses.dataclass
class Hit:
    """The nearest hit of each ray."""

    hit: Bool[Array, " N"]  # the ray hit something
    t: Float[Array, " N"]  # distance to the hit; 0 where it missed
    index: Int[Array, " N"]  # which object was hit (-1 where it missed)
    P: Vec3  # hit point (the origin where it missed)
    N_out: Vec3  # outward unit normal at P (0 where it missed)


def nearest_hit(prims: list[Primitive], o: Vec3, d: Vec3) -> Hit:
    """The nearest surface at t > 0 along each ray (spheres seen from inside included).

    Which object is nearest has no derivative; t's derivative is that of the hit
    object's root alone (:func:`_hit_distance`), and the normal is formed once from
    the hit object's parameters, not per object and then selected."""
    stop = jax.lax.stop_gradient
    t_best = jnp.full(jnp.broadcast_shapes(*(a.shape for a in (*o, *d))), jnp.inf,
                      dtype=jnp.result_type(o.x, d.x))
    index = jnp.full(t_best.shape, -1)
    for k, prim in enumerate(prims):
        t, ok = first_root(_stopped(prim), stop(o), stop(d))
        # strict: on a tie the first object keeps the hit
        closer = ok & (t < t_best)
        t_best = jnp.where(closer, t, t_best)
        index = jnp.where(closer, k, index)
    hit = index >= 0
    # stored: the tangents below read them, and XLA would otherwise repeat the whole
    # search in each tangent's loop (for every row of jacfwd's batched tangents)
    index, t_best = fusion_barrier((index.astype(t_best.dtype), jnp.where(hit, t_best, 0.0)),
                                   jnp.zeros_like(t_best) + d.x)
    index = index.astype(int)
    at = hit_parameters(prims, index, t_best.dtype)
    t = _hit_distance(tuple(p.is_sphere for p in prims), t_best, index, o, d, at)
    P = o + d * t
    centre, _, _, normal = at
    N_out = normal
    on_sphere = any_object(index, [p.is_sphere for p in prims])
    if on_sphere is not None:
        N_out = select(on_sphere, safe_normalize(P - centre), N_out)
    return Hit(hit, t, index, P, N_out)


def _stopped(prim: Primitive) -> Primitive:
    return Primitive(prim.is_sphere, **{
        f: jax.lax.stop_gradient(getattr(prim, f))
        for f in ("center", "radius", "point", "normal") if getattr(prim, f) is not None})


def any_object(index: Array, flags: list[bool]) -> Array | None:
    """Whether each ray hit an object whose static flag is set (None: no object has it)."""
    if not any(flags):
        return None
    out = jnp.zeros(index.shape, bool)
    for k, flag in enumerate(flags):
        if flag:
            out = out | (index == k)
    return out


def hit_parameters(prims: list[Primitive], index: Array, dtype
                   ) -> tuple[Vec3, Array, Vec3, Vec3]:
    """Per ray, the parameters of the object it hit: a sphere's centre and radius, a
    plane's point and normal (zeros for the other kind and where the ray missed)."""
    zero = jnp.zeros(index.shape, dtype)
    zeros = Vec3(zero, zero, zero)
    centre, radius, point, normal = zeros, zero, zeros, zeros
    for k, prim in enumerate(prims):
        on = index == k
        if prim.is_sphere:
            centre = select(on, prim.center, centre)
            radius = jnp.where(on, prim.radius, radius)
        else:
            point = select(on, prim.point, point)
            normal = select(on, prim.normal, normal)
    return centre, radius, point, normal


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _hit_distance(kinds: tuple[bool, ...], t: Array, index: Array, o: Vec3, d: Vec3,
                  at: tuple) -> Array:
    """The distance ``t`` to each ray's nearest hit (0 where it missed), found by
    testing every object, given as is; its JVP is that of the hit object's root,
    from ``at`` = :func:`hit_parameters` (the other objects' roots have none)."""
    return t


def _hit_distance_jvp(kinds, primals, tangents):
    t, index, o, d, at = primals
    _, _, do, dd, dat = tangents

    def root(o, d, at):
        centre, radius, point, normal = at
        t_sphere = t_plane = jnp.zeros_like(t)
        if any(kinds):
            t0, t1, _ = sphere_roots(o, d, centre, radius)
            t_sphere = jnp.where(t0 > 0, t0, t1)
        if not all(kinds):
            t_plane, _ = plane_root(o, d, point, normal)
        on_sphere = any_object(index, list(kinds))
        root_t = t_plane if on_sphere is None else jnp.where(on_sphere, t_sphere, t_plane)
        return jnp.where(index >= 0, root_t, 0.0)

    # root is elementwise over the rays, so its VJP of ones is each ray's partial
    # derivatives: stored once, tangents (jacfwd's batched ones too) are combined with
    # them by multiply-adds instead of re-deriving the roots per tangent
    _, pullback = jax.vjp(root, o, d, at)
    partials = fusion_barrier(pullback(jnp.ones_like(t)), t)
    terms = [g * x for g, x in zip(jax.tree.leaves(partials), jax.tree.leaves((do, dd, dat)))
             if not isinstance(x, SymbolicZero)]
    # the primal through _hit_distance again, so that outer derivatives (nested jvp,
    # Hessians) reach its rule too: t itself, a stopped search, has none
    return (_hit_distance(kinds, t, index, o, d, at),
            sum(terms) if terms else jnp.zeros_like(t))


_hit_distance.defjvp(_hit_distance_jvp, symbolic_zeros=True)


def by_object(index: Int[Array, " N"], values: Float[Array, " O"]) -> Float[Array, " N"]:
    """values[index] per ray, 0 where index is -1 (a miss).

    A chain of ``where``s over the few objects: it fuses into the loop over the rays
    (a gather or a one-hot matmul is a kernel of its own on the CPU), and its
    derivative is a sum per object, not a scatter.
    """
    out = jnp.zeros(index.shape, values.dtype)
    for k in range(values.shape[0]):
        out = jnp.where(index == k, values[k], out)
    return out


def crossings(prim: Primitive, o: Vec3, d: Vec3, t_max: Array) -> tuple[Array, ...]:
    """The masks of one primitive's surface crossings strictly between 0 and t_max.

    A sphere gives two masks (entry and exit), a plane one. ``t_max`` may be inf.
    """
    if prim.is_sphere:
        t0, t1, ok = sphere_roots(o, d, prim.center, prim.radius)
        # a tangent ray (disc = 0) touches without crossing
        ok = ok & (t1 > t0)
        return (ok & (t0 > 0) & (t0 < t_max), ok & (t1 > 0) & (t1 < t_max))
    t, ok = plane_root(o, d, prim.point, prim.normal)
    return (ok & (t > 0) & (t < t_max),)


def offset_origin(P: Vec3, N: Vec3, towards: Vec3) -> Vec3:
    """P moved RAY_OFFSET along ±N, to the side of ``towards`` (a direction)."""
    side = jnp.sign(dot(N, towards))
    return P + N * (RAY_OFFSET * side)
