"""What a render or a fit will need, estimated from its structure before any work, and
the sizes past which a request is refused (docs/robustness.md).

Two kinds of limit:

- hard limits, from the renderer's 32-bit integer indices: pixels per image, rays per
  tile and nodes per ray tree. Past them the result would be wrong, so nothing lets a
  run go ahead.
- estimates of memory and time. The ray tree of depth d has 2^(d+1) - 1 nodes; every
  pixel traces spp samples through it, each carrying C colour channels. From these
  counts (and the tile size) come the memory a run needs at its peak and a lower bound
  on its time. Where the memory exceeds this machine's, or the time bound exceeds
  :data:`TIME_LIMIT`, the run is refused with the numbers; ``--force`` goes ahead.

The estimates are conservative in memory (they round the per-ray working set up) and
optimistic in time (each constant is that of a fast machine): they refuse only what
cannot work, and let through anything that merely takes a while.
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np

from .cli_args import INT32_MAX, add_force_argument  # defined where the command line finds it
from .scene import InputError, Scene

TILE_SIZE = 4096  # diffhall.render.DEFAULT_TILE_SIZE, kept here so no JAX is imported
LANES = 16  # diffhall.render.LANES
MAX_DEPTH = 30  # 2^(d+1) - 1 nodes must be a 32-bit index
TIME_LIMIT = 24 * 3600.0
"""Seconds: a run whose time, at the least, exceeds a day is refused without --force."""

# The per-ray working set of one tile, in floats, measured from XLA's memory analysis
# of the compiled render (temp bytes per ray), rounded up: a base, per colour channel,
# and per channel and stack slot (the tree's stack holds depth + 2 records).
_BASE_FLOATS = 80
_FLOATS_PER_CHANNEL = 16
_FLOATS_PER_CHANNEL_SLOT = 4
_FLOATS_PER_THING = 4  # per object and light
_BYTES_PER_NODE = 800  # the tree's schedule: Python lists and NumPy arrays, then the device's
_BYTES_PER_IMAGE_VALUE = 48  # the image on device and host, and the encoding of a PNG
_BASELINE = 512 * 2**20  # the process itself: Python, JAX, XLA
# Lower bounds on time, seconds, each that of a fast machine.
_COMPILE_PER_CHANNEL = 0.2  # the compiled program holds each colour channel's arithmetic
_PER_RAY_NODE = 1e-9  # one ray through one node of its tree
_PER_SCAN_STEP = 1e-6  # one node of the tree for one tile: the loop's own overhead
_PER_SCHEDULE_NODE = 1e-6  # building the schedule, in Python


class Estimate(NamedTuple):
    """What a run needs: peak memory (bytes), a lower bound on time (seconds), and the
    structure they come from, for the message."""

    memory: float
    seconds: float
    why: str


# ------------------------------------------------------------------------ machine


def machine_memory() -> int:
    """The memory this process may use, in bytes: the machine's, or less where a
    container (cgroup) or ``ulimit -v`` sets a lower limit."""
    limits = []
    try:
        limits.append(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        pass
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_AS)
        if soft not in (resource.RLIM_INFINITY, -1) and soft > 0:
            limits.append(soft)
    except (ImportError, OSError, ValueError):
        pass
    for name in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(name) as f:
                text = f.read().strip()
        except OSError:
            continue
        if text.isdigit() and int(text) < 2**60:
            limits.append(int(text))
    return min(limits) if limits else 2**40


# -------------------------------------------------------------------------- counts


def tree_nodes(depth: int) -> float:
    """2^(depth+1) - 1, the nodes of a full ray tree, as a float (inf when huge)."""
    return math.inf if depth > 1000 else 2.0 ** (depth + 1) - 1


def _tile_pixels(n_pixels: int) -> int:
    return -(-min(TILE_SIZE, n_pixels) // LANES) * LANES


def check_structure(scene: Scene, cameras: Sequence[int] | None = None) -> None:
    """Refuse (:class:`InputError`) what the renderer's 32-bit indices cannot hold."""
    if scene.depth > MAX_DEPTH:
        raise InputError(f"depth {scene.depth}: the ray tree has 2^{scene.depth + 1} - 1 "
                         f"nodes; at most depth {MAX_DEPTH} (node indices are 32-bit)")
    for i in range(len(scene.cameras)) if cameras is None else cameras:
        cam = scene.cameras[i]
        pixels = cam.width * cam.height
        if pixels + TILE_SIZE > INT32_MAX:
            raise InputError(
                f"camera {cam.name!r}: {cam.width}x{cam.height} = {pixels} pixels; at most "
                f"{INT32_MAX - TILE_SIZE} (pixel indices are 32-bit)")
        rays = _tile_pixels(pixels) * scene.spp
        if rays > INT32_MAX:
            raise InputError(f"spp {scene.spp}: {rays} rays per tile of {_tile_pixels(pixels)} "
                             f"pixels; at most {INT32_MAX} (ray indices are 32-bit)")


def _ray_bytes(scene: Scene, itemsize: int) -> float:
    C = scene.n_channels
    things = len(scene.objects) + int(scene.lights.color.shape[0])
    floats = (_BASE_FLOATS + _FLOATS_PER_CHANNEL * C + _FLOATS_PER_THING * things
              + _FLOATS_PER_CHANNEL_SLOT * C * (scene.depth + 2))
    return floats * itemsize


def estimate_render(scene: Scene, cameras: Sequence[int], *, tangents: int = 0) -> Estimate:
    """Peak memory and least time of rendering ``cameras`` of ``scene`` one after
    another, each with ``tangents`` forward-mode tangents (a fit's Jacobian: one per
    free coordinate, plus the image itself)."""
    itemsize = np.dtype(scene.ambient.dtype).itemsize
    C = scene.n_channels
    nodes = tree_nodes(scene.depth)
    copies = 1 + tangents
    memory = seconds = 0.0
    for i in cameras:
        cam = scene.cameras[i]
        pixels = cam.width * cam.height
        tile = _tile_pixels(pixels)
        n_tiles = -(-pixels // tile)
        rays = pixels * scene.spp
        memory = max(memory, tile * scene.spp * _ray_bytes(scene, itemsize) * copies
                     + pixels * C * _BYTES_PER_IMAGE_VALUE * copies)
        seconds += copies * rays * _PER_RAY_NODE + n_tiles * nodes * _PER_SCAN_STEP
    memory += nodes * _BYTES_PER_NODE + _BASELINE
    seconds += C * _COMPILE_PER_CHANNEL + nodes * _PER_SCHEDULE_NODE
    cams = [scene.cameras[i] for i in cameras]
    sizes = ", ".join(f"{c.width}x{c.height}" for c in cams)
    why = (f"depth {scene.depth} ({_count(nodes)} ray-tree nodes per sample), {sizes} "
           f"pixels, spp {scene.spp}, C = {C}")
    if tangents:
        why += f", {tangents} free coordinates"
    return Estimate(memory, seconds, why)


# ------------------------------------------------------------------------- refusal


def _count(x: float) -> str:
    return f"{x:.0f}" if x < 1e6 else f"{x:.2g}"


def _bytes(x: float) -> str:
    if not math.isfinite(x):
        return "unbounded"
    for unit, size in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20)):
        if x >= size:
            return f"{x / size:.3g} {unit}"
    return f"{x / 2**20:.2g} MiB"


def _duration(s: float) -> str:
    if not math.isfinite(s):
        return "forever"
    for unit, size in (("years", 365 * 86400), ("days", 86400), ("hours", 3600),
                       ("minutes", 60)):
        if s >= size:
            return f"{s / size:.3g} {unit}"
    return f"{s:.2g} s"


def refuse_if_too_big(estimate: Estimate, *, force: bool, what: str = "this render") -> None:
    """:class:`InputError` with the numbers where ``estimate`` exceeds this machine's
    memory or :data:`TIME_LIMIT`, unless ``force``."""
    if force:
        return
    have = machine_memory()
    problems = []
    if estimate.memory > have:
        problems.append(f"about {_bytes(estimate.memory)} of memory (this machine has "
                        f"{_bytes(have)})")
    if estimate.seconds > TIME_LIMIT:
        problems.append(f"at least {_duration(estimate.seconds)}")
    if problems:
        raise InputError(f"{what} needs {' and '.join(problems)}: {estimate.why}; make it "
                         "smaller, or add --force to run it anyway")


def check_render(scene: Scene, camera: int, *, force: bool = False) -> None:
    """Before ``diffhall render``: the hard limits, then the estimate."""
    check_structure(scene, [camera])
    refuse_if_too_big(estimate_render(scene, [camera]), force=force)


def check_fit(scene: Scene, n_views: int, free: Sequence[str], *, force: bool = False) -> None:
    """Before ``diffhall fit`` with ``n_views`` targets (the largest cameras are assumed)
    and the ``free`` parameter paths: the hard limits, then the estimate of one step,
    the Jacobian by forward mode (one tangent per free coordinate), which a fit takes
    at least once; the Jacobian (pixels x C x coordinates) is kept, in float64."""
    by_size = sorted(range(len(scene.cameras)),
                     key=lambda i: -scene.cameras[i].width * scene.cameras[i].height)
    cameras = by_size[:max(1, min(n_views, len(by_size)))]
    check_structure(scene, cameras)
    coordinates = sum(int(np.size(scene.get(path))) for path in free)
    estimate = estimate_render(scene, cameras, tangents=coordinates)
    values = sum(scene.cameras[i].width * scene.cameras[i].height for i in cameras)
    jacobian = 3 * 8 * values * scene.n_channels * coordinates
    refuse_if_too_big(estimate._replace(memory=estimate.memory + jacobian), force=force,
                      what="this fit")


def check_rendered(image: np.ndarray, scene: Scene) -> None:
    """Refuse to write a render with non-finite pixels: the scene's values overflow
    the compute dtype somewhere (a light of 3e38 times a colour), and an image of
    inf would pass for a result."""
    bad = ~np.isfinite(np.asarray(image))
    if bad.any():
        pixels = int(bad.any(axis=-1).sum()) if bad.ndim == 3 else int(bad.sum())
        name = np.dtype(np.asarray(image).dtype).name
        top = max(float(np.max(np.asarray(scene.lights.color), initial=0.0)),
                  float(np.max(np.asarray(scene.ambient), initial=0.0)),
                  float(np.max(np.asarray(scene.background), initial=0.0)))
        raise InputError(f"the render overflows {name} at {pixels} pixel(s) (the largest "
                         f"light, ambient or background colour is {top:.3g}): scale the "
                         "scene's colours down; nothing written")


def check_fit_result(result: Any) -> None:
    """Refuse to write a fit whose loss is not finite: its renders or targets overflow
    the compute dtype (values near its largest), so nothing it found is a result."""
    if not math.isfinite(float(result.loss)):
        raise InputError(f"the fit's loss is {float(result.loss)} (not finite): the renders "
                         "overflow the compute dtype; scale the lights, colours and "
                         "targets down; nothing written")


# ----------------------------------------------------------------- values and flags


def check_target_values(image: np.ndarray, what: str) -> None:
    """Refuse a target whose values are not finite, or so large that the fit's loss
    (the sum of squared residuals, in the compute dtype) would overflow."""
    import jax.numpy as jnp

    values = np.asarray(image)
    if not np.all(np.isfinite(values)):
        raise InputError(f"{what}: the image has non-finite values (NaN or Inf)")
    dtype = jnp.result_type(float)
    bound = math.sqrt(float(np.finfo(dtype).max) / (4 * max(values.size, 1)))
    top = float(np.max(np.abs(values))) if values.size else 0.0
    if top > bound:
        raise InputError(
            f"{what}: values up to {top:.3g}; the fit's loss (squared residuals summed "
            f"in {np.dtype(dtype).name}) overflows above {bound:.3g}: scale the image "
            "(and the lights) down")


def int_argument(low: int, high: int = INT32_MAX, what: str = "an integer") -> Callable[[str], int]:
    """An argparse ``type``: an integer from ``low`` to ``high``."""
    words = f"{what} from {low} to {high}" if high < INT32_MAX else f"{what} >= {low}"

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {words}, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"expected {words}, got {value}")
        if value > high:
            raise argparse.ArgumentTypeError(
                f"expected {what} from {low} to {high}, got {value}")
        return value

    return parse


__all__ = ["Estimate", "INT32_MAX", "MAX_DEPTH", "TIME_LIMIT", "add_force_argument",
           "check_fit", "check_fit_result", "check_render", "check_rendered",
           "check_structure", "check_target_values", "estimate_render", "int_argument",
           "machine_memory", "refuse_if_too_big", "tree_nodes"]
