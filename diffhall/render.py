"""The public rendering entry points: whole images, split into tiles of pixels.

The pixel axis is a plain batch. It is cut into tiles of ``tile_size`` pixels that
``lax.map`` traces one after another, each under ``jax.checkpoint``: reverse-mode
gradients then keep only one tile's intermediates alive, so their memory does not
grow with the image.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jaxtyping import Array, Float

from . import compiler, fusion_barrier, sharding, traced
from .camera import pixel_spread, primary_directions
from .ray_tree import TERMS, primitives_once, trace_rays
from .scene import Camera, Scene
from .vec import Vec3

DEFAULT_TILE_SIZE = 4096
"""Pixels per tile. Large enough to keep the vector units busy, small enough that
one tile's reverse-mode intermediates stay in the tens of MB."""


LANES = 16
"""Tile sizes are rounded up to a multiple of this many pixels, so that a tile's rays
fill whole vectors (16 float32 lanes at 512 bits, see :mod:`diffhall.compiler`).
XLA:CPU computes the lanes left over at a loop's end with other code, whose rounding
differs (by up to ~1e-5 relative in float32): with whole vectors a pixel's value
does not depend on where in its tile it falls, and tiling changes nothing."""


def tile_pixels(n_pixels: int, tile_size: int) -> int:
    """The pixels per tile for an image of ``n_pixels``: ``tile_size`` (at most the
    image) rounded up to a multiple of :data:`LANES`."""
    return -(-min(tile_size, n_pixels) // LANES) * LANES


def _tile_points(camera: Camera, spp: int, tile: Array, tile_size: int) -> tuple[Array, Array]:
    """Image-plane points (px, py) of the pixels of one tile, sample-major: each of
    shape (spp * tile_size,), sample s of pixel p at s * tile_size + p."""
    k = int(round(spp**0.5))
    offsets = (np.arange(k) + 0.5) / k
    a, b = np.meshgrid(offsets, offsets, indexing="xy")
    dtype = camera.eye.dtype
    # padding pixels past the image's end wrap around; they are cropped afterwards
    pixel = (tile * tile_size + jnp.arange(tile_size)) % (camera.width * camera.height)
    column = (pixel % camera.width).astype(dtype)
    row = (pixel // camera.width).astype(dtype)
    px = column[None, :] + jnp.asarray(a.reshape(-1, 1), dtype)
    py = row[None, :] + jnp.asarray(b.reshape(-1, 1), dtype)
    return px.reshape(-1), py.reshape(-1)


def _terms_flat(
    scene: Scene, camera: Camera, tile_size: int, progress: Callable[[int, int], None] | None,
    mesh: Mesh | None = None, split: bool = True, tiles: Array | None = None,
) -> dict[str, Array]:
    """Per-pixel terms (H * W, C) for one camera, traced tile by tile (over ``mesh``);
    with ``split=False`` only their sum, as ``{"image": ...}``. With ``tiles`` (tile
    indices) only those tiles' pixels, uncropped (len(tiles) * tile pixels, C)."""
    n_pixels = camera.width * camera.height
    tile_size = tile_pixels(n_pixels, tile_size)
    if mesh is not None:
        tile_size = tile_pixels(n_pixels, sharding.sharded_tile_size(n_pixels, tile_size, mesh))
    n_tiles = -(-n_pixels // tile_size)
    spp = scene.spp
    prims = primitives_once(scene)

    @jax.checkpoint
    def one_tile(tile):
        d = primary_directions(camera, *_tile_points(camera, spp, tile, tile_size))
        terms = trace_rays(scene, Vec3.of(camera.eye), d, split=split,
                           spread=pixel_spread(camera, spp), prims=prims)
        # each channel (spp * tile,) -> (tile,): the samples' mean over a leading axis
        return {k: jnp.stack([c.reshape(spp, tile_size).mean(axis=0) for c in v], axis=-1)
                for k, v in terms.items()}

    def body(tile):
        if progress is not None:
            jax.debug.callback(progress, tile + 1, n_tiles)
        return one_tile(tile)

    if tiles is not None:
        out = jax.lax.map(one_tile, tiles)
        return {k: v.reshape(tiles.shape[0] * tile_size, -1) for k, v in out.items()}
    if mesh is not None:
        out = sharding.map_tiles(one_tile, n_tiles, mesh)
        return {k: v.reshape(-1, v.shape[-1])[:n_pixels] for k, v in out.items()}
    if n_tiles == 1:
        out = body(jnp.asarray(0))
        return {k: v[:n_pixels] for k, v in out.items()}
    out = jax.lax.map(body, jnp.arange(n_tiles))
    return {k: v.reshape(n_tiles * tile_size, -1)[:n_pixels] for k, v in out.items()}


@functools.partial(compiler.jit, static_argnames=("camera", "tile_size", "progress", "mesh",
                                                  "forward_mode_only"))
def _render(scene: Scene, camera: int, tile_size: int, progress=None, mesh=None,
            forward_mode_only: bool = False) -> Array:
    # forward_mode_only: fusion_barrier.is_forward_mode_only() where render was called,
    # which decides how the trace stores tangents: a static argument, so each way has
    # its own compilation
    cam = scene.cameras[camera]
    image = _terms_flat(scene, cam, tile_size, progress, mesh, split=False)["image"]
    return image.reshape(cam.height, cam.width, -1)


@functools.partial(compiler.jit, static_argnames=("camera", "tile_size", "group",
                                                  "forward_mode_only"))
def _render_group(scene: Scene, camera: int, tile_size: int, first: Array, group: int,
                  forward_mode_only: bool = False) -> Array:
    # the pixels (flat) of tiles first .. first + group - 1 (past the last: wrapped)
    cam = scene.cameras[camera]
    return _terms_flat(scene, cam, tile_size, None, split=False,
                       tiles=first + jnp.arange(group))["image"]


PROGRESS_CALLS = 16
"""At most this many ``progress`` calls per image."""


def _render_reporting(scene: Scene, camera: int, tile_size: int,
                      progress: Callable[[int, int], None]) -> Array:
    """The image of :func:`_render`, in groups of tiles run one after another from
    the host, with a ``progress`` call after each: a host callback inside the
    compiled program would keep JAX from storing it in the compilation cache
    (docs/cache.md). Every group is the same compiled program."""
    cam = scene.cameras[camera]
    n_pixels = cam.width * cam.height
    n_tiles = -(-n_pixels // tile_pixels(n_pixels, tile_size))
    group = -(-n_tiles // PROGRESS_CALLS)
    forward_mode_only = fusion_barrier.is_forward_mode_only()
    parts = []
    for first in range(0, n_tiles, group):
        parts.append(_render_group(scene, camera, tile_size, jnp.asarray(first), group,
                                   forward_mode_only))
        jax.block_until_ready(parts[-1])
        progress(min(first + group, n_tiles), n_tiles)
    image = parts[0] if len(parts) == 1 else jnp.concatenate(parts)
    return image[:n_pixels].reshape(cam.height, cam.width, -1)


@functools.partial(compiler.jit, static_argnames=("camera", "tile_size", "mesh"))
def _render_terms(scene: Scene, camera: int, tile_size: int, mesh=None) -> dict[str, Array]:
    cam = scene.cameras[camera]
    terms = _terms_flat(scene, cam, tile_size, None, mesh)
    return {k: v.reshape(cam.height, cam.width, -1) for k, v in terms.items()}


def render(
    scene: Scene,
    camera: str | int | None = None,
    *,
    tile_size: int = DEFAULT_TILE_SIZE,
    progress: Callable[[int, int], None] | None = None,
    mesh: Mesh | None = None,
) -> Float[Array, "H W C"]:
    """Render ``scene`` through ``camera`` (a name or index; the first by default).

    Returns linear radiance of shape (height, width, C) in the scene's float dtype.
    jit-compiled; differentiable with respect to every leaf of ``scene`` in both
    modes. ``progress(done, total)`` is called as tiles finish, if given.
    With ``mesh`` (:func:`diffhall.sharding.make_mesh`) the tiles are split over the
    mesh's devices and the image is a global array sharded over them (no progress
    calls); :func:`diffhall.sharding.to_host` fetches it across processes.
    """
    if mesh is not None:
        progress = None
    index = scene.camera_index(camera)
    concrete = not compiler._staging() and not any(
        isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(scene))
    if progress is not None and concrete:
        return _render_reporting(scene, index, int(tile_size), progress)
    forward_only = fusion_barrier.is_forward_mode_only()
    if concrete and progress is None and mesh is None and traced.active():
        # the command line's: a traced program kept beside the compiled ones
        tile = int(tile_size)
        return traced.call(
            "render", lambda s: _render(s, index, tile, None, None, forward_only), scene,
            static=(index, tile, forward_only),
            compiler_options=compiler.COMPILER_OPTIONS or None)
    return _render(scene, index, int(tile_size), progress, mesh, forward_only)


def render_terms(
    scene: Scene, camera: str | int | None = None, *, tile_size: int = DEFAULT_TILE_SIZE,
    mesh: Mesh | None = None,
) -> dict[str, Float[Array, "H W C"]]:
    """The image split into docs/model.md's six terms at the primary hit.

    Keys are ``diffhall.TERMS`` plus ``"background"`` (the background colour of
    pixels whose camera ray hit nothing); the values sum to :func:`render`.
    ``mesh`` splits the tiles over devices as in :func:`render`.
    """
    return _render_terms(scene, scene.camera_index(camera), int(tile_size), mesh)


__all__ = ["render", "render_terms", "TERMS", "DEFAULT_TILE_SIZE"]
