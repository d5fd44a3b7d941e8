"""The camera between the scene's linear render and a target's stored values.

A fitted view's model of its target (docs/photographs.md):

    stored = response(exposure · white_balance ⊙ render)

compared at the pixels that are fitted: the mask's nonzero pixels minus the clipped
ones (0 or the largest value in any channel of an integer-format target, where the
camera's sensor or encoder saturated and the stored value says only "at least" or
"at most"). ``exposure`` (one gain a view) and ``white_balance`` (one gain a view
and channel, the middle channel's fixed at 1) are fitted parameters, named
``camera.VIEW.exposure`` and ``camera.VIEW.white_balance`` next to the scene's.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

import diffhall as dh

RESPONSES = ("linear", "srgb", "gamma:G")
"""Response curve names accepted by ``--response`` and ``fitting.fit(response=...)``."""


@dataclasses.dataclass(frozen=True)
class Response:
    """A camera response curve, linear radiance -> stored value.

    The fit carries it as data (:meth:`as_array`, in :class:`Target`), not as part of
    the compiled program: fits that differ only in their curves share one program.
    """

    kind: str  # "linear", "srgb" or "gamma"
    gamma: float = 1.0

    @property
    def label(self) -> str:
        return f"gamma:{self.gamma:g}" if self.kind == "gamma" else self.kind

    def as_array(self, dtype) -> Array:
        """(1 for srgb else 0, G; 1 for linear): the curve as :func:`respond` takes it."""
        return jax.device_put(np.asarray([float(self.kind == "srgb"), self.gamma], dtype))

    def __call__(self, x: Array) -> Array:
        return respond(x, self.as_array(x.dtype))


def respond(x: Array, curve: Array) -> Array:
    """The response ``curve`` (:meth:`Response.as_array`) applied to linear values x."""
    is_srgb, G = curve[0], curve[1]
    # both branches finite everywhere: each power's base is kept above its knee
    power = 1.055 * jnp.power(jnp.maximum(x, 0.0031308), 1 / 2.4) - 0.055
    srgb = jnp.where(x <= 0.0031308, 12.92 * x, power)
    # x^(1/G) has an infinite slope at 0 (black pixels, for G > 1): below GAMMA_KNEE
    # the curve is the straight line through 0 meeting it at the knee
    knee = jnp.asarray(GAMMA_KNEE, x.dtype)
    gamma = jnp.where(x <= knee, x * (knee ** (1.0 / G) / knee),
                      jnp.power(jnp.maximum(x, knee), 1.0 / G))
    return jnp.where(is_srgb > 0, srgb, jnp.where(G == 1, x, gamma))


GAMMA_KNEE = 1e-4
"""Below this linear value ``gamma:G`` is a straight line through 0 (a finite slope)."""


def parse_response(text: Any, what: str = "response") -> Response:
    """``linear``, ``srgb`` or ``gamma:G`` (G > 0) as a :class:`Response`."""
    if isinstance(text, Response):
        return text
    name = str(text).strip().lower()
    if name in ("linear", "srgb"):
        return Response(name)
    kind, sep, value = name.partition(":")
    if kind == "gamma" and sep:
        try:
            gamma = float(value)
        except ValueError:
            gamma = float("nan")
        if np.isfinite(gamma) and gamma > 0:
            return Response("gamma", gamma)
        raise dh.InputError(f"{what} {text}: expected gamma:G with a number G > 0")
    raise dh.InputError(f"{what} {text}: unknown response curve "
                        f"(known: {', '.join(RESPONSES)})")


def parse_camera(camera: Any) -> tuple[bool, bool]:
    """(exposure, white_balance) from ``fit(camera=...)``: None, or a mapping of bools."""
    if camera is None:
        return False, False
    if not isinstance(camera, Mapping):
        raise dh.InputError("camera: expected a mapping such as "
                            "{'exposure': True, 'white_balance': True}")
    unknown = set(camera) - {"exposure", "white_balance"}
    if unknown:
        raise dh.InputError(f"camera: unknown key(s) {', '.join(map(repr, sorted(unknown)))} "
                            "(known: 'exposure', 'white_balance')")
    return bool(camera.get("exposure", False)), bool(camera.get("white_balance", False))


def exposure_path(view: str) -> str:
    return f"camera.{view}.exposure"


def white_balance_path(view: str) -> str:
    return f"camera.{view}.white_balance"


def is_camera_path(path: str) -> bool:
    return path.startswith("camera.") and path.endswith((".exposure", ".white_balance"))


def middle_channel(n_channels: int) -> int:
    """The white-balance channel held at 1 (green for RGB): the exposure carries the
    overall gain."""
    return n_channels // 2


@dataclasses.dataclass(frozen=True)
class ViewModel:
    """How one target view is compared (static): its camera and gains."""

    camera: int  # the scene's camera index
    name: str  # the camera's name
    exposure: str | None  # the parameter name of its exposure, if fitted
    white_balance: str | None  # the parameter name of its white balance, if fitted


class Target(eqx.Module):
    """A view's stored values (H, W, C), its pixel weights (H, W, 1): 1 fitted, 0 not,
    and its response curve (:meth:`Response.as_array`)."""

    values: Array
    weight: Array
    curve: Array


def gain(view: ViewModel, theta: Mapping[str, Array], n_channels: int, dtype) -> Array:
    """exposure · white_balance of ``view`` (C,), 1 for what is not fitted."""
    g = jnp.ones((n_channels,), dtype)
    if view.exposure is not None and view.exposure in theta:
        g = g * theta[view.exposure][0]
    if view.white_balance is not None and view.white_balance in theta:
        g = g * theta[view.white_balance]
    return g


def compare(view: ViewModel, render: Array, g: Array, target: Target) -> Array:
    """The weighted residual response(g · render) - stored, (H, W, C)."""
    return (respond(render * g, target.curve) - target.values) * target.weight


def clipped_pixels(values: np.ndarray, top: float) -> np.ndarray:
    """(H, W): pixels with 0 or ``top`` in any channel."""
    return np.any((values <= 0) | (values >= top), axis=-1)
