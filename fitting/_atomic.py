"""Outputs written whole or not at all: a temporary file in the same folder, renamed."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import diffhall as dh


def check_writable(path: str | os.PathLike, what: str) -> Path:
    """``path`` as a Path, refused (InputError) if its folder cannot take a file."""
    path = Path(path)
    if path.is_dir():
        raise dh.InputError(f"{what} {path}: is a folder, expected a file name")
    folder = path.parent
    if not folder.is_dir():
        raise dh.InputError(f"{what} {path}: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise dh.InputError(f"{what} {path}: no permission to write in {folder}")
    return path


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path that replaces ``path`` (a rename: atomic) if the block succeeds."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp_path, 0o666 & ~mask)
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


def write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_output(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
