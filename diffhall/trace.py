"""The Hall ray tree, traced level by level (SPEC.md §1).

Level k holds 2^k rays per primary ray, pixel-major: ray j of level k spawns the
reflected ray 2j and the transmitted ray 2j + 1 of level k + 1. All levels are
traced top-down (hits and local terms); then the colours are combined bottom-up,
I = local + reflection from surfaces + transmission from surfaces, exactly as
the model's recursion writes them. The tree is full and its shape static:
a ray that is not spawned (a miss above it, total internal reflection) is
traced anyway and weighted 0.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import hall
from .intersect import Geometry, crossings, nearest_hit, offset_origin
from .safe import dot, reflect, refract, safe_normalize
from .scene import Scene

TERMS = (
    "ambient",
    "diffuse",
    "specular_reflection",
    "specular_transmission",
    "reflection_from_surfaces",
    "transmission_from_surfaces",
)
"""The six terms of SPEC.md §1, in the lecture's order."""


# --------------------------------------------------------------------- material lookup

_SCALARS = ("k_dr", "k_sr", "k_st", "n", "n_t", "eta", "checker_size", "is_checker",
            "is_dielectric")
_COLOURS = ("F_dr_a", "F_dr_b", "F_sr", "F_st", "T")


def object_table(scene: Scene) -> Array:
    """Every object's material fields as one row (O, 9 + 5C), spheres then planes.

    A hit looks its row up by a one-hot matmul: far cheaper to compile and run
    than a chain of ``where``s over materials.
    """
    m = scene.materials
    dtype = m.k_dr.dtype
    cols = [m.k_dr, m.k_sr, m.k_st, m.n, m.n_t, m.eta, m.checker_size,
            jnp.asarray(m.checker, dtype=dtype), jnp.asarray(m.dielectric, dtype=dtype)]
    table = jnp.concatenate(
        [jnp.stack(cols, axis=-1), m.F_dr[:, 0], m.F_dr[:, 1], m.F_sr, m.F_st, m.T], axis=-1
    )
    obj_mat = np.asarray(scene.spheres.material + scene.planes.material, dtype=int)
    onehot = np.zeros((len(obj_mat), len(m.names)))
    onehot[np.arange(len(obj_mat)), obj_mat] = 1.0
    return jnp.asarray(onehot, dtype=dtype) @ table


def _split_row(rows: Array, C: int) -> dict[str, Array]:
    out = {k: rows[:, i : i + 1] for i, k in enumerate(_SCALARS)}
    base = len(_SCALARS)
    for i, k in enumerate(_COLOURS):
        out[k] = rows[:, base + i * C : base + (i + 1) * C]
    return out


def checker_parity(P: Array, size: Array) -> Array:
    """(floor(Px/size) + floor(Py/size) + floor(Pz/size)) mod 2 == 1, per ray (N, 1)."""
    # piecewise constant in P and size: no gradient, and none of the division's NaNs
    cell = jnp.floor(jax.lax.stop_gradient(P / jnp.where(size > 0, size, 1.0)))
    return jnp.mod(jnp.sum(cell, axis=-1, keepdims=True), 2.0) == 1.0


# --------------------------------------------------------------------------- one hit


@dataclasses.dataclass
class Surface:
    """Everything the Hall terms need at the hits of one level (per ray)."""

    hit: Array  # (N,) the ray hit a surface
    t: Array  # (N,) distance travelled to the hit
    P: Array  # (N, 3) hit point
    N: Array  # (N, 3) unit normal facing the ray (N·V >= 0)
    V: Array  # (N, 3) unit vector to the eye / the previous hit
    k_dr: Array  # (N, 1)
    k_sr: Array
    k_st: Array
    n: Array
    n_t: Array
    F_dr: Array  # (N, C), the checker resolved
    F_sr: Array  # (N, C), times R in the dielectric mode
    F_st: Array  # (N, C), times 1 - R in the dielectric mode
    eta_near: Array  # (N, 1) index on V's side
    eta_far: Array  # (N, 1) index on the other side
    T_near: Array  # (N, C) transmittance on V's side
    T_far: Array  # (N, C) transmittance on the other side


def surface_at(scene: Scene, geom: Geometry, table: Array, o: Array, d: Array) -> Surface:
    """Trace rays (o, d) to their nearest hits and gather the material there."""
    C = scene.n_channels
    h = nearest_hit(geom, o, d)
    row = _split_row(h.onehot @ table, C)
    V = -d
    inside = dot(h.N_out, d) > 0  # the outward normal points along d
    N = jnp.where(inside, -h.N_out, h.N_out)
    hit = h.hit[:, None]
    # misses have an all-zero row: keep their index positive so ratios stay finite
    eta_mat = jnp.where(hit, row["eta"], 1.0)
    eta_med = scene.medium.eta
    eta_near = jnp.where(inside, eta_mat, eta_med)
    eta_far = jnp.where(inside, eta_med, eta_mat)
    T_med = jnp.broadcast_to(scene.medium.T, row["T"].shape)
    T_near = jnp.where(inside, row["T"], T_med)
    T_far = jnp.where(inside, T_med, row["T"])
    F_dr = jnp.where(
        checker_parity(h.P, row["checker_size"]) & (row["is_checker"] > 0.5),
        row["F_dr_b"], row["F_dr_a"],
    )
    R = hall.dielectric_reflectance(N, V, eta_near, eta_far)
    dielectric = row["is_dielectric"] > 0.5
    F_sr = jnp.where(dielectric, row["F_sr"] * R, row["F_sr"])
    F_st = jnp.where(dielectric, row["F_st"] * (1.0 - R), row["F_st"])
    return Surface(
        hit=h.hit, t=h.t, P=h.P, N=N, V=V, k_dr=row["k_dr"], k_sr=row["k_sr"],
        k_st=row["k_st"], n=row["n"], n_t=row["n_t"], F_dr=F_dr, F_sr=F_sr, F_st=F_st,
        eta_near=eta_near, eta_far=eta_far, T_near=T_near, T_far=T_far,
    )


def shadow_factor(
    geom: Geometry, k_st_F_st: Float[Array, "O C"], P: Array, N: Array, L: Array,
    dist: Array,
) -> Array:
    """S_j: the product of k_st F_st over every crossing strictly between P and the light."""
    o = offset_origin(P, N, L)
    S = jnp.ones((P.shape[0], k_st_F_st.shape[-1]), dtype=P.dtype)
    for j, masks in enumerate(crossings(geom, o, L, dist)):
        for crossed in masks:
            S = S * jnp.where(crossed[:, None], k_st_F_st[j], 1.0)
    return S


def local_terms(scene: Scene, geom: Geometry, table: Array, s: Surface) -> dict[str, Array]:
    """The four local terms at each hit, summed over lights; 0 where the ray missed."""
    C = scene.n_channels
    k_st_F_st = table[:, 2:3] * _split_row(table, C)["F_st"]
    beta = s.eta_far / s.eta_near
    out = {
        "ambient": hall.ambient(s.k_dr, scene.ambient, s.F_dr),
        "diffuse": 0.0,
        "specular_reflection": 0.0,
        "specular_transmission": 0.0,
    }
    for j in range(scene.lights.color.shape[0]):
        pos = scene.lights.position[j]
        w = jax.lax.stop_gradient(pos[3])  # structure (0 or 1), not a parameter
        to_light = pos[:3] - w * s.P
        L = safe_normalize(to_light)
        dist = jnp.where(w > 0.5, jnp.sqrt(jnp.maximum(dot(to_light, to_light)[:, 0], 0.0)),
                         jnp.inf)
        dist = jax.lax.stop_gradient(dist)  # only compared, never differentiated
        S = shadow_factor(geom, k_st_F_st, s.P, s.N, L, dist)
        I_l = scene.lights.color[j]
        out["diffuse"] += hall.diffuse(s.k_dr, I_l, s.F_dr, S, s.N, L)
        out["specular_reflection"] += hall.specular_reflection(
            s.k_sr, I_l, s.F_sr, S, s.N, L, s.V, s.n)
        out["specular_transmission"] += hall.specular_transmission(
            s.k_st, I_l, s.F_st, S, s.N, L, s.V, s.n_t, beta)
    hit = s.hit[:, None]
    return {k: jnp.where(hit, jnp.broadcast_to(v, (s.P.shape[0], C)), 0.0)
            for k, v in out.items()}


def spawn(s: Surface) -> tuple[Array, Array, Array]:
    """Children of each ray, interleaved (reflected, transmitted): origins, dirs, TIR mask."""
    R = reflect(s.V, s.N)
    eta_r = s.eta_near / s.eta_far
    T_dir, exists = refract(s.V, s.N, eta_r)
    o_r = offset_origin(s.P, s.N, s.N)
    o_t = offset_origin(s.P, s.N, -s.N)
    origins = jnp.stack([o_r, o_t], axis=1).reshape(-1, 3)
    dirs = jnp.stack([R, T_dir], axis=1).reshape(-1, 3)
    return origins, dirs, exists


# ------------------------------------------------------------------------ the tree


def trace(scene: Scene, o: Float[Array, "N 3"], d: Float[Array, "N 3"]) -> dict[str, Array]:
    """The colour along each ray, split into SPEC.md §1's six terms at the first hit.

    Returns the six ``TERMS`` plus ``"background"`` (the background colour where the
    ray itself hit nothing); they sum to the colour I along each ray. Shapes (N, C).
    """
    geom = Geometry(scene.spheres.center, scene.spheres.radius,
                    scene.planes.point, scene.planes.normal)
    table = object_table(scene)
    levels: list[tuple[Surface, dict[str, Array], Array | None]] = []
    for level in range(scene.depth + 1):
        s = surface_at(scene, geom, table, o, d)
        local = local_terms(scene, geom, table, s)
        exists = None
        if level < scene.depth:
            o, d, exists = spawn(s)
        levels.append((s, local, exists))

    background = scene.background
    I_child = None
    terms = {}
    for level in reversed(range(scene.depth + 1)):
        s, local, exists = levels[level]
        hit = s.hit[:, None]
        terms = dict(local)
        if I_child is None:
            terms["reflection_from_surfaces"] = jnp.zeros_like(local["ambient"])
            terms["transmission_from_surfaces"] = jnp.zeros_like(local["ambient"])
        else:
            child, below = I_child, levels[level + 1][0]
            I_sr, I_st = child[0::2], child[1::2]
            dist_r, dist_t = below.t[0::2, None], below.t[1::2, None]
            hit_r, hit_t = below.hit[0::2, None], below.hit[1::2, None]
            terms["reflection_from_surfaces"] = jnp.where(
                hit, hall.specular_reflection_from_surfaces(
                    s.k_sr, s.F_sr, I_sr, s.T_near, dist_r, hit_r), 0.0)
            terms["transmission_from_surfaces"] = jnp.where(
                hit, hall.specular_transmission_from_surfaces(
                    s.k_st, s.F_st, I_st, s.T_far, dist_t, hit_t, exists[:, None]), 0.0)
        terms["background"] = jnp.where(hit, 0.0, jnp.broadcast_to(background, hit.shape[:1]
                                                                    + background.shape))
        I_child = sum(terms[k] for k in (*TERMS, "background"))
    return terms
