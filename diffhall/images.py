"""Images on disk, chosen by extension (docs/cli.md).

- ``.png``: sRGB-encoded, clamped to [0, 1], 8-bit; 1 channel (grey) or 3 (RGB), or
  a spectrum of more channels at given wavelengths, converted to sRGB.
  Loading reads 8- and 16-bit PNGs (grey, RGB, with an opaque alpha) and decodes
  sRGB back to linear radiance.
- ``.jpg`` / ``.jpeg`` (loading only): 8-bit grey or RGB, sRGB-encoded.
- ``.exr``: linear float32, full range, any number of channels (R, G, B for C = 3,
  Y for C = 1, S0, S1, ... otherwise), lossless ZIP compression.
- ``.npy``: linear float32, full range, shape (H, W, C).

Images in memory are linear radiance of shape (height, width, C), row 0 at the top;
:func:`load_image` always returns float32 (H, W, C), :func:`load_stored` the values
as the file stores them. A file is read by its extension's format only (a ``.png``
that is not a PNG is refused, not guessed at), and its size is read from its header
and checked before its pixels are decoded, so a small file that decodes to a huge
image costs nothing. Writes are atomic (:mod:`diffhall.outputs`): a failed write
leaves no partial file and an existing file untouched.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import struct
import sys
import tempfile
import warnings
import zlib
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
from jaxtyping import ArrayLike, Float

from .outputs import atomic_path, atomic_write, check_outputs
from .scene import InputError

IMAGE_EXTENSIONS = (".png", ".exr", ".npy")
"""The extensions images are written as."""
READ_EXTENSIONS = (*IMAGE_EXTENSIONS, ".jpg", ".jpeg")
"""The extensions images are read from."""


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


def _extension(path: Path, known: tuple[str, ...] = IMAGE_EXTENSIONS) -> str:
    ext = path.suffix.lower()
    if ext not in known:
        shown = repr(path.suffix) if path.suffix else "no extension"
        raise InputError(f"{path}: unknown image type ({shown}); expected a file name "
                         f"ending in {', '.join(known)}")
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


def check_image_path(path: str | os.PathLike, n_channels: int | None = None, *,
                     what: str = "", inputs: Iterable[tuple[str, Any]] = (),
                     wavelengths: ArrayLike | None = None) -> Path:
    """Check, before any work, that an image can be saved at ``path``.

    Refuses (with :class:`~diffhall.InputError`) an unknown extension, a PNG for an
    image of C other than 1 or 3 without ``wavelengths`` (with them, a spectrum the PNG
    holds as sRGB: :func:`save_image`), and whatever :func:`diffhall.outputs.check_outputs`
    refuses (``inputs``, ``(what, path)`` pairs, are the run's inputs; ``what`` names
    the option the path came from).
    """
    path = Path(path)
    ext = _extension(path)
    if ext == ".png" and n_channels is not None and n_channels not in (1, 3) and \
            wavelengths is None:
        raise InputError(_png_channels_message(path, n_channels))
    (checked,) = check_outputs([(what, path)], inputs)
    return checked


def _png_channels_message(path: Path, C: int) -> str:
    return (f"{path}: a PNG holds 1 channel (grey) or 3 (RGB), this image has C = {C}; "
            "save it as .exr or .npy instead")


# --------------------------------------------------------------------------- saving


def save_image(path: str | os.PathLike, image: Float[ArrayLike, "H W *C"], *,
               wavelengths: ArrayLike | None = None) -> None:
    """Write a linear image (H, W, C) or (H, W) to ``path``, by extension (see module doc).

    ``wavelengths`` (nm, one per channel): the image is a spectrum; a PNG of C > 3
    channels then holds it converted to sRGB (:func:`diffhall.spectra.spectrum_to_srgb`),
    an EXR or NPY every channel."""
    path = Path(path)
    ext = _extension(path)
    img = _as_hwc(image, path)
    if ext == ".png" and wavelengths is not None and img.shape[-1] > 3:
        from .spectra import spectrum_to_srgb

        img = spectrum_to_srgb(np.nan_to_num(img, nan=0.0), np.asarray(wavelengths, float))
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
    # the plugin named: imageio's search for one imports every image library it knows
    # (some 30 ms, once per process)
    return iio.imwrite("<bytes>", pixels[:, :, 0] if C == 1 else pixels, extension=".png",
                       plugin="pillow")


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


def load_image(
    path: str | os.PathLike, *, expected_shape: tuple[int, int] | None = None
) -> Float[np.ndarray, "H W C"]:
    """A linear float32 image (H, W, C) from ``path``, by extension (see module doc).

    PNGs (8- or 16-bit, grey or RGB, opaque alpha allowed) and JPEGs are decoded from
    sRGB; EXR and NPY files are linear already (:func:`load_stored` gives the values
    as stored). ``expected_shape`` (height, width) is compared with the file's header
    before its pixels are decoded. Raises :class:`~diffhall.InputError` for a missing,
    unreadable or mis-sized file, and for values beyond float32's range.
    """
    values, bits = load_stored(path, expected_shape=expected_shape)
    if bits is not None:
        values = srgb_decode(values)
    with np.errstate(over="ignore"):
        image = values.astype(np.float32)
    overflow = np.isinf(image) & np.isfinite(values)
    if overflow.any():
        top = float(np.max(np.abs(values[overflow])))
        raise InputError(f"{path}: values up to {top:.3g} do not fit float32 (at most "
                         f"{float(np.finfo(np.float32).max):.3g})")
    return image


def load_stored(
    path: str | os.PathLike, *, expected_shape: tuple[int, int] | None = None
) -> tuple[Float[np.ndarray, "H W C"], int | None]:
    """The image's values as stored, float64 (H, W, C), and its bit depth.

    Integer formats (8- or 16-bit PNG, JPEG) are divided by 255 or 65535, not decoded
    from sRGB, and give their bit depth, 8 or 16 (PNGs of 1, 2 or 4 bits are read as
    8); EXR and NPY values are as stored (linear), with bit depth None. An opaque alpha
    channel is dropped; a transparent pixel, an animated PNG or a multi-part or deep
    EXR is refused. The size is read from the header first: a file whose (height,
    width) is not ``expected_shape``, or whose pixels would not fit in memory, is
    refused (:class:`~diffhall.InputError`) before anything is decoded.
    """
    path = Path(path)
    ext = _extension(path, READ_EXTENSIONS)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise InputError(f"{path}: no such image file") from None
    except OSError as err:
        raise InputError(f"{path}: cannot read the image ({err.strerror})") from None
    if os.path.isdir(path):
        raise InputError(f"{path}: is a folder, expected an image file")
    if not (st.st_mode & 0o170000) == 0o100000:
        raise InputError(f"{path}: not a regular file (a device, pipe or socket); "
                         "expected an image file")
    try:
        f = open(path, "rb")
    except OSError as err:
        raise InputError(f"{path}: cannot read the image ({err.strerror})") from None
    with f:
        if ext == ".png":
            return _read_png(f, path, expected_shape)
        if ext in (".jpg", ".jpeg"):
            return _read_jpeg(f, path, expected_shape), 8
        if ext == ".npy":
            return _read_npy(f, path, expected_shape), None
    return _read_exr(path, expected_shape), None


def _check_size(path: Path, height: int, width: int, channels: int,
                expected_shape: tuple[int, int] | None) -> None:
    """Refuse, from the header, an image of the wrong size or too big to read."""
    if height < 1 or width < 1 or channels < 1:
        raise InputError(f"{path}: the image has no pixels ({width}x{height}, "
                         f"{channels} channel(s))")
    if expected_shape is not None and (height, width) != tuple(expected_shape):
        h, w = expected_shape
        raise InputError(f"{path}: the image is {width}x{height}; expected {w}x{h}")
    from .limits import machine_memory

    need = 3 * 8 * height * width * channels  # float64 values and two working copies
    have = machine_memory()
    if need > have:
        raise InputError(f"{path}: a {width}x{height} image with {channels} channel(s) "
                         f"needs {need / 2**30:.3g} GiB to read; this machine has "
                         f"{have / 2**30:.3g} GiB")


def _opaque(img: np.ndarray, top: float, path: Path) -> np.ndarray:
    """``img`` without its alpha channel, which must be opaque (``top``) everywhere."""
    if not np.all(img[:, :, -1] == top):
        raise InputError(f"{path}: the image has transparent pixels (an alpha channel "
                         "below 1); expected an opaque image")
    return img[:, :, :-1]


@contextlib.contextmanager
def _library_output() -> Iterator[list[str]]:
    """What a library prints while it reads (OpenEXR prints its warnings to C's stderr
    and Python's stdout rather than raising them), kept off the user's terminal; the
    list yielded holds its lines afterwards, for an error message."""
    lines: list[str] = []
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no file descriptor 2: nothing to keep off it
        with contextlib.redirect_stdout(io.StringIO()):
            yield lines
        return
    with tempfile.TemporaryFile() as caught, contextlib.redirect_stdout(io.StringIO()) as out:
        os.dup2(caught.fileno(), 2)
        try:
            yield lines
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            caught.seek(0)
            text = caught.read().decode("utf-8", "replace") + out.getvalue()
            lines += [line.strip() for line in text.splitlines() if line.strip()]


def _first_line(err: BaseException) -> str:
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    return lines[0] if lines else type(err).__name__


# ---- PNG

_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}  # colour type -> channels once read


def _read_png(f, path: Path, expected_shape) -> tuple[np.ndarray, int]:
    # pypng reads the chunks before the pixels one at a time, so the size (IHDR) and an
    # animation (acTL, which must come before the first IDAT) are known before anything
    # is inflated; it also decodes 16-bit samples, which Pillow cuts to 8 bits.
    import png

    reader = png.Reader(file=f)
    header, frames = None, 1
    try:
        reader.validate_signature()
        while True:
            kind, data = reader.chunk()
            if kind == b"IHDR" and len(data) == 13:
                header = struct.unpack(">IIBBBBB", data)
            elif kind == b"acTL" and len(data) == 8:
                frames = struct.unpack(">II", data)[0]
            elif kind in (b"IDAT", b"IEND"):
                break
    except (png.Error, EOFError, struct.error, ValueError) as err:
        raise InputError(f"{path}: not a readable PNG image ({_first_line(err)})") from None
    if header is None:
        raise InputError(f"{path}: not a readable PNG image (no IHDR header)")
    width, height, bits, colour = header[:4]
    if colour not in _PNG_CHANNELS:
        raise InputError(f"{path}: not a readable PNG image (colour type {colour})")
    if frames > 1:
        raise InputError(f"{path}: an animated PNG of {frames} frames; expected one image")
    _check_size(path, height, width, _PNG_CHANNELS[colour], expected_shape)
    if bits == 16:
        f.seek(0)
        pixels, top = _decode_png16(f, path)
    else:
        pixels, top = _decode_with_pillow(path, "PNG"), 255.0
    img = pixels[:, :, None] if pixels.ndim == 2 else pixels
    if img.shape[:2] != (height, width):
        raise InputError(f"{path}: not a readable PNG image (its pixels are not the "
                         "size its header says)")
    if img.shape[-1] in (2, 4):  # grey + alpha, RGB + alpha
        img = _opaque(img, top, path)
    return img / top, 16 if bits == 16 else 8


def _decode_with_pillow(path: Path, fmt: str) -> np.ndarray:
    """8-bit pixels (H, W, C) of a PNG or JPEG, by Pillow, of that format only."""
    from PIL import Image

    try:
        with warnings.catch_warnings():
            # the size was checked from the header; Pillow's own guess is not needed
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path, formats=[fmt]) as im:
                im.load()
                mode = im.mode
                if mode == "P" or mode == "PA":
                    im = im.convert("RGBA" if "transparency" in im.info or mode == "PA"
                                    else "RGB")
                elif mode == "1":
                    im = im.convert("L")
                elif mode in ("L", "RGB") and "transparency" in im.info:
                    im = im.convert("LA" if mode == "L" else "RGBA")
                elif mode not in ("L", "LA", "RGB", "RGBA"):
                    raise InputError(f"{path}: a {fmt} of mode {mode}; expected grey or "
                                     "RGB")
                return np.asarray(im)
    except InputError:
        raise
    except Exception as err:  # Pillow raises many types for a broken file
        raise InputError(f"{path}: not a readable {fmt} image ({_first_line(err)})") from None


def _decode_png16(f, path: Path) -> tuple[np.ndarray, float]:
    """The pixels (H, W, C) of a 16-bit PNG, by pypng, with a tRNS colour key as an
    alpha channel; and the value of full scale (an sBIT chunk may lower it)."""
    import png

    try:
        width, height, rows, info = png.Reader(file=f).asDirect()
        pixels = np.array([np.asarray(row, np.uint16) for row in rows])
    except (png.Error, EOFError, ValueError, zlib.error) as err:
        raise InputError(f"{path}: not a readable PNG image ({_first_line(err)})") from None
    if pixels.shape != (height, width * info["planes"]):
        raise InputError(f"{path}: not a readable PNG image (its pixels are not the "
                         "size its header says)")
    return pixels.reshape(height, width, info["planes"]), float(2 ** info["bitdepth"] - 1)


# ---- JPEG, NPY, EXR


def _read_jpeg(f, path: Path, expected_shape) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(f, formats=["JPEG"]) as im:
            width, height = im.size
            bands = len(im.getbands())
    except Exception as err:
        raise InputError(f"{path}: not a readable JPEG image ({_first_line(err)})") from None
    _check_size(path, height, width, bands, expected_shape)
    pixels = _decode_with_pillow(path, "JPEG")
    img = pixels[:, :, None] if pixels.ndim == 2 else pixels
    return img / 255.0


def _read_npy(f, path: Path, expected_shape) -> np.ndarray:
    fmt = np.lib.format
    try:
        version = fmt.read_magic(f)
        header = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
        shape, _, dtype = header(f)
    except Exception as err:  # not an .npy file, or a header it cannot parse
        raise InputError(f"{path}: not a readable .npy array ({_first_line(err)})") from None
    if dtype.hasobject or dtype.kind not in "iuf":
        raise InputError(f"{path}: expected an image of real numbers, got dtype {dtype}")
    if len(shape) not in (2, 3):
        raise InputError(f"{path}: expected an image of shape (height, width, C), "
                         f"got shape {shape}")
    _check_size(path, shape[0], shape[1], shape[2] if len(shape) == 3 else 1, expected_shape)
    f.seek(0)
    try:
        arr = np.load(f, allow_pickle=False)
    except Exception as err:  # a truncated file: ValueError, EOFError, ...
        raise InputError(f"{path}: not a readable .npy array ({_first_line(err)})") from None
    return _as_hwc(arr, path).astype(np.float64)


_SPECTRAL = re.compile(r"^S(\d+)$")


def _read_exr(path: Path, expected_shape) -> np.ndarray:
    import OpenEXR

    def refuse(err: BaseException, printed: list[str]) -> InputError:
        said = printed[0] if printed else _first_line(err)
        said = said.removeprefix(f"{path}: ")
        return InputError(f"{path}: not a readable EXR image ({said})")

    error = None
    with _library_output() as printed:
        try:
            with OpenEXR.File(str(path), header_only=True) as exr:
                # read inside the block: the header is the open file's, emptied on close
                parts = len(exr.parts)
                header = exr.header()
                storage = str(header.get("type", ""))
                (x0, y0), (x1, y1) = (np.asarray(v).tolist() for v in header["dataWindow"])
                n_channels = len(header.get("channels", ()))
        except Exception as err:  # the binding raises RuntimeError with the library's text
            error = err
    if error is not None:
        raise refuse(error, printed)
    if parts != 1:
        raise InputError(f"{path}: an EXR of {parts} parts; expected one image")
    if "deep" in storage.lower():
        raise InputError(f"{path}: a deep EXR; expected a flat image")
    _check_size(path, int(y1) - int(y0) + 1, int(x1) - int(x0) + 1, n_channels,
                expected_shape)
    with _library_output() as printed:
        try:
            with OpenEXR.File(str(path), separate_channels=True) as exr:
                channels = {name: np.asarray(ch.pixels)
                            for name, ch in exr.channels().items()}
        except Exception as err:
            error = err
    if error is not None:
        raise refuse(error, printed)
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
    img = np.stack([channels[n].astype(np.float64) for n in order], axis=-1)
    if order[-1] == "A":
        img = _opaque(img, 1.0, path)
    return img


__all__ = [
    "IMAGE_EXTENSIONS",
    "READ_EXTENSIONS",
    "check_image_path",
    "load_image",
    "load_stored",
    "save_image",
    "srgb_decode",
    "srgb_encode",
]
