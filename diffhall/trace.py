"""The Hall ray tree (docs/model.md), traced node by node in one ``lax.scan``.

The tree is full and its shape static; its nodes are traced depth-first, each step
of the scan tracing one node for every ray of the batch, the rays still to trace
kept on a small stack (see :func:`_tree_schedule`). A ray that is not spawned (a
miss above it, total internal reflection) is traced anyway and weighted 0, unless no
ray of the batch at that node is: then the node is skipped (:func:`_any_exists`). Colours
are accumulated top-down, each ray carrying its weight in the pixel (see
:func:`trace_rays`), so no level's hits need to be kept for a bottom-up pass.

Layout: every per-ray value is an array of shape (N,) — vectors are ``Vec3``,
colours tuples of C arrays — so XLA fuses each step into a few loops over the rays
(see :mod:`diffhall.vec` and :func:`computed_once`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import hall
from .intersect import (
    Primitive,
    any_object,
    by_object,
    crossings,
    nearest_hit,
    offset_origin,
    primitives,
)
from .safe import dot, inverse_norm, pow_partials, reflect, refract, safe_norm, safe_normalize
from .scene import Scene
from .stored import computed_once
from .vec import Vec3, select

TERMS = (
    "ambient",
    "diffuse",
    "specular_reflection",
    "specular_transmission",
    "reflection_from_surfaces",
    "transmission_from_surfaces",
)
"""The six terms of docs/model.md, in the lecture's order."""


# --------------------------------------------------------------------- colours

# Colours are tuples of C arrays, one per channel, each of the rays' shape (N,): XLA
# then fuses each node's shading into loops over the rays that compute every channel
# at once. A (C, N) array would make it recompute all of a ray's shading per channel.


def channels(f, *args):
    """``f`` applied channel by channel: colour arguments (plain tuples) are indexed
    per channel, the others (arrays, ``Vec3``) passed whole. Returns a colour."""
    C = next(len(a) for a in args if type(a) is tuple)
    return tuple(f(*(a[c] if type(a) is tuple else a for a in args)) for c in range(C))


def _where(cond: Array, a: tuple, b) -> tuple:
    b = b if type(b) is tuple else (b,) * len(a)
    return tuple(jnp.where(cond, x, y) for x, y in zip(a, b))


def _columns(x: Array) -> tuple:
    """A (..., C) array of colours as a colour of C arrays."""
    return tuple(x[..., c] for c in range(x.shape[-1]))


# --------------------------------------------------------------------- material lookup


@dataclasses.dataclass
class ObjectMaterials:
    """Each material field per object (spheres then planes): arrays (O,) or, for
    colours, tuples of C arrays (O,); plus the static checker and Fresnel flags."""

    k_dr: Array
    k_sr: Array
    k_st: Array
    n: Array
    n_t: Array
    eta: Array
    checker_size: Array
    F_dr_a: tuple
    F_dr_b: tuple
    F_sr: tuple
    F_st: tuple
    T: tuple
    checker: list[bool]
    dielectric: list[bool]


def object_materials(scene: Scene) -> ObjectMaterials:
    m = scene.materials
    which = list(scene.spheres.material + scene.planes.material)
    # static indices: plain slices (a gather by an index array breaks inside shard_map)
    per_object = lambda x: jnp.stack([x[i] for i in which])  # noqa: E731
    return ObjectMaterials(
        k_dr=per_object(m.k_dr), k_sr=per_object(m.k_sr), k_st=per_object(m.k_st),
        n=per_object(m.n), n_t=per_object(m.n_t), eta=per_object(m.eta),
        checker_size=per_object(m.checker_size),
        F_dr_a=_columns(per_object(m.F_dr[:, 0])), F_dr_b=_columns(per_object(m.F_dr[:, 1])),
        F_sr=_columns(per_object(m.F_sr)), F_st=_columns(per_object(m.F_st)),
        T=_columns(per_object(m.T)),
        checker=[m.checker[i] for i in which], dielectric=[m.dielectric[i] for i in which],
    )


def checker_parity(P: Vec3, size: Array) -> Array:
    """(floor(Px/size) + floor(Py/size) + floor(Pz/size)) mod 2 == 1, per ray."""
    # piecewise constant in P and size: no gradient, and none of the division's NaNs
    P = jax.lax.stop_gradient(P)
    size = jax.lax.stop_gradient(jnp.where(size > 0, size, 1.0))
    cells = jnp.floor(P.x / size) + jnp.floor(P.y / size) + jnp.floor(P.z / size)
    return jnp.mod(cells, 2.0) == 1.0


# --------------------------------------------------------------------------- one hit


@dataclasses.dataclass
class Surface:
    """Everything the Hall terms need at the hits of one level (per ray).

    Scalars are arrays (N,), colours tuples of C arrays (N,), vectors ``Vec3``.
    """

    hit: Array  # the ray hit a surface
    index: Array  # which object was hit, as a float (-1 where the ray missed)
    t: Array  # distance travelled to the hit
    P: Vec3  # hit point
    N: Vec3  # unit normal facing the ray (N·V >= 0)
    V: Vec3  # unit vector to the eye / the previous hit
    k_dr: Array
    k_sr: Array
    k_st: Array
    n: Array
    n_t: Array
    F_dr: tuple  # the checker resolved
    F_sr: tuple  # times R in the dielectric mode
    F_st: tuple  # times 1 - R in the dielectric mode
    eta_near: Array  # index on V's side
    eta_far: Array  # index on the other side
    T_near: tuple  # transmittance on V's side
    T_far: tuple  # transmittance on the other side


def surface_at(scene: Scene, prims: list[Primitive], mats: ObjectMaterials, o: Vec3, d: Vec3,
               probes: dict | None = None) -> Surface:
    """Trace rays (o, d) to their nearest hits and gather the material there.

    ``probes`` (see :func:`material_probes`), if given, are added to the values looked
    up: zeros whose cotangents are the per-ray cotangents of those values."""
    h = nearest_hit(prims, o, d)
    h.index, h.t, h.P, h.N_out = computed_once(
        (h.index.astype(h.t.dtype), h.t, h.P, h.N_out), d.x)
    h.hit = h.index >= 0  # from the stored index, not the intersection chain again

    def at(values, field):
        value = by_object(h.index, values)
        return value if probes is None else value + probes[field]

    def at_colour(values, field):
        colour = tuple(by_object(h.index, v) for v in values)
        return colour if probes is None else tuple(map(jnp.add, colour, probes[field]))

    V = -d
    inside = dot(h.N_out, d) > 0  # the outward normal points along d
    N = select(inside, -h.N_out, h.N_out)
    # misses read 0: keep their index positive so ratios stay finite
    eta_mat = jnp.where(h.hit, at(mats.eta, "eta"), 1.0)
    eta_med = scene.medium.eta
    eta_near = jnp.where(inside, eta_mat, eta_med)
    eta_far = jnp.where(inside, eta_med, eta_mat)
    T_mat, T_med = at_colour(mats.T, "T"), _columns(scene.medium.T)
    T_near = _where(inside, T_mat, T_med)
    T_far = _where(inside, T_med, T_mat)
    F_dr = at_colour(mats.F_dr_a, "F_dr_a")
    checker = any_object(h.index, mats.checker)
    if checker is not None:
        checker = checker & checker_parity(h.P, by_object(h.index, mats.checker_size))
        F_dr = _where(checker, at_colour(mats.F_dr_b, "F_dr_b"), F_dr)
    F_sr, F_st = at_colour(mats.F_sr, "F_sr"), at_colour(mats.F_st, "F_st")
    dielectric = any_object(h.index, mats.dielectric)
    if dielectric is not None:
        R = hall.dielectric_reflectance(N, V, eta_near, eta_far)
        F_sr = _where(dielectric, tuple(F * R for F in F_sr), F_sr)
        F_st = _where(dielectric, tuple(F * (1.0 - R) for F in F_st), F_st)
    fields = computed_once(dict(
        t=h.t, P=h.P, N=N, V=V, k_dr=at(mats.k_dr, "k_dr"), k_sr=at(mats.k_sr, "k_sr"),
        k_st=at(mats.k_st, "k_st"), n=at(mats.n, "n"), n_t=at(mats.n_t, "n_t"), F_dr=F_dr,
        F_sr=F_sr, F_st=F_st, eta_near=eta_near, eta_far=eta_far, T_near=T_near,
        T_far=T_far,
    ), d.x)
    return Surface(hit=h.hit, index=h.index, **fields)


PROBED = ("k_dr", "k_sr", "k_st", "n", "n_t", "eta", "F_dr_a", "F_dr_b", "F_sr", "F_st", "T")
"""The material fields looked up per ray at the hits, which :func:`material_probes`
probes (``checker_size`` only decides the checker's parity: it has no derivative)."""


def material_table(mats: ObjectMaterials) -> dict:
    """The per-object values a node reads from the materials: the ``PROBED`` fields
    (arrays (O,), colours tuples of them) and ``k_st_F_st``, per object a colour of
    scalars (the shadow factor's)."""
    table = {f: getattr(mats, f) for f in PROBED}
    table["k_st_F_st"] = tuple(tuple(mats.k_st[k] * F[k] for F in mats.F_st)
                               for k in range(mats.k_st.shape[0]))
    return table


def material_probes(table: dict, like: Array) -> dict:
    """Zeros per ray for each value of :func:`material_table` (its structure, each
    leaf ``like``'s shape). Added where a node reads those values, their cotangents
    are the per-ray cotangents of what the node read: reverse mode then sums them per
    object once for all nodes (:func:`probe_sums`) instead of once per node."""
    return jax.tree.map(lambda _: jnp.zeros_like(like), table)


def probe_sums(ct_probes: dict, index: Array, n_objects: int) -> dict:
    """The cotangent of :func:`material_table` from its probes' cotangents (leaves of
    any shape, ``index`` that shape: the object each ray read, -1 for none)."""
    looked = {f: v for f, v in ct_probes.items() if f != "k_st_F_st"}
    leaves, treedef = jax.tree.flatten(looked)
    one_hot = (index.reshape(-1, 1) == jnp.arange(n_objects)).astype(leaves[0].dtype)
    # one product for all fields; (objects, rays) @ (rays, fields) ran 4x faster on
    # XLA:CPU than (fields, rays) @ (rays, objects)
    sums = (one_hot.T @ jnp.stack([x.reshape(-1) for x in leaves], axis=1)).T
    out = jax.tree.unflatten(treedef, list(sums))
    out["k_st_F_st"] = jax.tree.map(jnp.sum, ct_probes["k_st_F_st"])
    return out


def light_direction(position: Float[Array, " 4"], P: Vec3) -> tuple[Vec3, Array]:
    """L_j and the distance to light j from every hit (inf for a directional light)."""
    w = jax.lax.stop_gradient(position[3])  # structure (0 or 1), not a parameter
    to_light = Vec3(position[0], position[1], position[2]) - P * w
    L = safe_normalize(to_light)
    # only compared with crossing distances, never differentiated
    dist = jax.lax.stop_gradient(jnp.where(w > 0.5, safe_norm(to_light), jnp.inf))
    return L, dist


def crossing_counts(prims: list[Primitive], P: Vec3, N: Vec3, L: Vec3, dist: Array
                    ) -> tuple:
    """Per object, how often (0, 1 or 2) the shadow ray from P towards the light crosses
    its surface strictly before the light, as floats per ray (no derivative)."""
    o = jax.lax.stop_gradient(offset_origin(P, N, L))
    L = jax.lax.stop_gradient(L)
    return tuple(sum(c.astype(dist.dtype) for c in crossings(prim, o, L, dist))
                 for prim in prims)


def shadow_factor(counts: tuple, k_st_F_st: list[tuple]) -> tuple:
    """S_j: the product of k_st F_st over every crossing strictly between P and the
    light, from :func:`crossing_counts`. ``k_st_F_st`` holds, per object, a colour of
    per-ray arrays; returns a colour per ray."""
    S = None
    for n, kF in zip(counts, k_st_F_st):
        factor = tuple(jnp.where(n > 1.5, x * x, jnp.where(n > 0.5, x, 1.0)) for x in kF)
        S = factor if S is None else tuple(a * b for a, b in zip(S, factor))
    return S


@jax.custom_jvp
def specular_factors(N: Vec3, L: Vec3, V: Vec3, n: Array, n_t: Array, beta: Array
                     ) -> tuple[Array, Array]:
    """The geometric factors of one light's two specular terms: ``hall``'s
    specular_reflection and specular_transmission with unit k, I_l, F and S (the
    terms are those colour factors times these), per ray.

    Their JVP is written out: each ray's partial derivatives are computed once and
    stored, and tangents (or, in reverse mode, cotangents) are combined with them by
    a few multiply-adds. Differentiated by JAX instead, the powers, the halfway
    vectors' normalisations and the masks were recomputed in every transpose, for
    every channel and light: most of a node's reverse-mode cost.
    """
    return (hall.specular_reflection(1.0, 1.0, 1.0, 1.0, N, L, V, n),
            hall.specular_transmission(1.0, 1.0, 1.0, 1.0, N, L, V, n_t, beta))


def _lobe(lit: Array, N: Vec3, H: Vec3, inv_u: Array, n: Array):
    """[lit] max(0, N·H)^n for H = ±u / |u| (``inv_u`` = 1 / |u|), and its partial
    derivatives in n, in N and in u: d(N·H) = H·dN + (N - (N·H) H)·du / |u| for
    H = u / |u| (dH = (du - H (H·du)) / |u|; the sign flips the last one)."""
    x = dot(N, H)
    p, dp_dx, dp_dn = pow_partials(x, n)
    dp_dx = jnp.where(lit, dp_dx, 0.0)
    return (jnp.where(lit, p, 0.0), jnp.where(lit, dp_dn, 0.0), H * dp_dx,
            (N - H * x) * (dp_dx * inv_u))


@specular_factors.defjvp
def _specular_factors_jvp(primals, tangents):
    N, L, V, n, n_t, beta = primals
    dN, dL, dV, dn, dn_t, dbeta = tangents
    # reflection: H = u / |u|, u = L + V (0 if u = 0), lit where N·L > 0
    inv_u = inverse_norm(L + V)
    g_r, a_n, a_N, a_u = _lobe(dot(N, L) > 0, N, (L + V) * inv_u, inv_u, n)
    # transmission: H' = s w / |w|, s = sign(beta - 1), w = beta D - V = -beta L - V,
    # so dw = -beta dL - dV - L dbeta (the sign and the masks have derivative 0)
    D = -L
    refractable = (dot(D, V) >= jnp.minimum(beta, 1.0 / beta)) & (beta != 1.0)
    lit_t = (dot(N, L) < 0) & refractable
    w = D * beta - V
    inv_w = inverse_norm(w)
    s = jnp.sign(beta - 1.0)
    g_t, b_n, b_N, b_w = _lobe(lit_t, N, w * inv_w * s, inv_w, n_t)
    b_w = b_w * s
    b_beta = -dot(b_w, L)
    # stored once per ray: the tangents' combinations below read them
    g_r, g_t, a_n, a_N, a_u, b_n, b_N, b_w, b_beta = computed_once(
        (g_r, g_t, a_n, a_N, a_u, b_n, b_N, b_w, b_beta), n)
    dg_r = dot(a_N, dN) + dot(a_u, dL + dV) + a_n * dn
    dg_t = dot(b_N, dN) - dot(b_w, dL * beta + dV) + b_beta * dbeta + b_n * dn_t
    return (g_r, g_t), (dg_r, dg_t)


def local_terms(scene: Scene, prims: list[Primitive], mats: ObjectMaterials, s: Surface,
                counts: list[tuple] | None = None, probes: dict | None = None
                ) -> tuple[dict[str, tuple], list[tuple]]:
    """The four local terms at each hit, summed over lights; 0 where the ray missed.

    Also returns each light's :func:`crossing_counts`; given as ``counts`` (from an
    earlier pass over the same rays) they are not computed again. ``probes``: as in
    :func:`surface_at`, for the shadow factor's k_st F_st."""
    # one broadcast per object and channel: reverse mode sums each over the rays once
    k_st_F_st = [tuple(jnp.broadcast_to(kF, s.t.shape) for kF in per_object)
                 for per_object in material_table(mats)["k_st_F_st"]]
    if probes is not None:
        k_st_F_st = jax.tree.map(jnp.add, k_st_F_st, list(probes["k_st_F_st"]))
    beta = s.eta_far / s.eta_near
    out = {"ambient": channels(hall.ambient, s.k_dr, _columns(scene.ambient), s.F_dr)}
    lit = {k: [] for k in ("diffuse", "specular_reflection", "specular_transmission")}
    used = []
    for j, (position, colour) in enumerate(zip(scene.lights.position, scene.lights.color)):
        L, dist = computed_once(light_direction(position, s.P), s.t)
        if counts is None:
            # stored: reverse mode then reads them instead of re-running every crossing
            # test in each of the shadow product's transposes
            crossed = computed_once(crossing_counts(prims, s.P, s.N, L, dist), s.t)
        else:
            crossed = counts[j]
        used.append(crossed)
        S = computed_once(shadow_factor(crossed, k_st_F_st), s.t)
        I_l = _columns(colour)
        lit["diffuse"].append(channels(hall.diffuse, s.k_dr, I_l, s.F_dr, S, s.N, L))
        g_r, g_t = specular_factors(s.N, L, s.V, s.n, s.n_t, beta)
        lit["specular_reflection"].append(channels(
            lambda k, I, F, S: k * I * F * S * g_r, s.k_sr, I_l, s.F_sr, S))
        lit["specular_transmission"].append(channels(
            lambda k, I, F, S: k * I * F * S * g_t, s.k_st, I_l, s.F_st, S))
    zero = tuple(jnp.zeros_like(s.t) for _ in s.F_dr)
    for k, per_light in lit.items():
        out[k] = tuple(sum(c) for c in zip(*per_light)) if per_light else zero
    return {k: _where(s.hit, v, 0.0) for k, v in out.items()}, used


def spawn(s: Surface) -> tuple[Vec3, Vec3, Vec3, Vec3, Array]:
    """Each ray's children: reflected origin and direction, transmitted origin and
    direction, and whether the transmitted ray exists (False under TIR)."""
    R = reflect(s.V, s.N)
    eta_r = s.eta_near / s.eta_far
    T_dir, exists = refract(s.V, s.N, eta_r)
    return (offset_origin(s.P, s.N, s.N), R, offset_origin(s.P, s.N, -s.N), T_dir,
            exists)


# ------------------------------------------------------------------------ the tree


def _child_records(s: Surface, beta: tuple, exists: Array) -> tuple[dict, dict]:
    """What a ray hands to its reflected and its transmitted child: the child's ray,
    the parent's side of its "from surfaces" term, ``beta`` being the parent's weight
    in the pixel (0 where the parent missed: it spawns nothing), and whether the child
    exists (``exists``: whether the parent does; it must have hit a surface, and a
    transmitted child needs refraction, not TIR)."""
    o_r, d_r, o_t, d_t, refracts = spawn(s)
    beta = _where(s.hit, beta, 0.0)
    spawns = jnp.where(s.hit, exists, 0.0)
    reflected = dict(o=o_r, d=d_r, beta=beta, k=s.k_sr, F=s.F_sr, T=s.T_near,
                     exists=spawns)
    transmitted = dict(o=o_t, d=d_t, beta=beta, k=s.k_st, F=s.F_st, T=s.T_far,
                       exists=jnp.where(refracts, spawns, 0.0))
    return reflected, transmitted


_OWN_TERMS = ("ambient", "diffuse", "specular_reflection", "specular_transmission",
              "background")


def _tree_schedule(depth: int) -> dict[str, np.ndarray]:
    """The nodes of the full tree in depth-first pre-order (reflected child first), and
    per node: its kind; ``slots``, where the stack of rays still to trace takes its
    reflected and transmitted children's records (a dummy slot for a leaf's); ``next``,
    the slot of the next node's record; ``to_term``, the (TERMS + background, own
    terms) matrix that adds its own colour to the first-hit terms: the root's terms
    are themselves, every other node's whole colour goes to the "from surfaces" term
    of the root's child its subtree hangs from; and ``children``, the nodes of its
    reflected and transmitted children (the number of nodes, a slot of nothing, for a
    leaf's: :func:`trace_image_vjp` keeps one slot per node).

    The stack has depth + 2 slots: its top is the next node, a node above the leaves
    replaces itself by its transmitted child and pushes its reflected one, a leaf pops.
    """
    kind, side, slots, nxt, children = [], [], [], [], []  # kind: 0 root, 1 R, 2 T
    dummy = depth + 1
    n_nodes = 2 ** (depth + 1) - 1

    def visit(level: int, k: int, s: int, top: int) -> None:
        q = len(kind)
        kind.append(k)
        side.append(s)
        children.append([n_nodes, n_nodes])
        if level < depth:
            slots.append((top + 1, top))
            nxt.append(top + 1)
            children[q][0] = len(kind)
            visit(level + 1, 1, s if level else 4, top + 1)
            children[q][1] = len(kind)
            visit(level + 1, 2, s if level else 5, top)
        else:
            slots.append((dummy, dummy))
            nxt.append(max(top - 1, 0))

    visit(0, 0, 0, 0)
    # rows: TERMS then "background"; the root's own colour is its first-hit split
    to_term = np.zeros((n_nodes, len(TERMS) + 1, len(_OWN_TERMS)))
    to_term[0, [0, 1, 2, 3, 6], :] = np.eye(len(_OWN_TERMS))
    for q in range(1, n_nodes):
        to_term[q, side[q], :] = 1.0
    return dict(kind=np.asarray(kind), slots=np.asarray(slots), next=np.asarray(nxt),
                to_term=to_term, children=np.asarray(children))


def trace(scene: Scene, o: Float[Array, "N 3"], d: Float[Array, "N 3"]) -> dict[str, Array]:
    """The colour along each ray, split into docs/model.md's six terms at the first hit.

    Returns the six ``TERMS`` plus ``"background"`` (the background colour where the
    ray itself hit nothing); they sum to the colour I along each ray. Shapes (N, C).
    :func:`trace_rays` is the same on ``Vec3`` rays, with colours (C, N).
    """
    terms = trace_rays(scene, Vec3.of(o), Vec3.of(d))
    return {k: jnp.stack(v, axis=-1) for k, v in terms.items()}


def _node(scene: Scene, r: dict, kind: Array, counts: list[tuple] | None = None,
          probes: dict | None = None, reverse: bool = False
          ) -> tuple[list[tuple], tuple[dict, dict], list[tuple], Array]:
    """One node of the tree for every ray of record ``r``: its own colour terms
    (``_OWN_TERMS``, weighted by its beta), its children's records, its shadow rays'
    crossing counts (``counts``, if given, are used instead of computed) and the
    index of the object each ray hit. ``kind``: 0 root, 1 reflected, 2 transmitted (a
    traced scalar); ``probes``: see :func:`material_probes`. ``reverse``: the node is
    differentiated by :func:`trace_image_vjp`, which runs faster with its own terms'
    cotangents stored; forward mode, where each of their tangents has one consumer,
    runs faster without (on the bench scene: the Jacobian 8 % faster without, that
    gradient 8 % slower)."""
    prims = primitives(scene)
    mats = object_materials(scene)
    s = surface_at(scene, prims, mats, r["o"], r["d"], probes)
    # the weight in the pixel: the parent's "from surfaces" factor times its weight
    from_reflection = channels(hall.specular_reflection_from_surfaces,
                               r["k"], r["F"], r["beta"], r["T"], s.t, s.hit)
    from_transmission = channels(hall.specular_transmission_from_surfaces,
                                 r["k"], r["F"], r["beta"], r["T"], s.t, s.hit,
                                 r["exists"] > 0.5)
    beta = tuple(jnp.select([kind == 1, kind == 2], [a, b], root_beta)
                 for a, b, root_beta in zip(from_reflection, from_transmission, r["beta"]))
    beta = computed_once(beta, s.t)
    own, counts = local_terms(scene, prims, mats, s, counts, probes)
    own["background"] = tuple(jnp.where(s.hit, 0.0, b) for b in scene.background)
    own = [tuple(b * x for b, x in zip(beta, own[k])) for k in _OWN_TERMS]
    own = computed_once(own, s.t, tangents=reverse)
    return own, _child_records(s, beta, r["exists"]), counts, s.index


def _any_exists(r: dict) -> Array:
    """Whether any ray of record ``r`` exists (see :func:`_child_records`).

    Where none does, the scans skip the node (a ``lax.cond``): its rays and every ray
    below them have weight 0 with derivative 0 (the parent's miss masks its weight and
    its coefficients, TIR masks a transmitted ray's), so their colours and every
    cotangent they pass on are exactly 0. On the bench scene a third of the batches
    (tiles) of nodes at depth 1 to 3 are below misses only: skipped, in the forward
    render and in both modes of differentiation."""
    return jnp.any(r["exists"] > 0.5)


def _without_children(records: dict, slots: Array) -> dict:
    """The stack with the children at ``slots`` marked as not existing (their other
    fields are left as they are: nothing reads them), for a node that is skipped
    (:func:`_any_exists`)."""
    put = jax.lax.dynamic_update_index_in_dim
    none = jnp.zeros_like(records["exists"][0])
    return {**records, "exists": put(put(records["exists"], none, slots[0], 0), none,
                                      slots[1], 0)}


def _broadcast_rays(o: Vec3, d: Vec3) -> tuple[Vec3, Vec3]:
    shape = jnp.broadcast_shapes(*(a.shape for a in (*o, *d)))
    return tuple(Vec3(*(jnp.broadcast_to(a, shape) for a in v)) for v in (o, d))


def _root(o: Vec3, d: Vec3, C: int) -> dict:
    one = jnp.ones_like(o.x)
    return dict(o=o, d=d, beta=(one,) * C, k=one, F=(one,) * C, T=(one,) * C, exists=one)


def _nothing_to_hit(scene: Scene) -> bool:
    return not scene.spheres.material and not scene.planes.material


def _slots(tree, n: int):
    """``n`` zeroed slots of each leaf of ``tree``: arrays (n, *leaf.shape)."""
    return jax.tree.map(lambda x: jnp.zeros((n, *x.shape), x.dtype), tree)


def _put(records: dict, reflected: dict, transmitted: dict, slots: Array) -> dict:
    """The stack with the children's records written at ``slots`` (in place)."""
    put = jax.lax.dynamic_update_index_in_dim
    return jax.tree.map(lambda buf, a, b: put(put(buf, a, slots[0], 0), b, slots[1], 0),
                        records, reflected, transmitted)


def _get(records: dict, slot: Array) -> dict:
    return jax.tree.map(lambda x: jax.lax.dynamic_index_in_dim(x, slot, keepdims=False),
                        records)


def trace_rays(scene: Scene, o: Vec3, d: Vec3, split: bool = True) -> dict[str, tuple]:
    """:func:`trace` on rays given as ``Vec3`` of shape (N,); each term is a colour,
    a tuple of C arrays (N,). With ``split=False`` only their sum, ``{"image": I}``
    (cheaper: one accumulator per channel instead of seven).

    The model's recursion I = local + k_sr F_sr I_sr T_near^dist_r + k_st F_st I_st
    T_far^dist_t is linear in I_sr and I_st, so it is evaluated top-down: every ray of
    the tree carries its weight beta in the pixel (the product of the "from surfaces"
    factors above it) and adds beta (local + background) to the first-hit term of its
    subtree. One ``lax.scan`` step traces one node of the tree for all N rays, so the
    compiled program holds the tree's body once, whatever the depth.
    """
    o, d = _broadcast_rays(o, d)
    shape, dtype, C = o.x.shape, o.x.dtype, scene.n_channels
    zero = jnp.zeros(shape, dtype)
    if _nothing_to_hit(scene):
        # nothing to hit: every ray sees the background
        background = tuple(jnp.broadcast_to(b, shape).astype(dtype) for b in scene.background)
        return ({**{k: (zero,) * C for k in TERMS}, "background": background} if split
                else {"image": background})
    schedule = _tree_schedule(scene.depth)
    root = _root(o, d, C)
    # the stack of records of rays still to trace
    records = _slots(root, scene.depth + 2)

    # Rematerialised in reverse mode: the scan then keeps only each node's record, not
    # the hundreds of values its shading makes.
    node = jax.checkpoint(lambda r, kind: _node(scene, r, kind)[:2], prevent_cse=False)

    def traced(carry, xs):
        # r, the record of this step's node, was read at the end of the step before:
        # reading it here, ahead of this step's writes, makes XLA copy every buffer
        records, r, terms = carry
        own, (reflected, transmitted) = node(r, xs["kind"])
        if split:
            # to_term[q] is a constant per node: a handful of scalar multiply-adds
            terms = tuple(
                tuple(acc + sum(xs["to_term"][i, j] * own[j][c] for j in range(len(own)))
                      for c, acc in enumerate(term))
                for i, term in enumerate(terms))
        else:
            terms = (tuple(acc + sum(x[c] for x in own) for c, acc in enumerate(terms[0])),)
        records = _put(records, reflected, transmitted, xs["slots"])
        return records, _get(records, xs["next"]), terms

    def skipped(carry, xs):
        records, _, terms = carry
        records = _without_children(records, xs["slots"])
        return records, _get(records, xs["next"]), terms

    def step(carry, xs):
        return jax.lax.cond(_any_exists(carry[1]), traced, skipped, carry, xs), None

    xs = {k: jnp.asarray(schedule[k], dtype=dtype if k == "to_term" else None)
          for k in ("kind", "slots", "next", "to_term")}
    terms = tuple((zero,) * C for _ in range(len(TERMS) + 1 if split else 1))
    (_, _, terms), _ = jax.lax.scan(step, (records, root, terms), xs)
    if not split:
        return {"image": terms[0]}
    return dict(zip((*TERMS, "background"), terms))


def trace_image_vjp(build, part, o: Vec3, d: Vec3, geometry: bool = True):
    """The image along rays (o, d) of the scene ``build(part)``, and its VJP, with
    the reverse pass over the tree written out by hand.

    Returns ``(image, vjp)``: ``image`` a colour (C arrays (N,)), as
    ``trace_rays(build(part), o, d, split=False)["image"]``; ``vjp(ct)`` maps a
    cotangent colour of the image to ``(ct_part, ct_o, ct_d)``.

    ``geometry=False`` says that no leaf of ``part`` moves a ray (``moves_rays``) and
    that (o, d) do not depend on it: the rays down the tree are then constants, and
    the reverse pass leaves out their cotangents (the geometry's reverse pass, a
    quarter of the gradient's time on the bench scene); ``ct_o`` and ``ct_d`` are 0.

    The same derivative as ``jax.vjp`` of :func:`trace_rays`, computed differently:
    the forward scan writes each node's children's records (17 values per ray) and
    its shadow rays' crossing counts in slots of their own, one per node (the nodes
    of ``_tree_schedule``'s ``children``); the reverse scan visits the nodes backwards, reads
    its node's children's cotangents from their slots of the same layout and writes
    the node's own cotangent in its slot. Each node's VJP (``jax.vjp``) recomputes
    its shading, but not its shadow rays; a node none of whose rays exists is skipped
    both ways (:func:`_any_exists`): its slots keep their zeros. All of it is read
    and written in place inside the scans' conditionals: kept as the scans' outputs
    and inputs, with a stack of depth + 2 slots, each node's values were copied once
    more per field, on the way out and on the way in (the gradient was 20 % slower).
    Memory, per batch of rays: about 80 values per ray and node on the bench scene.
    """
    scene = build(part)
    o, d = _broadcast_rays(o, d)
    shape, dtype, C = o.x.shape, o.x.dtype, scene.n_channels
    if _nothing_to_hit(scene):
        image, pullback = jax.vjp(
            lambda p, o, d: trace_rays(build(p), o, d, split=False)["image"], part, o, d)
        return image, pullback
    schedule = _tree_schedule(scene.depth)
    n_nodes = len(schedule["kind"])
    root = _root(o, d, C)
    put = jax.lax.dynamic_update_index_in_dim
    # one slot per node and one, never written, for the leaves' children
    records = jax.tree.map(lambda buf, x: put(buf, x, 0, 0), _slots(root, n_nodes + 1), root)
    xs = dict(node=jnp.arange(n_nodes), kind=jnp.asarray(schedule["kind"]),
              children=jnp.asarray(schedule["children"]))
    stored_counts = _slots(jax.eval_shape(lambda r: _node(scene, r, xs["kind"][0])[2], root),
                           n_nodes)

    def alive(records, q):
        """Whether any ray of node q exists (its slot's ``exists``, see _any_exists)."""
        return _any_exists({"exists": jax.lax.dynamic_index_in_dim(records["exists"], q,
                                                                   keepdims=False)})

    def traced(carry, xs):
        records, stored_counts, image = carry
        own, (reflected, transmitted), counts, _ = _node(scene, _get(records, xs["node"]),
                                                         xs["kind"])
        image = tuple(acc + sum(x[c] for x in own) for c, acc in enumerate(image))
        records = _put(records, reflected, transmitted, xs["children"])
        stored_counts = jax.tree.map(lambda buf, x: put(buf, x, xs["node"], 0),
                                     stored_counts, counts)
        return records, stored_counts, image

    def step(carry, xs):
        return jax.lax.cond(alive(carry[0], xs["node"]), traced, lambda c, xs: c,
                            carry, xs), None

    zero = jnp.zeros(shape, dtype)
    (records, stored_counts, image), _ = jax.lax.scan(
        step, (records, stored_counts, (zero,) * C), xs)

    # the materials' cotangents are taken per ray through probes and summed per object
    # once, after the reverse scan: summed in each node's VJP, they were a reduction
    # over the rays per object, field and node (~120 per node)
    table, table_pullback = jax.vjp(lambda p: material_table(object_materials(build(p))), part)
    probes = material_probes(table, o.x)

    def frozen(p):
        scene = build(p)
        return scene.replace(materials=jax.lax.stop_gradient(scene.materials))

    # the records' fields the reverse pass differentiates (without the rays' origins and
    # directions where those are constants)
    fields = [k for k in root if geometry or k not in ("o", "d")]

    def differentiated(record: dict) -> dict:
        return {k: record[k] for k in fields}

    def vjp(ct_image: tuple):
        ct_image = tuple(jnp.broadcast_to(c, shape).astype(dtype) for c in ct_image)
        ct_own = [ct_image] * len(_OWN_TERMS)
        ct_records = _slots(differentiated(root), n_nodes + 1)
        ct_part = jax.tree.map(jnp.zeros_like, part)
        # a skipped node's probes keep these: cotangent 0, no object
        ct_probes = _slots(probes, n_nodes)
        index = jnp.full((n_nodes, *shape), -1.0, dtype)

        def traced(carry, xs):
            ct_records, ct_probes, index, ct_part = carry
            q = xs["node"]
            r = _get(records, q)
            counts = _get(stored_counts, q)

            # the shadow rays' crossings are kept from the forward scan: they have no
            # derivative, and with 2 lights they are two thirds of a node's ray tests
            def node(p, dr, probes):
                own, children, _, index = _node(frozen(p), {**r, **dr}, xs["kind"],
                                                counts, probes, reverse=True)
                return (own, tuple(map(differentiated, children))), index

            _, pullback, node_index = jax.vjp(node, part, differentiated(r), probes,
                                              has_aux=True)
            ct_children = (_get(ct_records, xs["children"][0]),
                           _get(ct_records, xs["children"][1]))
            ct_p, ct_r, ct_node_probes = pullback((ct_own, ct_children))
            ct_records = jax.tree.map(lambda buf, x: put(buf, x, q, 0), ct_records, ct_r)
            ct_probes = jax.tree.map(lambda buf, x: put(buf, x, q, 0), ct_probes,
                                     ct_node_probes)
            index = put(index, node_index, q, 0)
            return ct_records, ct_probes, index, jax.tree.map(jnp.add, ct_part, ct_p)

        def back(carry, xs):
            # a skipped node's cotangents are 0 (see _any_exists): its slot's zeros
            return jax.lax.cond(alive(records, xs["node"]), traced, lambda c, xs: c,
                                carry, xs), None

        (ct_records, ct_probes, index, ct_part), _ = jax.lax.scan(
            back, (ct_records, ct_probes, index, ct_part), xs, reverse=True)
        (ct_materials,) = table_pullback(probe_sums(ct_probes, index, len(table["k_dr"])))
        ct_part = jax.tree.map(jnp.add, ct_part, ct_materials)
        if not geometry:
            return ct_part, jax.tree.map(jnp.zeros_like, o), jax.tree.map(jnp.zeros_like, d)
        ct_root = _get(ct_records, jnp.asarray(0))
        return ct_part, ct_root["o"], ct_root["d"]

    return image, vjp
