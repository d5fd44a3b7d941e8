"""Outputs written whole or not at all: a temporary file in the same folder, renamed."""

from __future__ import annotations

import os
from pathlib import Path

import diffhall as dh
from diffhall.io import atomic_write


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


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` whole or not at all (:func:`diffhall.io.atomic_write`)."""
    atomic_write(path, text.encode("utf-8"))
