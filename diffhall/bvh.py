"""Bounding volume hierarchies over a scene's spheres and over its triangles.

A hierarchy's shape is static structure, built once in NumPy when the scene is made
(:func:`build`): a complete binary tree over slots, ``leaf_size`` slots to a leaf,
each node's primitives split in two where the surface area heuristic is least among
the splits its two halves of slots can hold (a node may have empty slots: the tree
has the next power of two of them). What it stores is the order of the primitives
in the slots. The
boxes are values: every render computes them from the primitives as they are then
(:func:`node_boxes`), so a primitive that has moved (a fit of positions, a mesh's
placement) is still found, only less quickly, and changing a value never recompiles.

Nodes are numbered as a heap: node 1 is the root, node k's children are 2k and
2k + 1, and with depth D the leaves are the nodes 2^D .. 2^(D+1) - 1, leaf i holding
slots i L .. (i + 1) L - 1. Node 0 stands for "no node" in the traversals.

The traversals (:func:`nearest`, :func:`crossings`) run per ray as a
``lax.while_loop`` without a stack, mapped over the rays, and have no derivatives: the
hit they find is intersected again, differentiably, by the caller
(:mod:`diffhall.intersect`), as it is after the brute-force search. On a CPU they run
as kernels of the extension ``diffhall._search`` where it was built: the same
traversals, step for step and with the same arithmetic, compiled (and run over the
rays in parallel threads) instead of mapped.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

LEAF_SIZE = 1
"""Slots per leaf. Mapped over rays, every step of a traversal computes a leaf's
tests whether or not it is at a leaf, so one primitive a leaf is the fastest (the
teapot's camera rays at 128² are searched 2.1× faster than with four)."""

MIN_SPHERES = 1024
"""A scene with at least this many spheres searches them through a hierarchy by the
traversal in JAX; fewer are tested by brute force, every ray against every sphere,
which XLA vectorises so well that it renders as fast at about this many on a CPU
(benchmarks/objects.py measures both ways)."""

MIN_TRIANGLES = 1024
"""The same for triangles (5,120 render 3.8× faster searched)."""

KERNEL_MIN_SPHERES = 64
"""The same where diffhall._search's kernels search (:func:`kernels_search`): 64
spheres render about as fast either way at 256² (0.28 s searched, 0.30 s not), 256
2.4× faster searched."""

KERNEL_MIN_TRIANGLES = 16
"""The same for triangles: 20 render as fast either way, 80 2.1× faster searched."""

_EMPTY = 1e30
"""An empty node's box runs from +_EMPTY to -_EMPTY (lo > hi: never entered)."""

BOX_MARGIN = 1e-5
"""Boxes are widened by this fraction of (1 + the largest coordinate's magnitude), so
that rounding in the box test never loses a hit that the intersection finds on a
box's face."""


@dataclasses.dataclass(frozen=True, eq=False)
class Hierarchy:
    """The static shape of a hierarchy: which primitive sits in each slot."""

    order: np.ndarray  # (leaf_size 2^depth,) the primitive in each slot, -1: empty
    axis: np.ndarray  # (2^depth,) the axis each inner node's primitives were split on
    depth: int  # D: the leaves are 2^D nodes at depth D
    leaf_size: int  # L, slots per leaf
    digest: str  # identifies ``order`` (hash and equality, as jit's static keys)
    native: bool = True  # searched by diffhall._search's kernels on a CPU, where built

    def __hash__(self) -> int:
        return hash((self.digest, self.native))

    def __eq__(self, other) -> bool:
        return (isinstance(other, Hierarchy) and other.digest == self.digest
                and other.native == self.native)

    def __repr__(self) -> str:
        return (f"Hierarchy(primitives={int((self.order >= 0).sum())}, depth={self.depth}, "
                f"leaf_size={self.leaf_size}, digest={self.digest}, native={self.native})")

    @property
    def first_leaf(self) -> int:
        """The number of the first leaf, 2^D."""
        return 1 << self.depth


def _box_area(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Surface areas of boxes (3, ...), coordinates first; 0 for an empty one
    (lo > hi)."""
    e = hi - lo
    np.maximum(e, 0.0, out=e)
    e[~np.isfinite(e)] = 0.0
    return 2.0 * (e[0] * e[1] + e[1] * e[2] + e[2] * e[0])


def _split_costs(key: np.ndarray, s: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 count: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For every node of a level (rows of slots ``s``, -1 empty), its slots ordered by
    their primitives' ``key``, and the surface area heuristic's cost of splitting them
    after the first k of them, for k = 0 .. size - 1 (inf where the halves of the
    tree's layout cannot take the split). ``lo``, ``hi``: the primitives' boxes
    (3, n + 1), coordinates first, the last an empty box."""
    size = s.shape[1]
    half = size // 2
    # stable: ties keep the slots' order, so the build is deterministic
    ids = np.take_along_axis(s, np.argsort(np.where(s >= 0, key, np.inf), axis=1,
                                           kind="stable"), axis=1)
    box_lo, box_hi = lo[:, ids], hi[:, ids]  # an empty slot (-1) takes the empty box
    left = _box_area(np.minimum.accumulate(box_lo, axis=2), np.maximum.accumulate(box_hi, axis=2))
    right = _box_area(np.minimum.accumulate(box_lo[..., ::-1], axis=2)[..., ::-1],
                      np.maximum.accumulate(box_hi[..., ::-1], axis=2)[..., ::-1])
    k = np.arange(size)[None, :]
    # the first k slots go left: the left box is the prefix up to k - 1, the right the
    # suffix from k
    cost = np.full(s.shape, np.inf)
    cost[:, 1:] = left[:, :-1] * k[:, 1:] + right[:, 1:] * (count[:, None] - k[:, 1:])
    allowed = ((k >= np.maximum(1, count[:, None] - half)) & (k <= half)
               & (k <= count[:, None] - 1))
    return ids, np.where(allowed, cost, np.inf)


def build(centres: np.ndarray, lo: np.ndarray | None = None, hi: np.ndarray | None = None,
          leaf_size: int = LEAF_SIZE) -> Hierarchy:
    """A hierarchy over primitives with these centres (n, 3) and boxes (lo, hi; the
    centres where not given): level by level, for all nodes of a level at once, each
    node's primitives sorted along each axis by their centres and split where the
    surface area heuristic is least (the sum over both children of their boxes' area
    times their number of primitives) among the splits both halves of the node's
    slots can hold."""
    centres = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    n = len(centres)
    # float32 is enough to choose splits by, and halves the sweeps' memory traffic
    boxes = [np.concatenate([np.asarray(centres if b is None else b, np.float32).reshape(-1, 3).T,
                             np.full((3, 1), empty, np.float32)], axis=1)
             for b, empty in ((lo, np.inf), (hi, -np.inf))]
    depth = 0
    while leaf_size << depth < n:
        depth += 1
    capacity = leaf_size << depth
    slots = np.full(capacity, -1, dtype=np.int64)
    slots[:n] = np.arange(n)
    split_axis = np.zeros(1 << depth, dtype=np.int64)
    for level in range(depth):
        nodes = 1 << level
        size = capacity // nodes
        s = slots.reshape(nodes, size)
        valid = s >= 0
        count = valid.sum(axis=1)
        at = np.where(valid, s, 0)
        c = centres[at]
        splits = [_split_costs(c[..., a], s, *boxes, count) for a in range(3)]
        # of equal costs (two primitives split any way cost the same), the axis along
        # which the centres extend furthest: the traversal's near-first order is then
        # the most telling
        extent = (np.where(valid[..., None], c, -np.inf).max(axis=1)
                  - np.where(valid[..., None], c, np.inf).min(axis=1))
        preference = np.argsort(-np.where(np.isfinite(extent), extent, 0.0), axis=1,
                                kind="stable")  # (node, 3): the axes, longest first
        costs = np.stack([cost for _, cost in splits], axis=1)  # (node, axis, k)
        costs = np.take_along_axis(costs, preference[..., None], axis=1)
        flat = np.argmin(costs.reshape(nodes, -1), axis=1)
        axis = np.take_along_axis(preference, (flat // size)[:, None], axis=1)[:, 0]
        left = flat % size
        # a node of one primitive or none keeps it on the left
        axis = np.where(count >= 2, axis, 0)
        left = np.where(count >= 2, left, count)
        split_axis[nodes:2 * nodes] = axis
        s = np.stack([ordered for ordered, _ in splits])[axis, np.arange(nodes)]
        half = size // 2
        position = np.arange(size)[None, :]
        to_right = position >= left[:, None]
        child = np.where(to_right, 1, 0)
        within = np.where(to_right, position - left[:, None], position)
        children = np.full((nodes, 2, half), -1, dtype=np.int64)
        keep = position < count[:, None]
        rows = np.broadcast_to(np.arange(nodes)[:, None], s.shape)
        children[rows[keep], child[keep], within[keep]] = s[keep]
        slots = children.reshape(capacity)
    digest = hashlib.sha256(np.asarray([depth, leaf_size], np.int64).tobytes()
                            + slots.tobytes() + split_axis.tobytes()).hexdigest()[:16]
    return Hierarchy(slots, split_axis, depth, leaf_size, digest)


RAY_CHUNK = 1024
"""Rays are traversed in chunks of this many, one chunk after another: a chunk's
loop runs until its last ray is done, and neighbouring rays (a tile's pixels) take
similar paths, so the chunk's steps are few more than its rays need."""


def in_slots(h: Hierarchy, values: Array) -> Array:
    """Per slot, its primitive's row of ``values`` (n, ...), zeros for empty slots."""
    order = np.maximum(h.order, 0)
    return jnp.take(values, jnp.asarray(order, jnp.int32), axis=0)


def node_table(h: Hierarchy, lo: Array, hi: Array, rows: Array, ids: np.ndarray) -> Array:
    """One row per node (2^(D+1), 7 + L (W + 1)) that a traversal step reads at once:
    the node's box (lo, hi; :func:`node_boxes`), its split axis, and for a leaf its
    slots' rows of ``rows`` (slots, W), the primitives' data, and their ``ids``
    (slots,) as numbers (-1 for an empty slot; exact as floats below 2^24)."""
    box_lo, box_hi = node_boxes(h, lo, hi)
    L = h.leaf_size
    leaves = jnp.concatenate([rows.reshape(-1, L * rows.shape[1]),
                              jnp.asarray(ids.reshape(-1, L), rows.dtype)], axis=1)
    leaves = jnp.concatenate([jnp.zeros((h.first_leaf, leaves.shape[1]), rows.dtype), leaves])
    axis = np.concatenate([h.axis, np.zeros(h.first_leaf, h.axis.dtype)])[:, None]
    return jnp.concatenate([box_lo, box_hi, jnp.asarray(axis, rows.dtype), leaves], axis=1)


def _leaf_part(h: Hierarchy, row: Array, width: int) -> tuple[Array, Array]:
    """A node's row's leaf slots: their rows (L, width) and ids (L,)."""
    L = h.leaf_size
    return (row[7:7 + L * width].reshape(L, width),
            row[7 + L * width:].astype(jnp.int32))


def _in_chunks(one, *rays: Array) -> Array:
    """``one`` mapped over the rays (arrays with the rays first), chunk by chunk."""
    n = rays[0].shape[0]
    if n <= RAY_CHUNK:
        return jax.vmap(one)(*rays)
    chunks = -(-n // RAY_CHUNK)
    pad = chunks * RAY_CHUNK - n

    def split(x):
        x = jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad, *x.shape[1:]))]) if pad else x
        return x.reshape(chunks, RAY_CHUNK, *x.shape[1:])

    out = jax.lax.map(lambda chunk: jax.vmap(one)(*chunk), tuple(map(split, rays)))
    return jax.tree.map(lambda x: x.reshape(chunks * RAY_CHUNK, *x.shape[2:])[:n], out)


def node_boxes(h: Hierarchy, lo: Array, hi: Array) -> tuple[Array, Array]:
    """Every node's box (2^(D+1), 3) from the primitives' boxes (n, 3) (row 0, no
    node, is empty): the slots' boxes, their union per leaf, then up to the root.
    Widened by ``BOX_MARGIN``."""
    empty = jnp.asarray(h.order < 0)[:, None]
    slot_lo = jnp.where(empty, _EMPTY, in_slots(h, lo))
    slot_hi = jnp.where(empty, -_EMPTY, in_slots(h, hi))
    scale = jnp.max(jnp.where(empty, 0.0, jnp.maximum(jnp.abs(slot_lo), jnp.abs(slot_hi))))
    margin = BOX_MARGIN * (scale + 1.0)
    slot_lo = jnp.where(empty, slot_lo, slot_lo - margin)
    slot_hi = jnp.where(empty, slot_hi, slot_hi + margin)
    leaves_lo = slot_lo.reshape(-1, h.leaf_size, 3).min(axis=1)
    leaves_hi = slot_hi.reshape(-1, h.leaf_size, 3).max(axis=1)
    inner = jnp.full((h.first_leaf, 3), _EMPTY, lo.dtype)
    nodes = (jnp.concatenate([inner, leaves_lo]), jnp.concatenate([-inner, leaves_hi]))

    def up(_, nodes):
        # every inner node k from its children 2k and 2k + 1 at once: after D rounds
        # each level has its children's union (one loop for any depth: the program
        # does not grow with the number of primitives)
        lo, hi = nodes
        return (lo.at[:h.first_leaf].set(jnp.minimum(lo[0::2], lo[1::2])),
                hi.at[:h.first_leaf].set(jnp.maximum(hi[0::2], hi[1::2])))

    lo, hi = jax.lax.fori_loop(0, h.depth, up, nodes)
    return lo.at[0].set(_EMPTY), hi.at[0].set(-_EMPTY)


def _slabs(lo: Array, hi: Array, o: Array, inv_d: Array) -> tuple[Array, Array, Array]:
    """The ray's entry and exit distances through boxes (..., 3), and whether each box
    is non-empty."""
    t1 = (lo - o) * inv_d
    t2 = (hi - o) * inv_d
    near = jnp.max(jnp.minimum(t1, t2), axis=-1)
    far = jnp.min(jnp.maximum(t1, t2), axis=-1)
    return near, far, lo[..., 0] <= hi[..., 0]


def _inverse_direction(d: Array) -> Array:
    tiny = jnp.asarray(1e-30, d.dtype)
    return 1.0 / jnp.where(d == 0, tiny, d)


def _next(node: Array) -> Array:
    """The node visited after node's subtree, in the order root, left subtree, right
    subtree (0 after the last): up while the node is a right child, then its
    sibling. With t trailing ones in node's number, that is (node >> t) + 1."""
    lowest_zero = (~node) & (node + 1)
    t = jax.lax.population_count(lowest_zero - 1)
    after = (node >> t) + 1
    return jnp.where(after == 1, 0, after)


def _meets(row: Array, o: Array, inv_d: Array, t_limit: Array) -> Array:
    """Whether the ray meets the box of a node's row between 0 and t_limit."""
    near, far, full = _slabs(row[0:3], row[3:6], o, inv_d)
    return full & (far >= jnp.maximum(near, 0.0)) & (near <= t_limit)


def nearest(h: Hierarchy, table: Array, width: int, leaf_test, o: Array, d: Array,
            kernel: Kernel | None = None, live: Array | None = None) -> tuple[Array, Array]:
    """Each ray's nearest hit among the hierarchy's primitives: (t, index) arrays (N,),
    inf and -1 where there is none; of equal distances, the smallest index. ``live``
    (N,): rays where it is False are not searched and hit nothing (all are, if None).

    ``table``: :func:`node_table` with rows of ``width``. ``leaf_test(rows, ids, o,
    d)`` gives one ray's t over a leaf's slots, from their rows (L, width) and ids
    (L,) (inf where a slot has no hit at t > 0). ``o``, ``d``: arrays (N, 3).
    ``kernel``: the same test in diffhall._search, used where :func:`native` says. No
    derivatives.

    The traversal needs no stack: each step tests one node's box; where the ray meets
    it before the nearest hit so far, it goes down to the child on the near side of
    the node's split (by the sign of the ray's direction along its axis) and notes
    in a trail (a bit per level) that the other child is still to be visited; else
    it goes to the deepest such child (:func:`_pending`)."""
    live = jnp.ones(o.shape[0], bool) if live is None else live
    if native(h, kernel):
        return _native_nearest(h, kernel, table, o, d, live)
    first_leaf = h.first_leaf

    def one(o, d, live):
        inv_d = _inverse_direction(d)

        def body(state):
            node, trail, t_best, best = state
            row = table[node]
            met = _meets(row, o, inv_d, t_best)
            leaf = node >= first_leaf
            rows, ids = _leaf_part(h, row, width)
            for t, i in zip(leaf_test(rows, ids, o, d), ids):
                better = met & leaf & ((t < t_best) | ((t == t_best) & (i < best)))
                t_best = jnp.where(better, t, t_best)
                best = jnp.where(better, i, best)
            descend = met & ~leaf
            level = 31 - jax.lax.clz(node)
            away = (d[row[6].astype(jnp.int32)] < 0).astype(jnp.int32)
            after, trail_after = _pending(node, level, trail)
            node = jnp.where(descend, 2 * node + away, after)
            trail = jnp.where(descend, trail | (1 << (level + 1)), trail_after)
            return node, trail, t_best, best

        state = (jnp.where(live, 1, 0).astype(jnp.int32), jnp.int32(0),
                 jnp.asarray(jnp.inf, o.dtype), jnp.int32(-1))
        _, _, t, i = jax.lax.while_loop(lambda s: s[0] != 0, body, state)
        return t, i

    return _in_chunks(one, o, d, live)


def _pending(node: Array, level: Array, trail: Array) -> tuple[Array, Array]:
    """Where an ordered traversal goes after node (at ``level``; root 0) and its
    subtree: the far child it has yet to visit at the deepest level of ``trail``
    (bit l: the far child at level l is pending), with that bit cleared; 0 if none."""
    pending = trail & ((2 << level) - 1)
    top = jnp.maximum(31 - jax.lax.clz(pending), 0)
    sibling = (node >> jnp.maximum(level - top, 0)) ^ 1
    return (jnp.where(pending != 0, sibling, 0),
            jnp.where(pending != 0, trail & ~(1 << top), trail))


def crossings(h: Hierarchy, table: Array, width: int, leaf_crossings, o: Array, d: Array,
              t_max: Array, n_groups: int, opaque: Array, kernel: Kernel | None = None
              ) -> Array:
    """How often each ray crosses each group's primitives strictly between 0 and
    t_max: floats (N, groups).

    ``table``: :func:`node_table`, whose ids are the primitives' groups.
    ``leaf_crossings(rows, o, d, t_max)`` gives one ray's crossings (0, 1 or 2) per
    slot of a leaf. ``opaque`` (groups,): groups whose every crossing makes the
    shadow factor 0. A ray stops once it has crossed opaque surfaces twice: the
    shadow factor and all its first derivatives in the factors are then 0, so the
    counts it has are as good as all of them. ``kernel``: as for :func:`nearest`. No
    derivatives."""
    if native(h, kernel):
        return _native_crossings(h, kernel, table, o, d, t_max, n_groups, opaque)
    first_leaf = h.first_leaf
    groups = jnp.arange(n_groups)

    def one(o, d, t_max):
        inv_d = _inverse_direction(d)

        def body(state):
            node, counts, dark = state
            row = table[node]
            met = _meets(row, o, inv_d, t_max)
            leaf = node >= first_leaf
            rows, group = _leaf_part(h, row, width)
            crossed = jnp.where(met & leaf & (group >= 0), leaf_crossings(rows, o, d, t_max),
                                0.0)
            counts = counts + jnp.sum(crossed[:, None] * (group[:, None] == groups), axis=0)
            dark = dark + jnp.sum(crossed * opaque[jnp.maximum(group, 0)])
            node = jnp.where(met & ~leaf, 2 * node, _next(node))
            return jnp.where(dark >= 2.0, 0, node), counts, dark

        # nothing lies strictly between 0 and a t_max of 0: no node to visit
        state = (jnp.where(t_max > 0, 1, 0).astype(jnp.int32), jnp.zeros(n_groups, o.dtype),
                 jnp.zeros((), o.dtype))
        return jax.lax.while_loop(lambda s: s[0] != 0, body, state)[1]

    return _in_chunks(one, o, d, t_max)


@dataclasses.dataclass(frozen=True)
class Kernel:
    """Which of diffhall._search's leaf tests a hierarchy's primitives take."""

    kind: int  # 0: spheres, rows (centre, radius); 2: triangles, rows (v0, e1, e2)
    in_plane2: float  # a triangle's IN_PLANE squared (diffhall.intersect.triangle_root)


KERNELS = {"nearest": "diffhall_bvh_nearest", "crossings": "diffhall_bvh_crossings"}
"""The XLA custom-call targets of diffhall._search's kernels, by traversal."""


@functools.cache
def register_kernels() -> bool:
    """Register diffhall._search's kernels with XLA for the CPU, once per process;
    whether they are there (False where the extension was not built)."""
    try:
        from . import _search
    except ImportError:
        return False
    for traversal, target in KERNELS.items():
        jax.ffi.register_ffi_target(target, getattr(_search, traversal), platform="cpu")
    return True


def kernels_search() -> bool:
    """Whether searches run as diffhall._search's kernels here: JAX's default backend
    is a CPU and the extension was built."""
    return jax.default_backend() == "cpu" and register_kernels()


def min_primitives(kind: str) -> int:
    """From how many primitives of a kind ("spheres" or "triangles") a scene searches
    them through a hierarchy: fewer where the kernels search (:func:`kernels_search`),
    never more than :data:`MIN_SPHERES` or :data:`MIN_TRIANGLES` say."""
    jax_min, kernel_min = {"spheres": (MIN_SPHERES, KERNEL_MIN_SPHERES),
                           "triangles": (MIN_TRIANGLES, KERNEL_MIN_TRIANGLES)}[kind]
    return min(jax_min, kernel_min) if kernels_search() else jax_min


def native(h: Hierarchy, kernel: Kernel | None) -> bool:
    """Whether a search of ``h`` runs as diffhall._search's kernel: on a CPU (JAX's
    default backend), where the extension was built, unless ``h.native`` is off (the
    traversal in JAX, which runs everywhere, for a GPU and to compare the two)."""
    return kernel is not None and h.native and kernels_search()


def _kernel_attributes(h: Hierarchy, kernel: Kernel) -> dict:
    return dict(kind=np.int64(kernel.kind), leaf_size=np.int64(h.leaf_size),
                first_leaf=np.int64(h.first_leaf), in_plane2=np.float64(kernel.in_plane2))


def _native_inputs(*arrays: Array) -> list[Array]:
    """Arrays of one dtype, without derivatives (the kernels have none)."""
    dtype = jnp.result_type(*arrays)
    return [jax.lax.stop_gradient(jnp.asarray(x, dtype)) for x in arrays]


def _native_nearest(h: Hierarchy, kernel: Kernel, table: Array, o: Array, d: Array,
                    live: Array) -> tuple[Array, Array]:
    table, o, d, live = _native_inputs(table, o, d, live)
    n = o.shape[0]
    call = jax.ffi.ffi_call(KERNELS["nearest"],
                            (jax.ShapeDtypeStruct((n,), o.dtype),
                             jax.ShapeDtypeStruct((n,), jnp.int32)),
                            vmap_method="sequential")
    return tuple(call(table, o, d, live, **_kernel_attributes(h, kernel)))


def _native_crossings(h: Hierarchy, kernel: Kernel, table: Array, o: Array, d: Array,
                      t_max: Array, n_groups: int, opaque: Array) -> Array:
    table, o, d, t_max, opaque = _native_inputs(table, o, d, t_max, opaque)
    call = jax.ffi.ffi_call(KERNELS["crossings"],
                            jax.ShapeDtypeStruct((o.shape[0], n_groups), o.dtype),
                            vmap_method="sequential")
    return call(table, o, d, t_max, opaque.reshape(n_groups), **_kernel_attributes(h, kernel))
