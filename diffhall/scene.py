"""The scene as a JAX pytree: structure static, every physical value a traced leaf.

Objects of one type are stacked into arrays (spheres: ``center (n, 3)``,
``radius (n,)``); materials are stacked per field. Counts, names, the material
of each object, checker and Fresnel modes, depth, spp and image sizes are static
(part of the tree structure), so changing any *value* never recompiles.

Colours have a trailing spectrum axis of length C (3 for RGB, but nothing assumes 3).
"""

from __future__ import annotations

import dataclasses
import os
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import bvh, cache
from .dispersion import DISPERSIVE_LAWS, law_values
from .metals import METALS, RGB_WAVELENGTHS_NM, metal_index
from .safe import safe_div
from .spectra import check_wavelengths
from .textures import default_u_axis as plane_u_axis
from .values import check_value

cache.enable()  # before the first array of a scene is made (docs/cache.md)


class InputError(ValueError):
    """Bad input from a user (a file, an image, a command-line argument).

    The message names what is wrong and where; the command line reports it with
    exit status 2 and no traceback.
    """


class SceneError(InputError):
    """Bad scene input: the message names what is wrong and where."""


def _array(x: Any) -> Array:
    """A float leaf in JAX's default float dtype (float32, or float64 under x64)."""
    if any(isinstance(leaf, jax.Array | jax.core.Tracer) for leaf in jax.tree.leaves(x)):
        x = jnp.asarray(x)
        if not jnp.issubdtype(x.dtype, jnp.floating):
            x = x.astype(jnp.result_type(float))
        return x
    # values from Python or NumPy (a scene file's): converted on the host and put on
    # the device as they are, where jnp.asarray would compile a program for each
    # shape (some 10 ms each, in every process that loads a scene)
    x = np.asarray(x)
    dtype = x.dtype if np.issubdtype(x.dtype, np.floating) else jnp.result_type(float)
    return jax.device_put(np.asarray(x, dtype=jax.dtypes.canonicalize_dtype(dtype)))


class Camera(eqx.Module):
    """A pinhole camera (docs/model.md)."""

    eye: Float[Array, 3]  # the camera's position
    look_at: Float[Array, 3]  # a point the camera looks at
    up: Float[Array, 3]  # the approximate up direction
    fov: Float[Array, ""]  # the vertical field of view, degrees
    width: int = eqx.field(static=True)  # image width in pixels
    height: int = eqx.field(static=True)  # image height in pixels
    name: str = eqx.field(static=True, default="default")  # the camera's unique name


class Lights(eqx.Module):
    """All lights, stacked. w = 1 point light, w = 0 directional (towards the light)."""

    position: Float[Array, "L 4"]  # homogeneous (x, y, z, w)
    color: Float[Array, "L C"]  # I_l, the light's colour


class Texture(eqx.Module):
    """An image texture (docs/scene_file.md): linear texels repeating every ``size``."""

    texels: Float[Array, "h w C"]  # linear colours, row 0 at the top of the image
    size: Float[Array, " 2"]  # world units (su, sv) one repeat of the image covers
    file: str = eqx.field(static=True, default="")  # the file it was read from, if any


class Environment(eqx.Module):
    """An equirectangular environment map seen by rays that hit nothing (+y up)."""

    texels: Float[Array, "h w C"]  # linear colours, row 0 at the top (+y)
    rotate: Float[Array, ""]  # degrees the map is turned about +y
    file: str = eqx.field(static=True, default="")  # the file it was read from, if any


class Materials(eqx.Module):
    """All materials, stacked per field (docs/scene_file.md); index m is ``names[m]``."""

    k_dr: Float[Array, " M"]  # diffuse reflection coefficient
    k_sr: Float[Array, " M"]  # specular reflection coefficient
    k_st: Float[Array, " M"]  # specular transmission coefficient
    n: Float[Array, " M"]  # specular reflection exponent
    n_t: Float[Array, " M"]  # specular transmission exponent n'
    eta: Float[Array, " M"]  # index of refraction inside the material
    F_dr: Float[Array, "M 2 C"]  # diffuse Fresnel colour; [m, 1] is the second checker colour
    checker_size: Float[Array, " M"]  # checker cell size (unused for plain F_dr)
    F_sr: Float[Array, "M C"]  # specular reflection Fresnel colour
    F_st: Float[Array, "M C"]  # specular transmission Fresnel colour
    T: Float[Array, "M C"]  # interior transmittance per unit length
    # fresnel = "conductor": eta per channel, the real part n of the metal's index n + iκ
    eta_channels: Float[Array, "M C"]
    kappa: Float[Array, "M C"]  # fresnel = "conductor": the extinction κ per channel
    names: tuple[str, ...] = eqx.field(static=True)  # material names, in order
    checker: tuple[bool, ...] = eqx.field(static=True)  # F_dr is a checker
    dielectric: tuple[bool, ...] = eqx.field(static=True)  # fresnel = "dielectric"
    # fresnel = "hall": Hall and Greenberg's approximation, F_sr the normal-incidence colour
    hall: tuple[bool, ...] = eqx.field(static=True, default=())
    # fresnel = "conductor": a metal, of complex index eta_channels + i kappa
    conductor: tuple[bool, ...] = eqx.field(static=True, default=())
    # the checker is box-filtered over the ray's footprint (filter = "box")
    checker_box: tuple[bool, ...] = eqx.field(static=True, default=())
    # per material, the index in Scene.textures of its F_dr, F_sr and F_st image (-1: none)
    F_dr_image: tuple[int, ...] = eqx.field(static=True, default=())
    F_sr_image: tuple[int, ...] = eqx.field(static=True, default=())
    F_st_image: tuple[int, ...] = eqx.field(static=True, default=())
    # per material, the form of its eta (diffhall.dispersion.ETA_LAWS): "scalar" is eta,
    # "colour" eta_channels, "abbe" n_d and abbe, "sellmeier" sellmeier_B and sellmeier_C
    eta_law: tuple[str, ...] = eqx.field(static=True, default=())
    n_d: Float[Array, " M"] | None = None  # eta's index at the d line (587.6 nm), "abbe" law
    abbe: Float[Array, " M"] | None = None  # the Abbe number (n_d - 1) / (n_F - n_C)
    sellmeier_B: Float[Array, "M 3"] | None = None  # the Sellmeier law's B_i
    sellmeier_C: Float[Array, "M 3"] | None = None  # the Sellmeier law's C_i (µm²)

    def law(self, m: int) -> str:
        """Material m's form of eta (:data:`diffhall.dispersion.ETA_LAWS`)."""
        return self.eta_law[m] if m < len(self.eta_law) else "scalar"

    @property
    def dispersive(self) -> bool:
        """Whether some material's index of refraction may differ between channels."""
        return any(law in DISPERSIVE_LAWS for law in self.eta_law)

    def image(self, field: str, m: int) -> int:
        """The index in ``Scene.textures`` of material m's image for ``field``, or -1."""
        images = getattr(self, f"{field}_image", ())
        return images[m] if m < len(images) else -1

    def fresnel(self, m: int) -> str:
        """Material m's Fresnel mode: "constant", "dielectric", "hall" or "conductor"."""
        if self.dielectric[m]:
            return "dielectric"
        if m < len(self.conductor) and self.conductor[m]:
            return "conductor"
        return "hall" if m < len(self.hall) and self.hall[m] else "constant"

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            known = ", ".join(self.names)
            raise SceneError(f"unknown material {name!r} (known: {known})") from None


class Spheres(eqx.Module):
    """All spheres, stacked."""

    center: Float[Array, "S 3"]  # sphere centres
    radius: Float[Array, " S"]  # sphere radii
    material: tuple[int, ...] = eqx.field(static=True)  # material index of each sphere
    # the spheres' bounding volume hierarchy, where there are enough of them
    hierarchy: bvh.Hierarchy | None = eqx.field(static=True, default=None)


class Planes(eqx.Module):
    """All infinite planes, stacked; ``normal`` points to the plane's outside."""

    point: Float[Array, "P 3"]  # a point on each plane
    normal: Float[Array, "P 3"]  # outward normal (normalised where used)
    material: tuple[int, ...] = eqx.field(static=True)  # material index of each plane
    # the direction of an image texture's u on each plane (its normal part is dropped)
    u_axis: Float[Array, "P 3"] | None = None


class Triangles(eqx.Module):
    """Every mesh's triangles, stacked in object order (docs/scene_file.md's meshes),
    in each mesh's own coordinates, and each mesh's placement: scaled, then rotated
    about x, y and z, then translated (:meth:`placed_vertices`)."""

    vertices: Float[Array, "T 3 3"]  # each triangle's corners, counter-clockwise from outside
    normals: Float[Array, "T 3 3"]  # the shading normals at the corners, where smooth
    material: tuple[int, ...] = eqx.field(static=True)  # material index of each triangle
    smooth: tuple[bool, ...] = eqx.field(static=True)  # per mesh: interpolate the normals
    counts: tuple[int, ...] = eqx.field(static=True)  # per mesh: its number of triangles
    # per mesh: where it came from, for the scene writer (a file and how it is read, as
    # sorted (key, value) pairs; () for a mesh given as arrays)
    sources: tuple[tuple, ...] = eqx.field(static=True, default=())
    translate: Float[Array, "K 3"] | None = None  # per mesh: where its origin goes
    scale: Float[Array, "K 3"] | None = None  # per mesh: its scale along x, y, z (first)
    rotate: Float[Array, "K 3"] | None = None  # per mesh: degrees about x, then y, then z
    # the triangles' bounding volume hierarchy, where there are enough of them
    hierarchy: bvh.Hierarchy | None = eqx.field(static=True, default=None)

    def mesh_of(self) -> np.ndarray:
        """The mesh (0 .. K - 1) each triangle belongs to."""
        return np.repeat(np.arange(len(self.counts)), np.asarray(self.counts, int))

    def _matrices(self) -> tuple[Array, Array]:
        """Per triangle, its mesh's R diag(s) and R diag(1 / s) (the normals')."""
        a = jnp.deg2rad(self.rotate)
        c, s_ = jnp.cos(a), jnp.sin(a)
        one, zero = jnp.ones_like(c[:, 0]), jnp.zeros_like(c[:, 0])

        def rows(*r):
            return jnp.stack([jnp.stack(x, axis=-1) for x in r], axis=-2)

        rx = rows((one, zero, zero), (zero, c[:, 0], -s_[:, 0]), (zero, s_[:, 0], c[:, 0]))
        ry = rows((c[:, 1], zero, s_[:, 1]), (zero, one, zero), (-s_[:, 1], zero, c[:, 1]))
        rz = rows((c[:, 2], -s_[:, 2], zero), (s_[:, 2], c[:, 2], zero), (zero, zero, one))
        R = rz @ ry @ rx
        # a scale of 0 is refused where it is set; held finite here all the same
        inverse = safe_div(jnp.ones_like(self.scale), self.scale)
        which = self.mesh_of()
        return (jnp.take(R * self.scale[:, None, :], which, axis=0),
                jnp.take(R * inverse[:, None, :], which, axis=0))

    def placed_vertices(self) -> Array:
        """The corners (T, 3, 3) in world space."""
        if self.translate is None:
            return self.vertices
        M, _ = self._matrices()
        t = jnp.take(self.translate, self.mesh_of(), axis=0)
        return jnp.einsum("tij,tcj->tci", M, self.vertices) + t[:, None, :]

    def placed_normals(self) -> Array:
        """The corners' normals (T, 3, 3) in world space: by the inverse transpose of
        the placement, R diag(1 / s), unnormalised (the intersection normalises)."""
        if self.translate is None:
            return self.normals
        _, N = self._matrices()
        return jnp.einsum("tij,tcj->tci", N, self.normals)

    def shading_normals(self) -> Array:
        """The normals (T, 3, 3) the hits interpolate: the corners' normals on a smooth
        mesh, each triangle's geometric normal (from its corners) on a flat one."""
        v = self.placed_vertices()
        flat = jnp.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        smooth = np.repeat(np.asarray(self.smooth, bool), np.asarray(self.counts, int))
        return jnp.where(smooth[:, None, None], self.placed_normals(), flat[:, None, :])


class Medium(eqx.Module):
    """The space between objects."""

    eta: Float[Array, ""]  # the medium's index of refraction
    T: Float[Array, " C"]  # transmittance per unit length


MATERIAL_SCALARS = ("k_dr", "k_sr", "k_st", "n", "n_t", "eta")
MATERIAL_COLOURS = ("F_dr", "F_sr", "F_st", "T")
MATERIAL_FIELDS = MATERIAL_SCALARS + MATERIAL_COLOURS
IMAGE_FIELDS = ("F_dr", "F_sr", "F_st")
"""The material colours that may be image textures."""
CHECKER_FILTERS = ("box", "none")
"""A checker's ``filter``: box-filtered over the ray's footprint, or point-sampled."""
FRESNEL_MODES = ("constant", "dielectric", "hall", "conductor")
"""A material's ``fresnel`` modes (docs/model.md)."""


def conductor_index(spec: Mapping[str, Any], C: int, name: str,
                    wavelengths: Sequence[float] | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(eta, kappa) per channel of a material of ``fresnel = "conductor"``: ``eta`` a
    colour or a named metal, which sets kappa too (:data:`diffhall.metals.METALS` at
    R, G, B without ``wavelengths``, else :func:`diffhall.metals.metal_index`),
    ``kappa`` a colour."""
    eta = spec.get("eta", 1.0)
    if float(spec.get("k_st", 0.0)) != 0.0:
        raise SceneError(f"materials.{name}.k_st: a conductor transmits nothing: "
                         f"expected 0, got {spec['k_st']}")
    if isinstance(eta, str):
        if eta not in METALS:
            raise SceneError(f"materials.{name}.eta: unknown metal {eta!r} (known: "
                             f"{', '.join(METALS)})")
        if "kappa" in spec:
            raise SceneError(f"materials.{name}.kappa: the metal {eta!r} sets it")
        if wavelengths is None:
            if C != 3:
                raise SceneError(f"materials.{name}.eta: a named metal needs the channels' "
                                 f"wavelengths: give [render] wavelengths ({C} of them)")
            n, k = METALS[eta]
            return np.asarray(n, dtype=float), np.asarray(k, dtype=float)
        try:
            return metal_index(eta, wavelengths)
        except ValueError as err:
            raise SceneError(f"materials.{name}.eta: {err}") from None
    n = _colour(eta, C, f"materials.{name}.eta")
    k = _colour(spec.get("kappa", 0.0), C, f"materials.{name}.kappa")
    if np.any(n <= 0) or np.any(k < 0):
        raise SceneError(f"materials.{name}: a conductor needs eta > 0 and kappa >= 0, got "
                         f"eta {n.tolist()}, kappa {k.tolist()}")
    return n, k


MATERIAL_DEFAULTS: dict[str, Any] = dict(
    k_dr=0.0, k_sr=0.0, k_st=0.0, n=1.0, n_t=1.0, eta=1.0, F_dr=1.0, F_sr=1.0, F_st=1.0, T=1.0
)


class Scene(eqx.Module):
    """A whole scene. Build one with :func:`make_scene` or :func:`diffhall.load_scene`.

    ``objects`` records the order of docs/scene_file.md's ``[[objects]]`` list as
    ``(kind, index)`` pairs so that ``objects.I.FIELD`` paths and files round-trip.
    """

    cameras: tuple[Camera, ...]
    lights: Lights
    materials: Materials
    spheres: Spheres
    planes: Planes
    medium: Medium
    ambient: Float[Array, " C"]  # I_a, the ambient light
    background: Float[Array, " C"]  # colour of rays that hit nothing (without an environment)
    depth: int = eqx.field(static=True, default=3)  # ray-tree depth; 0 = local terms only
    spp: int = eqx.field(static=True, default=1)  # samples per pixel, a perfect square
    objects: tuple[tuple[str, int], ...] = eqx.field(static=True, default=())
    textures: tuple[Texture, ...] = ()  # the image textures materials refer to
    environment: Environment | None = None  # seen by rays that hit nothing, if given
    triangles: Triangles | None = None  # every mesh's triangles (None: no mesh)
    # the wavelength (nm) each channel stands for, where the scene gives them
    wavelengths: Float[Array, " C"] | None = None

    @property
    def dispersive(self) -> bool:
        """Whether some material's index differs between channels: each channel is
        then traced with its own index (docs/model.md's dispersion)."""
        return self.materials.dispersive

    def channel_wavelengths(self) -> Array:
        """The wavelength (nm) of each channel: the scene's ``wavelengths``, or for
        three channels without them R, G, B's :data:`diffhall.metals.RGB_WAVELENGTHS_NM`."""
        if self.wavelengths is not None:
            return self.wavelengths
        if self.n_channels != 3:
            raise SceneError(f"the scene's {self.n_channels} channels have no wavelengths "
                             "([render] wavelengths)")
        return jnp.asarray(RGB_WAVELENGTHS_NM, self.ambient.dtype)

    @property
    def n_channels(self) -> int:
        """C, the length of the spectrum axis."""
        return int(self.ambient.shape[-1])

    def camera(self, camera: str | int | Camera | None = None) -> Camera:
        """The camera named (or indexed) ``camera``; the first one by default."""
        if isinstance(camera, Camera):
            return camera
        if camera is None:
            return self.cameras[0]
        if isinstance(camera, int):
            return self.cameras[camera]
        for cam in self.cameras:
            if cam.name == camera:
                return cam
        names = ", ".join(c.name for c in self.cameras)
        raise SceneError(f"unknown camera {camera!r} (known: {names})")

    def camera_index(self, camera: str | int | None = None) -> int:
        if camera is None:
            return 0
        if isinstance(camera, int):
            if not 0 <= camera < len(self.cameras):
                raise SceneError(f"camera index {camera} out of range")
            return camera
        return self.cameras.index(self.camera(camera))

    def get(self, path: str) -> Array:
        """The value at a parameter path such as ``materials.glass.eta`` (docs/cli.md)."""
        where, index = _locate(self, path)
        return where(self)[index]

    def set(self, path: str, value: Any, *, check: bool = True) -> Scene:
        """A copy of the scene with the value at ``path`` replaced; works on traced values.

        A concrete value is checked as the scene file reader checks it (same rules and
        words, :mod:`diffhall.values`): a NaN, a k outside [0, 1], a radius <= 0, a
        string or a boolean raise :class:`SceneError`. Traced values (under ``jit``,
        ``grad``, ``vmap``) pass unchecked: they are not known yet. ``check=False``
        skips the rules for a number that is still a number, e.g. a finite difference
        that steps past a bound (k = 0 - h).
        """
        where, index = _locate(self, path)
        old = where(self)
        if check and not any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(value)):
            try:
                check_value(path, value, old.dtype)
            except ValueError as err:
                text = str(err)
                raise SceneError(f"{path}{text}" if text.startswith("[") else
                                 f"{path}: {text}") from None
        value = jnp.asarray(value, dtype=old.dtype)
        target_shape = old[index].shape
        if value.shape != target_shape:
            try:
                value = jnp.broadcast_to(value, target_shape)
            except ValueError:
                raise SceneError(
                    f"{path}: expected a value of shape {target_shape}, got {value.shape}"
                ) from None
        if where is _STATIC_WHERE["mesh.scale"] and not any(
                isinstance(x, jax.core.Tracer) for x in (value, old)) and \
                np.prod(np.sign(np.asarray(value))) != np.prod(np.sign(np.asarray(old[index]))):
            # whether the mesh is mirrored decided its faces' winding when it was read
            raise SceneError(f"{path}: a scale that mirrors the mesh (an odd number of "
                             "negative factors) is fixed when the mesh is read: keep its "
                             f"signs, {np.sign(np.asarray(old[index])).tolist()}")
        new = old.at[index].set(value)
        if where is _MATERIAL_WHERE["F_dr"] and not self.materials.checker[index[0]]:
            # a plain F_dr lives in slot 0; keep slot 1 equal so files and reprs stay tidy
            new = new.at[index[0], 1].set(value)
        return eqx.tree_at(where, self, new)

    def replace(self, **changes: Any) -> Scene:
        """A copy with static structure fields (depth, spp) or parts replaced."""
        return dataclasses.replace(self, **changes)

    def paths(self) -> list[str]:
        """Every parameter path this scene has, in a stable order."""
        out = []
        for m, name in enumerate(self.materials.names):
            out += [f"materials.{name}.{f}" for f in MATERIAL_FIELDS]
            if self.materials.fresnel(m) == "conductor":
                out.append(f"materials.{name}.kappa")
            law = self.materials.law(m)
            if law in _LAW_NAMES:
                out.remove(f"materials.{name}.eta")
                out += [f"materials.{name}.eta.{'.'.join(k)}" for k, (lw, _) in
                        _LAW_LEAVES.items() if lw == law]
        for i in range(self.lights.color.shape[0]):
            out += [f"lights.{i}.color", f"lights.{i}.position"]
        out += ["ambient.color", "medium.eta", "medium.T", "background"]
        for i, (kind, _) in enumerate(self.objects):
            out += [f"objects.{i}.{f}" for f in OBJECT_PATH_FIELDS[kind]]
        for cam in self.cameras:
            out += [f"cameras.{cam.name}.{f}" for f in ("eye", "look_at", "up", "fov")]
        return out


_MATERIAL_WHERE = {f: (lambda s, f=f: getattr(s.materials, f)) for f in MATERIAL_FIELDS}
_STATIC_WHERE = {
    "light.color": lambda s: s.lights.color,
    "light.position": lambda s: s.lights.position,
    "ambient": lambda s: s.ambient,
    "medium.eta": lambda s: s.medium.eta,
    "medium.T": lambda s: s.medium.T,
    "background": lambda s: s.background,
    "sphere.center": lambda s: s.spheres.center,
    "sphere.radius": lambda s: s.spheres.radius,
    "plane.point": lambda s: s.planes.point,
    "plane.normal": lambda s: s.planes.normal,
    "plane.u_axis": lambda s: s.planes.u_axis,
    "mesh.translate": lambda s: s.triangles.translate,
    "mesh.scale": lambda s: s.triangles.scale,
    "mesh.rotate": lambda s: s.triangles.rotate,
}
OBJECT_PATH_FIELDS = {"sphere": ("center", "radius"), "plane": ("point", "normal", "u_axis"),
                      "mesh": ("translate", "scale", "rotate")}


def leaf_indices(scene: Scene) -> Scene:
    """The scene's structure with each leaf replaced by its index in
    ``jax.tree.leaves(scene)``: a function that picks parts of a scene, applied to it,
    says which leaves it picks."""
    leaves, treedef = jax.tree.flatten(scene)
    return jax.tree.unflatten(treedef, list(range(len(leaves))))


def moves_rays(scene: Scene) -> Scene:
    """The scene's structure with leaves True where a parameter can move a ray (change
    an origin or a direction down the tree): cameras, spheres, planes and the indices of
    refraction. The rest (coefficients, exponents, colours, lights, transmittances)
    only shade: the rays do not depend on them."""
    spec = jax.tree.map(lambda _: False, scene)
    def geometry(s):
        # a dispersive scene's indices per channel (docs/model.md's dispersion)
        laws = (s.materials.eta_channels, s.materials.n_d, s.materials.abbe,
                s.materials.sellmeier_B, s.materials.sellmeier_C, s.wavelengths)
        parts = (s.cameras, s.spheres, s.planes, s.materials.eta, s.medium.eta,
                 *(x for x in laws if x is not None and scene.dispersive))
        return parts if scene.triangles is None else (*parts, s.triangles)

    return eqx.tree_at(geometry, spec, replace_fn=lambda x: jax.tree.map(lambda _: True, x))


def _camera_where(i: int, field: str):
    return lambda s: getattr(s.cameras[i], field)


def _locate(scene: Scene, path: str):
    """(where, index): ``where(scene)[index]`` is the value at ``path``."""
    parts = path.split(".")
    head = parts[0]
    if head == "materials" and len(parts) > 3 and parts[2] == "eta":
        return _law_location(scene, path, parts)
    if head == "materials" and len(parts) == 3:
        name, field = parts[1], parts[2]
        law = scene.materials.law(scene.materials.index(name)) if field == "eta" else ""
        if law in ("abbe", "sellmeier"):
            fields = ("n_d, .abbe" if law == "abbe" else "sellmeier.B, .sellmeier.C")
            raise SceneError(f"{path}: the index is a law of the wavelength ({law}): its "
                             f"parameters are {path}.{fields}")
        if law == "colour":  # one index per channel
            return (lambda s: s.materials.eta_channels), (scene.materials.index(name),)
        if field == "kappa" or (field == "eta" and scene.materials.fresnel(
                scene.materials.index(name)) == "conductor"):
            m = scene.materials.index(name)
            if scene.materials.fresnel(m) != "conductor":
                raise SceneError(f"{path}: only a conductor (fresnel = \"conductor\") has "
                                 "kappa")
            leaf = "eta_channels" if field == "eta" else "kappa"
            return (lambda s, leaf=leaf: getattr(s.materials, leaf)), (m,)
        if field not in MATERIAL_FIELDS:
            raise SceneError(f"{path}: unknown material field {field!r} "
                             f"(known: {', '.join(MATERIAL_FIELDS)})")
        m = scene.materials.index(name)
        k = scene.materials.image(field, m)
        if k >= 0:  # an image texture: the path frees all of its texels
            return (lambda s, k=k: s.textures[k].texels), ()
        if field == "F_dr":
            return _MATERIAL_WHERE[field], ((m,) if scene.materials.checker[m] else (m, 0))
        return _MATERIAL_WHERE[field], (m,)
    if head == "lights" and len(parts) == 3 and parts[2] in ("color", "position"):
        i = _parse_index(path, parts[1], scene.lights.color.shape[0])
        return _STATIC_WHERE[f"light.{parts[2]}"], (i,)
    if path in ("ambient.color", "ambient"):
        return _STATIC_WHERE["ambient"], ()
    if path in ("medium.eta", "medium.T"):
        return _STATIC_WHERE[path], ()
    if path in ("background", "render.background"):
        if scene.environment is not None:  # an environment map: all of its texels
            return (lambda s: s.environment.texels), ()
        return _STATIC_WHERE["background"], ()
    if head == "objects" and len(parts) == 3:
        i = _parse_index(path, parts[1], len(scene.objects))
        kind, k = scene.objects[i]
        fields = OBJECT_PATH_FIELDS[kind]
        if parts[2] not in fields:
            raise SceneError(f"{path}: a {kind} has fields {', '.join(fields)}")
        return _STATIC_WHERE[f"{kind}.{parts[2]}"], (k,)
    if head == "cameras" and len(parts) == 3 and parts[2] in ("eye", "look_at", "up", "fov"):
        i = scene.camera_index(parts[1] if not parts[1].isdigit() else int(parts[1]))
        return _camera_where(i, parts[2]), ()
    raise SceneError(
        f"unknown parameter path {path!r}: expected materials.NAME.FIELD, lights.I.color, "
        "lights.I.position, ambient.color, medium.eta, medium.T, background, "
        "objects.I.FIELD or cameras.NAME.FIELD"
    )


_LAW_LEAVES = {("n_d",): ("abbe", "n_d"), ("abbe",): ("abbe", "abbe"),
               ("sellmeier", "B"): ("sellmeier", "sellmeier_B"),
               ("sellmeier", "C"): ("sellmeier", "sellmeier_C")}
"""The paths under ``materials.NAME.eta`` of a law's parameters: (law, leaf)."""


def _law_location(scene: Scene, path: str, parts: list[str]):
    """(where, index) of a law's parameter, ``materials.NAME.eta.n_d`` and the like."""
    m = scene.materials.index(parts[1])
    law = scene.materials.law(m)
    known = _LAW_LEAVES.get(tuple(parts[3:]))
    if known is None or known[0] != law:
        have = {"abbe": "eta.n_d and eta.abbe", "sellmeier": "eta.sellmeier.B and "
                "eta.sellmeier.C"}.get(law, "eta")
        what = f"a {law} law" if law in _LAW_NAMES else "not a law of the wavelength"
        raise SceneError(f"{path}: unknown parameter path: the index of material "
                         f"{parts[1]!r} is {what}; its paths are materials.{parts[1]}.{have}")
    leaf = known[1]
    return (lambda s: getattr(s.materials, leaf)), (m,)


_LAW_NAMES = ("abbe", "sellmeier")


def _parse_index(path: str, text: str, count: int) -> int:
    if not text.isdigit() or int(text) >= count:
        raise SceneError(f"{path}: index {text!r} is not in 0..{count - 1}")
    return int(text)


# --------------------------------------------------------------------------- building


def _colour(value: Any, C: int, what: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full((C,), float(arr))
    if arr.shape != (C,):
        raise SceneError(f"{what}: expected a colour of length {C}, got shape {arr.shape}")
    return arr


def _texture(spec: dict[str, Any], C: int, what: str) -> Texture:
    """A :class:`Texture` from ``{"image": path or texels (h, w[, K]), "size": (su, sv)}``:
    a path is read by :func:`diffhall.textures.read_texture`."""
    from .textures import read_texture  # reads images: loaded only for scenes with textures

    image = spec["image"]
    if isinstance(image, str | os.PathLike):
        texels, file = read_texture(image, C, f"{what}.image"), os.fspath(image)
    else:
        texels, file = np.asarray(image, dtype=float), os.fspath(spec.get("file", ""))
        if texels.ndim == 2:
            texels = texels[..., None]
        if texels.ndim != 3 or texels.shape[0] < 1 or texels.shape[1] < 1:
            raise SceneError(f"{what}.image: expected texels of shape (h, w, C), got "
                             f"{texels.shape}")
        if texels.shape[-1] == 1:
            texels = np.broadcast_to(texels, (*texels.shape[:2], C))
        if texels.shape[-1] != C:
            raise SceneError(f"{what}.image: has {texels.shape[-1]} channels, expected 1 "
                             f"or {C}")
    size = np.broadcast_to(np.asarray(spec.get("size", 1.0), dtype=float), (2,))
    return Texture(texels=_array(np.array(texels)), size=_array(np.array(size)), file=file)


def make_camera(
    eye: Sequence[float],
    look_at: Sequence[float],
    fov: float,
    width: int,
    height: int,
    *,
    up: Sequence[float] = (0.0, 1.0, 0.0),
    name: str = "default",
) -> Camera:
    """A :class:`Camera` from plain numbers."""
    return Camera(
        eye=_array(eye), look_at=_array(look_at), up=_array(up), fov=_array(fov),
        width=int(width), height=int(height), name=name,
    )


def make_scene(
    *,
    cameras: Camera | Sequence[Camera],
    materials: dict[str, dict[str, Any]],
    objects: Sequence[dict[str, Any]],
    lights: Sequence[dict[str, Any]] = (),
    ambient: Any = 0.0,
    background: Any = 0.0,
    medium_eta: float = 1.0,
    medium_T: Any = 1.0,
    depth: int = 3,
    spp: int = 1,
    n_channels: int | None = None,
    wavelengths: Sequence[float] | None = None,
) -> Scene:
    """Build a :class:`Scene` in Python, without a file.

    ``materials`` maps a name to docs/scene_file.md fields (every one optional; ``F_dr`` may be
    ``{"checker": {"colors": [a, b], "size": s, "filter": "box" or "none"}}``; ``F_dr``,
    ``F_sr`` and ``F_st`` may be ``{"image": PATH or texels (h, w, C), "size": (su, sv)}``;
    ``fresnel`` is one of :data:`FRESNEL_MODES`). ``objects`` are dicts with
    ``type`` ``"sphere"`` (``center``, ``radius``) or ``"plane"`` (``point``, ``normal``,
    optional ``u_axis``) and ``material``. ``lights`` are dicts with ``position``
    (x, y, z, w) and ``color``. Colours may be scalars, broadcast to ``n_channels``
    (default: one per wavelength, else 3); ``background`` may be ``{"image": PATH or
    texels, "rotate": degrees}``, an environment map. ``wavelengths`` (nm, one per
    channel; for three channels R, G, B at :data:`diffhall.metals.RGB_WAVELENGTHS_NM`
    when not given) are where laws of the wavelength are evaluated. A material's
    ``eta`` may be a number, a colour (one index per channel), ``{"n_d": ..., "abbe":
    ...}``, ``{"sellmeier": {"B": [3], "C": [3]}}`` or a name of
    :data:`diffhall.dispersion.GLASSES` (docs/model.md's dispersion).
    """
    C = int(n_channels) if n_channels is not None else \
        len(wavelengths) if wavelengths is not None else 3
    if isinstance(cameras, Camera):
        cameras = (cameras,)
    objects = list(objects)
    meshes = {i: _mesh(obj, f"objects.{i}") for i, obj in enumerate(objects)
              if obj.get("type") == "mesh"}
    # a mesh file's own materials, where the scene does not define them
    materials = dict(materials)
    for mesh in meshes.values():
        for name, spec in mesh["file_materials"].items():
            materials.setdefault(name, spec)
    names = tuple(materials)
    cols: dict[str, list] = {f: [] for f in MATERIAL_FIELDS}
    checker_size, checker, checker_box, dielectric, hall = [], [], [], [], []
    conductor, eta_channels, kappa, laws = [], [], [], []
    if wavelengths is not None:
        try:
            wavelengths = check_wavelengths(wavelengths, C)
        except ValueError as err:
            raise SceneError(f"render.wavelengths: {err}") from None
    textures: list[Texture] = []
    images: dict[str, list[int]] = {f: [] for f in IMAGE_FIELDS}

    def colour_or_image(value: Any, field: str, name: str) -> np.ndarray:
        """The colour of a plain field, or an image texture's mean colour (what the
        per-object tables hold; hits look the image up)."""
        if isinstance(value, dict) and "image" in value:
            texture = _texture(value, C, f"materials.{name}.{field}")
            images[field].append(len(textures))
            textures.append(texture)
            return np.asarray(texture.texels, dtype=float).mean(axis=(0, 1))
        if field in images:
            images[field].append(-1)
        return _colour(value, C, f"materials.{name}.{field}")

    for name in names:
        spec = {**MATERIAL_DEFAULTS, **materials[name]}
        for f in MATERIAL_SCALARS:
            if f == "eta":
                # a conductor's is unused (it transmits nothing); a law's: set below
                cols[f].append(1.0)
                continue
            cols[f].append(float(spec[f]))
        f_dr = spec["F_dr"]
        if isinstance(f_dr, dict) and "checker" in f_dr:
            colors = f_dr["checker"]["colors"]
            cols["F_dr"].append([_colour(c, C, f"materials.{name}.F_dr") for c in colors])
            checker_size.append(float(f_dr["checker"]["size"]))
            checker.append(True)
            mode = f_dr["checker"].get("filter", "box")
            if mode not in CHECKER_FILTERS:
                raise SceneError(f"materials.{name}.F_dr.checker.filter: unknown filter "
                                 f"{mode!r} (expected 'box' or 'none')")
            checker_box.append(mode == "box")
            images["F_dr"].append(-1)
        else:
            c = colour_or_image(f_dr, "F_dr", name)
            cols["F_dr"].append([c, c])
            checker_size.append(1.0)
            checker.append(False)
            checker_box.append(False)
        for f in ("F_sr", "F_st"):
            cols[f].append(colour_or_image(spec[f], f, name))
        cols["T"].append(_colour(spec["T"], C, f"materials.{name}.T"))
        mode = spec.get("fresnel", "constant")
        if mode not in FRESNEL_MODES:
            raise SceneError(f"materials.{name}.fresnel: unknown mode {mode!r}")
        dielectric.append(mode == "dielectric")
        hall.append(mode == "hall")
        conductor.append(mode == "conductor")
        if mode == "conductor":
            n_c, k_c = conductor_index(spec, C, name, wavelengths)
            law = dict(eta_law="scalar")
        else:
            if "kappa" in spec:
                raise SceneError(f"materials.{name}.kappa: only a conductor "
                                 "(fresnel = \"conductor\") has kappa")
            try:
                law = law_values(spec["eta"], C)
            except ValueError as err:
                raise SceneError(f"materials.{name}.eta: {err}") from None
            cols["eta"][-1] = law["eta"]
            n_c, k_c = law["eta_channels"], np.zeros(C)
        eta_channels.append(n_c)
        kappa.append(k_c)
        laws.append(law)

    def mat_index(obj, i):
        try:
            return names.index(obj["material"])
        except ValueError:
            raise SceneError(
                f"objects.{i}.material: unknown material {obj['material']!r}"
            ) from None

    sph_c, sph_r, sph_m, pl_p, pl_n, pl_u, pl_m, order = [], [], [], [], [], [], [], []
    tri_v, tri_n, tri_m, tri_smooth, tri_counts, tri_sources = [], [], [], [], [], []
    tri_place: dict[str, list] = {"translate": [], "scale": [], "rotate": []}
    for i, obj in enumerate(objects):
        if obj["type"] == "sphere":
            order.append(("sphere", len(sph_r)))
            sph_c.append(obj["center"])
            sph_r.append(obj["radius"])
            sph_m.append(mat_index(obj, i))
        elif obj["type"] == "plane":
            order.append(("plane", len(pl_m)))
            pl_p.append(obj["point"])
            pl_n.append(obj["normal"])
            pl_u.append(obj.get("u_axis") if obj.get("u_axis") is not None
                        else plane_u_axis(obj["normal"]))
            pl_m.append(mat_index(obj, i))
        elif obj["type"] == "mesh":
            mesh = meshes[i]
            order.append(("mesh", len(tri_counts)))
            face_names = mesh["face_materials"]
            used = sorted(set(face_names))
            index = {name: mat_index({"material": name}, i) for name in used}
            for name in used:
                m = index[name]
                if any(images[f][m] >= 0 for f in IMAGE_FIELDS):
                    raise SceneError(f"objects.{i}: material {name!r} has an image texture; "
                                     "meshes carry no texture coordinates (not supported)")
                if cols["k_st"][m] > 0 and not mesh["closed"]:
                    raise SceneError(f"objects.{i}: the mesh is not closed, and its material "
                                     f"{name!r} transmits (k_st > 0): a transparent mesh must "
                                     "enclose its inside")
            tri_v.append(mesh["vertices"][mesh["faces"]])
            tri_n.append(mesh["normals"][mesh["faces"]])
            for key in tri_place:
                tri_place[key].append(mesh["placement"][key])
            tri_m += [index[name] for name in face_names]
            tri_smooth.append(bool(mesh["smooth"]))
            tri_counts.append(len(mesh["faces"]))
            tri_sources.append(mesh["source"])
        else:
            raise SceneError(f"objects.{i}.type: unknown object type {obj['type']!r}")

    law_names = tuple(law["eta_law"] for law in laws)
    if wavelengths is None and C != 3 and any(law in ("abbe", "sellmeier") for law in law_names):
        m = next(i for i, law in enumerate(law_names) if law in ("abbe", "sellmeier"))
        raise SceneError(f"materials.{names[m]}.eta: a law of the wavelength needs the "
                         f"channels' wavelengths: give [render] wavelengths ({C} of them)")
    uses_laws = any(law in ("abbe", "sellmeier") for law in law_names)

    placeholders = dict(n_d=1.0, abbe=1.0, sellmeier_B=np.zeros(3), sellmeier_C=np.zeros(3))

    def law_leaf(field: str, shape: tuple) -> Array | None:
        """A law's field for every material (placeholders where unused), if any law has
        one."""
        if not uses_laws:
            return None
        return _array(np.asarray([law.get(field, placeholders[field]) for law in laws],
                                 dtype=float).reshape(-1, *shape))

    environment = None
    if isinstance(background, dict):
        env = _texture({**background, "size": 1.0}, C, "render.background")
        environment = Environment(texels=env.texels,
                                  rotate=_array(float(background.get("rotate", 0.0))),
                                  file=env.file)
    M = len(names)
    light_pos = np.asarray([lt["position"] for lt in lights], dtype=float).reshape(-1, 4)
    light_col = np.asarray(
        [_colour(lt["color"], C, f"lights.{i}.color") for i, lt in enumerate(lights)], dtype=float
    ).reshape(-1, C)
    return Scene(
        cameras=tuple(cameras),
        lights=Lights(position=_array(light_pos), color=_array(light_col)),
        materials=Materials(
            **{f: _array(np.asarray(cols[f], dtype=float).reshape(M)) for f in MATERIAL_SCALARS},
            F_dr=_array(np.asarray(cols["F_dr"], dtype=float).reshape(M, 2, C)),
            checker_size=_array(np.asarray(checker_size, dtype=float).reshape(M)),
            **{f: _array(np.asarray(cols[f], dtype=float).reshape(M, C))
               for f in ("F_sr", "F_st", "T")},
            names=names,
            checker=tuple(checker),
            dielectric=tuple(dielectric),
            hall=tuple(hall),
            conductor=tuple(conductor),
            eta_channels=_array(np.asarray(eta_channels, dtype=float).reshape(M, C)),
            kappa=_array(np.asarray(kappa, dtype=float).reshape(M, C)),
            checker_box=tuple(checker_box),
            **{f"{f}_image": tuple(images[f]) for f in IMAGE_FIELDS},
            eta_law=law_names if any(law != "scalar" for law in law_names) else (),
            n_d=law_leaf("n_d", ()), abbe=law_leaf("abbe", ()),
            sellmeier_B=law_leaf("sellmeier_B", (3,)), sellmeier_C=law_leaf("sellmeier_C", (3,)),
        ),
        spheres=Spheres(
            center=_array(np.asarray(sph_c, dtype=float).reshape(-1, 3)),
            radius=_array(np.asarray(sph_r, dtype=float).reshape(-1)),
            material=tuple(sph_m),
            hierarchy=(_sphere_hierarchy(sph_c, sph_r)
                       if len(sph_m) >= bvh.min_primitives("spheres") else None),
        ),
        planes=Planes(
            point=_array(np.asarray(pl_p, dtype=float).reshape(-1, 3)),
            normal=_array(np.asarray(pl_n, dtype=float).reshape(-1, 3)),
            material=tuple(pl_m),
            u_axis=_array(np.asarray(pl_u, dtype=float).reshape(-1, 3)),
        ),
        medium=Medium(eta=_array(float(medium_eta)), T=_array(_colour(medium_T, C, "medium.T"))),
        ambient=_array(_colour(ambient, C, "ambient.color")),
        background=_array(_colour(0.0 if environment is not None else background, C,
                                  "render.background")),
        depth=int(depth),
        spp=int(spp),
        objects=tuple(order),
        textures=tuple(textures),
        environment=environment,
        triangles=None if not tri_counts else _with_hierarchy(Triangles(
            vertices=_array(np.concatenate(tri_v).reshape(-1, 3, 3)),
            normals=_array(np.concatenate(tri_n).reshape(-1, 3, 3)),
            material=tuple(tri_m), smooth=tuple(tri_smooth), counts=tuple(tri_counts),
            sources=tuple(tri_sources),
            **{k: _array(np.asarray(v, dtype=float).reshape(-1, 3))
               for k, v in tri_place.items()})),
        wavelengths=None if wavelengths is None else _array(np.asarray(wavelengths, float)),
    )


def _with_hierarchy(triangles: Triangles) -> Triangles:
    """The triangles with their hierarchy, built from where they are placed, where
    there are enough of them to be searched so."""
    if len(triangles.material) < bvh.min_primitives("triangles"):
        return triangles
    return dataclasses.replace(triangles, hierarchy=_triangle_hierarchy(triangles))


def _triangle_hierarchy(triangles: Triangles) -> bvh.Hierarchy:
    """The triangles' hierarchy, built from the boxes of where they are placed."""
    corners = np.asarray(triangles.placed_vertices(), dtype=float)
    return bvh.build(corners.mean(axis=1), corners.min(axis=1), corners.max(axis=1))


def _sphere_hierarchy(centres, radii) -> bvh.Hierarchy:
    """The spheres' hierarchy, built from their boxes."""
    c = np.asarray(centres, dtype=float).reshape(-1, 3)
    r = np.abs(np.asarray(radii, dtype=float).reshape(-1, 1))
    return bvh.build(c, c - r, c + r)


_WARNED: set[str] = set()


def _warn_once(message: str) -> None:
    """A mesh file's warning on stderr, once per process (docs/scene_file.md)."""
    if message not in _WARNED:
        _WARNED.add(message)
        print(f"diffhall: warning: {message}", file=sys.stderr)


MESH_FIELDS = ("file", "vertices", "faces", "normals", "material", "translate", "scale",
               "rotate", "smooth")
"""What a mesh object may give (docs/scene_file.md): a ``file`` (OBJ) or ``vertices``
and ``faces`` arrays, and its placement."""


def _mesh(obj: Mapping[str, Any], where: str) -> dict[str, Any]:
    """A mesh object's triangles in world space: vertices, faces, corner normals, each
    face's material name, whether it is closed, and its file's materials."""
    from . import mesh_file

    unknown = sorted(set(obj) - {"type", *MESH_FIELDS})
    if unknown:
        raise SceneError(f"{where}: unknown field {unknown[0]!r} of a mesh (known: "
                         f"{', '.join(MESH_FIELDS)})")
    file_materials: dict[str, dict] = {}
    if "file" in obj:
        data = mesh_file.load_obj(obj["file"])
        for message in data.warnings:
            _warn_once(message)
        vertices, faces, normals = data.vertices, data.faces, data.normals
        names = [data.material_names[m] if m >= 0 else None for m in data.face_material]
        file_materials = data.materials
    elif "vertices" in obj and "faces" in obj:
        vertices = np.asarray(obj["vertices"], dtype=float).reshape(-1, 3)
        faces = np.asarray(obj["faces"]).reshape(-1, 3)
        if not np.issubdtype(faces.dtype, np.integer) or faces.size == 0 or \
                faces.min() < 0 or faces.max() >= len(vertices):
            raise SceneError(f"{where}.faces: expected (F, 3) indices into the {len(vertices)} "
                             "vertices")
        normals = None if obj.get("normals") is None else \
            np.asarray(obj["normals"], dtype=float).reshape(-1, 3)
        names = [None] * len(faces)
    else:
        raise SceneError(f"{where}: a mesh needs a file (OBJ), or vertices and faces")
    if not np.all(np.isfinite(vertices)):
        raise SceneError(f"{where}: a vertex is not finite")
    if "material" in obj:
        names = [obj["material"]] * len(faces)
    elif any(n is None for n in names):
        raise SceneError(f"{where}.material: missing: the mesh has faces without a usemtl "
                         "material")
    placement = dict(translate=obj.get("translate", [0.0, 0.0, 0.0]),
                     scale=obj.get("scale", 1.0), rotate=obj.get("rotate", [0.0, 0.0, 0.0]))
    smooth = bool(obj.get("smooth", False))
    if smooth and normals is None:
        normals = mesh_file.vertex_normals(vertices, faces)
    # placed in the traced program (Triangles.placed_vertices): the placement is a
    # parameter; a mirroring scale's reversed winding is structure, decided here
    placement = {k: np.broadcast_to(np.asarray(v, float), (3,)).copy()
                 for k, v in placement.items()}
    if not np.all(np.isfinite(np.concatenate(list(placement.values())))) or \
            np.any(placement["scale"] == 0.0):
        raise SceneError(f"{where}: a mesh's translate, scale and rotate must be finite and "
                         f"its scale non-zero, got scale {placement['scale'].tolist()}")
    if mesh_file.reverses_winding(placement["scale"]):
        faces = faces[:, ::-1]
    if normals is None:
        normals = np.zeros_like(vertices)
    source = ()
    if "file" in obj:
        source = tuple(sorted({"file": str(obj["file"]), "smooth": smooth,
                               "material": obj.get("material")}.items()))
    return dict(vertices=np.asarray(vertices, dtype=float),
                faces=np.asarray(faces, dtype=np.int64), normals=normals,
                face_materials=names, closed=mesh_file.is_closed(faces), smooth=smooth,
                file_materials=file_materials, source=source, placement=placement)
