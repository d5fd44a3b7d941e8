"""Values computed once and stored, for XLA on the CPU (see :func:`computed_once`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array


def computed_once(tree, like: Array, tangents: bool = True):
    """``tree``'s float arrays unchanged, but computed once and stored.

    XLA on the CPU fuses each output of a step into its own loop and copies every
    cheap operation it depends on into each of them: a ray's whole shading would be
    recomputed for every colour channel, term and record it feeds. It never copies
    a division by a per-element array, so dividing by ones (1 + 0·``like``, ``like``
    being finite and per ray, which XLA cannot fold away) makes each value one
    stored array. Exact: x / 1 = x, with derivative 1 (``like`` gets none, which also
    keeps an infinite x from making 0 · inf there).

    With ``tangents=False`` only the values are stored; tangents pass through as they
    are (for values whose tangents have one consumer each, where storing is a copy).
    """
    leaves, treedef = jax.tree.flatten(tree)
    floats = [jnp.issubdtype(x.dtype, jnp.floating) for x in leaves]
    store = _stored if tangents else _stored_values
    stored = iter(store(tuple(x for x, f in zip(leaves, floats) if f),
                        jax.lax.stop_gradient(like)))
    return jax.tree.unflatten(treedef, [next(stored) if f else x
                                        for x, f in zip(leaves, floats)])


@jax.custom_jvp
def _stored(xs: tuple, like: Array) -> tuple:
    unit = 1.0 + 0.0 * like
    return tuple(x / unit for x in xs)


def _stored_jvp(primals, tangents):
    xs, like = primals
    dxs, _ = tangents
    # Tangents batched by jacfwd are (P, N) against a (N,) unit, and XLA turns a division
    # by a broadcast into a multiplication (which it does copy into consumers). A
    # conditional with two identity branches stores them instead: XLA cannot look
    # through it, and it is linear, so reverse mode transposes it. Zero tangents (of
    # values with no derivative: indices, counts, distances) stay out of it: through
    # it, each would be a stored array of zeros, copied at every step.
    live = [i for i, t in enumerate(dxs) if not isinstance(t, SymbolicZero)]
    pred = 1.0 + 0.0 * like.reshape(-1)[0] > 0  # always True (like is finite)
    stored = jax.lax.cond(pred, lambda t: t, lambda t: jax.tree.map(jnp.zeros_like, t),
                          tuple(dxs[i] for i in live))
    out = [jnp.zeros_like(x) for x in xs]
    for i, t in zip(live, stored):
        out[i] = t
    return _stored(xs, like), tuple(out)


_stored.defjvp(_stored_jvp, symbolic_zeros=True)


@jax.custom_jvp
def _stored_values(xs: tuple, like: Array) -> tuple:
    return _stored(xs, like)


@_stored_values.defjvp
def _stored_values_jvp(primals, tangents):
    return _stored(*primals), tangents[0]
