"""Traced programs kept on disk beside the compiled ones (docs/cache.md): a second
process with the same scene structure neither compiles nor traces its render or its
fit's Jacobian again.

JAX's persistent cache stores what XLA compiled, under a key of the program's HLO;
to know that HLO, a process must first trace its Python functions, which for the
ray tree takes seconds. :func:`call` runs a function through a ``jax.export`` of it,
serialised in the ``traced`` folder of the compilation cache under a key of
everything that decides what the trace gives: the arguments' structure (pytree
definitions, static fields included), shapes and dtypes, the caller's static
arguments, the source of the diffhall and fitting packages (a program traced by other
code is never reused), the jax and jaxlib versions, ``jax_enable_x64``, the backend,
and the ``JAX_*`` and ``XLA_*`` environment. Entries are written whole (a temporary
name renamed into place) with a checksum; a damaged or unreadable one is traced
again, with one :class:`diffhall.cache.CacheWarning`.

The command line keeps traced programs (:func:`kept`, around each command): it is
where a process starts for one render or one fit. In Python, ``with
diffhall.traced.kept():`` does the same; elsewhere, and for calls under ``jit``,
``grad`` or ``vmap`` (the arguments are tracers) or where the cache is off, the
function is traced and compiled as a plain ``jax.jit`` would.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax

from . import cache

FOLDER = "traced"
"""The folder, in the compilation cache's, that holds the traced programs."""

_programs: dict[str, Callable] = {}  # key -> the loaded program, jitted, in this process
_active: list[bool] = []


@contextlib.contextmanager
def kept():
    """Within it, :func:`call` keeps and reuses traced programs."""
    _active.append(True)
    try:
        yield
    finally:
        _active.pop()


def active() -> bool:
    """Whether traced programs are kept here (inside :func:`kept`)."""
    return bool(_active)
_source: list[str] = []


def _source_digest() -> str:
    """A digest of every Python file of the diffhall and fitting packages."""
    if not _source:
        h = hashlib.sha256()
        root = Path(__file__).resolve().parent
        for package in (root, root.parent / "fitting"):
            for file in sorted(package.rglob("*.py")):
                h.update(str(file.relative_to(package.parent)).encode())
                h.update(file.read_bytes())
        _source.append(h.hexdigest())
    return _source[0]


def program_key(name: str, treedef: Any, leaves: list, static: tuple) -> str:
    """The key of a traced program (see the module's docstring)."""
    import jaxlib

    environment = sorted((k, v) for k, v in os.environ.items()
                         if k.startswith(("JAX_", "XLA_")))
    parts = (name, repr(treedef),
             [(tuple(x.shape), str(x.dtype)) for x in leaves],
             repr(static), _source_digest(), jax.__version__, jaxlib.__version__,
             bool(jax.config.jax_enable_x64), jax.default_backend(), environment)
    return hashlib.sha256(repr(parts).encode()).hexdigest()


def _store() -> cache.FolderCache | None:
    folder = cache.enabled_dir()
    if folder is None:
        return None
    path = Path(folder) / FOLDER
    if cache._usable(path) is not None:
        return None
    return cache.FolderCache(path)


def call(name: str, fn: Callable, *args: Any, static: tuple = (),
         compiler_options: dict | None = None) -> Any:
    """``fn(*args)``, by a traced program kept on disk where that is possible.

    ``fn`` is a function of the pytrees ``args`` whose leaves are arrays (its other
    arguments bound, and named in ``static``, which goes into the key), with no
    host callbacks and no ``jax.jit`` of its own that sets compiler options (a nested
    jit may not); ``compiler_options`` are the program's. ``name`` names the program
    in its key."""
    leaves, treedef = jax.tree.flatten(args)
    if not active() or any(isinstance(x, jax.core.Tracer) or not hasattr(x, "shape")
                           for x in leaves):
        return jax.jit(fn, compiler_options=compiler_options)(*args)
    store = _store()
    if store is None:
        return jax.jit(fn, compiler_options=compiler_options)(*args)
    key = program_key(name, treedef, leaves, static)
    program = _programs.get(key)
    if program is None:
        exported = None
        data = store.get(key)
        if data is not None:
            try:
                exported = jax.export.deserialize(bytearray(data))
            except Exception as err:  # noqa: BLE001 - any damage is a miss, traced again
                cache._warn_once(f"traced program {key[:12]} cannot be read "
                                 f"({type(err).__name__}); tracing it again")
        if exported is None:
            def flat(*xs):
                return fn(*jax.tree.unflatten(treedef, xs))

            specs = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves]
            exported = jax.export.export(jax.jit(flat))(*specs)
            try:
                data = exported.serialize()
            except Exception as err:  # noqa: BLE001 - not kept: used in this process only
                cache._warn_once(f"traced program {key[:12]} cannot be serialised "
                                 f"({type(err).__name__}: {err})")
            else:
                store.put(key, data)
        program = jax.jit(exported.call, compiler_options=compiler_options)
        _programs[key] = program
    # the program takes its arguments' dtypes strongly (a weakly typed scalar, a Python
    # number's, would make jit compile it again)
    strong = [jax.numpy.asarray(x, dtype=x.dtype) if getattr(x, "weak_type", False) else x
              for x in leaves]
    # on one device, committed: arguments that differ only in that compile again
    return program(*jax.device_put(strong, jax.devices()[0]))


def forget() -> None:
    """Drop this process's loaded programs (the files stay)."""
    _programs.clear()


__all__ = ["FOLDER", "active", "call", "forget", "kept", "program_key"]
