"""Images on disk, chosen by extension (docs/cli.md).

- ``.png``: sRGB-encoded, clamped to [0, 1], 8-bit; 1 channel (grey) or 3 (RGB).
  Loading decodes sRGB back to linear radiance.
- ``.exr``: linear float32, full range, any number of channels (R, G, B for C = 3,
  Y for C = 1, S0, S1, ... otherwise), lossless ZIP compression.
- ``.npy``: linear float32, full range, shape (H, W, C).

Images in memory are linear radiance of shape (height, width, C), row 0 at the top;
:func:`load_image` always returns float32 (H, W, C). Writes are atomic: a failed
write leaves no partial file and an existing file untouched.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import numpy as np
from jaxtyping import ArrayLike, Float

from .io import atomic_path, atomic_write
from .scene import InputError

IMAGE_EXTENSIONS = (".png", ".exr", ".npy")


def srgb_encode(linear: ArrayLike) -> np.ndarray:
    """The sRGB transfer function (IEC 61966-2-1), linear -> encoded; not clamped."""
    x = np.asarray(linear, dtype=np.float64)
    # the power's branch is only taken above the knee; clip keeps it off negatives
    return np.where(x <= 0.0031308, 12.92 * x,
                    1.055 * np.power(np.maximum(x, 0.0031308), 1 / 2.4) - 0.055)


def srgb_decode(encoded: ArrayLike) -> np.ndarray:
    """The inverse of :func:`srgb_encode`, encoded -> linear."""
    x = np.asarray(encoded, dtype=np.float64)
    return np.where(x <= 0.04045, x / 12.92,
                    np.power((np.maximum(x, 0.04045) + 0.055) / 1.055, 2.4))


def _extension(path: Path) -> str:
    ext = path.suffix.lower()
    if ext not in IMAGE_EXTENSIONS:
        shown = repr(path.suffix) if path.suffix else "no extension"
        raise InputError(f"{path}: unknown image type ({shown}); expected a file name "
                         f"ending in {', '.join(IMAGE_EXTENSIONS)}")
    return ext


def _as_hwc(image: Any, path: Path) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[:, :, None]
    if img.ndim != 3 or 0 in img.shape:
        raise InputError(f"{path}: expected an image of shape (height, width, C), "
                         f"got shape {np.shape(image)}")
    if not (np.issubdtype(img.dtype, np.floating) or np.issubdtype(img.dtype, np.integer)):
        raise InputError(f"{path}: expected an image of real numbers, got dtype {img.dtype}")
    return img


def check_image_path(path: str | os.PathLike, n_channels: int | None = None) -> Path:
    """Check, before any work, that an image can be saved at ``path``.

    Refuses (with :class:`~diffhall.InputError`) an unknown extension, a PNG for an
    image of C other than 1 or 3, a folder that does not exist or cannot be written,
    and a path that is a folder.
    """
    path = Path(path)
    ext = _extension(path)
    if ext == ".png" and n_channels is not None and n_channels not in (1, 3):
        raise InputError(_png_channels_message(path, n_channels))
    folder = path.parent
    if path.is_dir():
        raise InputError(f"{path}: is a folder, expected an image file name")
    if folder.exists() and not folder.is_dir():
        raise InputError(f"cannot write {path}: {folder} is not a folder")
    if not folder.is_dir():
        raise InputError(f"cannot write {path}: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"cannot write {path}: no permission to write in {folder}")
    return path


def _png_channels_message(path: Path, C: int) -> str:
    return (f"{path}: a PNG holds 1 channel (grey) or 3 (RGB), this image has C = {C}; "
            "save it as .exr or .npy instead")


# --------------------------------------------------------------------------- saving


def save_image(path: str | os.PathLike, image: Float[ArrayLike, "H W *C"]) -> None:
    """Write a linear image (H, W, C) or (H, W) to ``path``, by extension (see module doc)."""
    path = Path(path)
    ext = _extension(path)
    img = _as_hwc(image, path)
    if ext == ".png":
        atomic_write(path, _png_bytes(img, path))
    elif ext == ".npy":
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.save(f, img.astype(np.float32), allow_pickle=False)
    else:
        _write_exr(path, img.astype(np.float32))


def _png_bytes(img: np.ndarray, path: Path) -> bytes:
    import imageio.v3 as iio

    C = img.shape[-1]
    if C not in (1, 3):
        raise InputError(_png_channels_message(path, C))
    # NaN would become an arbitrary byte; it is no radiance, so it is written black
    encoded = np.clip(srgb_encode(np.nan_to_num(img, nan=0.0)), 0.0, 1.0)
    pixels = np.round(encoded * 255.0).astype(np.uint8)
    return iio.imwrite("<bytes>", pixels[:, :, 0] if C == 1 else pixels, extension=".png")


def _exr_channel_names(C: int) -> list[str]:
    if C == 3:
        return ["R", "G", "B"]
    if C == 1:
        return ["Y"]
    return [f"S{i}" for i in range(C)]


def _write_exr(path: Path, img: np.ndarray) -> None:
    import OpenEXR

    channels = {name: np.ascontiguousarray(img[:, :, i])
                for i, name in enumerate(_exr_channel_names(img.shape[-1]))}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp:
        with OpenEXR.File(header, channels) as exr:
            exr.write(str(tmp))


# --------------------------------------------------------------------------- loading


def load_image(path: str | os.PathLike) -> Float[np.ndarray, "H W C"]:
    """A linear float32 image (H, W, C) from ``path``, by extension (see module doc).

    PNGs (8- or 16-bit, grey or RGB, opaque alpha allowed) are decoded from sRGB.
    Raises :class:`~diffhall.InputError` for a missing or unreadable file.
    """
    path = Path(path)
    ext = _extension(path)
    if not path.exists():
        raise InputError(f"{path}: no such image file")
    if path.is_dir():
        raise InputError(f"{path}: is a folder, expected an image file")
    if ext == ".png":
        return _read_png(path)
    if ext == ".npy":
        return _read_npy(path)
    return _read_exr(path)


def _drop_opaque_alpha(img: np.ndarray, opaque: float, path: Path) -> np.ndarray:
    if not np.all(img[:, :, -1] == opaque):
        raise InputError(f"{path}: the image has transparent pixels (an alpha channel "
                         "below 1); expected an opaque image")
    return img[:, :, :-1]


def _read_png(path: Path) -> np.ndarray:
    import imageio.v3 as iio

    try:
        pixels = iio.imread(path, extension=".png")
    except Exception as err:  # imageio raises many types for a broken file
        raise InputError(f"{path}: not a readable PNG image ({err})") from None
    if pixels.dtype not in (np.uint8, np.uint16):
        raise InputError(f"{path}: expected an 8- or 16-bit PNG, got {pixels.dtype} pixels")
    top = float(np.iinfo(pixels.dtype).max)
    img = pixels[:, :, None] if pixels.ndim == 2 else pixels
    if img.shape[-1] in (2, 4):  # grey + alpha, RGB + alpha
        img = _drop_opaque_alpha(img, top, path)
    return srgb_decode(img / top).astype(np.float32)


def _read_npy(path: Path) -> np.ndarray:
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as err:  # a broken or pickled file: ValueError, EOFError, ...
        raise InputError(f"{path}: not a readable .npy array ({err})") from None
    if not isinstance(arr, np.ndarray):
        raise InputError(f"{path}: expected one array, got {type(arr).__name__}")
    return _as_hwc(arr, path).astype(np.float32)


_SPECTRAL = re.compile(r"^S(\d+)$")


def _read_exr(path: Path) -> np.ndarray:
    import OpenEXR

    try:
        with OpenEXR.File(str(path), separate_channels=True) as exr:
            channels = {name: np.asarray(ch.pixels) for name, ch in exr.channels().items()}
    except Exception as err:  # the binding raises RuntimeError with the library's text
        raise InputError(f"{path}: not a readable EXR image ({err})") from None
    names = set(channels)
    if {"R", "G", "B"} <= names:
        order = ["R", "G", "B"] + (["A"] if "A" in names else [])
    elif "Y" in names:
        order = ["Y"] + (["A"] if "A" in names else [])
    elif names and all(_SPECTRAL.match(n) for n in names):
        order = sorted(names, key=lambda n: int(n[1:]))
    else:
        raise InputError(f"{path}: expected EXR channels R, G, B or Y or S0, S1, ...; "
                         f"got {', '.join(sorted(names)) or 'none'}")
    img = np.stack([channels[n].astype(np.float32) for n in order], axis=-1)
    if order[-1] == "A":
        img = _drop_opaque_alpha(img, 1.0, path)
    return img


__all__ = [
    "IMAGE_EXTENSIONS",
    "check_image_path",
    "load_image",
    "save_image",
    "srgb_decode",
    "srgb_encode",
]
