"""Ray–primitive intersection: nearest hits and shadow-ray crossings.

Rays are a batch of ``Vec3`` (one array per component, see :mod:`diffhall.vec`);
primitives are data, :class:`Primitives`: one array per field over all primitives of
a kind. Each ray is tested against every primitive of a kind at once, as arrays of
shape (rays, objects) (brute force; the compiled program is the same for any number
of objects), or, where a kind has a hierarchy (:mod:`diffhall.bvh`), searched through
it; each ray's hit object's fields are then gathered by its index and its root is
differentiated from them alone. A miss is ``inf`` in the comparisons, never a Python
``if``; the values that flow on are guarded so that misses stay finite.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, Bool, Float, Int

from . import bvh
from .bvh import Hierarchy
from .fusion_barrier import fusion_barrier
from .safe import dot, safe_div, safe_normalize, safe_sqrt
from .vec import Vec3, cross, select

# Secondary and shadow rays start this far off the surface (docs/model.md).
RAY_OFFSET = 1e-4

IN_PLANE = 1e-5
"""A ray whose direction is within this angle (radians, roughly) of a triangle's
plane misses it: there its root is rounding, and so it is for a triangle whose
corners lie on a line (docs/model.md)."""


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
    sphere_tree: Hierarchy | None = None  # static: the spheres' hierarchy, if searched so
    triangle_tree: Hierarchy | None = None  # static: the triangles' hierarchy, if so
    tables: dict | None = None  # per searched kind, its node tables (:func:`with_tables`)
    table_groups: str | None = None  # static: a digest of the crossings tables' groups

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
                             "edge1", "edge2", "corner_normals", "tables"],
    meta_fields=["sphere_tree", "triangle_tree", "table_groups"])


def make_primitives(center, radius, point, normal, u_axis=None, vertices=None,
                    normals=None, sphere_tree=None, triangle_tree=None) -> Primitives:
    """:class:`Primitives` from arrays (S, 3), (S,), (P, 3), (P, 3), (P, 3), and the
    triangles' corners (T, 3, 3) and shading normals there (T, 3, 3; default: each
    triangle's geometric normal); the normals are normalised here. ``sphere_tree``,
    ``triangle_tree``: :class:`~diffhall.bvh.Hierarchy` of each kind, or None for
    brute force."""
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
                      corner_normals, sphere_tree, triangle_tree)


def primitives(scene) -> Primitives:
    """The scene's primitives in object order: spheres, planes, then triangles."""
    tri = scene.triangles
    return make_primitives(scene.spheres.center, scene.spheres.radius, scene.planes.point,
                           scene.planes.normal, scene.planes.u_axis,
                           None if tri is None else tri.placed_vertices(),
                           None if tri is None else tri.shading_normals(),
                           scene.spheres.hierarchy, None if tri is None else tri.hierarchy)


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
    included (Möller and Trumbore's solution; either face, for unit d not within
    ``IN_PLANE`` of its plane)."""
    p = cross(d, e2)
    det = dot(e1, p)
    # det = d·(e2 × e1): below IN_PLANE |e1| |e2| it is rounding, and so is t (a ray
    # along an edge, a triangle of three corners on a line)
    in_plane = det * det <= IN_PLANE**2 * (dot(e1, e1) * dot(e2, e2))
    inv = safe_div(jnp.ones_like(det), det)
    s = o - v0
    b1 = dot(s, p) * inv
    q = cross(s, e1)
    b2 = dot(d, q) * inv
    t = dot(e2, q) * inv
    ok = ~in_plane & (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1)
    return t, b1, b2, ok


def _against_objects(v: Vec3) -> Vec3:
    """Rays' vectors with a trailing axis that broadcasts against the objects'."""
    return Vec3(v.x[..., None], v.y[..., None], v.z[..., None])


def _sphere_first_root(o: Vec3, d: Vec3, center: Vec3, radius: Array) -> Array:
    """A sphere's nearest root at t > 0 (its far side from inside), inf if none."""
    t0, t1, ok = sphere_roots(o, d, center, radius)
    # the near root if it lies ahead, else the far one (a ray inside the sphere)
    t = jnp.where(t0 > 0, t0, t1)
    return jnp.where(ok & (t > 0), t, jnp.inf)


def _triangle_first_root(o: Vec3, d: Vec3, v0: Vec3, e1: Vec3, e2: Vec3) -> Array:
    """A triangle's root at t > 0 (either face), inf if none."""
    t, _, _, ok = triangle_root(o, d, v0, e1, e2)
    return jnp.where(ok & (t > 0), t, jnp.inf)


def _sphere_crossings(o: Vec3, d: Vec3, center: Vec3, radius: Array, t_max: Array) -> Array:
    """How often (0, 1 or 2) a ray crosses a sphere strictly between 0 and t_max."""
    t0, t1, ok = sphere_roots(o, d, center, radius)
    # a tangent ray (disc = 0) touches without crossing
    ok = ok & (t1 > t0)
    return sum((ok & (t > 0) & (t < t_max)).astype(t_max.dtype) for t in (t0, t1))


def _triangle_crossings(o: Vec3, d: Vec3, v0: Vec3, e1: Vec3, e2: Vec3, t_max: Array) -> Array:
    """Whether (1) or not (0) a ray crosses a triangle strictly between 0 and t_max."""
    t, _, _, ok = triangle_root(o, d, v0, e1, e2)
    return (ok & (t > 0) & (t < t_max)).astype(t_max.dtype)


def _first_roots_by_kind(prims: Primitives, o: Vec3, d: Vec3) -> tuple[Array, ...]:
    """Every sphere's, plane's and triangle's nearest root at t > 0 along each ray (a
    sphere's far side from inside), inf where there is none: arrays (..., S), (..., P)
    and (..., T). An empty kind has one column of inf; a kind searched through its
    hierarchy is None."""
    o, d = _against_objects(o), _against_objects(d)
    t_plane, ok = plane_root(o, d, prims.point, prims.normal)
    t_plane = jnp.where(ok & (t_plane > 0), t_plane, jnp.inf)
    t_sphere = (None if prims.sphere_tree is not None
                else _sphere_first_root(o, d, prims.center, prims.radius))
    kinds = [t_sphere, t_plane]
    if prims.triangle_tree is not None:
        kinds.append(None)
    elif prims.corner.x.shape[0]:
        kinds.append(_triangle_first_root(o, d, prims.corner, prims.edge1, prims.edge2))
    else:
        kinds.append(t_plane[..., :0])
    shape = jnp.broadcast_shapes(*(t.shape[:-1] for t in kinds if t is not None))
    return tuple(None if t is None else jnp.full((*shape, 1), jnp.inf, t.dtype)
                 if t.shape[-1] == 0 else t for t in kinds)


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


def nearest_hit(prims: Primitives, o: Vec3, d: Vec3, live: Array | None = None) -> Hit:
    """The nearest surface at t > 0 along each ray (spheres seen from inside, and the
    back faces of triangles, included). ``live`` (the rays' shape): rays where it is
    False hit nothing, and where a hierarchy searches, are not searched.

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
    shape = jnp.broadcast_shapes(o.x.shape, d.x.shape)
    t_best = jnp.full(shape, jnp.inf, prims.point.x.dtype)
    index = jnp.full(t_best.shape, -1)
    searched = _searched_nearest(stop(prims), stop(o), stop(d), live)
    for kind, (t_kind, offset, n) in enumerate(zip(roots, first, kinds)):
        if not n and offset:  # no object of the kind (the first kind's inf column stays)
            continue
        if t_kind is None:
            best, arg = searched[kind]
        else:
            best, arg = jnp.min(t_kind, axis=-1), offset + jnp.argmin(t_kind, axis=-1)
        closer = best < t_best
        index = jnp.where(closer, arg, index)
        t_best = jnp.minimum(best, t_best)
    if live is not None:
        t_best = jnp.where(live, t_best, jnp.inf)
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


def _rays(o: Vec3, d: Vec3) -> tuple[Array, Array, tuple]:
    """Rays as arrays (N, 3) of origins and directions, and their batch shape."""
    shape = jnp.broadcast_shapes(o.x.shape, d.x.shape)
    flat = lambda v: jnp.stack([jnp.broadcast_to(c, shape).reshape(-1)  # noqa: E731
                                for c in (v.x, v.y, v.z)], axis=-1)
    return flat(o), flat(d), shape


def _sphere_rows(prims: Primitives) -> tuple[Array, Array, Array]:
    """The spheres' rows (S, 4), centre and radius, and their boxes (S, 3) twice."""
    c, r = prims.center.array(), prims.radius
    r3 = jnp.abs(r)[:, None]
    return jnp.concatenate([c, r[:, None]], axis=1), c - r3, c + r3


def _triangle_rows(prims: Primitives) -> tuple[Array, Array, Array]:
    """The triangles' rows (T, 9), v0, e1 and e2, and their boxes (T, 3) twice."""
    v0, e1, e2 = prims.corner.array(), prims.edge1.array(), prims.edge2.array()
    corners = jnp.stack([v0, v0 + e1, v0 + e2], axis=1)
    return jnp.concatenate([v0, e1, e2], axis=1), corners.min(axis=1), corners.max(axis=1)


def _sphere_leaf_roots(rows: Array, ids: Array, o: Array, d: Array) -> Array:
    t = _sphere_first_root(Vec3.of(o), Vec3.of(d), Vec3.of(rows[:, :3]), rows[:, 3])
    return jnp.where(ids >= 0, t, jnp.inf)


def _triangle_leaf_roots(rows: Array, ids: Array, o: Array, d: Array) -> Array:
    t = _triangle_first_root(Vec3.of(o), Vec3.of(d), Vec3.of(rows[:, :3]),
                             Vec3.of(rows[:, 3:6]), Vec3.of(rows[:, 6:]))
    return jnp.where(ids >= 0, t, jnp.inf)


def _sphere_leaf_crossings(rows: Array, o: Array, d: Array, t_max: Array) -> Array:
    return _sphere_crossings(Vec3.of(o), Vec3.of(d), Vec3.of(rows[:, :3]), rows[:, 3], t_max)


def _triangle_leaf_crossings(rows: Array, o: Array, d: Array, t_max: Array) -> Array:
    return _triangle_crossings(Vec3.of(o), Vec3.of(d), Vec3.of(rows[:, :3]),
                               Vec3.of(rows[:, 3:6]), Vec3.of(rows[:, 6:]), t_max)


_SEARCHED = (  # per kind searched through a hierarchy: its rows, width, leaf tests
    (0, "sphere_tree", _sphere_rows, 4, _sphere_leaf_roots, _sphere_leaf_crossings,
     bvh.Kernel(0, IN_PLANE**2)),
    (2, "triangle_tree", _triangle_rows, 9, _triangle_leaf_roots, _triangle_leaf_crossings,
     bvh.Kernel(2, IN_PLANE**2)),
)


def _first_object(prims: Primitives, kind: int) -> int:
    """The object number of a kind's first primitive."""
    return (0, prims.n_spheres, prims.n_spheres + prims.n_planes)[kind]


def _node_table(prims: Primitives, h: Hierarchy, rows_of, id_of: np.ndarray) -> Array:
    """A kind's :func:`diffhall.bvh.node_table`, each slot's id ``id_of[primitive]``
    (-1 for an empty slot)."""
    rows, lo, hi = rows_of(prims)
    ids = np.where(h.order >= 0, np.asarray(id_of)[np.maximum(h.order, 0)], -1)
    return bvh.node_table(h, lo, hi, bvh.in_slots(h, rows), ids)


def searched(prims: Primitives) -> bool:
    """Whether some kind of the primitives is searched through a hierarchy."""
    return prims.sphere_tree is not None or prims.triangle_tree is not None


def with_tables(prims: Primitives, group_of: np.ndarray) -> Primitives:
    """The primitives with their searched kinds' node tables made once, for every
    search of them that follows: the nearest hit's (ids: the objects) and the
    crossings' (ids: the groups ``group_of`` (objects,), static). A render makes them
    before its tiles, which otherwise would make them again at every node of every
    tile's tree."""
    group_of = np.asarray(group_of)
    tables = {}
    for kind, field, rows_of, *_ in _SEARCHED:
        h = getattr(prims, field)
        if h is None:
            continue
        offset = _first_object(prims, kind)
        tables[kind] = (_node_table(prims, h, rows_of, np.arange(offset, offset + len(h.order))),
                        _node_table(prims, h, rows_of, group_of[offset:]))
    return dataclasses.replace(prims, tables=tables, table_groups=_digest(group_of))


def _digest(group_of: np.ndarray) -> str:
    """Identifies the groups of the objects (static: compared at tracing only)."""
    return hashlib.sha256(np.asarray(group_of, np.int64).tobytes()).hexdigest()


def _searched_nearest(prims: Primitives, o: Vec3, d: Vec3, live: Array | None = None
                      ) -> dict:
    """Per kind searched through its hierarchy (0 spheres, 2 triangles), each ray's
    nearest root and its object, (t, index) as :func:`nearest_hit` finds them by brute
    force (inf and -1 where none, and where ``live`` is False: those are not
    searched)."""
    out = {}
    o_rows, d_rows, shape = _rays(o, d)
    live_rows = None if live is None else jnp.broadcast_to(live, shape).reshape(-1)
    for kind, field, rows_of, width, roots, _, kernel in _SEARCHED:
        h = getattr(prims, field)
        if h is None:
            continue
        offset = _first_object(prims, kind)
        if prims.tables is not None:
            table = prims.tables[kind][0]
        else:
            table = _node_table(prims, h, rows_of, np.arange(offset, offset + len(h.order)))
        t, i = bvh.nearest(h, table, width, roots, o_rows, d_rows, kernel, live_rows)
        out[kind] = t.reshape(shape), i.reshape(shape)
    return out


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


def surface_crossings(prims: Primitives, o: Vec3, d: Vec3, t_max: Array,
                      searched: bool = True) -> Array:
    """How often (0, 1 or 2) each ray crosses each object's surface strictly between 0
    and t_max (which may be inf), as floats (objects, ...): objects lead, so that the
    product over them reads contiguous rows. A ray through an edge shared by two
    triangles crosses both. ``searched=False``: the kinds that have a hierarchy are
    left out (no rows for them)."""
    o, d = _leading_objects(o), _leading_objects(d)
    t_max = t_max[None]
    column = lambda a: a.reshape(-1, *(1,) * (t_max.ndim - 1))  # noqa: E731
    per_object = lambda v: Vec3(*map(column, v))  # noqa: E731
    kinds = []
    if searched or prims.sphere_tree is None:
        kinds.append(_sphere_crossings(o, d, per_object(prims.center), column(prims.radius),
                                       t_max))
    t, ok = plane_root(o, d, per_object(prims.point), per_object(prims.normal))
    kinds.append((ok & (t > 0) & (t < t_max)).astype(t_max.dtype))
    if prims.corner.x.shape[0] and (searched or prims.triangle_tree is None):
        kinds.append(_triangle_crossings(o, d, per_object(prims.corner),
                                         per_object(prims.edge1), per_object(prims.edge2),
                                         t_max))
    shape = jnp.broadcast_shapes(*(k.shape[1:] for k in kinds))
    return jnp.concatenate([jnp.broadcast_to(k, (k.shape[0], *shape)) for k in kinds], axis=0)


def crossings_by_group(prims: Primitives, o: Vec3, d: Vec3, t_max: Array,
                       group_of: np.ndarray, n_groups: int,
                       opaque: Array | None = None) -> Array:
    """How often each ray crosses the surfaces of each group's objects strictly
    between 0 and t_max, as floats (groups, ...); ``group_of`` (objects,) is each
    object's group (static). ``opaque`` (groups,), for the kinds searched through a
    hierarchy: the groups whose crossing makes the shadow factor 0; a ray that has
    crossed them twice is followed no further (:func:`diffhall.bvh.crossings`)."""
    group_of = np.asarray(group_of)
    n_s, n_p = prims.n_spheres, prims.n_planes
    tested = np.ones(len(group_of), bool)  # the objects tested by brute force
    if prims.sphere_tree is not None:
        tested[:n_s] = False
    if prims.triangle_tree is not None:
        tested[n_s + n_p:] = False
    counts = surface_crossings(prims, o, d, t_max, searched=False)
    tested_groups = group_of[tested]
    identity = n_groups == len(group_of) and (group_of == np.arange(n_groups)).all()
    if not (identity and tested.all()):
        members = (np.arange(n_groups)[:, None] == tested_groups[None, :])
        counts = jnp.tensordot(jnp.asarray(members.astype(counts.dtype)), counts, axes=1)
    if tested.all():
        return counts
    if opaque is None:
        opaque = jnp.zeros(n_groups, bool)
    opaque = opaque.astype(counts.dtype)
    o_rows, d_rows, shape = _rays(o, d)
    t_rows = jnp.broadcast_to(t_max, shape).reshape(-1)
    for kind, field, rows_of, width, _, leaf_crossings, kernel in _SEARCHED:
        h = getattr(prims, field)
        if h is None:
            continue
        offset = _first_object(prims, kind)
        if prims.tables is not None and prims.table_groups == _digest(group_of):
            table = prims.tables[kind][1]
        else:
            table = _node_table(prims, h, rows_of, group_of[offset:])
        found = bvh.crossings(h, table, width, leaf_crossings, o_rows, d_rows, t_rows,
                              n_groups, opaque, kernel)
        counts = counts + found.T.reshape(n_groups, *shape)
    return counts


def _leading_objects(v: Vec3) -> Vec3:
    """Rays' vectors with a leading axis that broadcasts against the objects'."""
    return Vec3(v.x[None], v.y[None], v.z[None])


def offset_origin(P: Vec3, N: Vec3, towards: Vec3) -> Vec3:
    """P moved RAY_OFFSET along ±N, to the side of ``towards`` (a direction)."""
    side = jnp.sign(dot(N, towards))
    return P + N * (RAY_OFFSET * side)
