"""Values computed once and stored, for XLA on the CPU (see :func:`computed_once`)."""

from __future__ import annotations

import contextlib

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
    Traced inside :func:`forward_only`, tangents are stored in a way only forward mode
    can use (see there).
    """
    leaves, treedef = jax.tree.flatten(tree)
    floats = [jnp.issubdtype(x.dtype, jnp.floating) for x in leaves]
    store = (_stored_forward if _forward_only else _stored) if tangents else _stored_values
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

_forward_only = False


@contextlib.contextmanager
def forward_only():
    """Within this block, :func:`computed_once` stores tangents by dividing them by
    1 + 0·tangent, each a stored array (one loop, no copy), instead of passing them
    through the identity conditional of :func:`_stored_jvp` (a copy per tangent and
    step). Exact, but not linear in the tangent: values traced here can be
    differentiated in forward mode only (``jax.jvp``, ``jax.jacfwd``); reverse mode
    through them fails to transpose, loudly. Used by :mod:`diffhall.derivatives`,
    which traces the render for forward mode alone (the Jacobian 15 % faster on the
    bench scene). Functions jitted inside must key their compilations on
    :func:`is_forward_only` (see ``render._render``)."""
    global _forward_only
    before, _forward_only = _forward_only, True
    try:
        yield
    finally:
        _forward_only = before


def is_forward_only() -> bool:
    """Whether :func:`forward_only` is active (a static property of a trace)."""
    return _forward_only


@jax.custom_jvp
def _stored_forward(xs: tuple, like: Array) -> tuple:
    return _stored(xs, like)


def _stored_forward_jvp(primals, tangents):
    xs, like = primals
    dxs, _ = tangents
    # a tangent batched by jacfwd (P, N) divided by a unit of its own shape: XLA keeps
    # the division (it would turn one by a broadcast (N,) into a multiplication and
    # copy that into every consumer)
    out = [jnp.zeros_like(x) if isinstance(t, SymbolicZero)
           else t / (1.0 + 0.0 * jax.lax.stop_gradient(t)) for x, t in zip(xs, dxs)]
    return _stored_forward(xs, like), tuple(out)


_stored_forward.defjvp(_stored_forward_jvp, symbolic_zeros=True)


@jax.custom_jvp
def _stored_values(xs: tuple, like: Array) -> tuple:
    return _stored(xs, like)


@_stored_values.defjvp
def _stored_values_jvp(primals, tangents):
    return _stored(*primals), tangents[0]
