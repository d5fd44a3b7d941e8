"""The hand-written reverse pass over the ray tree: an image and its VJP.

:func:`trace_image_vjp` is what ``jax.vjp`` of :func:`diffhall.ray_tree.trace_rays`
computes, the image along a batch of rays and a function that maps the image's
cotangent to the cotangents of a part of the scene and of the rays, but with the
reverse pass over the tree written out: the forward scan keeps each node's record and
its shadow rays' crossing counts in slots of their own, one per node; a reverse scan
visits the nodes backwards, reads its node's children's cotangents from their slots
and writes the node's own in its slot, each node's own VJP by ``jax.vjp`` (which
recomputes its shading, but not its shadow rays). The materials' cotangents are taken
per ray through probes (:func:`material_probes`) and summed per object once, after
the reverse scan (:func:`probe_sums`). :func:`diffhall.loss_and_grad` calls it once
per tile.

Why it is not a ``jax.custom_vjp`` of ``trace_rays``:

- ``trace_rays`` is differentiated in both modes: ``jax.grad`` of a render, and
  forward mode for derivative images (``jax.jvp``, ``jax.jacfwd``). JAX cannot
  differentiate a ``custom_vjp`` function in forward mode; kept apart, the reverse
  pass changes nothing for ``jax.jvp``, ``jax.grad`` or nested derivatives of the
  render.
- ``loss_and_grad`` pulls a tile's loss back through the tree in the same step of
  its scan over tiles in which it traced that tile, so only one tile's records and
  counts are alive at a time. Under ``jax.grad``, a ``custom_vjp``'s backward rule
  runs after the whole forward pass: the residuals of every tile would have to be
  kept, or every tile traced again. Returning ``(image, vjp)`` as ``jax.vjp`` does
  lets the caller pull back at once.

Writing the reverse pass instead of letting JAX transpose the forward scan keeps
every buffer in place: JAX's transpose of a scan that reads a stack of records
zero-fills a whole stack-sized cotangent per read and adds it, and copies the stack
at every step.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array

from . import ray_tree
from .intersect import FEW_OBJECTS, Primitives, primitives
from .ray_tree import (
    OWN_TERMS,
    broadcast_rays,
    nothing_to_hit,
    put_children,
    read_slot,
    root_record,
    trace_node,
    trace_rays,
    tree_schedule,
    zeroed_slots,
)
from .shading import material_table, object_materials
from .vec import Vec3


def material_probes(table: dict, like: Array) -> dict:
    """Zeros per ray for each value of :func:`material_table` (its structure, each
    leaf ``like``'s shape; the shadow factor's ``k_st_F_st`` per material and ray).
    Added where a node reads those values, their cotangents are the per-ray cotangents
    of what the node read: reverse mode then sums them per object once for all nodes
    (:func:`probe_sums`) instead of once per node."""
    probes = {f: jax.tree.map(lambda _: jnp.zeros_like(like), v) for f, v in table.items()
              if f != "k_st_F_st"}
    probes["k_st_F_st"] = tuple(jnp.zeros((kF.shape[0], *like.shape), like.dtype)
                                for kF in table["k_st_F_st"])
    return probes


def probe_sums(ct_probes: dict, index: Array, n_objects: int) -> dict:
    """The cotangent of :func:`material_table` from its probes' cotangents (leaves of
    any shape, ``index`` that shape: the object each ray read, -1 for none)."""
    looked = {f: v for f, v in ct_probes.items() if f != "k_st_F_st"}
    leaves, treedef = jax.tree.flatten(looked)
    values = jnp.stack([x.reshape(-1) for x in leaves], axis=1)
    index = index.reshape(-1)
    if n_objects <= FEW_OBJECTS:
        one_hot = (index.reshape(-1, 1) == jnp.arange(n_objects)).astype(leaves[0].dtype)
        # one product for all fields, (objects, rays) @ (rays, fields): XLA:CPU runs
        # this orientation much faster than (fields, rays) @ (rays, objects)
        sums = (one_hot.T @ values).T
    else:
        # many objects: a sum per object by index (a one-hot matrix would have a
        # column per object); a miss (-1) goes to a last segment, dropped
        slot = jnp.where(index >= 0, index, n_objects).astype(jnp.int32)
        sums = jax.ops.segment_sum(values, slot, num_segments=n_objects + 1)[:-1].T
    out = jax.tree.unflatten(treedef, list(sums))
    # each leaf (nodes, objects, rays): summed over the nodes and the rays
    out["k_st_F_st"] = tuple(x.sum(axis=tuple(i for i in range(x.ndim) if i != 1))
                             for x in ct_probes["k_st_F_st"])
    return out


class _Forward(NamedTuple):
    """What the forward scan carries: buffers with one slot per node, written in place."""

    records: dict  # each node's record (and one slot, never written, for a leaf's children)
    counts: list  # each node's shadow rays' crossing counts, per light (materials, rays)
    image: tuple  # the colour accumulated so far


class _Reverse(NamedTuple):
    """What the reverse scan carries: buffers with one slot per node, written in place."""

    ct_records: dict  # the cotangent of each node's record (its differentiated fields)
    ct_probes: dict  # the cotangents of each node's material probes
    index: Array  # the object each ray of each node hit (-1: none, or a skipped node)
    ct_part: Any  # the cotangent of ``part`` from the nodes visited so far


def trace_image_vjp(build, part, o: Vec3, d: Vec3, geometry: bool = True,
                    spread: Array | None = None, searched: Primitives | None = None):
    """The image along rays (o, d) of the scene ``build(part)``, and its VJP, with
    the reverse pass over the tree written out by hand (see the module's docstring).

    Returns ``(image, vjp)``: ``image`` a colour (C arrays (N,)), as
    ``trace_rays(build(part), o, d, split=False, spread=spread)["image"]``; ``vjp(ct)``
    maps a cotangent colour of the image to ``(ct_part, ct_o, ct_d, ct_spread)``.

    ``searched``: the scene's primitives with their node tables, made once by the
    caller (:func:`~diffhall.ray_tree.primitives_once`); the searches in both scans
    read those tables, which have no derivatives.

    ``geometry=False`` says that no leaf of ``part`` moves a ray (``moves_rays``) and
    that (o, d) and the cones' ``spread`` do not depend on it: the rays down the tree
    are then constants, and the reverse pass leaves out their cotangents; ``ct_o``,
    ``ct_d`` and ``ct_spread`` are 0.

    The forward scan writes each node's children's records (17 values per ray in
    RGB) and its shadow rays' crossing counts in slots of their own, one per node
    (the nodes of :func:`~diffhall.ray_tree.tree_schedule`'s ``children``); the
    reverse scan visits the nodes backwards, reads its node's children's cotangents
    from their slots of the same layout and writes the node's own cotangent in its
    slot. A node none of whose rays exists is skipped both ways
    (:func:`~diffhall.ray_tree.any_exists`): its slots keep their zeros. All of it is
    read and written in place inside the scans' conditionals, not kept as the scans'
    outputs and inputs, which XLA would copy field by field on the way out of each
    conditional and on the way into the next.
    """
    scene = build(part)
    o, d = broadcast_rays(o, d)
    shape, dtype, C = o.x.shape, o.x.dtype, scene.n_channels
    root = root_record(o, d, C, spread)
    if nothing_to_hit(scene) or scene.dispersive:
        # a dispersive scene traces its channels one by one (ray_tree._trace_channels):
        # JAX's own reverse mode of that
        image, pullback = jax.vjp(
            lambda p, o, d, spread: trace_rays(build(p), o, d, split=False,
                                               spread=spread)["image"],
            part, o, d, root["spread"])
        return image, pullback
    schedule = tree_schedule(scene.depth)
    n_nodes = len(schedule["kind"])
    put = jax.lax.dynamic_update_index_in_dim
    # one slot per node and one, never written, for the leaves' children
    records = jax.tree.map(lambda buf, x: put(buf, x, 0, 0), zeroed_slots(root, n_nodes + 1),
                           root)
    xs = dict(node=jnp.arange(n_nodes), kind=jnp.asarray(schedule["kind"]),
              children=jnp.asarray(schedule["children"]))
    stored_counts = zeroed_slots(jax.eval_shape(lambda r: trace_node(scene, r, xs["kind"][0])[2],
                                                root), n_nodes)

    def alive(records, q):
        """Whether any ray of node q exists (its slot's ``exists``). ``any_exists`` is
        looked up in :mod:`diffhall.ray_tree` as the scans are traced, as the forward
        render's scan looks it up."""
        return ray_tree.any_exists({"exists": jax.lax.dynamic_index_in_dim(
            records["exists"], q, keepdims=False)})

    def traced(carry: _Forward, xs) -> _Forward:
        own, (reflected, transmitted), counts, _ = trace_node(
            scene, read_slot(carry.records, xs["node"]), xs["kind"], prims=searched)
        image = tuple(acc + sum(x[c] for x in own) for c, acc in enumerate(carry.image))
        records = put_children(carry.records, reflected, transmitted, xs["children"])
        stored_counts = jax.tree.map(lambda buf, x: put(buf, x, xs["node"], 0),
                                     carry.counts, counts)
        return _Forward(records, stored_counts, image)

    def step(carry: _Forward, xs):
        return jax.lax.cond(alive(carry.records, xs["node"]), traced, lambda c, xs: c,
                            carry, xs), None

    zero = jnp.zeros(shape, dtype)
    forward, _ = jax.lax.scan(step, _Forward(records, stored_counts, (zero,) * C), xs)
    records, stored_counts, image = forward.records, forward.counts, forward.image

    # the materials' cotangents are taken per ray through probes and summed per object
    # once, after the reverse scan: summed in each node's VJP, they would be a reduction
    # over the rays per object, field and node
    table, table_pullback = jax.vjp(lambda p: material_table(object_materials(build(p))), part)
    probes = material_probes(table, o.x)

    def frozen(p):
        scene = build(p)
        return scene.replace(materials=jax.lax.stop_gradient(scene.materials))

    # the records' fields the reverse pass differentiates (without the rays' origins,
    # directions and cones where those are constants)
    fields = [k for k in root if geometry or k not in ("o", "d", "w", "spread")]

    def differentiated(record: dict) -> dict:
        return {k: record[k] for k in fields}

    def vjp(ct_image: tuple):
        ct_image = tuple(jnp.broadcast_to(c, shape).astype(dtype) for c in ct_image)
        ct_own = [ct_image] * len(OWN_TERMS)
        ct_records = zeroed_slots(differentiated(root), n_nodes + 1)
        ct_part = jax.tree.map(jnp.zeros_like, part)
        # a skipped node's probes keep these: cotangent 0, no object
        ct_probes = zeroed_slots(probes, n_nodes)
        index = jnp.full((n_nodes, *shape), -1.0, dtype)

        def traced(carry: _Reverse, xs) -> _Reverse:
            q = xs["node"]
            r = read_slot(records, q)
            counts = read_slot(stored_counts, q)

            # the shadow rays' crossings are kept from the forward scan: they have no
            # derivative, and with 2 lights they are two thirds of a node's ray tests
            def node(p, dr, probes):
                scene = frozen(p)
                prims = None
                if searched is not None:
                    # differentiable primitives of p; the tables, searched only, as made
                    prims = dataclasses.replace(primitives(scene), tables=searched.tables,
                                                table_groups=searched.table_groups)
                own, children, _, index = trace_node(scene, {**r, **dr}, xs["kind"],
                                                     counts, probes, reverse=True, prims=prims)
                return (own, tuple(map(differentiated, children))), index

            _, pullback, node_index = jax.vjp(node, part, differentiated(r), probes,
                                              has_aux=True)
            ct_children = (read_slot(carry.ct_records, xs["children"][0]),
                           read_slot(carry.ct_records, xs["children"][1]))
            ct_p, ct_r, ct_node_probes = pullback((ct_own, ct_children))
            return _Reverse(
                ct_records=jax.tree.map(lambda buf, x: put(buf, x, q, 0), carry.ct_records,
                                        ct_r),
                ct_probes=jax.tree.map(lambda buf, x: put(buf, x, q, 0), carry.ct_probes,
                                       ct_node_probes),
                index=put(carry.index, node_index, q, 0),
                ct_part=jax.tree.map(jnp.add, carry.ct_part, ct_p))

        def back(carry: _Reverse, xs):
            # a skipped node's cotangents are 0 (see ray_tree.any_exists): its slot's zeros
            return jax.lax.cond(alive(records, xs["node"]), traced, lambda c, xs: c,
                                carry, xs), None

        reverse, _ = jax.lax.scan(back, _Reverse(ct_records, ct_probes, index, ct_part), xs,
                                  reverse=True)
        (ct_materials,) = table_pullback(probe_sums(reverse.ct_probes, reverse.index,
                                                    len(table["k_dr"])))
        ct_part = jax.tree.map(jnp.add, reverse.ct_part, ct_materials)
        if not geometry:
            return (ct_part, jax.tree.map(jnp.zeros_like, o), jax.tree.map(jnp.zeros_like, d),
                    jnp.zeros_like(root["spread"]))
        ct_root = read_slot(reverse.ct_records, jnp.asarray(0))
        return ct_part, ct_root["o"], ct_root["d"], ct_root["spread"]

    return image, vjp
