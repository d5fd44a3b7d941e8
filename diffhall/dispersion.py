"""Indices of refraction that depend on wavelength: the laws a material's ``eta`` may
be given as, evaluated at the channels' wavelengths (docs/model.md's dispersion).

A material's ``eta`` is one of (``Materials.eta_law``):

- ``"scalar"``: one index for every channel (``Materials.eta``), no dispersion;
- ``"colour"``: one index per channel (``Materials.eta_channels``);
- ``"abbe"``: the index n_d at the Fraunhofer d line and the Abbe number
  V = (n_d − 1) / (n_F − n_C), through Cauchy's two-term form n(λ) = A + B / λ²
  (:func:`abbe_index`);
- ``"sellmeier"``: n(λ)² = 1 + Σ B_i λ² / (λ² − C_i), λ in µm and C_i in µm²
  (:func:`sellmeier_index`); the named glasses of :data:`GLASSES` are such laws.

A scene where some material's index differs between channels traces each channel
with its own index (:func:`channel_indices` gives them; :mod:`diffhall.ray_tree`
traces one channel at a time).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .safe import safe_div, safe_sqrt

ETA_LAWS = ("scalar", "colour", "abbe", "sellmeier")
"""The forms a material's ``eta`` takes (see the module docstring)."""

DISPERSIVE_LAWS = ("colour", "abbe", "sellmeier")
"""The laws whose index may differ between channels."""

FRAUNHOFER_NM = {"F": 486.1, "d": 587.6, "C": 656.3}
"""The Fraunhofer lines (nm) that n_d and the Abbe number are defined at: F (hydrogen,
blue), d (helium, yellow) and C (hydrogen, red)."""

GLASSES: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    # name: ((B1, B2, B3), (C1, C2, C3) in µm²)
    "BK7": ((1.03961212, 0.231792344, 1.01046945),
            (0.00600069867, 0.0200179144, 103.560653)),
    "F2": ((1.34533359, 0.209073176, 0.937357162),
           (0.00997743871, 0.0470450767, 111.886764)),
}
"""Named glasses as Sellmeier laws: Schott's catalogue coefficients for N-BK7
(borosilicate crown, n_d = 1.5168, V = 64.17) and F2 (flint, n_d = 1.6200,
V = 36.37), from the SCHOTT optical glass data sheets."""


def _inverse_square_um(wavelength_nm: Array) -> Array:
    """1 / λ² with λ in µm."""
    um = wavelength_nm * 1e-3
    return safe_div(jnp.ones_like(um), um * um)


def abbe_index(n_d: Array, abbe: Array, wavelength_nm: Array) -> Array:
    """n(λ) = A + B / λ², the Cauchy form through n_d at the d line whose Abbe number
    (n_d − 1) / (n_F − n_C) is ``abbe``: B = (n_d − 1) / (abbe (λ_F⁻² − λ_C⁻²)) and
    A = n_d − B λ_d⁻². Broadcasts; λ in nm."""
    f, d, c = (_inverse_square_um(jnp.asarray(FRAUNHOFER_NM[k])) for k in "FdC")
    B = safe_div(n_d - 1.0, abbe) / (f - c)
    return n_d + B * (_inverse_square_um(wavelength_nm) - d)


def sellmeier_index(B: Float[Array, "... 3"], C: Float[Array, "... 3"],
                    wavelength_nm: Array) -> Array:
    """n(λ) = sqrt(1 + Σ_i B_i λ² / (λ² − C_i)), λ in µm, C_i in µm²; ``B`` and ``C``
    broadcast against ``wavelength_nm[..., None]``."""
    um2 = (jnp.asarray(wavelength_nm) * 1e-3)[..., None] ** 2
    # at a resonance (λ² = C_i) the term is held finite: no glass is used there
    terms = safe_div(B * um2, um2 - C)
    return safe_sqrt(1.0 + jnp.sum(terms, axis=-1))


def channel_indices(materials, wavelengths: Float[Array, " C"]) -> Float[Array, "M C"]:
    """Every material's index of refraction per channel, (M, C): each by its law,
    at ``wavelengths`` (nm; only read by the abbe and sellmeier laws)."""
    law = np.asarray(materials.eta_law if materials.eta_law else
                     ("scalar",) * materials.eta.shape[0])
    C = materials.eta_channels.shape[-1]
    out = jnp.broadcast_to(materials.eta[:, None], (law.size, C))
    if np.any(law == "colour"):
        out = jnp.where((law == "colour")[:, None], materials.eta_channels, out)
    if np.any(law == "abbe"):
        cauchy = abbe_index(materials.n_d[:, None], materials.abbe[:, None], wavelengths)
        out = jnp.where((law == "abbe")[:, None], cauchy, out)
    if np.any(law == "sellmeier"):
        sellmeier = sellmeier_index(materials.sellmeier_B[:, None, :],
                                    materials.sellmeier_C[:, None, :], wavelengths)
        out = jnp.where((law == "sellmeier")[:, None], sellmeier, out)
    return out


def law_values(eta, C: int) -> dict:
    """A material's ``eta`` as given to :func:`diffhall.make_scene` (a number, a
    colour of C numbers, ``{"n_d", "abbe"}``, ``{"sellmeier": {"B", "C"}}`` or a
    name of :data:`GLASSES`), as the fields of :class:`diffhall.scene.Materials`:
    ``eta_law``, ``eta`` (its index at the d line, or the colour's mean), and
    ``eta_channels``, ``n_d``, ``abbe``, ``sellmeier_B``, ``sellmeier_C`` (placeholders
    where the law does not use them). A colour whose channels are all equal is the
    scalar index. Raises ValueError (a message without the key's name) on a wrong
    form."""
    out = dict(eta_law="scalar", n_d=1.0, abbe=1.0, sellmeier_B=np.zeros(3),
               sellmeier_C=np.zeros(3))
    if isinstance(eta, str):
        if eta not in GLASSES:
            raise ValueError(f"unknown glass {eta!r} (known: {', '.join(GLASSES)})")
        eta = {"sellmeier": {"B": GLASSES[eta][0], "C": GLASSES[eta][1]}}
    if isinstance(eta, dict):
        if set(eta) == {"n_d", "abbe"}:
            n_d, abbe = float(eta["n_d"]), float(eta["abbe"])
            if not (n_d > 0 and abbe > 0 and np.isfinite(n_d) and np.isfinite(abbe)):
                raise ValueError(f"expected n_d > 0 and abbe > 0, got n_d {n_d}, "
                                 f"abbe {abbe}")
            return {**out, "eta_law": "abbe", "n_d": n_d, "abbe": abbe, "eta": n_d,
                    "eta_channels": np.full(C, n_d)}
        if set(eta) == {"sellmeier"} and isinstance(eta["sellmeier"], dict) and \
                set(eta["sellmeier"]) == {"B", "C"}:
            B = np.asarray(eta["sellmeier"]["B"], dtype=float)
            Cs = np.asarray(eta["sellmeier"]["C"], dtype=float)
            if B.shape != (3,) or Cs.shape != (3,) or not np.all(np.isfinite(B)) or \
                    not np.all(np.isfinite(Cs)) or np.any(B < 0) or np.any(Cs < 0):
                raise ValueError("expected sellmeier = { B = [3 numbers >= 0], "
                                 "C = [3 numbers >= 0] } (C in µm²)")
            n_d = float(sellmeier_index(B, Cs, np.asarray(FRAUNHOFER_NM["d"])))
            return {**out, "eta_law": "sellmeier", "sellmeier_B": B, "sellmeier_C": Cs,
                    "eta": n_d, "eta_channels": np.full(C, n_d)}
        raise ValueError("expected a number, a colour, { n_d = ..., abbe = ... } or "
                         "{ sellmeier = { B = [...], C = [...] } }")
    value = np.asarray(eta, dtype=float)
    if value.ndim == 0:
        return {**out, "eta": float(value), "eta_channels": np.full(C, float(value))}
    if value.shape != (C,):
        raise ValueError(f"expected a colour of length {C}, got shape {value.shape}")
    if np.all(value == value[0]):
        return {**out, "eta": float(value[0]), "eta_channels": value}
    return {**out, "eta_law": "colour", "eta": float(value.mean()), "eta_channels": value}


__all__ = ["DISPERSIVE_LAWS", "ETA_LAWS", "FRAUNHOFER_NM", "GLASSES", "abbe_index",
           "channel_indices", "law_values", "sellmeier_index"]
