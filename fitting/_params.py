"""Free parameters: which scene values a fit moves, their bounds and their gauge.

A fit works on unconstrained coordinates ``u``; each free parameter maps them to
its physical value ``theta`` through a reparametrisation that keeps it inside its
bounds (never a clip, which would zero the gradient at the bound):

- ``unit``: k in [0, 1], and T (a material's or the medium's transmittance per unit
  length: above 1, T^dist would grow without bound along long rays), theta = sigmoid(u);
- ``positive``: exponents, colours, radii, theta = softplus(u) >= 0;
- ``above`` / ``below``: a material's eta on the side of the medium's eta that its
  start is on, theta = eta_medium + softplus(u) or eta_medium * sigmoid(u), so a fit
  never crosses beta = 1 (where the refraction flips and the loss is not smooth);
- ``real``: positions and directions, theta = u.

Where a fit frees both a k and its F colour (k_dr and F_dr, k_sr and F_sr, k_st and
F_st) the images determine only the product k F: the fit moves the product
(k = 1, F = k F during the fit) and reports it in the gauge max(F) = 1.

A view's camera gains (``camera.VIEW.exposure``, ``camera.VIEW.white_balance``,
fitting/_camera.py) are parameters like the others, bound ``positive``, starting at
1; they set no scene value. Where they are fitted with a light's, the ambient's or
an F colour, the images determine the product gain · colour better than either (in
a scene lit by that light alone, only the product): it is reported too, as a gauge
product ``camera.VIEW.white_balance*lights.0.color``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

import diffhall as dh

from . import _camera

PRODUCTS = (("k_dr", "F_dr"), ("k_sr", "F_sr"), ("k_st", "F_st"))
"""The (k, F) pairs whose product alone the images determine."""

_COLOUR_FIELDS = ("F_dr", "F_sr", "F_st", "T")

START_MARGIN = 1e-3
"""How far inside an open bound a start value on (or past) the bound is moved: a
sigmoid or softplus reaches its bound only at u = -inf, where its gradient is 0."""


@dataclasses.dataclass(frozen=True)
class Parameter:
    """One free quantity of a fit: a scene value, or a gauge product k F.

    Static (hashable): its name keys the unconstrained coordinates ``y[name]``.
    ``fitted`` lists the flat indices of the coordinates the fit moves; the others
    (ones the images do not determine) stay exactly at their start values.
    """

    name: str  # a scene path, or "materials.M.k_dr*F_dr" for a gauge product
    paths: tuple[str, ...]  # the scene paths it sets: (path,) or (k path, F path)
    bound: str  # "unit", "positive", "above", "below" or "real"
    shape: tuple[int, ...]  # the shape of its value
    fitted: tuple[int, ...]  # flat indices of the coordinates that are fitted

    @property
    def is_product(self) -> bool:
        return len(self.paths) == 2

    @property
    def size(self) -> int:
        return int(np.prod(self.shape, dtype=int))

    def coordinate_names(self) -> list[str]:
        """A readable name for each flat coordinate: the path, with [i] for arrays."""
        if self.size == 1 and self.shape == ():
            return list(self.paths) if not self.is_product else [self.name]
        label = self.name
        index = np.ndindex(*self.shape)
        return [f"{label}[{', '.join(map(str, i))}]" for i in index]


def value_of(scene: dh.Scene, path: str) -> Array:
    """The scene's value at ``path``; a camera gain's start value (1) for camera paths."""
    if _camera.is_camera_path(path):
        shape = () if path.endswith(".exposure") else (scene.n_channels,)
        return jnp.ones(shape, scene.ambient.dtype)
    return scene.get(path)


def camera_parameters(
    scene: dh.Scene, views: Sequence[str], *, exposure: bool, white_balance: bool
) -> tuple[Parameter, ...]:
    """The gains ``camera.VIEW.exposure`` / ``.white_balance`` of each view, if fitted."""
    C = scene.n_channels
    out = []
    for view in views:
        if exposure:
            out.append(Parameter(_camera.exposure_path(view), (_camera.exposure_path(view),),
                                 "positive", (), (0,)))
        if white_balance:
            fitted = tuple(i for i in range(C) if i != _camera.middle_channel(C))
            path = _camera.white_balance_path(view)
            out.append(Parameter(path, (path,), "positive", (C,), fitted))
    return tuple(out)


_GAUGE_COLOURS = ("color", "F_dr", "F_sr", "F_st")


def gauge_products(scene: dh.Scene, params: Sequence[Parameter]) -> list[tuple]:
    """(name, gain parameter names, colour parameter name) of each reported product."""
    C = scene.n_channels
    gains: dict[str, list[str]] = {}
    for p in params:
        if _camera.is_camera_path(p.name):
            gains.setdefault(p.name.rsplit(".", 1)[0], []).append(p.name)
    colours = [p for p in params if not _camera.is_camera_path(p.name)
               and p.shape == (C,) and p.paths[-1].split(".")[-1] in _GAUGE_COLOURS
               and (p.paths[-1].startswith(("lights.", "materials."))
                    or p.name == "ambient.color")]
    out = []
    for prefix, names in gains.items():
        label = prefix + "." + "*".join(n.rsplit(".", 1)[1] for n in names)
        out += [(f"{label}*{p.name}", tuple(names), p.name) for p in colours]
    return out


def _bound(scene: dh.Scene, path: str) -> str:
    parts = path.split(".")
    field = parts[-1]
    if parts[0] == "materials":
        if field in ("k_dr", "k_sr", "k_st", "T"):
            return "unit"
        if field == "eta" and scene.materials.fresnel(
                scene.materials.index(parts[1])) == "conductor":
            return "positive"  # a metal's eta per channel, often below 1
        if field in ("eta", "n_d"):
            # a colour of indices (dispersion) stays on one side of the medium's as a whole
            start = float(jnp.mean(scene.get(path)))
            return "below" if start < float(scene.medium.eta) else "above"
        return "positive"  # n, n_t, the colours, the Abbe number and Sellmeier's B and C
    if path == "medium.T":
        return "unit"
    if parts[0] == "lights" and field == "position":
        return "real"
    if parts[0] == "objects" and field == "scale" and bool(np.all(
            np.asarray(scene.get(path)) > 0)):
        return "positive"  # a mesh's scale: never through 0, where the mesh vanishes
    if parts[0] == "objects" and field != "radius":
        return "real"
    if parts[0] == "cameras" and field != "fov":
        return "real"
    return "positive"  # colours, medium eta and T, background, radius, fov


def build_parameters(scene: dh.Scene, free: Sequence[str]) -> tuple[Parameter, ...]:
    """The fit's parameters for the paths ``free``, with the gauge products formed.

    Raises :class:`diffhall.SceneError` naming a path the scene does not have or one
    given twice.
    """
    if isinstance(free, str):
        free = [free]
    free = list(free)
    if not free:
        raise dh.SceneError("--free: no parameter to fit (give at least one path)")
    canonical = []
    for path in free:
        if not isinstance(path, str):
            raise dh.SceneError(f"free parameter {path!r}: expected a path string")
        scene.get(path)  # raises SceneError naming the path and what paths look like
        canonical.append("ambient.color" if path == "ambient" else path)
    seen = set()
    for path in canonical:
        if path in seen:
            raise dh.SceneError(f"free parameter {path!r} is given twice")
        seen.add(path)

    params = []
    used = set()
    for path in canonical:
        if path in used:
            continue
        parts = path.split(".")
        partner = None
        if parts[0] == "materials":
            for k, F in PRODUCTS:
                other = {k: F, F: k}.get(parts[2])
                if other is not None and f"materials.{parts[1]}.{other}" in seen:
                    partner = (f"materials.{parts[1]}.{k}", f"materials.{parts[1]}.{F}")
        if partner is not None:
            k_path, F_path = partner
            shape = tuple(scene.get(F_path).shape)
            k_field, F_field = k_path.split(".")[2], F_path.split(".")[2]
            name = f"materials.{parts[1]}.{k_field}*{F_field}"
            size = int(np.prod(shape, dtype=int))
            params.append(Parameter(name, (k_path, F_path), "unit", shape, tuple(range(size))))
            used.update(partner)
            continue
        shape = tuple(scene.get(path).shape)
        size = int(np.prod(shape, dtype=int))
        fitted = tuple(range(size))
        if parts[0] == "lights" and parts[-1] == "position":
            fitted = (0, 1, 2)  # w says point or directional: structure, not a value
        params.append(Parameter(path, (path,), _bound(scene, path), shape, fitted))
        used.add(path)
    # medium.eta first: a material's eta bound is relative to the medium's current eta
    params.sort(key=lambda p: p.name != "medium.eta")
    return tuple(params)


# ------------------------------------------------------------------ reparametrisation


def _softplus_inverse(x: Array) -> Array:
    # log(exp(x) - 1), written to stay finite for large x
    return x + jnp.log(-jnp.expm1(-x))


def to_physical(bound: str, u: Array, eta_medium: Array) -> Array:
    """theta from unconstrained u (see the module docstring)."""
    if bound == "unit":
        return jax.nn.sigmoid(u)
    if bound == "positive":
        return jax.nn.softplus(u)
    if bound == "above":
        return eta_medium + jax.nn.softplus(u)
    if bound == "below":
        return eta_medium * jax.nn.sigmoid(u)
    return u


def to_unconstrained(bound: str, theta: Array, eta_medium: Array) -> Array:
    """u from theta, a start value on or past an open bound moved START_MARGIN inside."""
    m = START_MARGIN
    if bound == "unit":
        t = jnp.clip(theta, m, 1.0 - m)
        return jnp.log(t) - jnp.log1p(-t)
    if bound == "positive":
        return _softplus_inverse(jnp.maximum(theta, m))
    if bound == "above":
        return _softplus_inverse(jnp.maximum(theta - eta_medium, m))
    if bound == "below":
        t = jnp.clip(theta / eta_medium, m, 1.0 - m)
        return jnp.log(t) - jnp.log1p(-t)
    return theta


def start_values(scene: dh.Scene, params: Sequence[Parameter]) -> dict[str, Array]:
    """Each parameter's start value theta0, flat (a product's is k F)."""
    out = {}
    for p in params:
        if p.is_product:
            value = scene.get(p.paths[0]) * scene.get(p.paths[1])
        else:
            value = value_of(scene, p.paths[0])
        out[p.name] = jnp.ravel(value)
    return out


def initial_y(
    scene: dh.Scene, params: Sequence[Parameter], theta0: Mapping[str, Array]
) -> dict[str, Array]:
    """The unconstrained start y: for each parameter, its fitted coordinates' u."""
    y = {}
    eta_medium = scene.medium.eta
    for p in params:
        if not p.fitted:
            continue
        if p.name == "medium.eta":
            eta_medium = theta0[p.name][0]
        u = to_unconstrained(p.bound, theta0[p.name], eta_medium)
        y[p.name] = u[np.asarray(p.fitted, dtype=int)]
    return y


def physical_values(
    scene: dh.Scene,
    params: Sequence[Parameter],
    y: Mapping[str, Array],
    theta0: Mapping[str, Array],
) -> dict[str, Array]:
    """theta (flat) of every parameter: fitted coordinates from y, the rest from theta0."""
    out = {}
    eta_medium = scene.medium.eta
    for p in params:
        theta = theta0[p.name]
        if p.fitted:
            idx = np.asarray(p.fitted, dtype=int)
            theta = theta.at[idx].set(to_physical(p.bound, y[p.name], eta_medium))
        if p.name == "medium.eta":
            eta_medium = theta[0]
        out[p.name] = theta
    return out


def apply(
    scene: dh.Scene,
    params: Sequence[Parameter],
    y: Mapping[str, Array],
    theta0: Mapping[str, Array],
) -> dh.Scene:
    """The scene with every free parameter set from y (traceable)."""
    theta = physical_values(scene, params, y, theta0)
    for p in params:
        if _camera.is_camera_path(p.name):
            continue  # a gain of the view, applied to its render (fitting/_fit.py)
        value = theta[p.name].reshape(p.shape)
        if p.is_product:
            # only k F enters the image: carry the product in F, with k = 1
            scene = scene.set(p.paths[0], jnp.ones((), value.dtype))
            scene = scene.set(p.paths[1], value)
        else:
            scene = scene.set(p.paths[0], value)
    return scene


def reported_values(
    scene: dh.Scene,
    params: Sequence[Parameter],
    y: Mapping[str, Array],
    theta0: Mapping[str, Array],
) -> dict[str, Array]:
    """The values a result reports, by scene path; a product in the gauge max(F) = 1.

    A product none of whose coordinates was fitted is reported as its start k and F.
    """
    theta = physical_values(scene, params, y, theta0)
    out = {}
    for p in params:
        value = theta[p.name].reshape(p.shape)
        if p.is_product:
            if not p.fitted:
                out[p.paths[0]] = scene.get(p.paths[0])
                out[p.paths[1]] = scene.get(p.paths[1])
                continue
            k = jnp.max(value)
            # k = 0 leaves F undetermined: report F = 1 there, not 0 / 0
            safe_k = jnp.where(k > 0, k, 1.0)
            out[p.paths[0]] = k
            out[p.paths[1]] = jnp.where(k > 0, value / safe_k, jnp.ones_like(value))
        else:
            out[p.paths[0]] = value
    dtype = scene.ambient.dtype
    for name, gains, colour in gauge_products(scene, params):
        g = jnp.ones((scene.n_channels,), dtype)
        for gain in gains:
            g = g * theta[gain]  # exposure (1,) or white balance (C,)
        out[name] = g * theta[colour]
    return out


def reported_shapes(scene: dh.Scene, params: Sequence[Parameter]) -> dict[str, tuple]:
    """The shape of each value :func:`reported_values` returns, by its key."""
    shapes = {path: tuple(np.shape(value_of(scene, path))) for p in params for path in p.paths}
    for name, _, _ in gauge_products(scene, params):
        shapes[name] = (scene.n_channels,)
    return shapes


def product_notes(params: Sequence[Parameter]) -> list[str]:
    """One line per gauge product, saying how it is reported."""
    notes = []
    for p in params:
        if p.is_product:
            k_path, F_path = p.paths
            k, F = k_path.split(".")[-1], F_path.split(".")[-1]
            notes.append(
                f"{k_path} and {F_path}: the images determine only their product {k}·{F}; "
                f"it was fitted and is reported with max({F}) = 1"
            )
    return notes


def gauge_notes(scene: dh.Scene, params: Sequence[Parameter]) -> list[str]:
    """One line per gauge product of a camera gain and a colour, saying how it is reported."""
    return [f"{' and '.join(gains)} with {colour}: the images determine their product "
            "better than either (only it, where that colour alone lights or colours the "
            f"view); it is reported as {name} under \"gauge\""
            for name, gains, colour in gauge_products(scene, params)]


def with_fitted(params: Sequence[Parameter], keep: Mapping[str, Sequence[int]]) -> tuple:
    """The parameters with ``fitted`` narrowed to ``keep[name]``."""
    return tuple(dataclasses.replace(p, fitted=tuple(keep.get(p.name, p.fitted)))
                 for p in params)

