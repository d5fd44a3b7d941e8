"""The XLA options diffhall compiles its entry points with (:data:`COMPILER_OPTIONS`).

XLA on the CPU vectorises loops 256 bits wide by default, also on CPUs with AVX-512
(a default chosen for older chips, which slow their clocks on 512-bit
instructions). The tracer is arithmetic on arrays of rays: 512-bit vectors make its
gradient and its Jacobian faster and its forward render no slower
(docs/performance.md).

XLA also copies a loop's carried buffers where its default analysis cannot prove
that a value is dead before it is overwritten; the tracer's scans carry a stack of
ray records (and, in reverse mode, of their cotangents) written in place every
step. Copy insertion with region analysis proves more of those writes safe, so fewer
buffers are copied, with bit-identical results (docs/performance.md).
``loss_and_grad``'s per-node slots (``reverse_pass.trace_image_vjp``) depend on it:
without it they are copied every step.
"""

from __future__ import annotations

import functools
import os

import jax

from . import cache

# on before diffhall compiles anything (docs/cache.md)
cache.enable()


def _cpu_has_avx512() -> bool:
    """Whether this machine's CPU reports AVX-512 (Linux; False where it cannot tell)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return "avx512f" in line.split()
    except OSError:
        pass
    return False


def _options() -> dict:
    # an option set in XLA_FLAGS is the user's: left as it is
    flags = os.environ.get("XLA_FLAGS", "")
    options = {}
    if "xla_cpu_prefer_vector_width" not in flags and _cpu_has_avx512():
        options["xla_cpu_prefer_vector_width"] = 512
    if "xla_cpu_copy_insertion_use_region_analysis" not in flags:
        options["xla_cpu_copy_insertion_use_region_analysis"] = True
    return options


COMPILER_OPTIONS: dict = _options()
"""Options for ``jax.jit(..., compiler_options=...)``: copy insertion with region
analysis, and 512-bit vectors on a CPU with AVX-512 (either left out where
``XLA_FLAGS`` sets it). diffhall's entry points (``render``, ``render_terms``,
``loss_and_grad``, ``derivative_images``, the fits) compile with them when called
outside a ``jax.jit``. JAX takes compiler options from the outermost jit only: a
jitted function of yours that calls them compiles with its own, so pass these to it
(``jax.jit(f, compiler_options=diffhall.COMPILER_OPTIONS)``) for the same speed."""


def _staging() -> bool:
    """Whether this call is being staged into another program (a jit, or a
    transformation inside one), where JAX refuses compiler options.

    JAX says so only after tracing the function, so asking first saves tracing its
    body twice. False where JAX's internals are not as expected: then the tuned jit
    is tried and its refusal caught."""
    try:
        from jax._src import core
        from jax._src.interpreters import partial_eval as pe

        trace = core.trace_ctx.trace
        while trace is not None:
            if isinstance(trace, pe.DynamicJaxprTrace):
                return True
            trace = getattr(trace, "parent_trace", None)
    except (ImportError, AttributeError):
        pass
    return False


class _Jitted:
    """A function jitted twice: with :data:`COMPILER_OPTIONS` for calls at the top
    level, without them for calls inside another trace (a jit, scan or
    linearisation), where JAX refuses compiler options.

    The tuned jit's body is a call of the plain one, so that the function itself is
    traced once per signature, whichever way it is called first: JAX keeps the traced
    program of a jit, and a nested call with the same signature reuses it (a render
    traced for the target image is not traced again inside a fit's Jacobian). XLA
    inlines the call: the compiled program is the one the function alone gives."""

    def __init__(self, fun, kwargs: dict):
        functools.update_wrapper(self, fun)
        self._plain = plain = jax.jit(fun, **kwargs)

        @functools.wraps(fun)  # the signature, for static_argnames
        def staged(*args, **kw):
            return plain(*args, **kw)

        self._tuned = jax.jit(staged, compiler_options=COMPILER_OPTIONS, **kwargs) \
            if COMPILER_OPTIONS else None

    def __call__(self, *args, **kwargs):
        if self._tuned is not None and not _staging():
            try:
                return self._tuned(*args, **kwargs)
            except ValueError as e:
                # raised while staging, before anything is recorded in the outer trace
                if "top-level" not in str(e):
                    raise
        return self._plain(*args, **kwargs)

    def _cache_size(self) -> int:
        """Compilations so far, both ways."""
        tuned = self._tuned._cache_size() if self._tuned is not None else 0
        return self._plain._cache_size() + tuned


def jit(fun=None, **kwargs):
    """``jax.jit`` with :data:`COMPILER_OPTIONS` at the top level (see :class:`_Jitted`);
    usable as ``functools.partial(jit, static_argnames=...)``."""
    if fun is None:
        return functools.partial(jit, **kwargs)
    return _Jitted(fun, kwargs)


__all__ = ["COMPILER_OPTIONS", "jit"]
