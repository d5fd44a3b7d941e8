"""Spectral renders to sRGB: the CIE 1931 matching functions, the flat-spectrum white,
linearity, monochromatic spectra and the clip, and the wavelength checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from diffhall.spectra import (
    check_wavelengths,
    cie_1931_matching,
    quadrature_weights,
    spectrum_to_srgb,
    spectrum_to_srgb_matrix,
    spectrum_to_xyz_matrix,
)

# CIE 1931 2° observer, tabulated (CIE 15): wavelength nm -> (x̄, ȳ, z̄)
CIE_1931_TABLE = {
    400.0: (0.01431, 0.000396, 0.06785),
    450.0: (0.33620, 0.03800, 1.77211),
    500.0: (0.00490, 0.32300, 0.27200),
    555.0: (0.51205, 1.00000, 0.00575),
    600.0: (1.06220, 0.63100, 0.00080),
    650.0: (0.28350, 0.10700, 0.00000),
    700.0: (0.01136, 0.00410, 0.00000),
}
# the functions' peaks in the table: x̄ at 600 nm, ȳ at 555 nm, z̄ at 445 nm
PEAKS = np.array([1.0622, 1.0, 1.78259])

WAVELENGTH_SETS = {
    "8 from 400 to 700": np.linspace(400.0, 700.0, 8),
    "16 from 380 to 780": np.linspace(380.0, 780.0, 16),
    "decreasing": np.linspace(700.0, 400.0, 8),
    "uneven": np.array([400.0, 430.0, 470.0, 520.0, 560.0, 610.0, 680.0]),
}

# 400..700 nm every 50 nm: holds 450, 550 and 650 nm as samples
SPIKE_WAVELENGTHS = np.arange(400.0, 701.0, 50.0)


def _spike(nm: float) -> np.ndarray:
    spectrum = np.zeros(len(SPIKE_WAVELENGTHS))
    spectrum[list(SPIKE_WAVELENGTHS).index(nm)] = 1.0
    return spectrum


@pytest.mark.parametrize("nm", sorted(CIE_1931_TABLE))
def test_matching_functions_follow_the_cie_table(nm):
    # Wyman, Sloan and Shirley's multi-lobe fit stays within about 1 % of each
    # function's peak of the table; 3 % allows for that and still catches a wrong lobe
    # (a swapped sigma or a lost lobe moves values by 10 % of the peak or more).
    fitted = np.array(cie_1931_matching(nm))
    error = np.abs(fitted - np.array(CIE_1931_TABLE[nm]))
    assert np.all(error <= 0.03 * PEAKS), (fitted, CIE_1931_TABLE[nm])


def test_matching_functions_at_named_values():
    x, y, z = cie_1931_matching(np.array([555.0, 600.0, 450.0, 650.0]))
    assert y[0] == pytest.approx(1.0, abs=0.03)
    assert x[1] == pytest.approx(1.0622, abs=0.03 * PEAKS[0])
    assert z[2] == pytest.approx(1.7721, abs=0.03 * PEAKS[2])
    assert x[2] == pytest.approx(0.3362, abs=0.03 * PEAKS[0])
    assert y[3] == pytest.approx(0.107, abs=0.03)


def test_matching_functions_take_scalars_and_arrays():
    x, y, z = cie_1931_matching(555.0)
    assert np.shape(x) == np.shape(y) == np.shape(z) == ()
    grid = np.linspace(360.0, 830.0, 12).reshape(3, 4)
    x, y, z = cie_1931_matching(grid)
    assert x.shape == y.shape == z.shape == (3, 4) and x.dtype == np.float64
    assert float(y[0, 0]) == pytest.approx(float(cie_1931_matching(360.0)[1]))


def test_quadrature_weights_tile_the_range():
    np.testing.assert_allclose(quadrature_weights([400.0, 500.0, 700.0]), [100.0, 150.0, 200.0])
    np.testing.assert_allclose(quadrature_weights([700.0, 500.0, 400.0]), [200.0, 150.0, 100.0])
    np.testing.assert_allclose(quadrature_weights([450.0, 550.0]), [100.0, 100.0])
    lam = WAVELENGTH_SETS["uneven"]
    # the bins tile [first - gap/2, last + gap/2]
    total = (lam[-1] - lam[0]) + (lam[1] - lam[0]) / 2 + (lam[-1] - lam[-2]) / 2
    assert quadrature_weights(lam).sum() == pytest.approx(total)


@pytest.mark.parametrize("wavelengths", [[550.0], [], [500.0, 500.0], [400.0, 500.0, 450.0]])
def test_quadrature_weights_refuse_what_cannot_be_binned(wavelengths):
    with pytest.raises(ValueError):
        quadrature_weights(wavelengths)


@pytest.mark.parametrize("name", sorted(WAVELENGTH_SETS))
def test_a_flat_spectrum_is_y_1_and_srgb_white(name):
    lam = WAVELENGTH_SETS[name]
    flat = np.ones(len(lam))
    xyz = spectrum_to_xyz_matrix(lam) @ flat
    assert xyz[1] == pytest.approx(1.0, abs=1e-12)
    # close to illuminant E (X = Y = Z), the sampling aside
    np.testing.assert_allclose(xyz, [1.0, 1.0, 1.0], atol=0.03)
    np.testing.assert_allclose(spectrum_to_srgb_matrix(lam) @ flat, [1.0, 1.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(spectrum_to_srgb(flat, lam), [1.0, 1.0, 1.0], atol=1e-12)


def test_srgb_white_is_the_d65_white():
    # linear sRGB (1, 1, 1) is D65 with Y = 1 (IEC 61966-2-1's xy = 0.3127, 0.3290)
    from diffhall.spectra import D65_WHITE_XYZ, XYZ_TO_LINEAR_SRGB

    xyz = np.linalg.solve(XYZ_TO_LINEAR_SRGB, np.ones(3))
    assert xyz[1] == pytest.approx(1.0, abs=1e-3)
    assert xyz[0] / xyz.sum() == pytest.approx(0.3127, abs=1e-4)
    assert xyz[1] / xyz.sum() == pytest.approx(0.3290, abs=1e-4)
    np.testing.assert_allclose(D65_WHITE_XYZ, xyz, atol=3e-4)


def test_the_conversion_is_linear_and_scales():
    lam = WAVELENGTH_SETS["16 from 380 to 780"]
    rng = np.random.default_rng(0)
    a, b = rng.random(len(lam)), rng.random(len(lam))
    m = spectrum_to_srgb_matrix(lam)
    np.testing.assert_allclose(m @ (2.0 * a + 3.0 * b), 2.0 * (m @ a) + 3.0 * (m @ b))
    # smooth positive spectra stay in gamut, so the clip leaves the scaling alone
    smooth = 0.5 + 0.3 * np.sin(np.linspace(0.0, 3.0, len(lam)))
    rgb = spectrum_to_srgb(smooth, lam)
    assert np.all(rgb > 0)
    np.testing.assert_allclose(spectrum_to_srgb(4.0 * smooth, lam), 4.0 * rgb)
    np.testing.assert_allclose(spectrum_to_srgb(np.zeros(len(lam)), lam), 0.0)


def test_images_convert_pixel_by_pixel():
    lam = WAVELENGTH_SETS["8 from 400 to 700"]
    image = np.random.default_rng(1).random((5, 4, len(lam)))
    rgb = spectrum_to_srgb(image, lam)
    assert rgb.shape == (5, 4, 3)
    np.testing.assert_allclose(rgb[2, 3], spectrum_to_srgb(image[2, 3], lam))


@pytest.mark.parametrize("nm, dominant", [(450.0, 2), (550.0, 1), (650.0, 0)])
def test_monochromatic_spectra_land_in_gamut_by_the_clip(nm, dominant):
    rgb = spectrum_to_srgb(_spike(nm), SPIKE_WAVELENGTHS)
    assert np.all(rgb >= 0)
    assert int(np.argmax(rgb)) == dominant  # blue, green, red
    assert rgb[dominant] > 0


def test_monochromatic_spectra_are_out_of_gamut_before_the_clip():
    m = spectrum_to_srgb_matrix(SPIKE_WAVELENGTHS)
    unclipped = {nm: m @ _spike(nm) for nm in (450.0, 550.0, 650.0)}
    assert any(np.any(rgb < 0) for rgb in unclipped.values())
    for nm, rgb in unclipped.items():
        np.testing.assert_allclose(
            spectrum_to_srgb(_spike(nm), SPIKE_WAVELENGTHS), np.maximum(rgb, 0.0)
        )


def _share(rgb: np.ndarray, channel: int) -> float:
    return float(rgb[channel] / rgb.sum())


def test_hues_are_ordered_by_wavelength():
    rgb = {nm: spectrum_to_srgb(_spike(nm), SPIKE_WAVELENGTHS) for nm in (450.0, 550.0, 650.0)}
    assert _share(rgb[550.0], 1) > _share(rgb[650.0], 1)  # 550 greener than 650
    assert _share(rgb[550.0], 1) > _share(rgb[450.0], 1)  # and than 450
    assert _share(rgb[650.0], 0) > _share(rgb[550.0], 0)  # 650 redder than 550
    assert _share(rgb[650.0], 0) > _share(rgb[450.0], 0)  # and than 450
    assert _share(rgb[450.0], 2) > _share(rgb[550.0], 2)
    assert _share(rgb[450.0], 2) > _share(rgb[650.0], 2)


@pytest.mark.parametrize(
    "wavelengths, C",
    [
        ([650, 550, 450], 3),
        ((400.0, 500.0, 600.0, 700.0), 4),
        (list(np.linspace(360.0, 830.0, 8)), 8),
        (np.linspace(700.0, 400.0, 5), 5),
        ([550.0], 1),
    ],
)
def test_check_wavelengths_accepts_good_lists(wavelengths, C):
    checked = check_wavelengths(wavelengths, C)
    assert isinstance(checked, tuple) and len(checked) == C
    assert all(type(w) is float for w in checked)
    assert checked == tuple(float(w) for w in wavelengths)


@pytest.mark.parametrize(
    "wavelengths, C, message",
    [
        ([400.0, 500.0, 600.0], 8, "expected 8 wavelengths (one per channel), got 3"),
        ([400.0, 500.0, 600.0, 700.0], 3, "expected 3 wavelengths (one per channel), got 4"),
        ([400.0, math.nan, 600.0], 3, "wavelength nan is not a finite number"),
        ([400.0, 500.0, math.inf], 3, "wavelength inf is not a finite number"),
        ([400.0, 500.0, 900.0], 3, "wavelength 900.0 nm is outside 360..830 nm"),
        ([359.0, 500.0, 600.0], 3, "wavelength 359.0 nm is outside 360..830 nm"),
        ([400.0, "500", 600.0], 3, "wavelength '500' is not a number"),
        ([400.0, True, 600.0], 3, "wavelength True is not a number"),
        ("400 500 600", 3, "wavelengths must be a list of numbers, got str"),
        (550.0, 1, "wavelengths must be a list of numbers, got float"),
    ],
)
def test_check_wavelengths_says_what_is_wrong(wavelengths, C, message):
    with pytest.raises(ValueError) as raised:
        check_wavelengths(wavelengths, C)
    assert str(raised.value) == message


@pytest.mark.parametrize(
    "wavelengths",
    [[400.0, 500.0, 450.0, 600.0], [400.0, 500.0, 500.0, 600.0], [700.0, 600.0, 650.0, 400.0]],
)
def test_check_wavelengths_refuses_lists_that_are_not_monotonic(wavelengths):
    with pytest.raises(ValueError) as raised:
        check_wavelengths(wavelengths, len(wavelengths))
    assert str(raised.value) == (
        "wavelengths must be strictly increasing (or decreasing, as R, G, B are)"
    )


def test_spectrum_to_srgb_refuses_a_channel_count_mismatch():
    lam = WAVELENGTH_SETS["8 from 400 to 700"]
    with pytest.raises(ValueError, match=r"7 channels.*8 wavelengths"):
        spectrum_to_srgb(np.ones((2, 2, 7)), lam)
    with pytest.raises(ValueError, match=r"3 channels.*8 wavelengths"):
        spectrum_to_srgb(np.ones(3), lam)
