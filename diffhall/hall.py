"""The Hall illumination model: one function per term of docs/model.md.

Arguments are named by the symbols of docs/model.md; the formulas are elementwise, so any
broadcast-compatible layout works. Vectors are ``Vec3`` (one array per component)
or arrays with a trailing axis of 3 (see :func:`diffhall.safe.dot`). The renderer
calls each term once per colour channel with per-ray arrays of shape (N,); the
tests also call them with scalars (N, 1) and colours (N, C). Light-dependent terms
take one light; the tracer sums over lights.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array

from .safe import dot, fresnel_reflectance, safe_div, safe_normalize, safe_pow, safe_sqrt


def ambient(k_dr: Array, I_a: Array, F_dr: Array) -> Array:
    """k_dr I_a F_dr."""
    return k_dr * I_a * F_dr


def diffuse(k_dr: Array, I_l: Array, F_dr: Array, S: Array, N: Array, L: Array) -> Array:
    """[N·L > 0] S k_dr I_l F_dr (N·L)."""
    NL = dot(N, L)
    return jnp.where(NL > 0, S * k_dr * I_l * F_dr * NL, 0.0)


def specular_reflection(
    k_sr: Array, I_l: Array, F_sr: Array, S: Array, N: Array, L: Array, V: Array, n: Array
) -> Array:
    """[N·L > 0] S k_sr I_l F_sr max(0, N·H)^n, H = normalize(L + V)."""
    NL = dot(N, L)
    H = safe_normalize(L + V)
    return jnp.where(NL > 0, S * k_sr * I_l * F_sr * safe_pow(dot(N, H), n), 0.0)


def transmission_halfway(D: Array, V: Array, beta: Array) -> Array:
    """H' = normalize((beta D - V) / (beta - 1)); D is the light's direction of travel.

    Normalising makes the division a sign, so this is finite at beta = 1 (where the
    term using it is 0 anyway).
    """
    return jnp.sign(beta - 1.0) * safe_normalize(beta * D - V)


def specular_transmission(
    k_st: Array, I_l: Array, F_st: Array, S: Array, N: Array, L: Array, V: Array,
    n_t: Array, beta: Array,
) -> Array:
    """[N·L < 0] S k_st I_l F_st max(0, N·H')^n_t, 0 unless D·V >= min(beta, 1/beta).

    beta = eta_far / eta_near. Beyond Hall's critical-angle test no microfacet can
    refract the light into V; at beta = 1 the term is 0.
    """
    D = -L
    H_t = transmission_halfway(D, V, beta)
    refractable = (dot(D, V) >= jnp.minimum(beta, 1.0 / beta)) & (beta != 1.0)
    lit = (dot(N, L) < 0) & refractable
    return jnp.where(lit, S * k_st * I_l * F_st * safe_pow(dot(N, H_t), n_t), 0.0)


def attenuation(T: Array, dist: Array, hit: Array) -> Array:
    """T^dist along a secondary ray; 1 for a ray that hit nothing (background is unattenuated)."""
    return jnp.where(hit, safe_pow(T, dist), 1.0)


def specular_reflection_from_surfaces(
    k_sr: Array, F_sr: Array, I_sr: Array, T_near: Array, dist_r: Array, hit_r: Array
) -> Array:
    """k_sr F_sr I_sr T_near^dist_r; hit_r says whether the reflected ray hit a surface."""
    return k_sr * F_sr * I_sr * attenuation(T_near, dist_r, hit_r)


def specular_transmission_from_surfaces(
    k_st: Array, F_st: Array, I_st: Array, T_far: Array, dist_t: Array, hit_t: Array,
    exists: Array,
) -> Array:
    """k_st F_st I_st T_far^dist_t; 0 where there is no transmitted ray (total internal
    reflection)."""
    term = k_st * F_st * I_st * attenuation(T_far, dist_t, hit_t)
    return jnp.where(exists, term, 0.0)


def dielectric_reflectance(N: Array, V: Array, eta_near: Array, eta_far: Array) -> Array:
    """R, the unpolarised Fresnel reflectance from eta_near into eta_far at angle (V, N)."""
    return fresnel_reflectance(dot(N, V), eta_near, eta_far)


HALL_R0_MAX = 1.0 - 1e-6
"""R0 is held below 1 in Hall's approximation: n̄ = (1 + √R0) / (1 − √R0) and its
division by 1 − R0 stay finite."""


def hall_reflectance(F0: Array, R0: Array, N: Array, V: Array, eta_near: Array,
                     eta_far: Array) -> Array:
    """Fr, Hall and Greenberg's approximation of the Fresnel reflectance from F0, the
    reflectance at normal incidence (F_sr, per channel), and R0 = mean(F0):
    clamp(F0 + (1 - F0) (F̄(θ) - R0) / (1 - R0), 0, 1), F̄ the dielectric reflectance
    for the relative index n̄ = (1 + √R0) / (1 - √R0) at the angle between V and N;
    1 under total internal reflection from eta_near into eta_far."""
    cos_i = jnp.clip(dot(N, V), 0.0, 1.0)
    R0 = jnp.clip(R0, 0.0, HALL_R0_MAX)
    root = safe_sqrt(R0)
    n_bar = (1.0 + root) / (1.0 - root)
    F_bar = fresnel_reflectance(cos_i, jnp.ones_like(n_bar), n_bar)
    Fr = jnp.clip(F0 + (1.0 - F0) * (F_bar - R0) / (1.0 - R0), 0.0, 1.0)
    sin_t2 = safe_div(eta_near, eta_far) ** 2 * (1.0 - cos_i**2)
    return jnp.where(sin_t2 >= 1.0, 1.0, Fr)


def conductor_reflectance(N: Array, V: Array, eta_near: Array, eta: Array, kappa: Array
                          ) -> Array:
    """R, the unpolarised Fresnel reflectance from a medium of index eta_near into a
    conductor of complex index eta + i kappa, at the angle between V and N.

    With n + iκ relative to eta_near, a² + b² = sqrt((n² − κ² − sin²θ)² + 4 n² κ²) and
    a = sqrt((a² + b² + n² − κ² − sin²θ) / 2):
    R_s = (a² + b² + cos²θ − 2 a cosθ) / (a² + b² + cos²θ + 2 a cosθ),
    R_p = R_s (cos²θ (a² + b²) + sin⁴θ − 2 a cosθ sin²θ)
              / (cos²θ (a² + b²) + sin⁴θ + 2 a cosθ sin²θ),  R = (R_s + R_p) / 2.
    """
    cos_i = jnp.clip(dot(N, V), 0.0, 1.0)
    n = safe_div(eta, eta_near)
    k = safe_div(kappa, eta_near)
    sin2 = 1.0 - cos_i**2
    t0 = n**2 - k**2 - sin2
    a2b2 = safe_sqrt(t0**2 + 4.0 * n**2 * k**2)
    a = safe_sqrt(0.5 * (a2b2 + t0))
    t1 = a2b2 + cos_i**2
    t2 = 2.0 * a * cos_i
    Rs = safe_div(t1 - t2, t1 + t2)
    t3 = cos_i**2 * a2b2 + sin2**2
    t4 = t2 * sin2
    Rp = Rs * safe_div(t3 - t4, t3 + t4)
    # at grazing both fractions are 0/0 in the limit 1: R -> 1
    return jnp.where(cos_i > 0.0, 0.5 * (Rs + Rp), 1.0)
