"""Ray–primitive intersection: nearest hits and shadow-ray crossings.

Rays are a batch of ``Vec3`` (one array per component, see :mod:`diffhall.vec`);
primitives are data, :class:`Primitives`: one array per field over all primitives of
a kind. Each ray is tested against every primitive at once, as arrays of shape
(rays, objects) (brute force; the compiled program is the same for any number of
objects), and each ray's hit object's fields are gathered by its index. A miss is
``inf`` in the comparisons, never a Python ``if``; the values that flow on are
guarded so that misses stay finite.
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
class Primitives:
    """Every sphere and plane of a scene, as arrays (components of shape (S,) or (P,)).

    Objects are numbered spheres first, then planes: object k < S is sphere k, object
    S + j plane j."""

    center: Vec3  # the spheres' centres
    radius: Array  # the spheres' radii (S,)
    point: Vec3  # a point on each plane
    normal: Vec3  # the planes' unit outward normals
    u_axis: Vec3  # the direction of an image texture's u on each plane

    @property
    def n_spheres(self) -> int:
        """S, the number of spheres."""
        return self.radius.shape[0]

    @property
    def n_objects(self) -> int:
        """The number of objects, spheres and planes."""
        return self.radius.shape[0] + self.point.x.shape[0]


jax.tree_util.register_dataclass(
    Primitives, data_fields=["center", "radius", "point", "normal", "u_axis"], meta_fields=[])


def make_primitives(center, radius, point, normal, u_axis=None) -> Primitives:
    """:class:`Primitives` from arrays (S, 3), (S,), (P, 3), (P, 3) and (P, 3); the
    normals are normalised here."""
    point = jnp.asarray(point)
    u_axis = jnp.zeros_like(point) if u_axis is None else u_axis
    return Primitives(Vec3.of(center), jnp.asarray(radius), Vec3.of(point),
                      safe_normalize(Vec3.of(normal)), Vec3.of(u_axis))


def primitives(scene) -> Primitives:
    """The scene's primitives in object order: spheres first, then planes."""
    return make_primitives(scene.spheres.center, scene.spheres.radius, scene.planes.point,
                           scene.planes.normal, scene.planes.u_axis)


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


def _against_objects(v: Vec3) -> Vec3:
    """Rays' vectors with a trailing axis that broadcasts against the objects'."""
    return Vec3(v.x[..., None], v.y[..., None], v.z[..., None])


def _first_roots_by_kind(prims: Primitives, o: Vec3, d: Vec3) -> tuple[Array, Array]:
    """Every sphere's and every plane's nearest root at t > 0 along each ray (a
    sphere's far side from inside), inf where there is none: arrays (..., S) and
    (..., P). An empty kind has one column of inf."""
    o, d = _against_objects(o), _against_objects(d)
    t0, t1, ok = sphere_roots(o, d, prims.center, prims.radius)
    # the near root if it lies ahead, else the far one (a ray inside the sphere)
    t_sphere = jnp.where(t0 > 0, t0, t1)
    t_sphere = jnp.where(ok & (t_sphere > 0), t_sphere, jnp.inf)
    t_plane, ok = plane_root(o, d, prims.point, prims.normal)
    t_plane = jnp.where(ok & (t_plane > 0), t_plane, jnp.inf)
    shape = jnp.broadcast_shapes(t_sphere.shape[:-1], t_plane.shape[:-1])
    return tuple(jnp.full((*shape, 1), jnp.inf, t.dtype) if t.shape[-1] == 0 else t
                 for t in (t_sphere, t_plane))


def first_roots(prims: Primitives, o: Vec3, d: Vec3) -> Array:
    """Every object's nearest root at t > 0 along each ray, inf where there is none:
    an array (..., objects), spheres then planes."""
    t_sphere, t_plane = _first_roots_by_kind(prims, o, d)
    return _concat(t_sphere[..., :prims.n_spheres],
                   t_plane[..., :prims.n_objects - prims.n_spheres])


def _concat(spheres: Array, planes: Array) -> Array:
    """Per-object arrays of the spheres and of the planes side by side (..., objects)."""
    shape = jnp.broadcast_shapes(spheres.shape[:-1], planes.shape[:-1])
    return jnp.concatenate([jnp.broadcast_to(spheres, (*shape, spheres.shape[-1])),
                            jnp.broadcast_to(planes, (*shape, planes.shape[-1]))], axis=-1)


@dataclasses.dataclass
class Hit:
    """The nearest hit of each ray."""

    hit: Bool[Array, " N"]  # the ray hit something
    t: Float[Array, " N"]  # distance to the hit; 0 where it missed
    index: Int[Array, " N"]  # which object was hit (-1 where it missed)
    P: Vec3  # hit point (the origin where it missed)
    N_out: Vec3  # outward unit normal at P (0 where it missed)
    at: HitParameters  # the hit object's parameters


@dataclasses.dataclass
class HitParameters:
    """Per ray, the parameters of the object it hit (:func:`hit_parameters`)."""

    center: Vec3  # a sphere's centre
    radius: Array  # a sphere's radius
    point: Vec3  # a plane's point
    normal: Vec3  # a plane's unit outward normal
    u_axis: Vec3  # a plane's texture u axis


jax.tree_util.register_dataclass(
    HitParameters, data_fields=["center", "radius", "point", "normal", "u_axis"],
    meta_fields=[])


def nearest_hit(prims: Primitives, o: Vec3, d: Vec3) -> Hit:
    """The nearest surface at t > 0 along each ray (spheres seen from inside included).

    Which object is nearest has no derivative; t's derivative is that of the hit
    object's root alone (:func:`_hit_distance`), and the normal is formed once from
    the hit object's parameters, not per object and then selected."""
    stop = jax.lax.stop_gradient
    t_sphere, t_plane = _first_roots_by_kind(stop(prims), stop(o), stop(d))
    # per kind, the nearest root and its object; argmin takes the first of equal
    # roots, and spheres come first: on a tie the first object keeps the hit
    best_sphere, best_plane = jnp.min(t_sphere, axis=-1), jnp.min(t_plane, axis=-1)
    t_best = jnp.minimum(best_sphere, best_plane)
    hit = t_best < jnp.inf
    index = jnp.where(best_sphere <= best_plane, jnp.argmin(t_sphere, axis=-1),
                      prims.n_spheres + jnp.argmin(t_plane, axis=-1))
    index = jnp.where(hit, index, -1)
    # stored: the tangents below read them, and XLA would otherwise repeat the whole
    # search in each tangent's loop (for every row of jacfwd's batched tangents)
    index, t_best = fusion_barrier((index.astype(t_best.dtype), jnp.where(hit, t_best, 0.0)),
                                   jnp.zeros_like(t_best) + d.x)
    index = index.astype(int)
    at = hit_parameters(prims, index)
    t = _hit_distance(prims.n_spheres, t_best, index, o, d, at)
    P = o + d * t
    on_sphere = index < prims.n_spheres
    N_out = select(on_sphere, safe_normalize(P - at.center), at.normal)
    zero = jnp.zeros_like(t)
    N_out = select(index >= 0, N_out, Vec3(zero, zero, zero))
    return Hit(hit, t, index, P, N_out, at)


FEW_OBJECTS = 8
"""Up to this many objects, a ray's value of a per-object array is selected from the
array's rows by a chain of ``where``s, which XLA fuses into the loops that read it;
beyond it, gathered by index (a gather is a kernel of its own on the CPU, which costs
a handful of objects more than the chain)."""


def object_slot(index: Array, n: int) -> Array:
    """An object index (int or float, -1 for none) as a valid index into n values."""
    return jnp.clip(index.astype(jnp.int32), 0, max(n - 1, 0))


def gather_by_object(index: Array, tables):
    """Each ray's value of every per-object array in ``tables`` (a pytree of arrays
    (O,)) at the object it hit; 0 (False) where index is -1 (a miss)."""
    return jax.tree.map(lambda values: _by_object(index, values), tables)


def _by_object(index: Array, values: Array) -> Array:
    n = values.shape[0]
    zero = jnp.zeros((), values.dtype)
    if n <= FEW_OBJECTS:
        out = jnp.full(index.shape, zero)
        for k in range(n):
            out = jnp.where(index == k, values[k], out)
        return out
    return jnp.where(index >= 0, jnp.take(values, object_slot(index, n)), zero)


def by_object(index: Array, values: Array) -> Array:
    """values[index] per ray (values (O,)), 0 where index is -1 (a miss)."""
    return gather_by_object(index, values)


def object_flags(flags) -> Array | None:
    """A static flag per object as a constant boolean array (None: no object has it;
    True: every object has it)."""
    flags = [bool(f) for f in flags]
    if not any(flags):
        return None
    return jnp.asarray(flags)


def any_object(index: Array, flags) -> Array | None:
    """Whether each ray hit an object whose static flag is set (None: no object has it)."""
    table = object_flags(flags)
    if table is None:
        return None
    return by_object(index, table)


def hit_parameters(prims: Primitives, index: Array) -> HitParameters:
    """Per ray, the parameters of the object it hit, gathered: a sphere's centre and
    radius, a plane's point, normal and u axis (zeros for the other kind and where the
    ray missed)."""
    S, P = prims.n_spheres, prims.n_objects - prims.n_spheres
    dtype = prims.radius.dtype

    def spheres_then_planes(sphere_values, plane_values):
        zeros = jnp.zeros
        return jnp.concatenate([zeros(S, dtype) if sphere_values is None else sphere_values,
                                zeros(P, dtype) if plane_values is None else plane_values])

    tables = HitParameters(
        center=Vec3(*(spheres_then_planes(c, None) for c in prims.center)),
        radius=spheres_then_planes(prims.radius, None),
        point=Vec3(*(spheres_then_planes(None, c) for c in prims.point)),
        normal=Vec3(*(spheres_then_planes(None, c) for c in prims.normal)),
        u_axis=Vec3(*(spheres_then_planes(None, c) for c in prims.u_axis)))
    return gather_by_object(index, tables)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _hit_distance(n_spheres: int, t: Array, index: Array, o: Vec3, d: Vec3,
                  at: HitParameters) -> Array:
    """The distance ``t`` to each ray's nearest hit (0 where it missed), found by
    testing every object, given as is; its JVP is that of the hit object's root,
    from ``at`` = :func:`hit_parameters` (the other objects' roots have none)."""
    return t


def _hit_distance_jvp(n_spheres, primals, tangents):
    t, index, o, d, at = primals
    _, _, do, dd, dat = tangents

    def root(o, d, at):
        t0, t1, _ = sphere_roots(o, d, at.center, at.radius)
        t_sphere = jnp.where(t0 > 0, t0, t1)
        t_plane, _ = plane_root(o, d, at.point, at.normal)
        root_t = jnp.where(index < n_spheres, t_sphere, t_plane)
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
    return (_hit_distance(n_spheres, t, index, o, d, at),
            sum(terms) if terms else jnp.zeros_like(t))


_hit_distance.defjvp(_hit_distance_jvp, symbolic_zeros=True)


def surface_crossings(prims: Primitives, o: Vec3, d: Vec3, t_max: Array) -> Array:
    """How often (0, 1 or 2) each ray crosses each object's surface strictly between 0
    and t_max (which may be inf), as floats (objects, ...): objects lead, so that the
    product over them reads contiguous rows."""
    o, d = _leading_objects(o), _leading_objects(d)
    t_max = t_max[None]
    column = lambda a: a.reshape(-1, *(1,) * (t_max.ndim - 1))  # noqa: E731
    per_object = lambda v: Vec3(*map(column, v))  # noqa: E731
    t0, t1, ok = sphere_roots(o, d, per_object(prims.center), column(prims.radius))
    # a tangent ray (disc = 0) touches without crossing
    ok = ok & (t1 > t0)
    dtype = t_max.dtype
    spheres = sum((ok & (t > 0) & (t < t_max)).astype(dtype) for t in (t0, t1))
    t, ok = plane_root(o, d, per_object(prims.point), per_object(prims.normal))
    planes = (ok & (t > 0) & (t < t_max)).astype(dtype)
    shape = jnp.broadcast_shapes(spheres.shape[1:], planes.shape[1:])
    return jnp.concatenate([jnp.broadcast_to(spheres, (spheres.shape[0], *shape)),
                            jnp.broadcast_to(planes, (planes.shape[0], *shape))], axis=0)


def _leading_objects(v: Vec3) -> Vec3:
    """Rays' vectors with a leading axis that broadcasts against the objects'."""
    return Vec3(v.x[None], v.y[None], v.z[None])


def offset_origin(P: Vec3, N: Vec3, towards: Vec3) -> Vec3:
    """P moved RAY_OFFSET along ±N, to the side of ``towards`` (a direction)."""
    side = jnp.sign(dot(N, towards))
    return P + N * (RAY_OFFSET * side)
