"""Spectral renders to sRGB: a render with C channels at wavelengths λ_1..λ_C (nm)
becomes linear sRGB for the PNG writer.

The spectrum is integrated against the CIE 1931 2° colour-matching functions with
one bin per sample, normalised so that a flat spectrum of 1 has Y = 1; the XYZ is
then adapted to D65 and converted to linear sRGB, normalised so that a flat spectrum
of 1 is exactly (1, 1, 1). Sources:

- the matching functions: the multi-lobe piecewise-Gaussian fit (eq. 2 and Table 1)
  of C. Wyman, P.-P. Sloan and P. Shirley, "Simple Analytic Approximations to the
  CIE XYZ Color Matching Functions", Journal of Computer Graphics Techniques 2(2),
  2013, which approximates CIE 15, "Colorimetry" (the CIE 1931 standard observer);
- the sRGB primaries, D65 white (x, y) = (0.3127, 0.3290) and the XYZ to linear
  sRGB matrix: IEC 61966-2-1:1999, "Default RGB colour space - sRGB";
- the chromatic adaptation: the Bradford transform (K. M. Lam, "Metamerism and
  colour constancy", PhD thesis, University of Bradford, 1985), in its linearised
  von Kries form as used by ICC.1 (the ICC profile specification).
"""

from __future__ import annotations

import math
from numbers import Real

import numpy as np

# the range over which CIE 15 tabulates the 1931 observer; scenes keep to it
MIN_WAVELENGTH_NM = 360.0
MAX_WAVELENGTH_NM = 830.0

# (weight, mean, sigma below the mean, sigma above the mean), in nm: Wyman, Sloan and
# Shirley (2013), eq. 2 and Table 1.
_X_LOBES = ((1.056, 599.8, 37.9, 31.0), (0.362, 442.0, 16.0, 26.7), (-0.065, 501.1, 20.4, 26.2))
_Y_LOBES = ((0.821, 568.8, 46.9, 40.5), (0.286, 530.9, 16.3, 31.1))
_Z_LOBES = ((1.217, 437.0, 11.8, 36.0), (0.681, 459.0, 26.0, 13.8))

_D65_XY = (0.3127, 0.3290)
D65_WHITE_XYZ = np.array(
    [_D65_XY[0] / _D65_XY[1], 1.0, (1.0 - _D65_XY[0] - _D65_XY[1]) / _D65_XY[1]]
)
"""The D65 white point's XYZ with Y = 1, from the chromaticity IEC 61966-2-1 gives."""

XYZ_TO_LINEAR_SRGB = np.array(
    [
        [3.2406, -1.5372, -0.4986],
        [-0.9689, 1.8758, 0.0415],
        [0.0557, -0.2040, 1.0570],
    ]
)
"""XYZ (D65-relative) to linear sRGB, as IEC 61966-2-1 gives it."""

BRADFORD = np.array(
    [
        [0.8951, 0.2664, -0.1614],
        [-0.7502, 1.7135, 0.0367],
        [0.0389, -0.0685, 1.0296],
    ]
)
"""XYZ to the Bradford transform's cone-like responses."""


def _lobes(wavelength_nm: np.ndarray, lobes) -> np.ndarray:
    total = np.zeros_like(wavelength_nm)
    for weight, mean, sigma_below, sigma_above in lobes:
        t = (wavelength_nm - mean) / np.where(wavelength_nm < mean, sigma_below, sigma_above)
        total = total + weight * np.exp(-0.5 * t * t)
    return total


def cie_1931_matching(wavelength_nm) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (x̄, ȳ, z̄), the CIE 1931 2° colour-matching functions at ``wavelength_nm``.

    The multi-lobe piecewise-Gaussian fit of Wyman, Sloan and Shirley, "Simple Analytic
    Approximations to the CIE XYZ Color Matching Functions" (JCGT 2(2), 2013, eq. 2 and
    Table 1): each function is a sum of Gaussians whose width differs on either side of
    the mean. It follows the tabulated observer to within about 1 % of each function's
    peak over the visible range. Accepts a scalar or an array (nm); returns float64
    arrays of its shape.
    """
    lam = np.asarray(wavelength_nm, dtype=np.float64)
    return _lobes(lam, _X_LOBES), _lobes(lam, _Y_LOBES), _lobes(lam, _Z_LOBES)


def _as_wavelength_array(wavelengths_nm) -> np.ndarray:
    lam = np.asarray(wavelengths_nm, dtype=np.float64)
    if lam.ndim != 1:
        raise ValueError(f"wavelengths must be a 1-D list, got an array of shape {lam.shape}")
    if lam.size < 2:
        raise ValueError(
            f"a spectrum needs at least 2 wavelengths to integrate over, got {lam.size}"
        )
    if not np.all(np.isfinite(lam)):
        raise ValueError("wavelengths must be finite numbers")
    steps = np.diff(lam)
    if not (np.all(steps > 0) or np.all(steps < 0)):
        raise ValueError("wavelengths must be strictly increasing (or decreasing)")
    return lam


def quadrature_weights(wavelengths_nm) -> np.ndarray:
    """Return the (C,) bin widths (nm): each sample's share of the spectrum.

    The samples are the centres of bins that tile the range: a bin reaches half-way to
    each neighbour, and an end sample's bin reaches as far outward as it does inward.
    Works for increasing and decreasing lists; raises ValueError for fewer than two
    wavelengths or a list that is not strictly monotonic.
    """
    lam = _as_wavelength_array(wavelengths_nm)
    gaps = np.abs(np.diff(lam))
    half = np.concatenate([gaps[:1], gaps, gaps[-1:]]) / 2.0
    return half[:-1] + half[1:]


def spectrum_to_xyz_matrix(wavelengths_nm) -> np.ndarray:
    """Return the (3, C) matrix M with XYZ = M @ spectrum; a flat spectrum of 1 has Y = 1.

    Rows are x̄, ȳ, z̄ at the samples times the samples' bin widths, all divided by the
    ȳ row's sum. Dividing by the sampled sum rather than the observer's exact integral
    makes a flat spectrum's Y exactly 1 whatever the sampling.
    """
    lam = _as_wavelength_array(wavelengths_nm)
    weights = quadrature_weights(lam)
    m = np.stack(cie_1931_matching(lam)) * weights
    return m / m[1].sum()


def _bradford_adaptation(source_white_xyz: np.ndarray, target_white_xyz: np.ndarray) -> np.ndarray:
    """Return the 3x3 matrix taking XYZ under ``source_white_xyz`` to ``target_white_xyz``."""
    scale = (BRADFORD @ target_white_xyz) / (BRADFORD @ source_white_xyz)
    return np.linalg.solve(BRADFORD, scale[:, None] * BRADFORD)


def spectrum_to_srgb_matrix(wavelengths_nm) -> np.ndarray:
    """Return the (3, C) matrix M with linear sRGB = M @ spectrum; a flat 1 gives (1, 1, 1).

    A flat spectrum is the renderer's white (a white light on a white surface), so it
    must come out as sRGB white. Its XYZ from :func:`spectrum_to_xyz_matrix` is close to,
    but because of the sampling not exactly, illuminant E; the Bradford transform adapts
    that white to D65, the IEC 61966-2-1 matrix takes D65-relative XYZ to linear sRGB,
    and each row is then divided by what a flat spectrum gives in it. That last step
    removes the residual of the four-digit standard matrix (under 2 parts in 10⁴), so a
    flat spectrum of 1 is (1, 1, 1), whose Y is 1, to rounding.
    """
    to_xyz = spectrum_to_xyz_matrix(wavelengths_nm)
    flat_xyz = to_xyz.sum(axis=1)
    m = XYZ_TO_LINEAR_SRGB @ _bradford_adaptation(flat_xyz, D65_WHITE_XYZ) @ to_xyz
    return m / m.sum(axis=1, keepdims=True)


def spectrum_to_srgb(image, wavelengths_nm):
    """Return the (..., 3) linear sRGB of a (..., C) spectral image, negatives set to 0.

    Applies :func:`spectrum_to_srgb_matrix` over the last axis as ``image @ M.T``, so a
    NumPy or a JAX array works. Colours outside the sRGB gamut, such as monochromatic
    spectra, have a negative component. The rule: negative components are set to 0;
    values above 1 are left for the PNG writer's clamp to [0, 1], as for RGB renders.
    Raises ValueError when the image's last axis is not one channel per wavelength.
    """
    if not hasattr(image, "shape"):
        image = np.asarray(image, dtype=np.float64)
    n_wavelengths = len(wavelengths_nm)
    n_channels = image.shape[-1] if len(image.shape) else None
    if n_channels != n_wavelengths:
        raise ValueError(
            f"the image has {n_channels} channels on its last axis but {n_wavelengths} "
            "wavelengths were given; they must match, one wavelength per channel"
        )
    m = spectrum_to_srgb_matrix(wavelengths_nm)
    rgb = image @ m.T
    return rgb.clip(min=0.0)


def check_wavelengths(wavelengths, C: int) -> tuple[float, ...]:
    """Return ``wavelengths`` as a tuple of floats after checking they suit C channels.

    They must be a list of C finite numbers (nm), each in 360..830 nm (the CIE 1931
    observer's range), strictly increasing or strictly decreasing. Raises ValueError
    saying what is wrong.
    """
    if isinstance(wavelengths, np.ndarray):
        if wavelengths.ndim != 1:
            raise ValueError(
                f"wavelengths must be a list of numbers, got an array of shape {wavelengths.shape}"
            )
        wavelengths = wavelengths.tolist()
    if not isinstance(wavelengths, list | tuple):
        raise ValueError(f"wavelengths must be a list of numbers, got {type(wavelengths).__name__}")
    if len(wavelengths) != C:
        raise ValueError(f"expected {C} wavelengths (one per channel), got {len(wavelengths)}")
    values = []
    for w in wavelengths:
        # bool is an int to Python, but true/false in a scene file is a mistake
        if isinstance(w, bool) or not isinstance(w, Real):
            raise ValueError(f"wavelength {w!r} is not a number")
        w = float(w)
        if not math.isfinite(w):
            raise ValueError(f"wavelength {w} is not a finite number")
        if not MIN_WAVELENGTH_NM <= w <= MAX_WAVELENGTH_NM:
            raise ValueError(
                f"wavelength {w} nm is outside {MIN_WAVELENGTH_NM:g}..{MAX_WAVELENGTH_NM:g} nm"
            )
        values.append(w)
    steps = [b - a for a, b in zip(values, values[1:], strict=False)]
    if not (all(s > 0 for s in steps) or all(s < 0 for s in steps)):
        raise ValueError("wavelengths must be strictly increasing (or decreasing, as R, G, B are)")
    return tuple(values)
