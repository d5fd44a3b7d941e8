"""Named metals for ``fresnel = "conductor"``: the complex index n + iκ at the
channels' wavelengths (docs/model.md's Fresnel modes).

With three channels the wavelengths are :data:`RGB_WAVELENGTHS_NM`, one per channel
in the order R, G, B. The values are linear interpolations, at those wavelengths, of:

- gold, silver, copper: P. B. Johnson and R. W. Christy, "Optical constants of the
  noble metals", Phys. Rev. B 6, 4370 (1972);
- aluminium: A. D. Rakić, "Algorithm for the determination of intrinsic optical
  constants of metal films: application to aluminum", Appl. Opt. 34, 4755 (1995),

as tabulated by the refractiveindex.info database (pages main/Au/Johnson,
main/Ag/Johnson, main/Cu/Johnson and main/Al/Rakic).
"""

from __future__ import annotations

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
