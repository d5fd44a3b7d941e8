"""Texture math: the filtered checker, mip-mapped image lookup, and the UV of each surface.

Everything here is a pure JAX function of traced values:
per-ray values are arrays of shape (N,) (any broadcast shape), vectors ``Vec3``,
colours tuples of C arrays. No dtype is fixed: float32 by default, float64 under
``jax_enable_x64``. Values and gradients (forward and reverse) are finite for every
finite input.

Conventions:

- **UV in repeats.** u = 1 is one image width, v = 1 one image height. u grows to the
  right, with column 0 starting at u = 0; v grows *upward*: v = 0 is the bottom edge of
  the image and row 0 of the (h, w, C) array is its top, so the row coordinate is
  (1 - v) h. Texel centres are at half-integers of (u w, (1 - v) h).
- **Footprints in repeats.** ``width_u`` and ``width_v`` are the footprint's width in
  repeats (a world width w on a plane of size (su, sv) is w / su and w / sv); an
  environment map takes the ray's angular width in radians.
- **Mip levels.** Level 0 is the image; level l + 1 has max(1, ceil(h_l / 2)) by
  max(1, ceil(w_l / 2)) texels, each the exact area mean of level l over its span
  (fractional weights where h_l or w_l is odd), down to 1 x 1.
- **Trilinear lookup.** The level is lambda = log2(max(width_u w0, width_v h0, 1)),
  clamped to the last level; the colour is bilinear at floor(lambda) and at the next
  level, linear in the fraction between them. u always repeats; v repeats, or for an
  environment map clamps to the edge rows. The result is continuous in u, v, the
  widths and every texel.
- **Checker.** The box-filtered checker averages the point-sampled checker (docs/model.md) over the
  cube of side w centred at P, in closed form (a product of three box-filtered square
  waves), so it moves continuously with P and w.
"""

from __future__ import annotations

import math
import os

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike

from .safe import dot, inverse_norm, safe_div, safe_sqrt
from .vec import Vec3, cross

# Below this fraction of a cell a box filter is a point sample: the filtered formula
# divides by w, and its rounding error grows as 1/w.
POINT_WIDTH = 1e-6
# The normal within this angle (radians) of ±x gives a plane the z axis as default u.
PARALLEL_TOLERANCE = 1e-3


# --------------------------------------------------------------------------- checker


def square_wave_box(x: Array, size: Array, w: Array) -> Array:
    """The mean of the square wave s (+1 where floor(x/size) is even, -1 where odd)
    over [x - w/2, x + w/2]; s(x) itself, without derivative, where w <= 1e-6 size.

    Windows up to two cells wide (w <= 2 size) are measured from x's own cell: the
    parts outside it lie in the neighbours, of the other sign, so the mean is
    s(x) (1 - 2 outside / w), exact to rounding however small w is (the difference of
    the triangle-wave antiderivative would cancel to noise of order size / w, in the
    value and worse in d/dw). Wider windows use that difference, the triangle wave
    T(y) = size - |y mod 2 size - size|: (T(x + w/2) - T(x - w/2)) / w. A size <= 0
    is read as 1 (the scene refuses it).
    """
    p = jnp.where(size > 0, size, 1.0)
    filtered = w > POINT_WIDTH * p
    w_safe = jnp.where(filtered, w, p)
    half = 0.5 * w_safe
    k = jnp.floor(x / p)
    s = 1.0 - 2.0 * jnp.mod(k, 2.0)  # s(x), constant on each cell: no derivative
    f = x - k * p  # from the left edge of x's cell, in [0, p] to rounding
    outside = jnp.maximum(half - f, 0.0) + jnp.maximum(half - (p - f), 0.0)
    near = s * (1.0 - 2.0 * outside / w_safe)
    t = x - 2.0 * p * jnp.floor(x / (2.0 * p))  # x within its period: less to cancel
    far = (_triangle(t + half, p) - _triangle(t - half, p)) / w_safe
    boxed = jnp.where(w_safe <= 2.0 * p, near, far)
    return jnp.where(filtered, boxed, jax.lax.stop_gradient(s))


def _triangle(y: Array, p: Array) -> Array:
    """The antiderivative of the square wave of cell size p, 0 at y = 0."""
    period = 2.0 * p
    return p - jnp.abs(y - period * jnp.floor(y / period) - p)


def checker_weight(P: Vec3, size: Array, w: Array | Vec3, filtered: bool) -> Array:
    """The weight in [0, 1] of the checker's second colour ``colors[1]`` at P.

    ``filtered=False``: the point sample, 1 where (floor(Px/size) + floor(Py/size) +
    floor(Pz/size)) mod 2 == 1, else 0, with no derivative. ``filtered=True``: its
    mean over the box centred at P of sides w (a ``Vec3`` of the sides along x, y and
    z, or one side for a cube), (1 - sx sy sz) / 2 with each factor
    :func:`square_wave_box` (where a side is below a millionth of a cell, the point
    sample along it).
    """
    if filtered:
        if not isinstance(w, Vec3):
            w = Vec3(w, w, w)
        sx = square_wave_box(P.x, size, w.x)
        sy = square_wave_box(P.y, size, w.y)
        sz = square_wave_box(P.z, size, w.z)
        return 0.5 * (1.0 - sx * sy * sz)
    P = jax.lax.stop_gradient(P)
    size = jax.lax.stop_gradient(jnp.where(size > 0, size, 1.0))
    cells = jnp.floor(P.x / size) + jnp.floor(P.y / size) + jnp.floor(P.z / size)
    return jnp.mod(cells, 2.0)


# --------------------------------------------------------------------------- image textures


def _odd_taps(n: int) -> np.ndarray:
    """(3, m) weights, m = (n + 1) / 2 for odd n: span i, [i n/m, (i+1) n/m], is at
    most 2 texels long and meets texels 2i - 1, 2i, 2i + 1 only (texel -1 and texel n
    with weight 0); each weight the overlap over the span's length."""
    m = (n + 1) // 2
    i = np.arange(m)[None, :]
    j = 2 * i - 1 + np.arange(3)[:, None]
    lo, hi = i * n / m, (i + 1) * n / m
    return np.clip(np.minimum(hi, j + 1) - np.maximum(lo, j), 0.0, None) / (n / m)


def _downsample(level: Array, axis: int) -> Array:
    """Area means along ``axis`` (0 rows, 1 columns) onto max(1, ceil(n / 2)) texels."""
    n = level.shape[axis]
    if n == 1:
        return level
    if n % 2 == 0:
        return 0.5 * (jax.lax.slice_in_dim(level, 0, n, 2, axis)
                      + jax.lax.slice_in_dim(level, 1, n, 2, axis))
    # strided slices of the texels with a zero texel at each end, no gathers: their
    # transposes in the gradient are pads, not scatters
    m = (n + 1) // 2
    padding = [(0, 0)] * level.ndim
    padding[axis] = (1, 1)
    padded = jnp.pad(level, padding)
    shape = [1] * level.ndim
    shape[axis] = m
    out = 0.0
    for k, w in enumerate(_odd_taps(n)):
        tap = jax.lax.slice_in_dim(padded, k, k + 2 * m - 1, 2, axis)
        out = out + jnp.asarray(w, level.dtype).reshape(shape) * tap
    return out


def mip_levels(texels: Array) -> list[Array]:
    """The mip pyramid of ``texels`` (h, w, C): level 0 the texels, each next level
    max(1, ceil(h/2)) x max(1, ceil(w/2)) area means of the one before, down to 1 x 1.

    Odd sizes get fractional weights (a texel of a 5-row level spans 5/3 rows of it):
    exact area means, so the mean of every level is the image's mean. A span meets at
    most 3 texels, so each level is a few weighted strided slices per axis (static
    weights), linear in the texels' count and differentiable in them.
    """
    level = jnp.asarray(texels)
    levels = [level]
    while level.shape[0] > 1 or level.shape[1] > 1:
        level = _downsample(_downsample(level, 0), 1)
        levels.append(level)
    return levels


def filtered_lookup(levels: list[Array], u: Array, v: Array, width_u: Array,
                    width_v: Array, wrap_v: bool = True) -> tuple[Array, ...]:
    """The texture at (u, v) in repeats, trilinear over the mip ``levels`` for a
    footprint of ``width_u`` x ``width_v`` repeats (conventions in the module doc).

    u repeats; v repeats with ``wrap_v``, else clamps to the edge rows. All levels are
    laid end to end in one array per channel, so each ray gathers its eight texels from
    the two levels it needs, whichever they are.
    """
    C = levels[0].shape[-1]
    h0, w0 = levels[0].shape[:2]
    last = len(levels) - 1
    flat = jnp.concatenate([jnp.moveaxis(lv, -1, 0).reshape(C, -1) for lv in levels], axis=1)
    sizes = [(lv.shape[0], lv.shape[1]) for lv in levels]
    offsets = np.cumsum([0] + [h * w for h, w in sizes[:-1]])
    table = (jnp.asarray([h for h, _ in sizes], jnp.int32),
             jnp.asarray([w for _, w in sizes], jnp.int32),
             jnp.asarray(offsets, jnp.int32))
    u, v, width_u, width_v = jnp.broadcast_arrays(u, v, width_u, width_v)
    footprint = jnp.maximum(jnp.maximum(width_u * w0, width_v * h0), 1.0)
    lam = jnp.minimum(jnp.log2(footprint), float(last))
    lower = jnp.floor(lam)
    frac = lam - lower
    l0 = lower.astype(jnp.int32)
    l1 = jnp.minimum(l0 + 1, last)
    i0, a0 = _bilinear_taps(table, l0, u, v, wrap_v)
    i1, a1 = _bilinear_taps(table, l1, u, v, wrap_v)
    # one gather of all eight texels (and one scatter-add in its transpose)
    texels = jnp.take(flat, jnp.stack(i0 + i1), axis=1, mode="clip")  # (C, 8, *shape)
    weights = [(1.0 - frac) * a for a in a0] + [frac * a for a in a1]
    # summed term by term, not as a reduction over the short axis (see diffhall.vec)
    colour = sum(weights[k] * texels[:, k] for k in range(8))
    return tuple(colour[c] for c in range(C))


def _bilinear_taps(table: tuple[Array, Array, Array], level: Array, u: Array, v: Array,
                   wrap_v: bool) -> tuple[list[Array], list[Array]]:
    """The flat indices and bilinear weights of the four texels around (u, v) in
    ``level`` (per ray) of the laid-out levels."""
    h, w, offset = (t[level] for t in table)
    hf, wf = h.astype(u.dtype), w.astype(u.dtype)
    # reduced to one repeat first, so that u w keeps its fraction at large u
    x = (u - jnp.floor(u)) * wf - 0.5
    if wrap_v:
        y = (1.0 - (v - jnp.floor(v))) * hf - 0.5
    else:  # beyond the edge rows' centres the colour is constant; clip keeps ints small
        y = jnp.clip((1.0 - v) * hf - 0.5, -1.0, hf)
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = x - x0, y - y0
    j0 = jnp.mod(x0.astype(jnp.int32), w)
    j1 = jnp.mod(j0 + 1, w)
    i0 = y0.astype(jnp.int32)
    if wrap_v:
        i0 = jnp.mod(i0, h)
        i1 = jnp.mod(i0 + 1, h)
    else:
        i1 = jnp.clip(i0 + 1, 0, h - 1)
        i0 = jnp.clip(i0, 0, h - 1)
    index = [offset + i * w + j for i in (i0, i1) for j in (j0, j1)]
    weight = [wy * wx for wy in (1.0 - fy, fy) for wx in (1.0 - fx, fx)]
    return index, weight


def srgb_to_linear(x: Array) -> Array:
    """The sRGB decoding (IEC 61966-2-1), encoded -> linear, for JAX arrays."""
    # the power is fed the knee where the linear branch is taken: no NaN below 0
    return jnp.where(x <= 0.04045, x / 12.92,
                     ((jnp.maximum(x, 0.04045) + 0.055) / 1.055) ** 2.4)


def read_texture(path: str | os.PathLike, n_channels: int, where: str) -> np.ndarray:
    """The linear texels (h, w, C) float64 of the image at ``path``, C = ``n_channels``.

    PNG/JPEG are decoded from sRGB, EXR/NPY are linear (:func:`diffhall.images.load_image`;
    an opaque alpha is dropped there). A grey image broadcasts to C; any other needs
    exactly C channels. Raises :class:`~diffhall.SceneError` naming ``where`` (the scene
    file and key) and the path for a missing or unreadable file, an empty image or the
    wrong number of channels.
    """
    # imported here: scene.py (which defines the errors) may import this module
    from .images import load_image
    from .scene import InputError, SceneError

    try:
        image = load_image(path)
    except InputError as err:
        raise SceneError(f"{where}: {err}") from None
    if image.ndim != 3 or 0 in image.shape:
        raise SceneError(f"{where}: {path}: the image has no pixels (shape {image.shape})")
    K = image.shape[-1]
    if K == n_channels:
        return image.astype(np.float64)
    if K == 1:
        return np.repeat(image.astype(np.float64), n_channels, axis=-1)
    expected = "1" if n_channels == 1 else f"1 or {n_channels}"
    raise SceneError(f"{where}: {path}: the image has {K} channels, expected {expected} "
                     "(the scene's colours have "
                     f"{n_channels} channel{'s' if n_channels != 1 else ''})")


# --------------------------------------------------------------------------- UV


def _atan2(y: Array, x: Array) -> Array:
    """atan2(y, x), and 0 with derivative 0 at (and just around) the origin."""
    # the derivative (x, -y) / (x² + y²) is inf at the origin; below the smallest normal
    # number the squares underflow, so the guard starts there
    sq = x * x + y * y
    ok = sq > jnp.finfo(sq.dtype).tiny
    return jnp.where(ok, jnp.arctan2(jnp.where(ok, y, 0.0), jnp.where(ok, x, 1.0)), 0.0)


def _latitude(d: Vec3) -> Array:
    """The angle of d above the xz plane, in [-pi/2, pi/2] (0 for d = 0)."""
    return _atan2(d.y, safe_sqrt(d.x * d.x + d.z * d.z))


def plane_uv(P: Vec3, point: Array, normal: Array, u_axis: Array,
             size: Array) -> tuple[Array, Array]:
    """(u, v) in repeats of P on a plane: u along ``u_axis`` (its normal component
    removed), v along normal × u, both from ``point``; ``size`` = (su, sv) world units
    per repeat.

    ``point``, ``normal``, ``u_axis`` have shape (3,), or (..., 3) per ray; ``size``
    (2,) or (..., 2). The normal need not be unit length.
    """
    n = _unit(jnp.asarray(normal))
    a = jnp.asarray(u_axis)
    a = a - dot(a, n) * n
    u_hat = Vec3.of(_unit(a))
    v_hat = cross(Vec3.of(n), u_hat)
    rel = P - Vec3.of(point)
    size = jnp.asarray(size)
    return safe_div(dot(rel, u_hat), size[..., 0]), safe_div(dot(rel, v_hat), size[..., 1])


def _unit(a: Array) -> Array:
    """a / |a| over the last axis (the zero vector stays 0)."""
    return a * inverse_norm(a)


def default_u_axis(normal: ArrayLike) -> np.ndarray:
    """A plane's u axis where the scene gives none: the world x axis projected onto the
    plane, or the world z axis where the normal is within 1e-3 radians of ±x.

    A floor (normal +y) gets u = +x and v = normal × u = -z: the image upright to a
    camera on +z looking along -z. The normal must be nonzero (the scene refuses 0).
    """
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    for axis in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])):
        a = axis - np.dot(axis, n) * n
        length = np.linalg.norm(a)
        if length > math.sin(PARALLEL_TOLERANCE):
            return a / length
    raise AssertionError("unreachable: x and z cannot both be parallel to a normal")


def u_axis_is_valid(normal: ArrayLike, u_axis: ArrayLike) -> bool:
    """Whether ``u_axis`` gives a plane a u direction: finite, nonzero and more than 1e-3
    radians away from parallel to the (nonzero) ``normal``."""
    n = np.asarray(normal, dtype=np.float64)
    a = np.asarray(u_axis, dtype=np.float64)
    if n.shape != (3,) or a.shape != (3,):
        return False
    if not (np.all(np.isfinite(n)) and np.all(np.isfinite(a))):
        return False
    n_len, a_len = np.linalg.norm(n), np.linalg.norm(a)
    if n_len == 0.0 or a_len == 0.0:
        return False
    sine = np.linalg.norm(np.cross(n / n_len, a / a_len))
    return bool(sine > math.sin(PARALLEL_TOLERANCE))


def sphere_uv(P: Vec3, center: Array, radius: Array, size: Array) -> tuple[Array, Array]:
    """(u, v) in repeats of P on a sphere: longitude and latitude about +y through the
    centre, as arc lengths on the equator and a meridian over (su, sv) = ``size``.

    Longitude phi = atan2(x, z) of p = P - center is 0 on the +z side, pi/2 on +x, with
    the seam on the -z side; latitude is pi/2 at the north (+y) pole. u = radius phi / su,
    v = radius lat / sv, so su = 2 pi r, sv = pi r puts the image on the sphere once. At
    the poles the longitude is 0 with derivative 0 (it is undefined there). ``center``
    is (3,) or (..., 3) per ray, ``size`` (2,) or (..., 2).
    """
    # the angles do not depend on p's length: no division by the radius
    p = P - Vec3.of(center)
    phi = _atan2(p.x, p.z)
    size = jnp.asarray(size)
    return (safe_div(radius * phi, size[..., 0]),
            safe_div(radius * _latitude(p), size[..., 1]))


def environment_uv(d: Vec3, rotate_degrees: Array) -> tuple[Array, Array]:
    """(u, v) in an equirectangular image of the direction d (any length), +y up, the
    map turned by ``rotate_degrees`` about +y (right-handed).

    d' = d turned by -rotate; u = 0.5 + atan2(d'x, -d'z) / 2 pi (the centre column is
    seen looking along -z, +x to its right), v = 0.5 + lat / pi (the top row is +y).
    Straight up or down, u = 0.5 with derivative 0.
    """
    r = jnp.deg2rad(rotate_degrees)
    c, s = jnp.cos(r), jnp.sin(r)
    # turning by -r about y: x' = x cos r - z sin r, z' = x sin r + z cos r
    dr = Vec3(d.x * c - d.z * s, d.y, d.x * s + d.z * c)
    u = 0.5 + _atan2(dr.x, -dr.z) / (2.0 * math.pi)
    v = 0.5 + _latitude(dr) / math.pi
    return u, v


def environment_lookup(levels: list[Array], d: Vec3, rotate_degrees: Array,
                       spread: Array) -> tuple[Array, ...]:
    """The environment map's colour along d, filtered over an angular footprint of
    ``spread`` radians (widths spread / 2 pi in u and spread / pi in v; v clamps)."""
    u, v = environment_uv(d, rotate_degrees)
    return filtered_lookup(levels, u, v, spread / (2.0 * math.pi), spread / math.pi,
                           wrap_v=False)


__all__ = [
    "checker_weight",
    "default_u_axis",
    "environment_lookup",
    "environment_uv",
    "filtered_lookup",
    "mip_levels",
    "plane_uv",
    "read_texture",
    "sphere_uv",
    "square_wave_box",
    "srgb_to_linear",
    "u_axis_is_valid",
]
