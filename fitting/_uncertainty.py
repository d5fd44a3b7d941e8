"""How well the images determine the parameters: identifiability and standard errors.

Both come from the Jacobian J (m residuals x p unconstrained coordinates):

- identifiability: a coordinate whose column of J is zero does not change the image;
  a direction along which the *scaled* Jacobian (columns of unit norm, so that units
  do not matter) has a singular value below ``rcond`` times the largest changes it
  no more than rounding does. Such a direction is frozen one coordinate at a time:
  the coordinate with the largest weight in it.
- a camera gain (``camera.VIEW....``) in such a direction is the coordinate held, so
  that the scene's colours carry the product (reported as a gauge product).
- standard errors: sigma^2 = RSS / (m - p), m the residuals fitted, cov(u) =
  sigma^2 (J^T J)^-1 on the determined coordinates, carried to each reported value
  theta(u) by the delta method, cov(theta) = G cov(u) G^T with G = d theta / d u.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np


@dataclasses.dataclass
class Identifiability:
    """Which fitted coordinates the images do not determine, and why."""

    frozen: list[tuple[str, int, str]] = dataclasses.field(default_factory=list)
    notes: list[str] = dataclasses.field(default_factory=list)
    singular_values: list[float] = dataclasses.field(default_factory=list)

    def keep(self, params) -> dict[str, tuple[int, ...]]:
        """For each parameter, its fitted coordinates minus the frozen ones."""
        frozen = {(name, i) for name, i, _ in self.frozen}
        return {p.name: tuple(i for i in p.fitted if (p.name, i) not in frozen)
                for p in params}


def default_rcond(dtype) -> float:
    """Singular values below this fraction of the largest are rounding, not signal."""
    return float(1e3 * np.finfo(dtype).eps)


def identifiability(
    J: np.ndarray, index: Sequence[tuple[str, int, str]], *, rcond: float | None = None
) -> Identifiability:
    """The coordinates of J's columns (named by ``index``) that the images do not fix."""
    out = Identifiability()
    if J.shape[1] == 0:
        return out
    eps = np.finfo(J.dtype).eps
    rcond = default_rcond(J.dtype) if rcond is None else rcond
    norms = np.linalg.norm(J, axis=0)
    largest = float(norms.max())
    active = []
    for j, (name, i, label) in enumerate(index):
        if not largest > 0 or norms[j] <= 100 * eps * largest:
            out.frozen.append((name, i, label))
            out.notes.append(f"{label}: does not change the images; held at its start value")
        else:
            active.append(j)
    while active:
        scaled = J[:, active] / norms[active]
        _, s, Vt = np.linalg.svd(scaled, full_matrices=False)
        out.singular_values = [float(v) for v in s]
        if s[-1] >= rcond * s[0] or len(active) == 1:
            break
        weights = np.abs(Vt[-1])
        worst = int(np.argmax(weights))
        order = [k for k in np.argsort(-weights) if weights[k] > 0.1]
        involved = [index[active[k]][2] for k in order]
        gains = [k for k in order if index[active[k]][0].startswith("camera.")]
        if gains and len(gains) < len(order):
            worst = gains[0]
        name, i, label = index[active[worst]]
        out.frozen.append((name, i, label))
        if gains and len(gains) < len(order):
            out.notes.append(
                f"only the product of {', '.join(involved)} is determined by the images; "
                f"{label} is held at its start value and the product is reported under "
                "\"gauge\"")
        else:
            out.notes.append(
                f"only a combination of {', '.join(involved)} is determined by the images; "
                f"{label} is held at its start value"
            )
        del active[worst]
    return out


def standard_errors(
    residual: np.ndarray,
    J: np.ndarray | None,
    G: np.ndarray,
    index: Sequence[tuple[str, int, str]],
    undetermined: Identifiability,
    *,
    m: int | None = None,
) -> np.ndarray:
    """The std_err of each reported value (G's rows); 0 where nothing is fitted.

    Coordinates in ``undetermined`` get no variance here; the caller reports them as
    undetermined (no std_err) instead. ``m`` is the number of residuals fitted (J's
    rows less those of pixels left out, which are zero), by default all of J's rows.
    """
    q = G.shape[0]
    if J is None or J.shape[1] == 0:
        return np.zeros((q,), dtype=G.dtype)
    rows, p = J.shape
    m = rows if m is None else int(m)
    frozen = {(name, i) for name, i, _ in undetermined.frozen}
    det = [j for j, (name, i, _) in enumerate(index) if (name, i) not in frozen]
    cov = np.zeros((p, p), dtype=J.dtype)
    if det:
        dof = max(m - len(det), 1)
        sigma2 = float(np.sum(residual**2)) / dof
        Jd = J[:, det]
        norms = np.linalg.norm(Jd, axis=0)
        # the SVD of the scaled J, not the normal equations: cond(J^T J) = cond(J)^2
        _, s, Vt = np.linalg.svd(Jd / norms, full_matrices=False)
        inv = (Vt.T / s**2) @ Vt
        cov[np.ix_(det, det)] = sigma2 * inv / np.outer(norms, norms)
    var = np.einsum("ij,jk,ik->i", G, cov, G)
    return np.sqrt(np.maximum(var, 0.0))
