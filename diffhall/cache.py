"""The persistent compilation cache (docs/cache.md): compiled programs kept on disk,
so that a second process with the same scene structure compiles nothing.

diffhall turns JAX's persistent compilation cache on the first time one of its
compiled entry points is imported (:mod:`diffhall.compiler`), in a per-user folder
under the platform's cache directory (``~/.cache/diffhall/xla`` on Linux).
``DIFFHALL_CACHE_DIR`` moves it; ``DIFFHALL_CACHE=0`` turns it off (so does the
command line's ``--no-cache``). Where JAX's own cache is configured already
(``JAX_COMPILATION_CACHE_DIR`` or ``jax.config``), diffhall leaves it as it is.

The cache is JAX's: it holds every program the process compiles, diffhall's and
any other ``jax.jit`` of the same process, each under a key of the program's HLO,
the compiler options and flags, the devices and the jax and jaxlib versions, so an
upgrade of either finds no old entry and writes new ones. The folder here replaces
JAX's file store by one that is safe to share: entries are written to a temporary
name and renamed into place (a reader never sees half an entry), carry a checksum
(a truncated or overwritten entry is a miss, removed, not a crash), and a folder that
cannot be created, read or written turns the cache off with one warning: the
program is compiled, never lost.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
import threading
import warnings
from pathlib import Path

ENV_DIR = "DIFFHALL_CACHE_DIR"
"""The environment variable that moves the cache folder."""

ENV_SWITCH = "DIFFHALL_CACHE"
"""The environment variable that turns the cache off: ``0``, ``false``, ``no``, ``off``."""

_OFF = ("0", "false", "no", "off")
_MAGIC = b"diffhall-xla-cache-1\n"
_SUFFIX = "-cache"


class CacheWarning(UserWarning):
    """The compilation cache cannot be used (the program is compiled instead)."""


def default_dir() -> Path:
    """The per-user cache folder: ``xla`` in diffhall's folder under the platform's cache
    directory (``$XDG_CACHE_HOME/diffhall`` or ``~/.cache/diffhall`` on Linux,
    ``~/Library/Caches/diffhall`` on macOS, ``%LOCALAPPDATA%\\diffhall\\Cache`` on
    Windows)."""
    import platformdirs

    return platformdirs.user_cache_path("diffhall", appauthor=False) / "xla"


def switched_off() -> bool:
    """Whether ``DIFFHALL_CACHE`` turns the cache off."""
    return os.environ.get(ENV_SWITCH, "").strip().lower() in _OFF


def cache_dir() -> Path | None:
    """The folder the cache uses: ``DIFFHALL_CACHE_DIR``, else :func:`default_dir`;
    None when ``DIFFHALL_CACHE`` turns it off."""
    if switched_off():
        return None
    given = os.environ.get(ENV_DIR, "").strip()
    return Path(given).expanduser() if given else default_dir()


_warned = threading.Event()


def _warn_once(message: str) -> None:
    if not _warned.is_set():
        _warned.set()
        warnings.warn(f"compilation cache: {message}; compiling without it", CacheWarning,
                      stacklevel=3)


def _checked(data: bytes) -> bytes | None:
    """The entry inside a stored file, or None when the file is not one whole entry."""
    head = len(_MAGIC) + 32
    if len(data) < head or not data.startswith(_MAGIC):
        return None
    value = data[head:]
    return value if hashlib.sha256(value).digest() == data[len(_MAGIC):head] else None


_fresh = threading.local()


@contextlib.contextmanager
def fresh_compiles():
    """Within it (in this thread), JAX's cache finds nothing and compiles anew (and
    stores what it compiled, as always): for programs that are serialised again, which
    XLA cannot do for a CPU executable that was itself loaded from a serialisation
    (it runs, then fails on a missing kernel in the process that loads it)."""
    _fresh.on = True
    try:
        yield
    finally:
        _fresh.on = False


class FolderCache:
    """JAX's cache interface (``get``, ``put``) on a folder, safe to share between
    processes (see the module's docstring). Any failure is a miss or a skipped write
    and turns the store off for this process, with one :class:`CacheWarning`."""

    def __init__(self, path: Path):
        self.path = self._path = Path(path)
        self._failed = False

    def _fail(self, what: str, err: BaseException) -> None:
        self._failed = True
        _warn_once(f"cannot {what} {self.path} ({type(err).__name__}: {err})")

    def get(self, key: str) -> bytes | None:
        if self._failed or not key or getattr(_fresh, "on", False):
            return None
        file = self.path / f"{key}{_SUFFIX}"
        try:
            data = file.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as err:
            self._fail("read", err)
            return None
        value = _checked(data)
        if value is None:
            _warn_once(f"{file} is damaged (removed)")
            try:
                file.unlink()
            except OSError:
                pass
        return value

    def put(self, key: str, value: bytes) -> None:
        if self._failed or not key:
            return
        file = self.path / f"{key}{_SUFFIX}"
        try:
            fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=self.path)
            try:
                with os.fdopen(fd, "wb") as f:
                    f.write(_MAGIC + hashlib.sha256(value).digest() + value)
                # atomic: a process reading this key sees no entry or a whole one
                os.replace(tmp, file)
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
        except OSError as err:
            self._fail("write to", err)

    def clear(self) -> None:
        for file in self.path.glob(f"*{_SUFFIX}"):
            file.unlink(missing_ok=True)


_state: dict = {"path": None, "decided": False}
_lock = threading.Lock()


def _usable(path: Path) -> OSError | None:
    """None when ``path`` is a folder this process can create, write and read."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".probe-", dir=path)
        os.close(fd)
        os.unlink(tmp)
        with os.scandir(path) as entries:  # closed here: an open iterator warns when collected
            next(entries, None)
    except OSError as err:
        return err
    return None


def enable(path: str | os.PathLike | None = None) -> Path | None:
    """Turn the persistent compilation cache on in ``path`` (default :func:`cache_dir`)
    for the rest of this process, before anything is compiled; returns the folder,
    or None when the cache is off (``DIFFHALL_CACHE=0``, JAX's own cache configured,
    or a folder that cannot be used: then one :class:`CacheWarning`).

    Called by :mod:`diffhall.compiler` on import; later calls return the first
    call's answer.
    """
    with _lock:
        if _state["decided"]:
            return _state["path"]
        _state["decided"] = True
        folder = Path(path) if path is not None else cache_dir()
        if folder is None:
            return None
        import jax
        from jax._src import compilation_cache

        if jax.config.jax_compilation_cache_dir is not None:
            return None  # the user's own JAX cache: theirs to configure
        err = _usable(folder)
        if err is not None:
            _warn_once(f"cannot use {folder} ({type(err).__name__}: {err})")
            return None
        jax.config.update("jax_compilation_cache_dir", str(folder))
        # every program, however quick to compile: a second process compiles nothing
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
        # JAX opens its store on the first compilation: ours is in place before it
        compilation_cache.reset_cache()
        compilation_cache._cache = FolderCache(folder)
        compilation_cache._cache_initialized = True
        _state["path"] = folder
        return folder


def disable() -> None:
    """Keep the cache off in this process (the command line's ``--no-cache``); call it
    before :func:`enable` runs, that is before any compiled entry point is imported."""
    with _lock:
        _state["decided"] = True


def enabled_dir() -> Path | None:
    """The folder the cache is on in, or None (off, or not yet decided)."""
    return _state["path"]


__all__ = ["CacheWarning", "ENV_DIR", "ENV_SWITCH", "FolderCache", "cache_dir",
           "default_dir", "disable", "enable", "enabled_dir", "switched_off"]
