"""Outputs: the one place that decides whether a path may be written now, and the
atomic writes that write it whole or not at all (docs/robustness.md).

:func:`check_outputs` runs before any work: every output of a run is refused (with
:class:`~diffhall.InputError`, exit status 2) if it is an input of the same run or
another of its outputs, if its name is longer than the file system allows, if its
folder is missing, not a folder, or not writable and searchable, or if it is a folder,
a device, a pipe or a read-only file. What passes can then be written by
:func:`atomic_path` / :func:`atomic_write`: a temporary file in the same folder, whose
name always fits the file system, renamed over the output when complete. Inside
:func:`together` the renames of several outputs wait until all of them are complete.
Temporary files are registered with :mod:`diffhall.process`, so an interrupt removes
them and never cuts a rename in half.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

from . import process
from .scene import InputError

PathLike = str | os.PathLike

_RANDOM = 8  # the length of mkstemp's random part of a name
_batches: list[list[tuple[Path, Path]]] = []


# --------------------------------------------------------------------------- checks


def _limit(folder: Path, name: str, default: int) -> int:
    try:
        return int(os.pathconf(folder, name))
    except (OSError, ValueError):
        return default


def _named(what: str, path: Path) -> str:
    return f"{what} {path}" if what else str(path)


def check_output(path: PathLike, what: str = "") -> Path:
    """``path`` as a Path if a file may be written there now, else :class:`InputError`.

    ``what`` names the option it came from (``-o``, ``--plot``) for the message.
    Refused: an empty name, a name longer than the file system's limit (or a path
    longer than the system's), an existing folder, device, pipe or socket, an existing
    file without write permission, and a folder that does not exist, is not a folder,
    or is not writable and searchable.
    """
    text = os.fspath(path)
    if isinstance(text, bytes):
        text = os.fsdecode(text)
    if not text or text.endswith(os.sep):
        raise InputError(f"{_named(what, Path(text))}: expected a file name to write")
    path = Path(text)
    folder = path.parent
    named = _named(what, path)
    path_max = _limit(Path(os.sep), "PC_PATH_MAX", 4096)
    if len(os.fsencode(text)) + _RANDOM + 16 >= path_max:
        raise InputError(f"{_named(what, Path(text[:40] + '...'))}: the path is longer than "
                         f"the system allows ({path_max} bytes)")
    try:
        folder_stat = os.stat(folder)
    except FileNotFoundError:
        raise InputError(f"{named}: the folder {folder} does not exist") from None
    except NotADirectoryError:
        raise InputError(f"{named}: {_not_a_folder(folder)} is not a folder") from None
    except PermissionError:
        raise InputError(f"{named}: no permission to reach the folder {folder}") from None
    except OSError as err:  # a name in the path too long, a loop of links, ...
        raise InputError(f"{named}: {err.strerror}") from None
    if not stat.S_ISDIR(folder_stat.st_mode):
        raise InputError(f"{named}: {folder} is not a folder")
    if not os.access(folder, os.X_OK):
        raise InputError(f"{named}: no permission to search the folder {folder}")
    if not os.access(folder, os.W_OK):
        raise InputError(f"{named}: no permission to write in {folder}")
    name_max = _limit(folder, "PC_NAME_MAX", 255)
    size = len(os.fsencode(path.name))
    if size > name_max:
        raise InputError(f"{named}: the file name is {size} bytes long; the file system "
                         f"allows {name_max}")
    try:
        existing = os.stat(path)
    except FileNotFoundError:
        return path
    except OSError as err:
        raise InputError(f"{named}: {err.strerror}") from None
    if stat.S_ISDIR(existing.st_mode):
        raise InputError(f"{named}: is a folder, expected a file name to write")
    if not stat.S_ISREG(existing.st_mode):
        raise InputError(f"{named}: is not a regular file (a device, pipe or socket); "
                         "expected a file name to write")
    if not os.access(path, os.W_OK):
        raise InputError(f"{named}: the file is read-only; not replacing it")
    return path


def _not_a_folder(folder: Path) -> Path:
    """The first part of ``folder`` that exists and is not a folder."""
    for part in reversed((folder, *folder.parents)):
        if part.exists() and not part.is_dir():
            return part
    return folder


def _same(a: Path, b: Path) -> bool:
    """Whether two paths name one file: the same file on disk (hard and symbolic links
    included), or the same name once resolved."""
    with contextlib.suppress(OSError):
        if os.path.samefile(a, b):
            return True
    return os.path.realpath(a) == os.path.realpath(b)


def check_outputs(
    outputs: Sequence[tuple[str, PathLike | None]],
    inputs: Iterable[tuple[str, PathLike | None]] = (),
) -> list[Path | None]:
    """Check every output of a run (``(option, path)``, path None where not asked for)
    with :func:`check_output`, and refuse one that is also an input (``(what, path)``)
    or another output of the same run. Returns the paths, None kept."""
    inputs = [(what, Path(p)) for what, p in inputs if p is not None and os.fspath(p)]
    checked: list[tuple[str, Path]] = []
    out: list[Path | None] = []
    for what, given in outputs:
        if given is None:
            out.append(None)
            continue
        path = check_output(given, what)
        for other, source in inputs:
            if _same(path, source):
                raise InputError(f"{_named(what, path)}: is also {other} (an input of this "
                                 "run); choose another name for the output")
        for other, earlier in checked:
            if _same(path, earlier):
                raise InputError(f"{_named(what, path)}: is also the {other} output; give "
                                 "each output its own name")
        checked.append((what, path))
        out.append(path)
    return out


# --------------------------------------------------------------------------- writes


def _temporary_parts(name: str, name_max: int) -> tuple[str, str]:
    """The prefix and suffix of a temporary file for the output ``name``:
    ``.NAME.`` + mkstemp's random part + ``.tmp.EXT``, in at most ``name_max`` bytes
    (NAME is shortened, at a character boundary, where ``name`` is near the limit)."""
    ext = Path(name).suffix
    if len(os.fsencode(ext)) > 16:
        ext = ""
    suffix = f".tmp{ext}"
    room = name_max - len(os.fsencode(suffix)) - _RANDOM - 2
    stem = name
    while len(os.fsencode(stem)) > room:
        stem = stem[:-1]
    return f".{stem}.", suffix


def _temporary(path: Path) -> Path:
    folder = path.parent
    prefix, suffix = _temporary_parts(path.name, _limit(folder, "PC_NAME_MAX", 255))
    try:
        with process.lock:
            fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=folder)
            process.track(tmp)
    except FileNotFoundError:
        raise InputError(f"{path}: the folder {folder} does not exist") from None
    except NotADirectoryError:
        raise InputError(f"{path}: {folder} is not a folder") from None
    except PermissionError:
        raise InputError(f"{path}: no permission to write in {folder}") from None
    os.close(fd)
    return Path(tmp)


def _discard(tmp: Path) -> None:
    with process.lock:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        process.untrack(str(tmp))


def _commit(pairs: Sequence[tuple[Path, Path]]) -> None:
    """Rename each complete temporary file over its output, all under the lock."""
    for tmp, _ in pairs:
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
    umask = _umask()
    with process.lock:
        for tmp, path in pairs:
            # mkstemp makes the file private (0600); give it the mode a plain open() would
            try:
                mode = path.stat().st_mode & 0o777
            except FileNotFoundError:
                mode = 0o666 & ~umask
            os.chmod(tmp, mode)
            os.replace(tmp, path)
            process.untrack(str(tmp))


@contextlib.contextmanager
def atomic_path(path: PathLike) -> Iterator[Path]:
    """A temporary path in ``path``'s folder that becomes ``path`` if the block succeeds.

    A rename within one folder is atomic, so readers see the old file or the new
    one, never part of one; on any error the temporary file is removed and an
    existing ``path`` is left as it was. Inside :func:`together` the rename waits
    for the end of that block.
    """
    path = Path(path)
    if os.path.isdir(path):  # False, not an error, where the folder cannot be searched
        raise InputError(f"{path}: is a folder, expected a file name to write")
    tmp = _temporary(path)
    try:
        yield tmp
        if _batches:
            _batches[-1].append((tmp, path))
        else:
            _commit([(tmp, path)])
    except BaseException:
        _discard(tmp)
        raise


@contextlib.contextmanager
def together() -> Iterator[None]:
    """Outputs written in this block are renamed into place together at its end, and
    none of them if the block fails: a run's outputs are all new or all old."""
    batch: list[tuple[Path, Path]] = []
    _batches.append(batch)
    try:
        yield
        _batches.pop()
        _commit(batch)
    except BaseException:
        if _batches and _batches[-1] is batch:
            _batches.pop()
        for tmp, _ in batch:
            if tmp.exists():
                _discard(tmp)
        raise


def atomic_write(path: PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)


def write_text(path: PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically (see :func:`atomic_path`)."""
    atomic_write(path, text.encode("utf-8"))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


__all__ = ["atomic_path", "atomic_write", "check_output", "check_outputs", "together",
           "write_text"]
