"""A fusion barrier for XLA on the CPU: values computed once and stored (see
:func:`fusion_barrier`)."""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array


def fusion_barrier(tree, like: Array, tangents: bool = True):
    """``tree``'s float arrays unchanged, behind a fusion barrier: computed once and
    stored, instead of recomputed inside every loop that reads them.

    XLA on the CPU fuses each output of a step into its own loop and copies every
    cheap operation it depends on into each of them: a ray's whole shading would be
    recomputed for every colour channel, term and record it feeds. It never copies
    a division by a per-element array, so dividing by ones (1 + 0·``like``, ``like``
    being finite and per ray, which XLA cannot fold away) makes each value one
    stored array. Exact: x / 1 = x, with derivative 1 (``like`` gets none, which also
    keeps an infinite x from making 0 · inf there).

    With ``tangents=False`` only the values are stored; tangents pass through as they
    are (for values whose tangents have one consumer each, where storing is a copy).
    Traced inside :func:`forward_mode_only`, tangents are stored in a way only forward
    mode can use (see there).
    """
    leaves, treedef = jax.tree.flatten(tree)
    floats = [jnp.issubdtype(x.dtype, jnp.floating) for x in leaves]
    store = ((_barrier_forward if _forward_mode_only else _barrier) if tangents
             else _barrier_values)
    stored = iter(store(tuple(x for x, f in zip(leaves, floats) if f),
                        jax.lax.stop_gradient(like)))
    return jax.tree.unflatten(treedef, [next(stored) if f else x
                                        for x, f in zip(leaves, floats)])


@jax.custom_jvp
def _barrier(xs: tuple, like: Array) -> tuple:
    unit = 1.0 + 0.0 * like
    return tuple(x / unit for x in xs)


def _barrier_jvp(primals, tangents):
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
    return _barrier(xs, like), tuple(out)


_barrier.defjvp(_barrier_jvp, symbolic_zeros=True)

_forward_mode_only = False


@contextlib.contextmanager
def forward_mode_only():
    """Within this block, :func:`fusion_barrier` stores tangents by dividing them by
    1 + 0·tangent, each a stored array (one loop, no copy), instead of passing them
    through the identity conditional of :func:`_barrier_jvp` (a copy per tangent and
    step). Exact, but not linear in the tangent: values traced here can be
    differentiated in forward mode only (``jax.jvp``, ``jax.jacfwd``); reverse mode
    through them fails to transpose, loudly. Used by :mod:`diffhall.derivatives`,
    which traces the render for forward mode alone. Functions jitted inside must key
    their compilations on :func:`is_forward_mode_only` (see ``render._render``)."""
    global _forward_mode_only
    before, _forward_mode_only = _forward_mode_only, True
    try:
        yield
    finally:
        _forward_mode_only = before


def is_forward_mode_only() -> bool:
    """Whether :func:`forward_mode_only` is active (a static property of a trace)."""
    return _forward_mode_only


@jax.custom_jvp
def _barrier_forward(xs: tuple, like: Array) -> tuple:
    return _barrier(xs, like)


def _barrier_forward_jvp(primals, tangents):
    xs, like = primals
    dxs, _ = tangents
    # a tangent batched by jacfwd (P, N) divided by a unit of its own shape: XLA keeps
    # the division (it would turn one by a broadcast (N,) into a multiplication and
    # copy that into every consumer)
    out = [jnp.zeros_like(x) if isinstance(t, SymbolicZero)
           else t / (1.0 + 0.0 * jax.lax.stop_gradient(t)) for x, t in zip(xs, dxs)]
    return _barrier_forward(xs, like), tuple(out)


_barrier_forward.defjvp(_barrier_forward_jvp, symbolic_zeros=True)


@jax.custom_jvp
def _barrier_values(xs: tuple, like: Array) -> tuple:
    return _barrier(xs, like)


@_barrier_values.defjvp
def _barrier_values_jvp(primals, tangents):
    return _barrier(*primals), tangents[0]
