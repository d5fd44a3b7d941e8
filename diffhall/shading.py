"""Shading at a hit: what one node of the ray tree computes for each of its rays.

For a batch of rays (``Vec3`` of shape (N,)): the nearest hit and the material
there (:func:`surface_at`, a :class:`Surface`), the four local terms of
docs/model.md summed over the lights, with each light's direction, shadow-ray
crossings and shadow factor S (:func:`local_terms`), and the rays a hit spawns
(:func:`spawn`). The ray tree (:mod:`diffhall.ray_tree`) calls these once per
node.

Layout: every per-ray value is an array of shape (N,) — vectors are ``Vec3``,
colours tuples of C arrays — so XLA fuses a node's shading into a few loops over
the rays (see :mod:`diffhall.vec` and :mod:`diffhall.fusion_barrier`).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, Float

from . import hall, textures
from .fusion_barrier import fusion_barrier
from .intersect import (
    Primitives,
    crossings_by_group,
    gather_by_object,
    nearest_hit,
    object_flags,
    offset_origin,
)
from .safe import (
    dot,
    inverse_norm,
    pow_partials,
    reflect,
    refract,
    safe_div,
    safe_norm,
    safe_normalize,
)
from .scene import IMAGE_FIELDS, Scene
from .vec import Vec3, select

# --------------------------------------------------------------------- colours

# Colours are tuples of C arrays, one per channel, each of the rays' shape (N,): XLA
# then fuses each node's shading into loops over the rays that compute every channel
# at once. A (C, N) array would make it recompute all of a ray's shading per channel.


def channels(f, *args):
    """``f`` applied channel by channel: colour arguments (plain tuples) are indexed
    per channel, the others (arrays, ``Vec3``) passed whole. Returns a colour."""
    C = next(len(a) for a in args if type(a) is tuple)
    return tuple(f(*(a[c] if type(a) is tuple else a for a in args)) for c in range(C))


def colour_where(cond: Array, a: tuple, b) -> tuple:
    """``jnp.where(cond, a, b)`` channel by channel; ``b`` a colour or one value."""
    b = b if type(b) is tuple else (b,) * len(a)
    return tuple(jnp.where(cond, x, y) for x, y in zip(a, b))


def as_colour(x: Array) -> tuple:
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
    checker: np.ndarray  # static flags per object (bool)
    dielectric: np.ndarray
    hall: np.ndarray  # fresnel = "hall"
    conductor: np.ndarray  # fresnel = "conductor"
    eta_channels: tuple  # a conductor's eta per channel
    kappa: tuple  # a conductor's extinction per channel
    checker_box: np.ndarray  # the checker is box-filtered over the footprint
    images: dict[str, np.ndarray]  # per image field, each object's texture (-1: none)
    curvature: Array  # each object's curvature seen from outside (1/radius, flat 0)
    material_of: np.ndarray  # static: each object's material (O,)
    k_st_F_st: tuple  # the shadow factor's k_st F_st per material, C arrays (M,)


def object_materials(scene: Scene) -> ObjectMaterials:
    m = scene.materials
    triangles = () if scene.triangles is None else scene.triangles.material
    which = list(scene.spheres.material + scene.planes.material + triangles)
    # each object's material: one gather by a constant index array over the objects
    material_of = np.asarray(which, dtype=np.int32)
    per_object = lambda x: jnp.take(x, material_of, axis=0)  # noqa: E731
    n_materials = len(m.names)

    def each_object(per_material) -> np.ndarray:
        """A static value per material, per object."""
        return np.asarray([per_material(k) for k in range(n_materials)])[material_of]

    images = {f: each_object(lambda k, f=f: m.image(f, k)) for f in IMAGE_FIELDS}
    F_sr, F_st = per_object(m.F_sr), per_object(m.F_st)
    shadow_F_st = m.F_st
    for texture in sorted(set(images["F_st"].tolist()) - {-1}):
        # what shadow rays crossing the object see: the image's mean colour, without
        # a derivative (docs/model.md)
        mean = jax.lax.stop_gradient(scene.textures[texture].texels.mean(axis=(0, 1)))
        uses = np.asarray([m.image("F_st", k) == texture for k in range(n_materials)])
        shadow_F_st = jnp.where(uses[:, None], mean, shadow_F_st)
        uses = np.asarray(images["F_st"]) == texture
        F_st = jnp.where(uses[:, None], mean, F_st)
    radius = scene.spheres.radius
    # planes and triangles are flat
    curvature = jnp.concatenate([safe_div(jnp.ones_like(radius), radius),
                                 jnp.zeros(len(which) - len(radius), radius.dtype)])
    return ObjectMaterials(
        k_dr=per_object(m.k_dr), k_sr=per_object(m.k_sr), k_st=per_object(m.k_st),
        n=per_object(m.n), n_t=per_object(m.n_t), eta=per_object(m.eta),
        checker_size=per_object(m.checker_size),
        F_dr_a=as_colour(per_object(m.F_dr[:, 0])), F_dr_b=as_colour(per_object(m.F_dr[:, 1])),
        F_sr=as_colour(F_sr), F_st=as_colour(F_st),
        T=as_colour(per_object(m.T)),
        checker=each_object(lambda k: m.checker[k]),
        dielectric=each_object(lambda k: m.dielectric[k]),
        hall=each_object(lambda k: m.fresnel(k) == "hall"),
        conductor=each_object(lambda k: m.fresnel(k) == "conductor"),
        eta_channels=as_colour(per_object(m.eta_channels)), kappa=as_colour(per_object(m.kappa)),
        checker_box=each_object(lambda k: m.checker[k] and m.checker_box[k]), images=images,
        curvature=curvature, material_of=material_of,
        k_st_F_st=as_colour(m.k_st[:, None] * shadow_F_st),
    )


def checker_parity(P: Vec3, size: Array) -> Array:
    """(floor(Px/size) + floor(Py/size) + floor(Pz/size)) mod 2 == 1, per ray."""
    # piecewise constant in P and size: no gradient, and none of the division's NaNs
    P = jax.lax.stop_gradient(P)
    size = jax.lax.stop_gradient(jnp.where(size > 0, size, 1.0))
    cells = jnp.floor(P.x / size) + jnp.floor(P.y / size) + jnp.floor(P.z / size)
    return jnp.mod(cells, 2.0) == 1.0


# --------------------------------------------------------------------------- footprints

FOOTPRINT_COS_FLOOR = 1e-3
"""N·V is floored here where a footprint is stretched by 1/sqrt(N·V): at grazing hits
the footprint stays finite (at most ~32 cone widths)."""


FOOTPRINT_THICKNESS = 1e-2
"""The checker's box extends this fraction of the cone's width along the surface
normal too: a plane lying on a cell boundary reads the mean of the two cells (as the
point sample cannot), and the box's extents stay smooth functions of N and V."""


def footprint_extents(width: Array, N: Vec3, V: Vec3) -> Vec3:
    """The extents along x, y and z of the footprint ellipse (the cone of ``width``
    meeting the surface of normal N, seen along -V): along axis e, width |e - (V·e /
    N·V) N|, the ellipse's bounding box. The checker's box filter spans it, so that a
    floor seen at a grazing angle is averaged along the view, where the ellipse is
    long, and not across it (N·V floored as for the footprint)."""
    cos_v = jnp.maximum(dot(N, V), FOOTPRINT_COS_FLOOR)
    thickness = FOOTPRINT_THICKNESS**2

    def extent(n, v):
        return width * jnp.sqrt((1.0 - n * n) + (n - v / cos_v) ** 2 + thickness)

    return Vec3(extent(N.x, V.x), extent(N.y, V.y), extent(N.z, V.z))


def cone_width(cone: tuple[Array, Array], t: Array) -> Array:
    """The width across the ray of a cone (width at the origin, spread) after t."""
    w = cone[0] + cone[1] * t
    # past a focus the cone opens again
    return jnp.where(w >= 0, w, -w)


def child_cones(s: Surface, spread: Array, T_dir: Vec3) -> tuple[Array, Array]:
    """The spread angles of the reflected and the transmitted ray's cones at a hit.

    Ray cones: each ray carries one width and one spread angle, not pbrt's four
    differential vectors. A direction d' = a d + mu N changes across the cone by
    a dd + mu dN, and the normal turns by curvature × width across it: spread' =
    a spread + mu curvature width, with a = 1, mu = 2 N·V for the reflection and
    a = eta_r, mu = eta_r N·V - cos(theta_t) for the transmission (isotropic cones,
    as in Akenine-Möller et al.'s texture LOD for ray tracing; docs/model.md)."""
    eta_r = s.eta_near / s.eta_far
    cos_v = dot(s.N, s.V)
    bend = s.curvature * s.width
    reflected = spread + 2.0 * cos_v * bend
    transmitted = eta_r * spread + (eta_r * cos_v + dot(s.N, T_dir)) * bend
    return reflected, transmitted


def image_colour(scene: Scene, texture: int, h, footprint: Array,
                 on_spheres: bool, on_planes: bool) -> tuple:
    """Texture ``texture`` at the hits ``h`` (a :class:`~diffhall.intersect.Hit`),
    filtered over the footprint, as the objects of the kinds it is on map it."""
    tex = scene.textures[texture]
    at = h.at
    if on_spheres:
        u, v = textures.sphere_uv(h.P, at.center.array(), at.radius, tex.size)
    if on_planes:
        uv = textures.plane_uv(h.P, at.point.array(), at.normal.array(), at.u_axis.array(),
                               tex.size)
        if on_spheres:
            on_sphere = h.index < len(scene.spheres.material)
            u, v = (jnp.where(on_sphere, a, b) for a, b in zip((u, v), uv))
        else:
            u, v = uv
    levels = textures.mip_levels(tex.texels)
    return textures.filtered_lookup(levels, u, v, footprint / tex.size[0],
                                    footprint / tex.size[1])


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
    F_sr: tuple  # times R in the dielectric and conductor modes; Fr in the hall mode
    F_st: tuple  # times 1 - R in the dielectric mode, 1 - Fr in the hall mode
    eta_near: Array  # index on V's side
    eta_far: Array  # index on the other side
    T_near: tuple  # transmittance on V's side
    T_far: tuple  # transmittance on the other side
    width: Array  # the ray cone's width at the hit, across the ray
    footprint: Array  # w, the cone's footprint width on the surface (docs/model.md)
    curvature: Array  # the surface's curvature on V's side (+1/r convex, planes 0)


def surface_at(scene: Scene, prims: Primitives, mats: ObjectMaterials, o: Vec3, d: Vec3,
               cone: tuple[Array, Array], probes: dict | None = None,
               live: Array | None = None) -> Surface:
    """Trace rays (o, d) to their nearest hits and gather the material there.

    ``cone``: each ray's cone, its width at the origin and its spread angle
    (docs/model.md's footprints), which decide the footprint that filters textures.
    ``probes`` (see :func:`diffhall.reverse_pass.material_probes`), if given, are added
    to the values looked up: zeros whose cotangents are the per-ray cotangents of those
    values. ``live``: as for :func:`diffhall.intersect.nearest_hit`; False for rays
    that do not exist, which then hit nothing."""
    h = nearest_hit(prims, o, d, live)
    if h.N_shading is h.N_out:  # no mesh: the shading normal is the geometric one
        h.index, h.t, h.P, h.N_out = fusion_barrier(
            (h.index.astype(h.t.dtype), h.t, h.P, h.N_out), d.x)
        h.N_shading = h.N_out
    else:
        h.index, h.t, h.P, h.N_out, h.N_shading = fusion_barrier(
            (h.index.astype(h.t.dtype), h.t, h.P, h.N_out, h.N_shading), d.x)
    h.hit = h.index >= 0  # from the stored index, not the intersection chain again

    # every per-object value this node reads, gathered at once
    tables = dict(k_dr=mats.k_dr, k_sr=mats.k_sr, k_st=mats.k_st, n=mats.n, n_t=mats.n_t,
                  eta=mats.eta, F_dr_a=mats.F_dr_a, F_sr=mats.F_sr, F_st=mats.F_st, T=mats.T,
                  curvature=mats.curvature)
    flags = dict(checker=mats.checker, checker_box=mats.checker_box,
                 dielectric=mats.dielectric, hall=mats.hall, conductor=mats.conductor)
    n_spheres = len(scene.spheres.material)
    image_uses = {}
    for field in IMAGE_FIELDS:
        which = np.asarray(mats.images[field])
        for texture in sorted(set(which.tolist()) - {-1}):
            image_uses[field, texture] = which == texture
            flags[f"{field}_image_{texture}"] = which == texture
    flags = {k: object_flags(v) for k, v in flags.items()}
    flags = {k: v for k, v in flags.items() if v is not None}
    if "checker" in flags:
        tables.update(F_dr_b=mats.F_dr_b, checker_size=mats.checker_size)
    if "conductor" in flags:
        tables.update(eta_channels=mats.eta_channels, kappa=mats.kappa)
    looked, flag = gather_by_object(h.index, (tables, flags))

    def at(field):
        value = looked[field]
        if probes is None:
            return value
        return (tuple(map(jnp.add, value, probes[field])) if type(value) is tuple
                else value + probes[field])

    V = -d
    # inside or outside by the geometric normal; N is the shading normal, turned to
    # face the ray with it
    inside = dot(h.N_out, d) > 0  # the outward normal points along d
    N = select(inside, -h.N_shading, h.N_shading)
    # misses read 0: keep their index positive so ratios stay finite
    eta_mat = jnp.where(h.hit, at("eta"), 1.0)
    eta_med = scene.medium.eta
    eta_near = jnp.where(inside, eta_mat, eta_med)
    eta_far = jnp.where(inside, eta_med, eta_mat)
    T_mat, T_med = at("T"), as_colour(scene.medium.T)
    T_near = colour_where(inside, T_mat, T_med)
    T_far = colour_where(inside, T_med, T_mat)
    width = cone_width(cone, h.t)
    footprint = width * jax.lax.rsqrt(jnp.maximum(dot(N, V), FOOTPRINT_COS_FLOOR))
    curvature = looked["curvature"]
    curvature = jnp.where(inside, -curvature, curvature)
    F_dr = at("F_dr_a")
    if "checker" in flag:
        F_dr_b = at("F_dr_b")
        size = at("checker_size")
        parity = flag["checker"] & checker_parity(h.P, size)
        point_sampled = colour_where(parity, F_dr_b, F_dr)
        if "checker_box" in flag:
            box = flag["checker_box"]
            weight = textures.checker_weight(h.P, jnp.where(size > 0, size, 1.0),
                                             footprint_extents(width, N, V), filtered=True)
            filtered = tuple(a + (b - a) * weight for a, b in zip(F_dr, F_dr_b))
            F_dr = colour_where(box, filtered, point_sampled)
        else:
            F_dr = point_sampled
    F_sr, F_st = at("F_sr"), at("F_st")
    looked_up = {"F_dr": F_dr, "F_sr": F_sr, "F_st": F_st}
    for (field, texture), uses in image_uses.items():
        colour = image_colour(scene, texture, h, footprint, bool(uses[:n_spheres].any()),
                              bool(uses[n_spheres:].any()))
        looked_up[field] = colour_where(flag[f"{field}_image_{texture}"], colour,
                                        looked_up[field])
    F_dr, F_sr, F_st = looked_up["F_dr"], looked_up["F_sr"], looked_up["F_st"]
    if "dielectric" in flag:
        dielectric = flag["dielectric"]
        R = hall.dielectric_reflectance(N, V, eta_near, eta_far)
        F_sr = colour_where(dielectric, tuple(F * R for F in F_sr), F_sr)
        F_st = colour_where(dielectric, tuple(F * (1.0 - R) for F in F_st), F_st)
    if "hall" in flag:
        hall_mode = flag["hall"]
        # F_sr is F0, the colour at normal incidence; R0 its mean over the channels
        R0 = sum(F_sr) / len(F_sr)
        Fr = tuple(hall.hall_reflectance(F0, R0, N, V, eta_near, eta_far) for F0 in F_sr)
        F_st = colour_where(hall_mode, tuple(F * (1.0 - R) for F, R in zip(F_st, Fr)), F_st)
        F_sr = colour_where(hall_mode, Fr, F_sr)
    if "conductor" in flag:
        conductor = flag["conductor"]
        # a metal seen from the medium: its own index is complex, per channel
        R = tuple(hall.conductor_reflectance(N, V, eta_med, n, k) for n, k in zip(
            at("eta_channels"), at("kappa")))
        F_sr = colour_where(conductor, tuple(F * r for F, r in zip(F_sr, R)), F_sr)
    fields = fusion_barrier(dict(
        t=h.t, P=h.P, N=N, V=V, k_dr=at("k_dr"), k_sr=at("k_sr"),
        k_st=at("k_st"), n=at("n"), n_t=at("n_t"), F_dr=F_dr,
        F_sr=F_sr, F_st=F_st, eta_near=eta_near, eta_far=eta_far, T_near=T_near,
        T_far=T_far, width=width, footprint=footprint, curvature=curvature,
    ), d.x)
    return Surface(hit=h.hit, index=h.index, **fields)


CONDUCTOR_PROBED = ("eta_channels", "kappa")
PROBED = ("k_dr", "k_sr", "k_st", "n", "n_t", "eta", "checker_size", "F_dr_a", "F_dr_b",
          "F_sr", "F_st", "T", *CONDUCTOR_PROBED)
"""The material fields looked up per ray at the hits, which the reverse pass probes
(:func:`diffhall.reverse_pass.material_probes`; ``checker_size`` has a derivative
where the checker is box-filtered, and none where it is point-sampled)."""


def material_table(mats: ObjectMaterials) -> dict:
    """The values a node reads from the materials: the ``PROBED`` fields per object
    (arrays (O,), colours tuples of them) and ``k_st_F_st``, the shadow factor's
    colour per material (a colour of arrays (M,))."""
    # a scene without a metal reads no conductor index: no probes for it either
    fields = PROBED if any(mats.conductor) else PROBED[:-len(CONDUCTOR_PROBED)]
    table = {f: getattr(mats, f) for f in fields}
    table["k_st_F_st"] = mats.k_st_F_st
    return table


def light_direction(position: Float[Array, " 4"], P: Vec3) -> tuple[Vec3, Array]:
    """L_j and the distance to light j from every hit (inf for a directional light)."""
    w = jax.lax.stop_gradient(position[3])  # structure (0 or 1), not a parameter
    to_light = Vec3(position[0], position[1], position[2]) - P * w
    L = safe_normalize(to_light)
    # only compared with crossing distances, never differentiated
    dist = jax.lax.stop_gradient(jnp.where(w > 0.5, safe_norm(to_light), jnp.inf))
    return L, dist


def crossing_counts(prims: Primitives, mats: ObjectMaterials, P: Vec3, N: Vec3, L: Vec3,
                    dist: Array) -> Array:
    """How often the shadow ray from P towards the light crosses the surfaces of each
    material's objects strictly before the light: floats (materials, N), no
    derivative."""
    o = jax.lax.stop_gradient(offset_origin(P, N, L))
    L = jax.lax.stop_gradient(L)
    n_materials = mats.k_st_F_st[0].shape[0]
    opaque = jax.lax.stop_gradient(
        jnp.all(jnp.stack([kF == 0 for kF in mats.k_st_F_st]), axis=0))
    return crossings_by_group(prims, o, L, dist, mats.material_of, n_materials, opaque)


def one_object_per_material(mats: ObjectMaterials) -> bool:
    """Whether object k has material k, for every object (a shadow ray then crosses
    each material at most twice)."""
    return (len(mats.material_of) == mats.k_st_F_st[0].shape[0]
            and bool((mats.material_of == np.arange(len(mats.material_of))).all()))


def shadow_factor(counts: Array, k_st_F_st: tuple, few: bool = False) -> tuple:
    """S_j: the product of k_st F_st over every crossing strictly between P and the
    light, from :func:`crossing_counts` (materials, N). ``k_st_F_st`` is a colour of
    arrays (materials, N) or (materials, 1), each material's factor (per ray, or for
    every ray); returns a colour per ray. ``few``: no count exceeds 2 (each material
    is on one object)."""
    return tuple(_crossed_product(few, counts, x) for x in k_st_F_st)


def _crossed_factors(few: bool, counts: Array, x: Array) -> tuple[Array, Array]:
    """x^counts per material and ray, and its derivative in x, counts x^(counts - 1)
    (counts are whole numbers; 0^0 = 1)."""
    once = counts > 0.5
    twice = counts > 1.5
    if few:  # counts 0, 1 or 2: products, no powers
        return (jnp.where(twice, x * x, jnp.where(once, x, 1.0)),
                jnp.where(twice, 2.0 * x, jnp.where(once, 1.0, 0.0)))
    c = jnp.round(counts).astype(jnp.int32)
    below = jax.lax.pow(x, jnp.maximum(c - 1, 0))
    return jnp.where(once, below * x, 1.0), jnp.where(once, counts * below, 0.0)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _crossed_product(few: bool, counts: Array, x: Array) -> Array:
    """The product over the materials (axis 0) of x^counts, per ray.

    Its JVP is written out: each ray's partial derivatives are stored once and
    combined with tangents by a multiply-add per material; JAX's own rule for a
    product differentiates a tree of pairwise products, per tangent and in its
    transpose."""
    return jnp.prod(_crossed_factors(few, counts, x)[0], axis=0)


def _crossed_product_jvp(few, primals, tangents):
    counts, x = primals
    _, dx = tangents
    f, slope = _crossed_factors(few, counts, x)
    S = jnp.prod(f, axis=0)
    if isinstance(dx, SymbolicZero):
        return S, jnp.zeros_like(S)
    # d S / d f_m is the product of the other materials' factors: S / f_m where
    # f_m != 0; where f_m is the only zero factor, the product of the non-zero ones;
    # else 0
    zero = f == 0
    n_zero = jnp.sum(zero.astype(x.dtype), axis=0)
    nonzero_product = jnp.prod(jnp.where(zero, 1.0, f), axis=0)
    others = jnp.where(zero, jnp.where(n_zero < 1.5, nonzero_product, 0.0),
                       jnp.where(n_zero < 0.5, nonzero_product, 0.0) / jnp.where(zero, 1.0, f))
    partials = fusion_barrier(others * slope, S)
    if all(n == 1 for n in dx.shape[1:]):
        # one tangent per material for every ray: a product with the partials' matrix
        # (jacfwd's batched tangents make it a matrix product)
        return S, jnp.tensordot(dx.reshape(-1), partials, axes=1)
    return S, jnp.sum(partials * dx, axis=0)


_crossed_product.defjvp(_crossed_product_jvp, symbolic_zeros=True)


@jax.custom_jvp
def specular_factors(N: Vec3, L: Vec3, V: Vec3, n: Array, n_t: Array, beta: Array
                     ) -> tuple[Array, Array]:
    """The geometric factors of one light's two specular terms: ``hall``'s
    specular_reflection and specular_transmission with unit k, I_l, F and S (the
    terms are those colour factors times these), per ray; beta = eta_far / eta_near.

    Their JVP is written out: each ray's partial derivatives are computed once and
    stored, and tangents (or, in reverse mode, cotangents) are combined with them by
    a few multiply-adds. Differentiated by JAX, the powers, the halfway vectors'
    normalisations and the masks would be recomputed in every transpose, for every
    channel and light.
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
    g_r, g_t, a_n, a_N, a_u, b_n, b_N, b_w, b_beta = fusion_barrier(
        (g_r, g_t, a_n, a_N, a_u, b_n, b_N, b_w, b_beta), n)
    dg_r = dot(a_N, dN) + dot(a_u, dL + dV) + a_n * dn
    dg_t = dot(b_N, dN) - dot(b_w, dL * beta + dV) + b_beta * dbeta + b_n * dn_t
    return (g_r, g_t), (dg_r, dg_t)


def local_terms(scene: Scene, prims: Primitives, mats: ObjectMaterials, s: Surface,
                counts: list[Array] | None = None, probes: dict | None = None
                ) -> tuple[dict[str, tuple], list[Array]]:
    """The four local terms at each hit, summed over lights; 0 where the ray missed.

    Also returns each light's :func:`crossing_counts`; given as ``counts`` (from an
    earlier pass over the same rays) they are not computed again. ``probes``: as in
    :func:`surface_at`, for the shadow factor's k_st F_st."""
    # per material (materials, 1): broadcast against the rays' counts where they are read
    k_st_F_st = tuple(kF.reshape(-1, *(1,) * s.t.ndim)
                      for kF in material_table(mats)["k_st_F_st"])
    if probes is not None:
        k_st_F_st = tuple(map(jnp.add, k_st_F_st, probes["k_st_F_st"]))
    few = one_object_per_material(mats)
    beta = s.eta_far / s.eta_near
    out = {"ambient": channels(hall.ambient, s.k_dr, as_colour(scene.ambient), s.F_dr)}
    lit = {k: [] for k in ("diffuse", "specular_reflection", "specular_transmission")}
    used = []
    for j, (position, colour) in enumerate(zip(scene.lights.position, scene.lights.color)):
        L, dist = fusion_barrier(light_direction(position, s.P), s.t)
        if counts is None:
            # stored: reverse mode then reads them instead of re-running every crossing
            # test in each of the shadow product's transposes
            # a ray that hit nothing has no local terms: its shadow rays, cut to
            # length 0, cross nothing and cost no search
            crossed = fusion_barrier(crossing_counts(prims, mats, s.P, s.N, L,
                                                     jnp.where(s.hit, dist, 0.0)), s.t)
        else:
            crossed = counts[j]
        used.append(crossed)
        S = fusion_barrier(shadow_factor(crossed, k_st_F_st, few), s.t)
        I_l = as_colour(colour)
        lit["diffuse"].append(channels(hall.diffuse, s.k_dr, I_l, s.F_dr, S, s.N, L))
        g_r, g_t = specular_factors(s.N, L, s.V, s.n, s.n_t, beta)
        lit["specular_reflection"].append(channels(
            lambda k, I, F, S: k * I * F * S * g_r, s.k_sr, I_l, s.F_sr, S))
        lit["specular_transmission"].append(channels(
            lambda k, I, F, S: k * I * F * S * g_t, s.k_st, I_l, s.F_st, S))
    zero = tuple(jnp.zeros_like(s.t) for _ in s.F_dr)
    for k, per_light in lit.items():
        out[k] = tuple(sum(c) for c in zip(*per_light)) if per_light else zero
    return {k: colour_where(s.hit, v, 0.0) for k, v in out.items()}, used


def spawn(s: Surface, spread: Array) -> tuple[Vec3, Vec3, Vec3, Vec3, Array, Array, Array]:
    """Each ray's children: reflected origin and direction, transmitted origin and
    direction, whether the transmitted ray exists (False under TIR), and the
    reflected and transmitted cones' spreads (:func:`child_cones`; ``spread`` is the
    parent's; both children's cones start with the parent's ``width``)."""
    R = reflect(s.V, s.N)
    eta_r = s.eta_near / s.eta_far
    T_dir, exists = refract(s.V, s.N, eta_r)
    spread_r, spread_t = child_cones(s, spread, T_dir)
    return (offset_origin(s.P, s.N, s.N), R, offset_origin(s.P, s.N, -s.N), T_dir,
            exists, spread_r, spread_t)
