"""PNG files for tests, written with pypng: 16-bit images (which Pillow cannot write),
interlaced ones, large ones streamed row by row, and headers that lie about the size."""

from __future__ import annotations

import io
import struct
import zlib
from pathlib import Path

import numpy as np
import png


def png_bytes(pixels: np.ndarray, *, interlace: bool = False) -> bytes:
    """A PNG of ``pixels`` (H, W, C), uint8 or uint16, C = 1 (grey) to 4 (RGBA)."""
    pixels = np.asarray(pixels)
    h, w, C = pixels.shape
    writer = png.Writer(w, h, greyscale=C in (1, 2), alpha=C in (2, 4),
                        bitdepth=16 if pixels.dtype == np.uint16 else 8, interlace=interlace)
    out = io.BytesIO()
    writer.write(out, pixels.reshape(h, w * C).tolist())
    return out.getvalue()


def lying_png(width: int, height: int) -> bytes:
    """A well-formed chunk stream whose header says ``width`` x ``height`` (8-bit RGB)
    over the pixel data of a 2 x 2 image."""
    out = io.BytesIO()
    png.write_chunks(out, [
        (b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)),
        (b"IDAT", zlib.compress(b"\x00" + b"\x00" * 6 + b"\x00" + b"\x00" * 6)),
        (b"IEND", b""),
    ])
    return out.getvalue()


def write_bomb(path: Path, width: int, height: int) -> int:
    """A real 8-bit RGB PNG of ``width`` x ``height`` black pixels, streamed row by row
    so that writing it needs little memory; returns its size in bytes."""
    row = bytes(3 * width)
    with open(path, "wb") as f:
        png.Writer(width, height, greyscale=False, bitdepth=8, compression=9).write(
            f, (row for _ in range(height)))
    return path.stat().st_size
