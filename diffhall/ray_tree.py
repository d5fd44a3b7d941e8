"""The Hall ray tree (docs/model.md), traced node by node in one ``lax.scan``.

The tree is full and its shape static; its nodes are traced depth-first, each step
of the scan tracing one node for every ray of the batch (:func:`trace_node`, the
shading of :mod:`diffhall.shading`), the rays still to trace kept on a small stack
(see :func:`tree_schedule`). A ray that is not spawned (a miss above it, total
internal reflection) is traced anyway and weighted 0, unless no ray of the batch at
that node is: then the node is skipped (:func:`any_exists`). Colours are
accumulated top-down, each ray carrying its weight in the pixel, its throughput
(see :func:`trace_rays`), so no level's hits need to be kept for a bottom-up pass.

A ray's record, what its parent hands it (:func:`_child_records`), is a dict: the ray
(``o``, ``d``), its ``throughput`` (a colour), its parent's side of its "from
surfaces" factor (``k``, ``F``, ``T``: k_sr, F_sr, T_near for a reflected ray, k_st,
F_st, T_far for a transmitted one), ``exists`` (1 where the ray is spawned at all) and
its cone: ``w``, its width at the origin, and ``spread``, its angle (docs/model.md's
footprints).

Layout: every per-ray value is an array of shape (N,) — vectors are ``Vec3``,
colours tuples of C arrays — so XLA fuses each step into a few loops over the rays
(see :mod:`diffhall.vec` and :mod:`diffhall.fusion_barrier`).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import hall, textures
from .dispersion import channel_indices
from .fusion_barrier import fusion_barrier
from .intersect import Primitives, primitives, searched, with_tables
from .scene import Scene
from .shading import (
    Surface,
    channels,
    colour_where,
    local_terms,
    object_materials,
    spawn,
    surface_at,
)
from .vec import Vec3

TERMS = (
    "ambient",
    "diffuse",
    "specular_reflection",
    "specular_transmission",
    "reflection_from_surfaces",
    "transmission_from_surfaces",
)
"""The six terms of docs/model.md, in the lecture's order."""


def _child_records(s: Surface, throughput: tuple, exists: Array, spread: Array
                   ) -> tuple[dict, dict]:
    """What a ray hands to its reflected and its transmitted child: the child's ray
    and its cone (``w``, ``spread``: see :func:`diffhall.shading.child_cones`),
    the parent's side of its "from surfaces" term, ``throughput`` being the parent's
    weight in the pixel (0 where the parent missed: it spawns nothing), and whether the
    child exists (``exists``: whether the parent does; it must have hit a surface, and
    a transmitted child needs refraction, not TIR)."""
    o_r, d_r, o_t, d_t, refracts, spread_r, spread_t = spawn(s, spread)
    throughput = colour_where(s.hit, throughput, 0.0)
    spawns = jnp.where(s.hit, exists, 0.0)
    reflected = dict(o=o_r, d=d_r, throughput=throughput, k=s.k_sr, F=s.F_sr, T=s.T_near,
                     exists=spawns, w=s.width, spread=spread_r)
    transmitted = dict(o=o_t, d=d_t, throughput=throughput, k=s.k_st, F=s.F_st, T=s.T_far,
                       exists=jnp.where(refracts, spawns, 0.0), w=s.width, spread=spread_t)
    return reflected, transmitted


OWN_TERMS = ("ambient", "diffuse", "specular_reflection", "specular_transmission",
             "background")
"""The colours a node adds itself: its local terms and, where its rays miss, the
background, each times its throughput."""


def tree_schedule(depth: int) -> dict[str, np.ndarray]:
    """The nodes of the full tree in depth-first pre-order (reflected child first), and
    per node: its kind; ``slots``, where the stack of rays still to trace takes its
    reflected and transmitted children's records (a dummy slot for a leaf's); ``next``,
    the slot of the next node's record; ``to_term``, the (TERMS + background, own
    terms) matrix that adds its own colour to the first-hit terms: the root's terms
    are themselves, every other node's whole colour goes to the "from surfaces" term
    of the root's child its subtree hangs from; and ``children``, the nodes of its
    reflected and transmitted children (the number of nodes, a slot of nothing, for a
    leaf's: :func:`diffhall.reverse_pass.trace_image_vjp` keeps one slot per node).

    The stack has depth + 2 slots: its top is the next node, a node above the leaves
    replaces itself by its transmitted child and pushes its reflected one, a leaf pops.
    """
    kind, side, slots, nxt, children = [], [], [], [], []  # kind: 0 root, 1 R, 2 T
    dummy = depth + 1
    n_nodes = 2 ** (depth + 1) - 1

    def visit(level: int, k: int, s: int, top: int) -> None:
        q = len(kind)
        kind.append(k)
        side.append(s)
        children.append([n_nodes, n_nodes])
        if level < depth:
            slots.append((top + 1, top))
            nxt.append(top + 1)
            children[q][0] = len(kind)
            visit(level + 1, 1, s if level else 4, top + 1)
            children[q][1] = len(kind)
            visit(level + 1, 2, s if level else 5, top)
        else:
            slots.append((dummy, dummy))
            nxt.append(max(top - 1, 0))

    visit(0, 0, 0, 0)
    # rows: TERMS then "background"; the root's own colour is its first-hit split
    to_term = np.zeros((n_nodes, len(TERMS) + 1, len(OWN_TERMS)))
    to_term[0, [0, 1, 2, 3, 6], :] = np.eye(len(OWN_TERMS))
    for q in range(1, n_nodes):
        to_term[q, side[q], :] = 1.0
    return dict(kind=np.asarray(kind), slots=np.asarray(slots), next=np.asarray(nxt),
                to_term=to_term, children=np.asarray(children))


def trace(scene: Scene, o: Float[Array, "N 3"], d: Float[Array, "N 3"]) -> dict[str, Array]:
    """The colour along each ray, split into docs/model.md's six terms at the first hit.

    Returns the six ``TERMS`` plus ``"background"`` (the background colour where the
    ray itself hit nothing); they sum to the colour I along each ray. Shapes (N, C).
    :func:`trace_rays` is the same on ``Vec3`` rays, with colours (C, N).
    """
    terms = trace_rays(scene, Vec3.of(o), Vec3.of(d))
    return {k: jnp.stack(v, axis=-1) for k, v in terms.items()}


def trace_node(scene: Scene, r: dict, kind: Array, counts: list[tuple] | None = None,
               probes: dict | None = None, reverse: bool = False,
               prims: Primitives | None = None
               ) -> tuple[list[tuple], tuple[dict, dict], list[tuple], Array]:
    """One node of the tree for every ray of record ``r``: its own colour terms
    (``OWN_TERMS``, weighted by its throughput), its children's records, its shadow
    rays' crossing counts (``counts``, if given, are used instead of computed) and the
    index of the object each ray hit. ``kind``: 0 root, 1 reflected, 2 transmitted (a
    traced scalar); ``probes``: see :func:`diffhall.reverse_pass.material_probes`.
    ``reverse``: the node is differentiated by the hand-written reverse pass
    (:mod:`diffhall.reverse_pass`), which runs faster with its own terms' cotangents
    stored; forward mode, where each of their tangents has one consumer, runs faster
    without. ``prims``: the scene's primitives, made once by the caller (else here)."""
    if prims is None:
        prims = primitives(scene)
    mats = object_materials(scene)
    # a ray that does not exist has throughput 0 (so has every ray below it): it is not
    # searched for, and hits nothing
    s = surface_at(scene, prims, mats, r["o"], r["d"], (r["w"], r["spread"]), probes,
                   live=r["exists"] > 0.5)
    # the throughput: the parent's "from surfaces" factor times the parent's throughput
    from_reflection = channels(hall.specular_reflection_from_surfaces,
                               r["k"], r["F"], r["throughput"], r["T"], s.t, s.hit)
    from_transmission = channels(hall.specular_transmission_from_surfaces,
                                 r["k"], r["F"], r["throughput"], r["T"], s.t, s.hit,
                                 r["exists"] > 0.5)
    throughput = tuple(jnp.select([kind == 1, kind == 2], [a, b], at_root)
                       for a, b, at_root in zip(from_reflection, from_transmission,
                                                r["throughput"]))
    throughput = fusion_barrier(throughput, s.t)
    own, counts = local_terms(scene, prims, mats, s, counts, probes)
    own["background"] = tuple(jnp.where(s.hit, 0.0, b)
                              for b in background(scene, r["d"], r["spread"]))
    own = [tuple(b * x for b, x in zip(throughput, own[k])) for k in OWN_TERMS]
    own = fusion_barrier(own, s.t, tangents=reverse)
    return own, _child_records(s, throughput, r["exists"], r["spread"]), counts, s.index


def background(scene: Scene, d: Vec3, spread: Array) -> tuple:
    """What a ray along d that hits nothing sees: the environment map, filtered over
    the ray's angular footprint, or the background colour."""
    env = scene.environment
    if env is None:
        return tuple(scene.background)
    levels = textures.mip_levels(env.texels)
    return textures.environment_lookup(levels, d, env.rotate, jnp.where(spread >= 0, spread,
                                                                         -spread))


def any_exists(r: dict) -> Array:
    """Whether any ray of record ``r`` exists (see :func:`_child_records`).

    Where none does, the scans skip the node (a ``lax.cond``): its rays and every ray
    below them have weight 0 with derivative 0 (the parent's miss masks its weight and
    its coefficients, TIR masks a transmitted ray's), so their colours and every
    cotangent they pass on are exactly 0. Skipped in the forward render and in both
    modes of differentiation (and in :mod:`diffhall.reverse_pass`, which looks this
    function up here)."""
    return jnp.any(r["exists"] > 0.5)


def _without_children(records: dict, slots: Array) -> dict:
    """The stack with the children at ``slots`` marked as not existing (their other
    fields are left as they are: nothing reads them), for a node that is skipped
    (:func:`any_exists`)."""
    put = jax.lax.dynamic_update_index_in_dim
    none = jnp.zeros_like(records["exists"][0])
    return {**records, "exists": put(put(records["exists"], none, slots[0], 0), none,
                                      slots[1], 0)}


def broadcast_rays(o: Vec3, d: Vec3) -> tuple[Vec3, Vec3]:
    """The rays' origins and directions broadcast to one shape (N,)."""
    shape = jnp.broadcast_shapes(*(a.shape for a in (*o, *d)))
    return tuple(Vec3(*(jnp.broadcast_to(a, shape) for a in v)) for v in (o, d))


def root_record(o: Vec3, d: Vec3, C: int, spread: Array | None = None) -> dict:
    """The record of the tree's root: the rays (o, d), throughput 1, unit "from
    surfaces" factors, every ray existing (see :func:`_child_records`), and cones of
    width 0 at the eye opening by ``spread`` (0: a point sample, no footprint)."""
    one = jnp.ones_like(o.x)
    spread = jnp.zeros_like(one) if spread is None else jnp.broadcast_to(spread, one.shape)
    return dict(o=o, d=d, throughput=(one,) * C, k=one, F=(one,) * C, T=(one,) * C,
                exists=one, w=jnp.zeros_like(one), spread=spread.astype(one.dtype))


def nothing_to_hit(scene: Scene) -> bool:
    """Whether the scene has no object (every ray sees the background)."""
    return not (scene.spheres.material or scene.planes.material or scene.triangles)


def zeroed_slots(tree, n: int):
    """``n`` zeroed slots of each leaf of ``tree``: arrays (n, *leaf.shape)."""
    return jax.tree.map(lambda x: jnp.zeros((n, *x.shape), x.dtype), tree)


def put_children(records: dict, reflected: dict, transmitted: dict, slots: Array) -> dict:
    """The stack with the children's records written at ``slots`` (in place)."""
    put = jax.lax.dynamic_update_index_in_dim
    return jax.tree.map(lambda buf, a, b: put(put(buf, a, slots[0], 0), b, slots[1], 0),
                        records, reflected, transmitted)


def read_slot(records: dict, slot: Array) -> dict:
    """The record (or any tree of per-slot buffers) at ``slot``."""
    return jax.tree.map(lambda x: jax.lax.dynamic_index_in_dim(x, slot, keepdims=False),
                        records)


class _Scan(NamedTuple):
    """What :func:`trace_rays`' scan carries from one node to the next."""

    stack: dict  # the records of the rays still to trace, one slot per level and a dummy
    # the record of the next node, read at the end of the step before: read at the start
    # of its step, ahead of that step's writes to the stack, it makes XLA copy the stack
    record: dict
    terms: tuple  # the colours accumulated so far: TERMS and "background", or the image


def primitives_once(scene: Scene) -> Primitives | None:
    """The scene's primitives, with their node tables (:func:`diffhall.intersect.
    with_tables`), for a caller to make once and hand to every :func:`trace_rays` of
    its tiles; None where nothing is searched through a hierarchy (each node makes its
    primitives, as cheap there as handing them down)."""
    prims = primitives(scene)
    if not searched(prims):
        return None
    return with_tables(prims, object_materials(scene).material_of)


def trace_rays(scene: Scene, o: Vec3, d: Vec3, split: bool = True,
               spread: Array | None = None, prims: Primitives | None = None
               ) -> dict[str, tuple]:
    """:func:`trace` on rays given as ``Vec3`` of shape (N,); each term is a colour,
    a tuple of C arrays (N,). With ``split=False`` only their sum, ``{"image": I}``
    (cheaper: one accumulator per channel instead of seven). ``spread``: each ray's
    cone angle (:func:`diffhall.camera.pixel_spread` for camera rays), which sets the
    footprints that filter textures; None, a point sample. ``prims``: the scene's
    primitives, made once by the caller (:func:`primitives_once`), else at each node.

    The model's recursion I = local + k_sr F_sr I_sr T_near^dist_r + k_st F_st I_st
    T_far^dist_t is linear in I_sr and I_st, so it is evaluated top-down: every ray of
    the tree carries its weight in the pixel, its throughput (the product of the "from
    surfaces" factors above it), and adds throughput × (local + background) to the
    first-hit term of its subtree. One ``lax.scan`` step traces one node of the tree
    for all N rays, so the compiled program holds the tree's body once, whatever the
    depth.
    """
    o, d = broadcast_rays(o, d)
    if scene.dispersive:
        return _trace_channels(scene, o, d, split, spread, prims)
    shape, dtype, C = o.x.shape, o.x.dtype, scene.n_channels
    zero = jnp.zeros(shape, dtype)
    root = root_record(o, d, C, spread)
    if nothing_to_hit(scene):
        # nothing to hit: every ray sees the background
        seen = tuple(jnp.broadcast_to(b, shape).astype(dtype)
                     for b in background(scene, d, root["spread"]))
        return ({**{k: (zero,) * C for k in TERMS}, "background": seen} if split
                else {"image": seen})
    schedule = tree_schedule(scene.depth)
    # the stack of records of rays still to trace
    records = zeroed_slots(root, scene.depth + 2)

    # Rematerialised in reverse mode: the scan then keeps only each node's record, not
    # the hundreds of values its shading makes.
    node = jax.checkpoint(lambda r, kind: trace_node(scene, r, kind, prims=prims)[:2],
                          prevent_cse=False)

    def traced(carry: _Scan, xs) -> _Scan:
        own, (reflected, transmitted) = node(carry.record, xs["kind"])
        if split:
            # to_term[q] is a constant per node: a handful of scalar multiply-adds
            terms = tuple(
                tuple(acc + sum(xs["to_term"][i, j] * own[j][c] for j in range(len(own)))
                      for c, acc in enumerate(term))
                for i, term in enumerate(carry.terms))
        else:
            terms = (tuple(acc + sum(x[c] for x in own)
                           for c, acc in enumerate(carry.terms[0])),)
        records = put_children(carry.stack, reflected, transmitted, xs["slots"])
        return _Scan(records, read_slot(records, xs["next"]), terms)

    def skipped(carry: _Scan, xs) -> _Scan:
        records = _without_children(carry.stack, xs["slots"])
        return _Scan(records, read_slot(records, xs["next"]), carry.terms)

    def step(carry: _Scan, xs):
        return jax.lax.cond(any_exists(carry.record), traced, skipped, carry, xs), None

    xs = {k: jnp.asarray(schedule[k], dtype=dtype if k == "to_term" else None)
          for k in ("kind", "slots", "next", "to_term")}
    terms = tuple((zero,) * C for _ in range(len(TERMS) + 1 if split else 1))
    terms = jax.lax.scan(step, _Scan(records, root, terms), xs)[0].terms
    if not split:
        return {"image": terms[0]}
    return dict(zip((*TERMS, "background"), terms))


def with_indices(scene: Scene, eta: Array) -> Scene:
    """The scene with every material's index of refraction ``eta`` (M,), the same in
    every channel: what one channel of a dispersive scene is traced in."""
    materials = dataclasses.replace(scene.materials, eta=eta, eta_law=())
    return dataclasses.replace(scene, materials=materials)


def _trace_channels(scene: Scene, o: Vec3, d: Vec3, split: bool, spread: Array | None,
                    prims: Primitives | None = None) -> dict[str, tuple]:
    """:func:`trace_rays` of a dispersive scene: each channel c is the channel c of the
    tree traced with every material's index at c (:func:`diffhall.dispersion.
    channel_indices`), so its transmitted rays follow their own directions and H', R
    and TIR are the channel's own. The channels are traced one after another by one
    ``lax.map``: the program holds the tree once."""
    indices = channel_indices(scene.materials, scene.channel_wavelengths())

    def one_channel(c):
        eta = jax.lax.dynamic_index_in_dim(indices, c, axis=1, keepdims=False)
        terms = trace_rays(with_indices(scene, eta), o, d, split, spread, prims)
        return {k: jax.lax.dynamic_index_in_dim(jnp.stack(v), c, keepdims=False)
                for k, v in terms.items()}

    out = jax.lax.map(one_channel, jnp.arange(scene.n_channels))
    return {k: tuple(v[c] for c in range(scene.n_channels)) for k, v in out.items()}
