"""NaN- and Inf-free math: every guarded function the renderer needs, in one place.

All of these use the double-``where`` trick: the unsafe operation is fed a harmless
input wherever its result is not wanted, because ``jnp.where`` alone still
differentiates the untaken branch, and ``0 * inf`` there is NaN in the gradient.
Values and derivatives (forward and reverse mode, float32 and float64) are finite
for every finite input.

Conventions where the true derivative is unbounded or undefined (docs/model.md):

- ``safe_sqrt`` at x <= 0: value 0, derivative 0 (at 0 the one-sided derivative is
  +inf). This is the convention at a tangent hit on a sphere (discriminant 0) and,
  through ``refract`` and ``fresnel_reflectance``, at the critical angle.
- ``safe_norm`` and ``safe_normalize`` of a zero vector: 0 (the zero vector),
  derivative 0. ``safe_div`` by 0: value 0, derivative 0 in both arguments.
- ``safe_pow(x, n)`` = max(0, x)^n for x <= 0: value 0 and derivative 0 in x and n,
  also at n = 0 (docs/model.md defines the value as 0 there, so this is exact for x < 0).
  For 0 < x < ``POW_FLOOR`` the base is floored: value POW_FLOOR^n, derivative 0
  in x. So d/dx = n x^(n-1) stays finite for n < 1 (at most n 1e30) and
  d/dn = x^n log x stays bounded (|log POW_FLOOR| < 70) as x -> 0 with n -> 0,
  where both grow without bound in truth. As T^dist it gives derivative 0 in T at
  T = 0 (unbounded in truth for dist < 1). Large exponents (n >= 1e9) are fine: the
  derivative is formed as n exp((n - 1) log x), never as inf * 0. Powers above
  exp(``POW_LOG_CAP``) (a transmittance T > 1 over a long ray) are capped there, with
  derivative 0, instead of overflowing to inf.
- ``refract`` under total internal reflection: a harmless direction (-N) with
  derivative 0 and ``exists`` False. At the critical angle itself the ray exists
  (grazing along the surface) and its direction's derivative through the square
  root is 0 by the ``safe_sqrt`` convention.
- ``fresnel_reflectance``: R = 1 at and beyond the critical angle with derivative 0
  (the one-sided derivative from the total-internal-reflection side; from the other
  side it is unbounded). R = 0 with derivative 0 at eta_near = eta_far (exact for
  cos_i > 0, where R has a double zero; at grazing R jumps from 1 to 0 there).
- Where ``fresnel_reflectance`` clips cos_i to [0, 1], at N·V = 0 or 1 exactly, the
  derivative is JAX's at a tie: the mean of the two one-sided ones.

The renderer's other conventions (edges are not differentiated, a light's w and its
distance carry no derivative) are listed in docs/model.md.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array

from .vec import Vec3, select

# Below this a positive pow base is floored. 1e-30 is representable in float32 and
# keeps n * x^(n-1) finite there for every n >= 0 (at n = 0 the factor n is 0).
POW_FLOOR = 1e-30
# Above exp(POW_LOG_CAP) a power is capped (with derivative 0): only a base above 1 gets
# there, i.e. a transmittance T > 1 (which docs/model.md allows) over a long ray, and
# without the cap T^dist overflows float32 to inf. exp(40) ~ 2.4e17 leaves headroom
# for the products the terms form with it.
POW_LOG_CAP = 40.0


def dot(a: Vec3 | Array, b: Vec3 | Array) -> Array:
    """Dot product: of two ``Vec3`` per element, or of arrays over their last axis,
    keeping it (shape (..., 1)).

    Every vector function below takes either layout; the renderer uses ``Vec3``.
    """
    if isinstance(a, Vec3):
        return a.x * b.x + a.y * b.y + a.z * b.z
    return jnp.sum(a * b, axis=-1, keepdims=True)


def safe_sqrt(x: Array) -> Array:
    """sqrt(max(x, 0)), with derivative 0 where x <= 0."""
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def safe_norm(v: Array) -> Array:
    """|v| over the last axis (keepdims), derivative 0 at v = 0."""
    return safe_sqrt(dot(v, v))


def safe_normalize(v: Array) -> Array:
    """v / |v| over the last axis; the zero vector maps to itself."""
    return v * inverse_norm(v)


def inverse_norm(v: Array) -> Array:
    """1 / |v| over the last axis (keepdims), and 0 for the zero vector."""
    sq = dot(v, v)
    nonzero = sq > 0
    return jnp.where(nonzero, 1.0 / jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def safe_div(a: Array, b: Array) -> Array:
    """a / b, and 0 where b == 0."""
    nonzero = b != 0
    return jnp.where(nonzero, a / jnp.where(nonzero, b, 1.0), 0.0)


def safe_pow(x: Array, n: Array) -> Array:
    """max(0, x)^n: 0 wherever x <= 0 for every n >= 0 (n = 0 included)."""
    return _pow(jnp.asarray(x), jnp.asarray(n))


@jax.custom_jvp
def _pow(x: Array, n: Array) -> Array:
    return pow_partials(x, n)[0]  # under jit the unused partials are dropped


@_pow.defjvp
def _pow_jvp(primals, tangents):
    x, n = primals
    dx, dn = tangents
    value, d_dx, d_dn = pow_partials(x, n)
    return value, d_dx * dx + d_dn * dn


def pow_partials(x: Array, n: Array) -> tuple[Array, Array, Array]:
    """``safe_pow(x, n)`` and its partial derivatives in x and n, by the conventions
    above."""
    # Differentiating exp(n log x) by the chain rule forms (dx / x) * n before the factor
    # x^n: at x = POW_FLOOR and n > 3e8 that is inf (float32) times 0, NaN. Written as
    # n x^(n-1) = n exp((n - 1) log x) the factor is one exp and never overflows.
    positive = x > 0
    base = jnp.where(positive, jnp.maximum(x, POW_FLOOR), 1.0)
    log_base = jnp.log(base)
    exponent = n * log_base
    capped = exponent > POW_LOG_CAP
    value = jnp.where(positive, jnp.exp(jnp.minimum(exponent, POW_LOG_CAP)), 0.0)
    d_dx = jnp.where((x > POW_FLOOR) & ~capped,
                     n * jnp.exp(jnp.minimum((n - 1.0) * log_base, POW_LOG_CAP)), 0.0)
    d_dn = jnp.where(capped, 0.0, value * log_base)
    return value, d_dx, d_dn


def reflect(V: Array, N: Array) -> Array:
    """The mirror direction R = 2 (N·V) N - V."""
    return 2.0 * dot(N, V) * N - V


def refract(V: Array, N: Array, eta_r: Array) -> tuple[Array, Array]:
    """Snell transmission direction and whether it exists (False under TIR).

    Tdir = (eta_r (N·V) - sqrt(1 - eta_r² (1 - (N·V)²))) N - eta_r V, with
    eta_r = eta_near / eta_far; N faces V. Under total internal reflection the
    direction returned is a harmless unit vector (-N) with a zero derivative.
    """
    cos_i = dot(N, V)
    k = 1.0 - eta_r**2 * (1.0 - cos_i**2)
    exists = k >= 0
    T = (eta_r * cos_i - safe_sqrt(k)) * N - eta_r * V
    if isinstance(V, Vec3):
        return select(exists, T, -N), exists
    return jnp.where(exists, T, -N), exists[..., 0]


def fresnel_reflectance(cos_i: Array, eta_near: Array, eta_far: Array) -> Array:
    """Unpolarised Fresnel reflectance R from eta_near into eta_far at cos_i = N·V.

    R = 1 under total internal reflection (and at its edge), R = 0 at eta_near = eta_far.
    """
    cos_i = jnp.clip(cos_i, 0.0, 1.0)
    sin_t2 = (eta_near / eta_far) ** 2 * (1.0 - cos_i**2)
    tir = sin_t2 >= 1.0
    cos_t = safe_sqrt(1.0 - sin_t2)
    rs = safe_div(eta_near * cos_i - eta_far * cos_t, eta_near * cos_i + eta_far * cos_t)
    rp = safe_div(eta_near * cos_t - eta_far * cos_i, eta_near * cos_t + eta_far * cos_i)
    # matched indices are no interface: exactly 0, also at grazing (where sin_t2 = 1
    # would say TIR) and where rounding leaves cos_t != cos_i
    return jnp.where(eta_near == eta_far, 0.0, jnp.where(tir, 1.0, 0.5 * (rs**2 + rp**2)))
