"""Looking at images in notebooks: tone-mapping, a labelled grid, derivative images.

Renders are linear radiance of shape (H, W, C). For display they are scaled by an
exposure, clipped to [0, 1] (or compressed, ``curve="reinhard"``) and sRGB-encoded,
the transfer function a screen expects. C = 3 is shown as RGB, C = 1 as grey and
any other C as the grey mean over channels: nothing here assumes C = 3.

Derivative images dI/dp have both signs, so they get a diverging colour map
centred on 0 (blue negative, white 0, red positive) with limits symmetric about 0.

matplotlib is imported inside the functions, so ``import diffhall`` stays fast
for the command line.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .images import srgb_encode

DIVERGING_CMAP = "RdBu_r"
"""The colour map of derivative images: blue < 0 < red, white at 0."""

_CURVES = ("clip", "reinhard")


def _finite_array(image: Any, what: str) -> np.ndarray:
    arr = np.asarray(image, dtype=float)
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3:
        raise ValueError(f"{what}: expected an image of shape (H, W) or (H, W, C), "
                         f"got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        # hiding a NaN behind a clip would hide a renderer bug
        raise ValueError(f"{what}: the image has non-finite values")
    return arr


def _to_rgb(arr: np.ndarray) -> np.ndarray:
    """(H, W, C) -> (H, W, 3): RGB as is, anything else as its grey channel mean."""
    if arr.shape[-1] == 3:
        return arr
    return np.repeat(arr.mean(axis=-1, keepdims=True), 3, axis=-1)


def tonemap(image: Any, *, exposure: float = 1.0, curve: str = "clip") -> np.ndarray:
    """Linear radiance (H, W, C) -> a displayable sRGB image (H, W, 3) in [0, 1].

    ``exposure`` scales the radiance first. ``curve="clip"`` clips at 1 (what a PNG
    of the render shows); ``"reinhard"`` maps x to x / (1 + x), which keeps
    highlights above 1 distinguishable at the price of darker mid-tones.
    """
    if curve not in _CURVES:
        raise ValueError(f"unknown tone curve {curve!r} (known: {', '.join(_CURVES)})")
    arr = _to_rgb(_finite_array(image, "tonemap")) * float(exposure)
    if curve == "reinhard":
        arr = np.maximum(arr, 0.0)
        arr = arr / (1.0 + arr)
    # the same transfer function as save_image's PNGs, so the notebook shows what a PNG holds
    return srgb_encode(np.clip(arr, 0.0, 1.0))


def derivative_scale(derivative: Any, *, quantile: float = 0.99) -> float:
    """The symmetric colour limit of a derivative image (channels averaged).

    The ``quantile`` of its non-zero |values|, so that a few extreme pixels (rays
    refracted at grazing angles) do not wash out the rest; 1 if it is 0 everywhere.
    ``quantile=1`` gives the largest |value|.
    """
    arr = np.abs(_finite_array(derivative, "derivative_scale").mean(axis=-1))
    nonzero = arr[arr > 0]
    if nonzero.size == 0:
        return 1.0
    return float(np.quantile(nonzero, quantile))


def diverging(derivative: Any, *, scale: float | None = None) -> np.ndarray:
    """A derivative image (H, W, C) or (H, W) -> RGB (H, W, 3) in [0, 1].

    The channels are averaged (the derivative of the grey value), then mapped by
    :data:`DIVERGING_CMAP` with -scale -> blue, 0 -> white, +scale -> red;
    ``scale`` defaults to :func:`derivative_scale`.
    """
    import matplotlib

    arr = _finite_array(derivative, "diverging").mean(axis=-1)
    s = derivative_scale(arr) if scale is None else float(scale)
    if not s > 0.0:
        raise ValueError(f"diverging: scale must be > 0, got {scale}")
    cmap = matplotlib.colormaps[DIVERGING_CMAP]
    return np.asarray(cmap(0.5 + 0.5 * np.clip(arr / s, -1.0, 1.0)))[..., :3]


def _new_axes(ax, size: float):
    import matplotlib.pyplot as plt

    if ax is not None:
        return ax.figure, ax
    fig, ax = plt.subplots(figsize=(size, size), layout="constrained")
    return fig, ax


def _draw_image(ax, image, title, exposure, curve):
    ax.imshow(tonemap(image, exposure=exposure, curve=curve), interpolation="nearest")
    ax.set_title(title or "", fontsize=9)
    ax.set_axis_off()


def _draw_derivative(ax, derivative, title, scale, colorbar):
    arr = _finite_array(derivative, title or "derivative").mean(axis=-1)
    s = derivative_scale(arr) if scale is None else float(scale)
    shown = ax.imshow(arr, cmap=DIVERGING_CMAP, vmin=-s, vmax=s, interpolation="nearest")
    ax.set_title(title or "", fontsize=9)
    ax.set_axis_off()
    if colorbar:
        ax.figure.colorbar(shown, ax=ax, shrink=0.8)


def show(
    image: Any,
    title: str | None = None,
    *,
    exposure: float = 1.0,
    curve: str = "clip",
    ax=None,
    size: float = 3.0,
):
    """Show one linear render, tone-mapped. Returns the matplotlib Figure."""
    fig, ax = _new_axes(ax, size)
    _draw_image(ax, image, title, exposure, curve)
    return fig


def show_derivative(
    derivative: Any,
    title: str | None = None,
    *,
    scale: float | None = None,
    colorbar: bool = True,
    ax=None,
    size: float = 3.0,
):
    """Show a derivative image dI/dp with the diverging map and a colour bar.

    The channels are averaged; the limits are ±``scale`` (default:
    :func:`derivative_scale`), so white is exactly 0. Returns the matplotlib Figure.
    """
    fig, ax = _new_axes(ax, size)
    _draw_derivative(ax, derivative, title, scale, colorbar)
    return fig


def image_grid(
    images: Mapping[str, Any] | Sequence[tuple[str, Any]],
    *,
    ncols: int | None = None,
    derivative: bool = False,
    scale: float | str | None = None,
    exposure: float = 1.0,
    curve: str = "clip",
    size: float = 2.2,
    title: str | None = None,
):
    """Images side by side, each with its label above it. Returns the Figure.

    ``images`` maps labels to images (or is a sequence of (label, image) pairs).
    Renders are tone-mapped with ``exposure`` and ``curve``. With
    ``derivative=True`` they are derivative images, drawn with the diverging map
    and a colour bar each; ``scale`` is then a number, ``None`` (each panel its own
    limits) or ``"shared"`` (one limit for all, to compare magnitudes).
    """
    import matplotlib.pyplot as plt

    items = list(images.items()) if isinstance(images, Mapping) else list(images)
    if not items:
        raise ValueError("image_grid: no images given")
    ncols = min(len(items), 4) if ncols is None else int(ncols)
    nrows = -(-len(items) // ncols)
    width = size * ncols * (1.25 if derivative else 1.0)
    fig, axes = plt.subplots(
        nrows, ncols, figsize=(width, size * nrows + (0.3 if title else 0.0)),
        squeeze=False, layout="constrained",
    )
    if derivative and scale == "shared":
        scale = max(derivative_scale(img) for _, img in items)
    elif isinstance(scale, str):
        raise ValueError(f"image_grid: scale must be a number, None or 'shared', got {scale!r}")
    for ax, (label, img) in zip(axes.flat, items):
        if derivative:
            _draw_derivative(ax, img, label, scale, colorbar=True)
        else:
            _draw_image(ax, img, label, exposure, curve)
    for ax in list(axes.flat)[len(items):]:
        ax.set_axis_off()
    if title:
        fig.suptitle(title)
    return fig


__all__ = [
    "DIVERGING_CMAP",
    "derivative_scale",
    "diverging",
    "image_grid",
    "show",
    "show_derivative",
    "tonemap",
]
