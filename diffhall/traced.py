"""Compiled programs kept on disk whole, traced and lowered (docs/cache.md): a second
process with the same scene structure neither traces, lowers nor compiles its render
or its fit's Jacobian again.

JAX's persistent cache stores what XLA compiled, under a key of the program's HLO;
to know that HLO, a process must first trace its Python functions (seconds, for the
ray tree) and lower them to HLO (a few tenths of a second). :func:`call` compiles a
function once and keeps the executable (``jax.experimental.serialize_executable``)
in the ``traced`` folder of the compilation cache, under a key of everything that
decides the program: the arguments' structure (pytree definitions, static fields
included), shapes and dtypes, the caller's static arguments, the compiler options,
the source of the diffhall and fitting packages (a program traced by other code is
never reused), the jax and jaxlib versions, ``jax_enable_x64``, the devices (on a
CPU, its instruction-set extensions too) and the ``JAX_*`` and ``XLA_*``
environment. Entries are written whole (a temporary name renamed into place) with a
checksum; a damaged or unloadable one is compiled again, with one
:class:`diffhall.cache.CacheWarning`.

The command line keeps its programs so (:func:`kept`, around each command): it is
where a process starts for one render or one fit. In Python, ``with
diffhall.traced.kept():`` does the same; elsewhere, and for calls under ``jit``,
``grad`` or ``vmap`` (the arguments are tracers) or where the cache is off, the
function is traced and compiled as a plain ``jax.jit`` would.

Loading a program takes time too (a fit's Jacobian: half a second, XLA reading its
HLO back), and XLA does it without Python's lock. ``kept(hint)`` names the work (the
command line names it by its arguments): the keys of the programs the last work of
that name called are stored under the hint, and the next one loads them in a thread
of its own while the main thread imports, reads the scene and traces what is not
kept. A program is used only where :func:`call` asks for its key, so a hint that is
out of date costs a load in that thread and nothing else.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import pickle
import re
import threading
from collections.abc import Callable
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import jax
import numpy as np

from . import cache

FOLDER = "traced"
"""The folder, in the compilation cache's, that holds the kept programs."""

_programs: dict[str, Callable] = {}  # key -> the loaded program, in this process
_pending: dict[str, Future] = {}  # key -> the program a hint's thread is loading
_active: list[list[str]] = []  # per kept(): the keys call() asked for, in order


@contextlib.contextmanager
def kept(hint: str | None = None):
    """Within it, :func:`call` keeps and reuses compiled programs. ``hint`` names the
    work done within (the command line's arguments, say): the programs the last work
    of that name called are loaded ahead, in a thread (see the module's docstring)."""
    store = _store() if hint else None
    hint_key = _hint_key(hint) if store else None
    before = _prefetch(store, hint_key)
    used: list[str] = []
    _active.append(used)
    try:
        yield
    finally:
        _active.pop()
        if hint_key is not None and used and used != before:
            store.put(hint_key, "\n".join(used).encode())


def _hint_key(hint: str) -> str:
    """The store's key of the programs a hint names."""
    return "hint-" + hashlib.sha256(hint.encode()).hexdigest()


def _prefetch(store: cache.FolderCache | None, hint_key: str | None) -> list[str]:
    """Start loading, in a thread, the programs listed under ``hint_key``; their keys."""
    data = store.get(hint_key) if hint_key is not None else None
    try:
        keys = data.decode().split("\n") if data else []
    except UnicodeDecodeError:
        keys = []
    keys = [k for k in keys if re.fullmatch(r"[0-9a-f]{64}", k)
            and k not in _programs and k not in _pending]
    if not keys:
        return keys
    futures = [_pending.setdefault(k, Future()) for k in keys]

    def load() -> None:
        for key, future in zip(keys, futures, strict=True):
            if not future.set_running_or_notify_cancel():
                continue
            try:
                entry = store.get(key)
                future.set_result(None if entry in (None, _UNSTORABLE)
                                  else _loaded(entry, key))
            except BaseException as err:  # noqa: BLE001 - the caller loads it itself
                future.set_exception(err)

    threading.Thread(target=load, name="diffhall-prefetch", daemon=True).start()
    return keys


def active() -> bool:
    """Whether compiled programs are kept here (inside :func:`kept`)."""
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


_machine: list[tuple] = []


def _machine_key() -> tuple:
    """What a compiled program depends on beyond jax's versions: the devices, and on a
    CPU its instruction-set extensions (XLA compiles for the host's, so a folder shared
    between machines must not hand one machine's program to another)."""
    if not _machine:
        device = jax.devices()[0]
        flags = ""
        if device.platform == "cpu":
            try:
                with open("/proc/cpuinfo") as f:
                    flags = next((line for line in f if line.startswith(("flags", "Features"))),
                                 "")
            except OSError:
                import platform

                flags = platform.processor() or platform.machine()
        _machine.append((device.platform, device.device_kind,
                         getattr(device.client, "platform_version", ""), jax.device_count(),
                         hashlib.sha256(flags.encode()).hexdigest()))
    return _machine[0]


def program_key(name: str, treedef: Any, leaves: list, static: tuple,
                compiler_options: dict | None = None) -> str:
    """The key of a compiled program (see the module's docstring)."""
    import jaxlib

    environment = sorted((k, v) for k, v in os.environ.items()
                         if k.startswith(("JAX_", "XLA_")))
    parts = (name, repr(treedef),
             [(tuple(x.shape), str(x.dtype)) for x in leaves],
             repr(static), sorted((compiler_options or {}).items()), _source_digest(),
             jax.__version__, jaxlib.__version__, bool(jax.config.jax_enable_x64),
             _machine_key(), environment)
    return hashlib.sha256(repr(parts).encode()).hexdigest()


def _store() -> cache.FolderCache | None:
    folder = cache.enabled_dir()
    if folder is None:
        return None
    path = Path(folder) / FOLDER
    if cache._usable(path) is not None:
        return None
    return cache.FolderCache(path)


_UNSTORABLE = b"diffhall: a program that cannot be stored\n"
"""What the store holds for a program it cannot hold (see :func:`_kept`)."""


def _initialize_lapack() -> None:
    """Give LAPACK's kernels the addresses a program calls them by. JAX does it when it
    lowers a linear-algebra operation; a process that loads a stored program lowers
    none, and the program would call through null pointers (a crash)."""
    from jax._src.lax import linalg

    linalg.initialize_lapack()


def _register_searches() -> None:
    """Register diffhall._search's kernels, which a stored render calls by name."""
    from . import bvh

    if not bvh.register_kernels():
        raise RuntimeError("the program calls diffhall._search, which is not built here")


def _custom_calls(compiled: Any) -> set[str]:
    """The custom-call targets (kernels outside XLA) the compiled program calls."""
    return set(re.findall(r'custom_call_target="([^"]+)"', compiled.as_text()))


def _loaded(data: bytes, key: str) -> Callable | None:
    """The compiled program ``data`` holds, loaded; None where it cannot be loaded (a
    damaged entry: one warning)."""
    from jax.experimental import serialize_executable

    try:
        payload, in_tree, out_tree, lapack, *searches = pickle.loads(data)
        if lapack:
            _initialize_lapack()
        if searches and searches[0]:
            _register_searches()
        return serialize_executable.deserialize_and_load(payload, in_tree, out_tree)
    except Exception as err:  # noqa: BLE001 - any damage is a miss, compiled again
        cache._warn_once(f"stored program {key[:12]} cannot be loaded "
                         f"({type(err).__name__}); tracing and compiling it again")
        return None


def _flat(fn: Callable, treedef: Any, compiler_options: dict | None) -> Callable:
    """``fn`` as a jitted function of its arguments' leaves."""
    def flat(*xs):
        return fn(*jax.tree.unflatten(treedef, xs))

    return jax.jit(flat, compiler_options=compiler_options)


def _compiled(program: Callable, leaves: list) -> Any:
    """``program`` (jitted) compiled for arguments like ``leaves``, by XLA itself."""
    specs = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves]
    lowered = program.lower(*specs)
    # what is serialised must not be a program loaded from JAX's cache: XLA cannot
    # serialise a loaded CPU program whole (another process running it misses kernels)
    with cache.fresh_compiles():
        return lowered.compile()


def _kept(store: cache.FolderCache, key: str, compiled: Any) -> None:
    """Store ``compiled`` under ``key`` where a later process can run it, else
    :data:`_UNSTORABLE`."""
    from jax.experimental import serialize_executable

    from . import bvh

    targets = _custom_calls(compiled)
    lapack = {t for t in targets if t.startswith("lapack_")}
    searches = targets & set(bvh.KERNELS.values())
    data = _UNSTORABLE
    if not targets - lapack - searches:
        # (other kernels are registered by whatever lowers their operations, unknown
        # here: a program that calls them is traced and compiled in each process, by a
        # plain jit, through JAX's cache where JAX can store it)
        try:
            payload, in_tree, out_tree = serialize_executable.serialize(compiled)
            # a pytree node whose static data does not survive pickling (a sentinel
            # object, say) would come back as another tree
            if pickle.loads(pickle.dumps(out_tree)) != out_tree:
                raise TypeError(f"its output's structure does not survive pickling: "
                                f"{out_tree}")
            data = pickle.dumps((payload, in_tree, out_tree, bool(lapack), bool(searches)))
        except Exception as err:  # noqa: BLE001 - not kept: traced in each process
            cache._warn_once(f"compiled program {key[:12]} cannot be stored "
                             f"({type(err).__name__}: {err})")
    store.put(key, data)


def call(name: str, fn: Callable, *args: Any, static: tuple = (),
         compiler_options: dict | None = None) -> Any:
    """``fn(*args)``, by a compiled program kept on disk where that is possible.

    ``fn`` is a function of the pytrees ``args`` whose leaves are arrays (its other
    arguments bound, and named in ``static``, which goes into the key), with no
    host callbacks and no ``jax.jit`` of its own that sets compiler options (a nested
    jit may not), returning arrays in tuples, lists or dicts (the output's structure
    is stored too); ``compiler_options`` are the program's. ``name`` names the
    program in its key."""
    leaves, treedef = jax.tree.flatten(args)
    if not active() or any(isinstance(x, jax.core.Tracer) or not hasattr(x, "shape")
                           for x in leaves):
        return jax.jit(fn, compiler_options=compiler_options)(*args)
    store = _store()
    if store is None:
        return jax.jit(fn, compiler_options=compiler_options)(*args)
    key = program_key(name, treedef, leaves, static, compiler_options)
    if key not in _active[-1]:
        _active[-1].append(key)
    program = _programs.get(key)
    if program is None and key in _pending:
        future = _pending.pop(key)
        program = _programs[key] = future.result() if future.exception() is None else None
    if program is None:
        data = store.get(key)
        if data == _UNSTORABLE:
            program = _flat(fn, treedef, compiler_options)  # a plain jit's, as before
        elif data is not None:
            program = _loaded(data, key)
        if program is None:
            program = _compiled(_flat(fn, treedef, compiler_options), leaves)
            _kept(store, key, program)
        _programs[key] = program
    # the program takes its arguments' dtypes strongly (a weakly typed scalar's too)
    # (made on the host: a cast on the device is a program of its own to look up)
    strong = [np.asarray(x) if getattr(x, "weak_type", False) else x for x in leaves]
    # on the one device it was compiled for
    return program(*jax.device_put(strong, jax.devices()[0]))


def forget() -> None:
    """Drop this process's loaded programs (the files stay)."""
    for future in _pending.values():
        future.cancel()
    _pending.clear()
    _programs.clear()


__all__ = ["FOLDER", "active", "call", "forget", "kept", "program_key"]
