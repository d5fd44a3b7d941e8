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
import numpy as np
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, Bool, Float, Int

from .fusion_barrier import fusion_barrier
from .safe import dot, safe_div, safe_normalize, safe_sqrt
from .vec import Vec3, cross, select

# Secondary and shadow rays start this far off the surface (docs/model.md).
RAY_OFFSET = 1e-4


@dataclasses.dataclass
class Primitives:
    """Every sphere, plane and triangle of a scene, as arrays (components of shape
    (S,), (P,) or (T,)).

    Objects are numbered spheres first, then planes, then triangles: object k < S is
    sphere k, object S + j plane j, object S + P + i triangle i."""

    center: Vec3  # the spheres' centres
    radius: Array  # the spheres' radii (S,)
    point: Vec3  # a point on each plane
    normal: Vec3  # the planes' unit outward normals
    u_axis: Vec3  # the direction of an image texture's u on each plane
    corner: Vec3  # each triangle's first corner, v0
    edge1: Vec3  # v1 - v0 (the corners run counter-clockwise seen from outside)
    edge2: Vec3  # v2 - v0
    corner_normals: tuple[Vec3, Vec3, Vec3]  # the shading normals at v0, v1, v2

    @property
    def n_spheres(self) -> int:
        """S, the number of spheres."""
        return self.radius.shape[0]

    @property
    def n_planes(self) -> int:
        """P, the number of planes."""
        return self.point.x.shape[0]

    @property
    def n_objects(self) -> int:
        """The number of objects: spheres, planes and triangles."""
        return self.radius.shape[0] + self.point.x.shape[0] + self.corner.x.shape[0]


jax.tree_util.register_dataclass(
    Primitives, data_fields=["center", "radius", "point", "normal", "u_axis", "corner",
                             "edge1", "edge2", "corner_normals"], meta_fields=[])


def make_primitives(center, radius, point, normal, u_axis=None, vertices=None,
                    normals=None) -> Primitives:
    """:class:`Primitives` from arrays (S, 3), (S,), (P, 3), (P, 3), (P, 3), and the
    triangles' corners (T, 3, 3) and shading normals there (T, 3, 3; default: each
    triangle's geometric normal); the normals are normalised here."""
    point = jnp.asarray(point)
    u_axis = jnp.zeros_like(point) if u_axis is None else u_axis
    vertices = jnp.zeros((0, 3, 3), point.dtype) if vertices is None else jnp.asarray(vertices)
    v0, v1, v2 = (Vec3.of(vertices[:, k]) for k in range(3))
    e1, e2 = v1 - v0, v2 - v0
    if normals is None:
        flat = safe_normalize(cross(e1, e2))
        corner_normals = (flat, flat, flat)
    else:
        normals = jnp.asarray(normals)
        corner_normals = tuple(safe_normalize(Vec3.of(normals[:, k])) for k in range(3))
    return Primitives(Vec3.of(center), jnp.asarray(radius), Vec3.of(point),
                      safe_normalize(Vec3.of(normal)), Vec3.of(u_axis), v0, e1, e2,
                      corner_normals)


def primitives(scene) -> Primitives:
    """The scene's primitives in object order: spheres, planes, then triangles."""
    tri = scene.triangles
    return make_primitives(scene.spheres.center, scene.spheres.radius, scene.planes.point,
                           scene.planes.normal, scene.planes.u_axis,
                           None if tri is None else tri.placed_vertices(),
                           None if tri is None else tri.shading_normals())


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


def triangle_root(o: Vec3, d: Vec3, v0: Vec3, e1: Vec3, e2: Vec3
                  ) -> tuple[Array, Array, Array, Array]:
    """The root t of o + t d on the triangle (v0, v0 + e1, v0 + e2), its barycentric
    coordinates (b1, b2) towards v1 and v2, and whether it lies on the triangle, edges
    included (Möller and Trumbore's solution; either face, d not in its plane)."""
    p = cross(d, e2)
    det = dot(e1, p)
    inv = safe_div(jnp.ones_like(det), det)
    s = o - v0
    b1 = dot(s, p) * inv
    q = cross(s, e1)
    b2 = dot(d, q) * inv
    t = dot(e2, q) * inv
    ok = (det != 0) & (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1)
    return t, b1, b2, ok


def _against_objects(v: Vec3) -> Vec3:
    """Rays' vectors with a trailing axis that broadcasts against the objects'."""
    return Vec3(v.x[..., None], v.y[..., None], v.z[..., None])


def _first_roots_by_kind(prims: Primitives, o: Vec3, d: Vec3) -> tuple[Array, ...]:
    """Every sphere's, plane's and triangle's nearest root at t > 0 along each ray (a
    sphere's far side from inside), inf where there is none: arrays (..., S), (..., P)
    and (..., T). An empty kind has one column of inf."""
    o, d = _against_objects(o), _against_objects(d)
    t0, t1, ok = sphere_roots(o, d, prims.center, prims.radius)
    # the near root if it lies ahead, else the far one (a ray inside the sphere)
    t_sphere = jnp.where(t0 > 0, t0, t1)
    t_sphere = jnp.where(ok & (t_sphere > 0), t_sphere, jnp.inf)
    t_plane, ok = plane_root(o, d, prims.point, prims.normal)
    t_plane = jnp.where(ok & (t_plane > 0), t_plane, jnp.inf)
    kinds = [t_sphere, t_plane]
    if prims.corner.x.shape[0]:
        t_tri, _, _, ok = triangle_root(o, d, prims.corner, prims.edge1, prims.edge2)
        kinds.append(jnp.where(ok & (t_tri > 0), t_tri, jnp.inf))
    else:
        kinds.append(t_plane[..., :0])
    shape = jnp.broadcast_shapes(*(t.shape[:-1] for t in kinds))
    return tuple(jnp.full((*shape, 1), jnp.inf, t.dtype) if t.shape[-1] == 0 else t
                 for t in kinds)


def first_roots(prims: Primitives, o: Vec3, d: Vec3) -> Array:
    """Every object's nearest root at t > 0 along each ray, inf where there is none:
    an array (..., objects), spheres, planes, then triangles."""
    counts = (prims.n_spheres, prims.n_planes, prims.n_objects - prims.n_spheres
              - prims.n_planes)
    return _concat(*(t[..., :n] for t, n in zip(_first_roots_by_kind(prims, o, d), counts)))


def _concat(*kinds: Array) -> Array:
    """Per-object arrays of each kind side by side (..., objects)."""
    shape = jnp.broadcast_shapes(*(k.shape[:-1] for k in kinds))
    return jnp.concatenate([jnp.broadcast_to(k, (*shape, k.shape[-1])) for k in kinds],
                           axis=-1)


@dataclasses.dataclass
class Hit:
    """The nearest hit of each ray."""

    hit: Bool[Array, " N"]  # the ray hit something
    t: Float[Array, " N"]  # distance to the hit; 0 where it missed
    index: Int[Array, " N"]  # which object was hit (-1 where it missed)
    P: Vec3  # hit point (the origin where it missed)
    N_out: Vec3  # outward unit (geometric) normal at P (0 where it missed)
    N_shading: Vec3  # the shading normal on N_out's side (a mesh's interpolated normal)
    at: HitParameters  # the hit object's parameters


@dataclasses.dataclass
class HitParameters:
    """Per ray, the parameters of the object it hit (:func:`hit_parameters`)."""

    center: Vec3  # a sphere's centre
    radius: Array  # a sphere's radius
    point: Vec3  # a plane's point
    normal: Vec3  # a plane's unit outward normal
    u_axis: Vec3  # a plane's texture u axis
    corner: Vec3  # a triangle's v0
    edge1: Vec3  # a triangle's v1 - v0
    edge2: Vec3  # a triangle's v2 - v0
    corner_normals: tuple[Vec3, Vec3, Vec3]  # a triangle's shading normals at its corners


jax.tree_util.register_dataclass(
    HitParameters, data_fields=["center", "radius", "point", "normal", "u_axis", "corner",
                                "edge1", "edge2", "corner_normals"], meta_fields=[])


def nearest_hit(prims: Primitives, o: Vec3, d: Vec3) -> Hit:
    """The nearest surface at t > 0 along each ray (spheres seen from inside, and the
    back faces of triangles, included).

    Which object is nearest has no derivative; t's derivative is that of the hit
    object's root alone (:func:`_hit_distance`), and the normal is formed once from
    the hit object's parameters, not per object and then selected."""
    stop = jax.lax.stop_gradient
    roots = _first_roots_by_kind(stop(prims), stop(o), stop(d))
    # per kind, the nearest root and its object; argmin takes the first of equal
    # roots, and the kinds come in object order: on a tie the first object keeps it
    kinds = (prims.n_spheres, prims.n_planes,
             prims.n_objects - prims.n_spheres - prims.n_planes)
    first = (0, kinds[0], kinds[0] + kinds[1])
    t_best = jnp.full(roots[0].shape[:-1], jnp.inf, roots[0].dtype)
    index = jnp.full(t_best.shape, -1)
    for t_kind, offset, n in zip(roots, first, kinds):
        if not n and offset:  # no object of the kind (the first kind's inf column stays)
            continue
        best = jnp.min(t_kind, axis=-1)
        closer = best < t_best
        index = jnp.where(closer, offset + jnp.argmin(t_kind, axis=-1), index)
        t_best = jnp.minimum(best, t_best)
    hit = t_best < jnp.inf
    index = jnp.where(hit, index, -1)
    # stored: the tangents below read them, and XLA would otherwise repeat the whole
    # search in each tangent's loop (for every row of jacfwd's batched tangents)
    index, t_best = fusion_barrier((index.astype(t_best.dtype), jnp.where(hit, t_best, 0.0)),
                                   jnp.zeros_like(t_best) + d.x)
    index = index.astype(int)
    at = hit_parameters(prims, index)
    t = _hit_distance(kinds, t_best, index, o, d, at)
    P = o + d * t
    on_sphere = index < prims.n_spheres
    N_out = select(on_sphere, safe_normalize(P - at.center), at.normal)
    N_shading = N_out
    if kinds[2]:
        on_triangle = index >= kinds[0] + kinds[1]
        flat = safe_normalize(cross(at.edge1, at.edge2))
        N_out = select(on_triangle, flat, N_out)
        b1, b2 = barycentric(P, at.corner, at.edge1, at.edge2)
        n0, n1, n2 = at.corner_normals
        smooth = safe_normalize(n0 * (1.0 - b1 - b2) + n1 * b1 + n2 * b2)
        # the interpolated normal on the geometric normal's side (a documented rule
        # for where the two disagree: docs/model.md)
        smooth = smooth * jnp.where(dot(smooth, flat) < 0, -1.0, 1.0)
        N_shading = select(on_triangle, smooth, N_out)
    zero = jnp.zeros_like(t)
    none = Vec3(zero, zero, zero)
    N_out, N_shading = (select(index >= 0, N, none) for N in (N_out, N_shading))
    return Hit(hit, t, index, P, N_out, N_shading, at)


def barycentric(P: Vec3, v0: Vec3, e1: Vec3, e2: Vec3) -> tuple[Array, Array]:
    """The barycentric coordinates (b1, b2) towards v1 and v2 of P's projection on the
    triangle's plane: P - v0 = b1 e1 + b2 e2 (0 for a degenerate triangle)."""
    r = P - v0
    d11, d12, d22 = dot(e1, e1), dot(e1, e2), dot(e2, e2)
    r1, r2 = dot(r, e1), dot(r, e2)
    det = d11 * d22 - d12 * d12
    return safe_div(d22 * r1 - d12 * r2, det), safe_div(d11 * r2 - d12 * r1, det)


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
    flags = np.asarray(flags, dtype=bool)
    if not flags.any():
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
    radius, a plane's point, normal and u axis, a triangle's corner, edges and corner
    normals (zeros for the other kinds and where the ray missed)."""
    counts = (prims.n_spheres, prims.n_planes,
              prims.n_objects - prims.n_spheres - prims.n_planes)
    dtype = prims.radius.dtype

    def only(kind: int, values):
        """A kind's values over all objects: zeros for the other kinds'."""
        return jax.tree.map(lambda v: jnp.concatenate(
            [v if k == kind else jnp.zeros(n, dtype) for k, n in enumerate(counts)]), values)

    tables = HitParameters(
        center=only(0, prims.center), radius=only(0, prims.radius),
        point=only(1, prims.point), normal=only(1, prims.normal), u_axis=only(1, prims.u_axis),
        corner=only(2, prims.corner), edge1=only(2, prims.edge1), edge2=only(2, prims.edge2),
        corner_normals=only(2, prims.corner_normals))
    if not counts[2]:  # no triangle: no lookups for them
        tables = dataclasses.replace(tables, corner_normals=(None, None, None))
        out = gather_by_object(index, dataclasses.replace(
            tables, corner=None, edge1=None, edge2=None))
        zero = jnp.zeros(index.shape, dtype)
        none = Vec3(zero, zero, zero)
        return dataclasses.replace(out, corner=none, edge1=none, edge2=none,
                                   corner_normals=(none, none, none))
    return gather_by_object(index, tables)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _hit_distance(kinds: tuple[int, int, int], t: Array, index: Array, o: Vec3, d: Vec3,
                  at: HitParameters) -> Array:
    """The distance ``t`` to each ray's nearest hit (0 where it missed), found by
    testing every object, given as is; its JVP is that of the hit object's root,
    from ``at`` = :func:`hit_parameters` (the other objects' roots have none).
    ``kinds``: the numbers of spheres, planes and triangles."""
    return t


def _hit_distance_jvp(kinds, primals, tangents):
    t, index, o, d, at = primals
    _, _, do, dd, dat = tangents
    n_spheres, n_planes, n_triangles = kinds

    def root(o, d, at):
        t0, t1, _ = sphere_roots(o, d, at.center, at.radius)
        t_sphere = jnp.where(t0 > 0, t0, t1)
        t_plane, _ = plane_root(o, d, at.point, at.normal)
        root_t = jnp.where(index < n_spheres, t_sphere, t_plane)
        if n_triangles:
            t_tri, _, _, _ = triangle_root(o, d, at.corner, at.edge1, at.edge2)
            root_t = jnp.where(index >= n_spheres + n_planes, t_tri, root_t)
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


def surface_crossings(prims: Primitives, o: Vec3, d: Vec3, t_max: Array) -> Array:
    """How often (0, 1 or 2) each ray crosses each object's surface strictly between 0
    and t_max (which may be inf), as floats (objects, ...): objects lead, so that the
    product over them reads contiguous rows. A ray through an edge shared by two
    triangles crosses both."""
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
    kinds = [spheres, (ok & (t > 0) & (t < t_max)).astype(dtype)]
    if prims.corner.x.shape[0]:
        t, _, _, ok = triangle_root(o, d, per_object(prims.corner), per_object(prims.edge1),
                                    per_object(prims.edge2))
        kinds.append((ok & (t > 0) & (t < t_max)).astype(dtype))
    shape = jnp.broadcast_shapes(*(k.shape[1:] for k in kinds))
    return jnp.concatenate([jnp.broadcast_to(k, (k.shape[0], *shape)) for k in kinds], axis=0)


def _leading_objects(v: Vec3) -> Vec3:
    """Rays' vectors with a leading axis that broadcasts against the objects'."""
    return Vec3(v.x[None], v.y[None], v.z[None])


def offset_origin(P: Vec3, N: Vec3, towards: Vec3) -> Vec3:
    """P moved RAY_OFFSET along ±N, to the side of ``towards`` (a direction)."""
    side = jnp.sign(dot(N, towards))
    return P + N * (RAY_OFFSET * side)
