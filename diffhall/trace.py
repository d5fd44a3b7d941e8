"""The Hall ray tree (SPEC.md §1), traced node by node in one ``lax.scan``.

The tree is full and its shape static: node q (breadth-first, root 0) spawns its
reflected child 2q + 1 and its transmitted child 2q + 2; each step of the scan
traces one node for every ray of the batch. A ray that is not spawned (a miss
above it, total internal reflection) is traced anyway and weighted 0. Colours are
accumulated top-down, each ray carrying its weight in the pixel (see
:func:`trace`), so no level's hits need to be kept for a bottom-up pass.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import hall
from .intersect import Geometry, crossings, nearest_hit, offset_origin
from .safe import dot, reflect, refract, safe_norm, safe_normalize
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


def light_directions(scene: Scene, P: Float[Array, "N 3"]) -> tuple[Array, Array]:
    """L_j and the distance to light j from every hit: (N, L, 3) and (N, L), inf if directional."""
    pos = scene.lights.position
    w = jax.lax.stop_gradient(pos[:, 3])  # structure (0 or 1), not a parameter
    to_light = pos[None, :, :3] - w[None, :, None] * P[:, None, :]
    L = safe_normalize(to_light)
    # only compared with crossing distances, never differentiated
    dist = jax.lax.stop_gradient(jnp.where(w > 0.5, safe_norm(to_light)[..., 0], jnp.inf))
    return L, dist


def shadow_factor(
    geom: Geometry, k_st_F_st: Float[Array, "O C"], P: Array, N: Array, L: Array,
    dist: Array,
) -> Array:
    """S_j: the product of k_st F_st over every crossing strictly between P and the light.

    ``P``, ``N`` (..., 3), ``L`` (..., 3) and ``dist`` (...) broadcast against each
    other; all lights' shadow rays are tested in one batch. Returns (..., C).
    """
    o = offset_origin(P, N, L)
    shape = jnp.broadcast_shapes(o.shape, L.shape)
    o = jnp.broadcast_to(o, shape).reshape(-1, 3)
    dist = jnp.broadcast_to(dist, shape[:-1]).reshape(-1)
    S = jnp.ones((o.shape[0], k_st_F_st.shape[-1]), dtype=o.dtype)
    # an unrolled product of a handful of factors fuses into one kernel, unlike prod()
    for j, masks in enumerate(crossings(geom, o, jnp.broadcast_to(L, shape).reshape(-1, 3),
                                        dist)):
        for crossed in masks:
            S = S * jnp.where(crossed[:, None], k_st_F_st[j], 1.0)
    # C explicitly: with no lights the array is empty and -1 cannot be inferred
    return S.reshape(*shape[:-1], k_st_F_st.shape[-1])


def local_terms(scene: Scene, geom: Geometry, table: Array, s: Surface) -> dict[str, Array]:
    """The four local terms at each hit, summed over lights; 0 where the ray missed.

    All lights are shaded at once on a light axis: (N, 1, ·) surface values against
    (N, L, ·) light values, summed over L.
    """
    C = scene.n_channels
    k_st_F_st = table[:, 2:3] * _split_row(table, C)["F_st"]
    beta = s.eta_far / s.eta_near
    L, dist = light_directions(scene, s.P)
    e = lambda x: x[:, None, :]  # noqa: E731 (a per-ray value on the light axis)
    N, V = e(s.N), e(s.V)
    S = shadow_factor(geom, k_st_F_st, e(s.P), N, L, dist)
    I_l = scene.lights.color[None]
    out = {
        "ambient": hall.ambient(s.k_dr, scene.ambient, s.F_dr),
        "diffuse": hall.diffuse(e(s.k_dr), I_l, e(s.F_dr), S, N, L).sum(axis=1),
        "specular_reflection": hall.specular_reflection(
            e(s.k_sr), I_l, e(s.F_sr), S, N, L, V, e(s.n)).sum(axis=1),
        "specular_transmission": hall.specular_transmission(
            e(s.k_st), I_l, e(s.F_st), S, N, L, V, e(s.n_t), e(beta)).sum(axis=1),
    }
    hit = s.hit[:, None]
    return {k: jnp.where(hit, jnp.broadcast_to(v, (s.P.shape[0], C)), 0.0)
            for k, v in out.items()}


def spawn(s: Surface) -> tuple[Array, Array, Array, Array, Array]:
    """Each ray's children: reflected origin and direction, transmitted origin and
    direction, and whether the transmitted ray exists (False under TIR)."""
    R = reflect(s.V, s.N)
    eta_r = s.eta_near / s.eta_far
    T_dir, exists = refract(s.V, s.N, eta_r)
    return (offset_origin(s.P, s.N, s.N), R, offset_origin(s.P, s.N, -s.N), T_dir,
            exists)


# ------------------------------------------------------------------------ the tree


def _child_records(s: Surface, beta: Array) -> tuple[dict[str, Array], dict[str, Array]]:
    """What a ray hands to its reflected and its transmitted child: the child's ray and
    the parent's side of its "from surfaces" term, ``beta`` being the parent's weight
    in the pixel (0 where the parent missed: it spawns nothing)."""
    o_r, d_r, o_t, d_t, exists = spawn(s)
    beta = jnp.where(s.hit[:, None], beta, 0.0)
    reflected = dict(o=o_r, d=d_r, beta=beta, k=s.k_sr, F=s.F_sr, T=s.T_near,
                     exists=jnp.ones_like(s.k_sr))
    transmitted = dict(o=o_t, d=d_t, beta=beta, k=s.k_st, F=s.F_st, T=s.T_far,
                       exists=exists[:, None].astype(s.k_st.dtype))
    return reflected, transmitted


_OWN_TERMS = ("ambient", "diffuse", "specular_reflection", "specular_transmission",
              "background")


def _tree_schedule(depth: int) -> dict[str, np.ndarray]:
    """Per node q of the full tree (breadth-first; children 2q+1 reflected, 2q+2
    transmitted): its kind, where its children's records go (a dummy slot for a
    leaf's), and ``to_term[q]``, the (TERMS + background, own terms) matrix that adds
    its own colour to the first-hit terms: the root's terms are themselves, every other
    node's whole colour goes to the "from surfaces" term of its subtree."""
    n_nodes = 2 ** (depth + 1) - 1
    kind = np.zeros(n_nodes, dtype=int)  # 0 root, 1 reflected, 2 transmitted child
    side = np.zeros(n_nodes, dtype=int)  # the subtree's first-hit term (4 or 5)
    # rows: TERMS then "background"; the root's own colour is its first-hit split
    to_term = np.zeros((n_nodes, len(TERMS) + 1, len(_OWN_TERMS)))
    to_term[0, [0, 1, 2, 3, 6], :] = np.eye(len(_OWN_TERMS))
    slots = np.full((n_nodes, 2), n_nodes)
    for q in range(1, n_nodes):
        parent = (q - 1) // 2
        kind[q] = 1 + (q - 1) % 2
        side[q] = 3 + kind[q] if parent == 0 else side[parent]
        to_term[q, side[q], :] = 1.0
    for q in range(n_nodes):
        if 2 * q + 2 < n_nodes:
            slots[q] = (2 * q + 1, 2 * q + 2)
    return dict(node=np.arange(n_nodes), kind=kind, slots=slots, to_term=to_term)


def trace(scene: Scene, o: Float[Array, "N 3"], d: Float[Array, "N 3"]) -> dict[str, Array]:
    """The colour along each ray, split into SPEC.md §1's six terms at the first hit.

    Returns the six ``TERMS`` plus ``"background"`` (the background colour where the
    ray itself hit nothing); they sum to the colour I along each ray. Shapes (N, C).

    The model's recursion I = local + k_sr F_sr I_sr T_near^dist_r + k_st F_st I_st
    T_far^dist_t is linear in I_sr and I_st, so it is evaluated top-down: every ray of
    the tree carries its weight beta in the pixel (the product of the "from surfaces"
    factors above it) and adds beta (local + background) to the first-hit term of its
    subtree. One ``lax.scan`` step traces one node of the tree for all N rays, so the
    compiled program holds the tree's body once, whatever the depth.
    """
    dtype = o.dtype
    C = scene.n_channels
    n = o.shape[0]
    if not scene.spheres.material and not scene.planes.material:
        # nothing to hit: every ray sees the background
        zeros = jnp.zeros((n, C), dtype)
        return {**{k: zeros for k in TERMS},
                "background": jnp.broadcast_to(scene.background, (n, C)).astype(dtype)}
    geom = Geometry(scene.spheres.center, scene.spheres.radius,
                    scene.planes.point, scene.planes.normal)
    table = object_table(scene)
    schedule = _tree_schedule(scene.depth)
    n_nodes = len(schedule["node"])
    one = jnp.ones((n, 1), dtype)
    root = dict(o=o, d=d, beta=jnp.ones((n, C), dtype), k=one, F=jnp.ones((n, C), dtype),
                T=jnp.ones((n, C), dtype), exists=one)
    # node q's record sits in slot q; a leaf's children go to the dummy slot n_nodes
    records = jax.tree.map(
        lambda x: jnp.zeros((n_nodes + 1, *x.shape), dtype).at[0].set(x), root)

    def step(carry, xs):
        records, terms = carry
        r = jax.tree.map(lambda x: jax.lax.dynamic_index_in_dim(x, xs["node"], keepdims=False),
                         records)
        s = surface_at(scene, geom, table, r["o"], r["d"])
        hit, dist = s.hit[:, None], s.t[:, None]
        # the weight in the pixel: the parent's "from surfaces" factor times its weight
        beta = jnp.select(
            [xs["kind"] == 1, xs["kind"] == 2],
            [hall.specular_reflection_from_surfaces(
                r["k"], r["F"], r["beta"], r["T"], dist, hit),
             hall.specular_transmission_from_surfaces(
                 r["k"], r["F"], r["beta"], r["T"], dist, hit, r["exists"] > 0.5)],
            r["beta"])
        own = local_terms(scene, geom, table, s)
        own["background"] = jnp.where(hit, 0.0, scene.background)
        own = beta * jnp.stack([own[k] for k in _OWN_TERMS])
        terms = terms + jnp.einsum("kj,jnc->knc", xs["to_term"], own)
        reflected, transmitted = _child_records(s, beta)
        put = jax.lax.dynamic_update_index_in_dim  # in place, unlike a scatter
        records = jax.tree.map(
            lambda buf, a, b: put(put(buf, a, xs["slots"][0], 0), b, xs["slots"][1], 0),
            records, reflected, transmitted)
        return (records, terms), None

    xs = {k: jnp.asarray(v, dtype=dtype if k == "to_term" else None)
          for k, v in schedule.items()}
    terms = jnp.zeros((len(TERMS) + 1, n, C), dtype)
    (_, terms), _ = jax.lax.scan(step, (records, terms), xs)
    return dict(zip((*TERMS, "background"), terms))
