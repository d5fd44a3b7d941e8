"""Robust losses for the least-squares solvers, by residual rewriting.

A least-squares solver minimises 0.5 sum r_i^2. A robust loss sum rho(r_i) is handed
to it as the residuals

    r~_i = sign(r_i) sqrt(2 rho(r_i))

whose half sum of squares is exactly sum rho(r_i): the solvers' gradient is the
robust loss's own, and their Gauss-Newton model J~^T J~ weights each pixel by
(d r~ / d r)^2, which is 1 for small residuals and falls off for large ones (Huber:
D^2 / (2 D |r| - D^2) beyond D, about half the D / |r| of iteratively reweighted
least squares; Cauchy: about D^2 / (r^2 log(r^2 / D^2)) far out). ``l2`` is
rho(r) = r^2 / 2, r~ = r.

- ``huber:D``: rho = r^2 / 2 for |r| <= D, D |r| - D^2 / 2 beyond;
- ``cauchy:D``: rho = (D^2 / 2) log(1 + (r / D)^2).

D is in the units of the compared values (stored values, so 0.02 is 2 % of an 8-bit
file's range). r~ is written so that its value and derivative are finite everywhere,
at r = 0 included (where both losses are r^2 / 2 to second order: r~ ~ r).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

import diffhall as dh

LOSSES = ("l2", "huber:D", "cauchy:D")
"""Loss names accepted by ``--loss`` and ``fitting.fit(loss=...)``."""


@dataclasses.dataclass(frozen=True)
class Loss:
    """A per-residual loss (static): ``kind`` "l2", "huber" or "cauchy", scale D."""

    kind: str = "l2"
    scale: float = 1.0

    @property
    def label(self) -> str:
        return "l2" if self.kind == "l2" else f"{self.kind}:{self.scale:g}"

    @property
    def robust(self) -> bool:
        return self.kind != "l2"

    def residuals(self, r: Array) -> Array:
        """r~ = sign(r) sqrt(2 rho(r)), elementwise."""
        if self.kind == "l2":
            return r
        D = jnp.asarray(self.scale, r.dtype)
        a = jnp.abs(r)
        if self.kind == "huber":
            # beyond D: sqrt(2 D |r| - D^2), its argument kept >= D^2 on the untaken side
            far = jnp.sign(r) * jnp.sqrt(2.0 * D * jnp.maximum(a, D) - D * D)
            return jnp.where(a <= D, r, far)
        # cauchy: r sqrt(log1p(s) / s), s = (r / D)^2; the ratio -> 1 - s / 2 at s -> 0
        s = (r / D) ** 2
        small = s < 1e-4
        safe_s = jnp.where(small, 1.0, s)
        ratio = jnp.where(small, 1.0 - 0.5 * s, jnp.log1p(safe_s) / safe_s)
        return r * jnp.sqrt(ratio)

    def rho(self, r: np.ndarray) -> np.ndarray:
        """rho(r) on the host (for reports)."""
        r = np.asarray(r, dtype=float)
        if self.kind == "l2":
            return 0.5 * r**2
        D, a = self.scale, np.abs(r)
        if self.kind == "huber":
            return np.where(a <= D, 0.5 * r**2, D * a - 0.5 * D**2)
        return 0.5 * D**2 * np.log1p((r / D) ** 2)

    def std_err_note(self) -> str:
        """What the standard errors assume under this loss."""
        if not self.robust:
            return ""
        return (f"loss {self.label}: std_err is the Gauss-Newton covariance of the robust "
                "loss, sigma^2 (J~^T J~)^-1 with r~ = sign(r) sqrt(2 rho(r)) and sigma^2 = "
                "sum 2 rho / (m - p); it assumes the pixels within D are Gaussian noise of "
                "one sigma and treats those beyond D as down-weighted (not as outliers "
                "removed), so it is reliable where few pixels lie beyond D")


def parse_loss(text: Any, what: str = "loss") -> Loss:
    """``l2``, ``huber:D`` or ``cauchy:D`` (D > 0) as a :class:`Loss`."""
    if isinstance(text, Loss):
        return text
    if text is None:
        return Loss()
    name = str(text).strip().lower()
    if name == "l2":
        return Loss()
    kind, sep, value = name.partition(":")
    if kind in ("huber", "cauchy"):
        try:
            scale = float(value) if sep else float("nan")
        except ValueError:
            scale = float("nan")
        if np.isfinite(scale) and scale > 0:
            return Loss(kind, scale)
        raise dh.InputError(f"{what} {text}: expected {kind}:D with a number D > 0")
    raise dh.InputError(f"{what} {text}: unknown loss (known: {', '.join(LOSSES)})")
