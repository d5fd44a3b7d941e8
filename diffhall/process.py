"""The ``diffhall`` command as a process: how it ends when interrupted, and what reaches
its stderr (docs/robustness.md).

SIGINT (Ctrl-C), SIGTERM (what ``timeout`` and SLURM send) and SIGHUP end the command
at once with exit status 128 + the signal's number (130, 143, 129) and one line on
stderr, whatever it is doing: importing, compiling, rendering, writing. Outputs are
replaced whole or not at all and no temporary file is left behind.

Why not Python's ``KeyboardInterrupt``: it is raised wherever the main thread happens
to be, which under JAX may be a garbage-collection callback (where Python prints
"Exception ignored" and the run goes on), or it unwinds into interpreter shutdown
with XLA's threads still running (a crash). Instead the C-level handler that Python
installs writes the signal's number to a pipe (``signal.set_wakeup_fd``), from
whichever thread the kernel interrupts, and a watcher thread blocked on that pipe
ends the process with ``os._exit``: after taking :data:`lock`, under which outputs
are created, renamed into place and removed (so that no rename is cut in half), and
after removing every temporary file still registered.

Importing this module runs :func:`install_for_command`; ``diffhall/__init__.py``
imports it first, before JAX is imported. It does anything only in the ``diffhall``
command itself (the console script or ``python -m diffhall``): a program that
imports diffhall keeps Python's own signal handling.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import warnings

SIGNALS = tuple(s for s in (getattr(signal, "SIGINT", None), getattr(signal, "SIGTERM", None),
                            getattr(signal, "SIGHUP", None)) if s is not None)

lock = threading.Lock()
"""Held while an output's temporary file is created, renamed into place or removed;
an interrupt takes it (and never gives it back) before the process ends."""

_temporaries: set[str] = set()
_installed = False


def track(name: str) -> None:
    """Register a temporary file to be removed if the process is interrupted (call with
    :data:`lock` held)."""
    _temporaries.add(name)


def untrack(name: str) -> None:
    """The temporary file ``name`` is gone or renamed (call with :data:`lock` held)."""
    _temporaries.discard(name)


def is_command() -> bool:
    """Whether this process is the ``diffhall`` command: the console script, or
    ``python -m diffhall`` (whose package is imported before its ``__main__`` runs)."""
    if sys.argv and os.path.basename(sys.argv[0]) == "diffhall":
        return True
    argv = list(getattr(sys, "orig_argv", ()))
    return any((a == "-m" and b == "diffhall") for a, b in zip(argv, argv[1:])) or \
        "-mdiffhall" in argv


def install_for_command() -> None:
    """In the ``diffhall`` command only: :func:`install`, and keep library warnings off
    the user's stderr (its one line is the command's message)."""
    if not is_command():
        return
    install()
    warnings.simplefilter("ignore")
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")  # XLA's C++ warnings
    import logging

    logging.getLogger("jax").setLevel(logging.ERROR)


def install() -> None:
    """End the process cleanly on SIGINT, SIGTERM and SIGHUP (see the module's doc).
    Call it from the main thread, before JAX starts any thread."""
    global _installed
    if _installed or threading.current_thread() is not threading.main_thread():
        return
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)
    for sig in SIGNALS:
        # a Python-level handler that does nothing: installing it makes Python's C
        # handler, which writes the wakeup pipe, the one the kernel calls
        signal.signal(sig, _nothing)
    signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
    threading.Thread(target=_watch, args=(read_fd,), name="diffhall-signals",
                     daemon=True).start()
    _installed = True


def _nothing(signum, frame) -> None:
    return None


def _watch(fd: int) -> None:
    while True:
        try:
            data = os.read(fd, 64)
        except InterruptedError:
            continue
        for signum in data:
            if signum in SIGNALS:
                _end(signum)


def _end(signum: int) -> None:
    lock.acquire()  # never released: a rename in progress finishes, none starts after
    for name in list(_temporaries):
        with contextlib.suppress(OSError):
            os.unlink(name)
    name = signal.Signals(signum).name
    with contextlib.suppress(OSError):
        os.write(2, f"diffhall: interrupted ({name})\n".encode())
    os._exit(128 + signum)


__all__ = ["install", "install_for_command", "is_command", "lock", "track", "untrack"]

install_for_command()
