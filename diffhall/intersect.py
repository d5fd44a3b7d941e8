"""Ray–primitive intersection: nearest hits and shadow-ray crossings.

Rays are batched on the leading axis; primitives are few, so each ray is tested
against all of them (brute force). A miss is ``inf`` in the comparisons, never a
Python ``if``; the values that flow on are guarded so that misses stay finite.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .safe import dot, safe_div, safe_normalize, safe_sqrt

# Secondary and shadow rays start this far off the surface (SPEC.md §1).
RAY_OFFSET = 1e-4


class Geometry:
    """The scene's primitives as flat arrays: spheres first, then planes.

    A plain container built inside the traced render, not a pytree leaf holder.
    """

    def __init__(self, center, radius, point, normal):
        self.center = center  # (S, 3)
        self.radius = radius  # (S,)
        self.point = point  # (P, 3)
        self.normal = safe_normalize(normal)  # (P, 3), unit outward normals
        self.n_spheres = center.shape[0]
        self.n_planes = point.shape[0]
        self.n_objects = self.n_spheres + self.n_planes


def sphere_roots(
    o: Float[Array, "N 3"], d: Float[Array, "N 3"], center: Float[Array, "S 3"],
    radius: Float[Array, " S"],
) -> tuple[Array, Array, Array]:
    """Both roots t0 <= t1 of |o + t d - c| = r for unit d, and whether they exist."""
    oc = o[:, None, :] - center[None, :, :]
    b = jnp.sum(oc * d[:, None, :], axis=-1)
    c = jnp.sum(oc * oc, axis=-1) - radius[None, :] ** 2
    disc = b * b - c
    s = safe_sqrt(disc)
    return -b - s, -b + s, disc >= 0


def plane_root(
    o: Float[Array, "N 3"], d: Float[Array, "N 3"], point: Float[Array, "P 3"],
    normal: Float[Array, "P 3"],
) -> tuple[Array, Array]:
    """The root t of (o + t d - p)·n = 0, and whether it exists (d not parallel)."""
    denom = d @ normal.T
    num = jnp.sum(point * normal, axis=-1)[None, :] - o @ normal.T
    return safe_div(num, denom), denom != 0


class Hit:
    """The nearest hit of each ray."""

    def __init__(self, hit, t, onehot, P, N_out):
        self.hit: Bool[Array, " N"] = hit  # the ray hit something
        self.t: Float[Array, " N"] = t  # distance to the hit; 0 where it missed
        self.onehot: Float[Array, "N O"] = onehot  # which object was hit
        self.P: Float[Array, "N 3"] = P  # hit point (the origin where it missed)
        self.N_out: Float[Array, "N 3"] = N_out  # outward unit normal at P


def nearest_hit(geom: Geometry, o: Float[Array, "N 3"], d: Float[Array, "N 3"]) -> Hit:
    """The nearest surface at t > 0 along each ray (spheres seen from inside included)."""
    ts, roots = [], []
    if geom.n_spheres:
        t0, t1, ok = sphere_roots(o, d, geom.center, geom.radius)
        # the near root if it lies ahead, else the far one (a ray inside the sphere)
        t_s = jnp.where(t0 > 0, t0, t1)
        roots.append(ok & (t_s > 0))
        ts.append(t_s)
    if geom.n_planes:
        t_p, ok = plane_root(o, d, geom.point, geom.normal)
        roots.append(ok & (t_p > 0))
        ts.append(t_p)
    t_all = jnp.concatenate(ts, axis=-1)
    ok_all = jnp.concatenate(roots, axis=-1)
    t_cmp = jnp.where(ok_all, t_all, jnp.inf)
    index = jnp.argmin(t_cmp, axis=-1)
    hit = jnp.isfinite(jnp.min(t_cmp, axis=-1))
    onehot = (jnp.arange(geom.n_objects)[None, :] == index[:, None]) & hit[:, None]
    onehot = onehot.astype(o.dtype)
    t = jnp.sum(onehot * jnp.where(ok_all, t_all, 0.0), axis=-1)
    P = o + t[:, None] * d
    S = geom.n_spheres
    if geom.n_spheres and geom.n_planes:
        on_sphere = jnp.sum(onehot[:, :S], axis=-1, keepdims=True) > 0
        N_sphere = safe_normalize(P - onehot[:, :S] @ geom.center)
        N_plane = onehot[:, S:] @ geom.normal
        N_out = jnp.where(on_sphere, N_sphere, N_plane)
    elif geom.n_spheres:
        N_out = safe_normalize(P - onehot @ geom.center)
    else:
        N_out = onehot @ geom.normal
    return Hit(hit, t, onehot, P, N_out)


def crossings(
    geom: Geometry, o: Float[Array, "N 3"], d: Float[Array, "N 3"], t_max: Float[Array, " N"]
) -> list[tuple[Array, ...]]:
    """Per object, the masks of its surface crossings strictly between 0 and t_max.

    A sphere gives two masks (entry and exit), a plane one. ``t_max`` may be inf.
    """
    out: list[tuple[Array, ...]] = []
    tm = t_max[:, None]
    if geom.n_spheres:
        t0, t1, ok = sphere_roots(o, d, geom.center, geom.radius)
        # a tangent ray (disc = 0) touches without crossing
        ok = ok & (t1 > t0)
        c0 = ok & (t0 > 0) & (t0 < tm)
        c1 = ok & (t1 > 0) & (t1 < tm)
        out += [(c0[:, j], c1[:, j]) for j in range(geom.n_spheres)]
    if geom.n_planes:
        t_p, ok = plane_root(o, d, geom.point, geom.normal)
        c = ok & (t_p > 0) & (t_p < tm)
        out += [(c[:, j],) for j in range(geom.n_planes)]
    return out


def offset_origin(P: Array, N: Array, towards: Array) -> Array:
    """P moved RAY_OFFSET along ±N, to the side of ``towards`` (a direction)."""
    side = jnp.sign(dot(N, towards))
    return P + RAY_OFFSET * side * N
