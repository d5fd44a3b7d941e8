"""PNG files written by hand for tests: any bit depth, every row filter, Adam7
interlacing, extra chunks, and headers that lie about the size (the PNG specification,
sections 5-9). Pillow writes none of 16-bit RGB, chosen filters or lying headers."""

from __future__ import annotations

import struct
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

COLOUR_TYPE = {1: 0, 2: 4, 3: 2, 4: 6}  # channels -> colour type
ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2),
         (0, 1, 1, 2))


def chunk(kind: bytes, data: bytes) -> bytes:
    return (struct.pack(">I", len(data)) + kind + data
            + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))


def _paeth(a: int, b: int, c: int) -> int:
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    return a if pa <= pb and pa <= pc else b if pb <= pc else c


def _filtered(rows: np.ndarray, bpp: int, filters: Sequence[int]) -> bytes:
    """Rows of bytes (h, row_bytes), each filtered with its type (cycled)."""
    out = bytearray()
    prior = [0] * rows.shape[1]
    for y, row in enumerate(rows.tolist()):
        kind = filters[y % len(filters)]
        line = []
        for i, x in enumerate(row):
            a = row[i - bpp] if i >= bpp else 0
            b = prior[i]
            c = prior[i - bpp] if i >= bpp else 0
            pred = (0, a, b, (a + b) >> 1, _paeth(a, b, c))[kind]
            line.append((x - pred) & 0xFF)
        out += bytes([kind]) + bytes(line)
        prior = row
    return bytes(out)


def png_bytes(pixels: np.ndarray, *, filters: Sequence[int] = (0,), interlace: bool = False,
              extra: Sequence[tuple[bytes, bytes]] = ()) -> bytes:
    """A PNG of ``pixels`` (H, W, C) uint8 or uint16, big-endian samples."""
    pixels = np.asarray(pixels)
    h, w, C = pixels.shape
    bits = 16 if pixels.dtype == np.uint16 else 8
    bpp = C * bits // 8
    samples = pixels.astype(">u2" if bits == 16 else np.uint8)
    passes = ADAM7 if interlace else ((0, 0, 1, 1),)
    raw = b""
    for x0, y0, dx, dy in passes:
        sub = samples[y0::dy, x0::dx]
        if sub.size:
            rows = np.frombuffer(sub.tobytes(), np.uint8).reshape(sub.shape[0], -1)
            raw += _filtered(rows, bpp, filters)
    ihdr = struct.pack(">IIBBBBB", w, h, bits, COLOUR_TYPE[C], 0, 0, int(interlace))
    body = b"".join(chunk(k, d) for k, d in extra)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + body
            + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


def write_bomb(path: Path, width: int, height: int, channels: int = 3) -> int:
    """A real PNG of ``width`` x ``height`` black pixels, compressed row by row so that
    writing it needs little memory; returns its size in bytes."""
    row = b"\x00" * (1 + width * channels)
    z = zlib.compressobj(9)
    parts = [z.compress(row) for _ in range(height)] + [z.flush()]
    ihdr = struct.pack(">IIBBBBB", width, height, 8, COLOUR_TYPE[channels], 0, 0, 0)
    data = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", b"".join(parts))
            + chunk(b"IEND", b""))
    path.write_bytes(data)
    return len(data)
