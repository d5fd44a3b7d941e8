"""Named metals for ``fresnel = "conductor"``: the complex index n + iκ at the
channels' wavelengths (docs/model.md's Fresnel modes).

With three channels and no ``wavelengths`` the wavelengths are
:data:`RGB_WAVELENGTHS_NM`, one per channel in the order R, G, B (:data:`METALS`);
at other wavelengths, :func:`metal_index`. Both are linear interpolations of the
published tables (:data:`TABLES`, their rows from 0.33 to 0.89 µm):

- gold, silver, copper: P. B. Johnson and R. W. Christy, "Optical constants of the
  noble metals", Phys. Rev. B 6, 4370 (1972);
- aluminium: A. D. Rakić, "Algorithm for the determination of intrinsic optical
  constants of metal films: application to aluminum", Appl. Opt. 34, 4755 (1995),

as tabulated by the refractiveindex.info database (pages main/Au/Johnson,
main/Ag/Johnson, main/Cu/Johnson and main/Al/Rakic).
"""

from __future__ import annotations

import numpy as np

RGB_WAVELENGTHS_NM = (650.0, 550.0, 450.0)
"""The wavelengths (nm) the three channels R, G, B stand for."""

METALS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    # name: ((n at 650, 550, 450 nm), (κ at 650, 550, 450 nm))
    "gold": ((0.1556, 0.4241, 1.3831), (3.6024, 2.4721, 1.9155)),
    "silver": ((0.0522, 0.0596, 0.0400), (4.4094, 3.5974, 2.6484)),
    "copper": ((0.2378, 1.0066, 1.2404), (3.6264, 2.5823, 2.3929)),
    "aluminium": ((1.5580, 1.0152, 0.6332), (7.7124, 6.6273, 5.4544)),
}
"""n and κ of each named metal at :data:`RGB_WAVELENGTHS_NM`."""


_ROWS = {
    # wavelength (µm), n, κ
    "gold": """
        0.3315 1.48 1.883   0.3425 1.48 1.871   0.3542 1.50 1.866   0.3679 1.48 1.895
        0.3815 1.46 1.933   0.3974 1.47 1.952   0.4133 1.46 1.958   0.4305 1.45 1.948
        0.4509 1.38 1.914   0.4714 1.31 1.849   0.4959 1.04 1.833   0.5209 0.62 2.081
        0.5486 0.43 2.455   0.5821 0.29 2.863   0.6168 0.21 3.272   0.6595 0.14 3.697
        0.7045 0.13 4.103   0.7560 0.14 4.542   0.8211 0.16 5.083   0.8920 0.17 5.663""",
    "silver": """
        0.3315 0.17 0.829   0.3425 0.14 1.142   0.3542 0.10 1.419   0.3679 0.07 1.657
        0.3815 0.05 1.864   0.3974 0.05 2.070   0.4133 0.05 2.275   0.4305 0.04 2.462
        0.4509 0.04 2.657   0.4714 0.05 2.869   0.4959 0.05 3.093   0.5209 0.05 3.324
        0.5486 0.06 3.586   0.5821 0.05 3.858   0.6168 0.06 4.152   0.6595 0.05 4.483
        0.7045 0.04 4.838   0.7560 0.03 5.242   0.8211 0.04 5.727   0.8920 0.04 6.312""",
    "copper": """
        0.3315 1.34 1.821   0.3425 1.36 1.864   0.3542 1.37 1.916   0.3679 1.36 1.975
        0.3815 1.33 2.045   0.3974 1.32 2.116   0.4133 1.28 2.207   0.4305 1.25 2.305
        0.4509 1.24 2.397   0.4714 1.25 2.483   0.4959 1.22 2.564   0.5209 1.18 2.608
        0.5486 1.02 2.577   0.5821 0.70 2.704   0.6168 0.30 3.205   0.6595 0.22 3.747
        0.7045 0.21 4.205   0.7560 0.24 4.665   0.8211 0.26 5.180   0.8920 0.30 5.768""",
    "aluminium": """
        0.32628 0.31474 3.9165   0.36466 0.39877 4.3957   0.41328 0.52135 5.0008
        0.44280 0.60790 5.3676   0.47687 0.72780 5.7781   0.51660 0.87340 6.2418
        0.56357 1.0728 6.7839    0.61993 1.3660 7.4052    0.65225 1.5724 7.7354
        0.68881 1.8301 8.0601    0.72932 2.1606 8.3565    0.77491 2.6154 8.4914
        0.79478 2.7675 8.3866    0.81569 2.7668 8.2573    0.83774 2.6945 8.1878
        0.88561 2.2802 8.1134""",
}

TABLES: dict[str, np.ndarray] = {
    name: np.asarray(rows.split(), dtype=float).reshape(-1, 3) for name, rows in _ROWS.items()}
"""Each named metal's published rows (wavelength in µm, n, κ) over the visible range."""


def metal_index(name: str, wavelengths_nm) -> tuple[np.ndarray, np.ndarray]:
    """(n, κ) of the named metal at each wavelength (nm), linearly interpolated in
    :data:`TABLES`; ValueError outside the tables' range."""
    table = TABLES[name]
    um = np.asarray(wavelengths_nm, dtype=float) * 1e-3
    if np.any(um < table[0, 0]) or np.any(um > table[-1, 0]):
        raise ValueError(f"{name} is tabulated from {table[0, 0] * 1e3:.0f} to "
                         f"{table[-1, 0] * 1e3:.0f} nm")
    return np.interp(um, table[:, 0], table[:, 1]), np.interp(um, table[:, 0], table[:, 2])
