"""Scaling out with JAX's own machinery: a device mesh, the sharded tile axis, and
``jax.distributed`` wiring for runs over several processes or hosts.

The image's pixels are already cut into tiles (:mod:`diffhall.render`). With a
``jax.sharding.Mesh`` the tile axis is split over all the mesh's devices with
``jax.shard_map``: each device traces its own tiles one after another with the same
per-tile function as the single-device path, and the image comes back as one global
array sharded over the mesh. Nothing here assumes the CPU: the same code runs on
GPUs, one process per host, after :func:`initialize_distributed`.
"""

from __future__ import annotations

import math
import os
import socket
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

# the command-line options live where the command line finds them without JAX
from .cli_args import (
    COORDINATOR_ENV,
    DEFAULT_TIMEOUT,
    NUM_PROCESSES_ENV,
    PROCESS_ID_ENV,
    add_distributed_arguments,
)
from .scene import InputError

PIXEL_AXIS = "pixels"
"""The name of the mesh axis that :func:`make_mesh` splits pixels over."""



def make_mesh(devices: Sequence[jax.Device] | int | None = None) -> Mesh:
    """A one-axis mesh (axis ``"pixels"``) over ``devices``.

    ``devices`` is a list of devices, a count (the first that many of
    ``jax.devices()``), or None for every device of every process. After
    :func:`initialize_distributed`, ``jax.devices()`` holds the devices of all hosts.
    """
    available = jax.devices()
    if devices is None:
        chosen = list(available)
    elif isinstance(devices, int):
        if not 1 <= devices <= len(available):
            raise InputError(f"devices: expected a count from 1 to {len(available)} "
                             f"(the devices JAX sees), got {devices}")
        chosen = list(available[:devices])
    else:
        chosen = list(devices)
        if not chosen:
            raise InputError("devices: expected at least one device, got none")
    return Mesh(np.array(chosen, dtype=object), (PIXEL_AXIS,))


def mesh_size(mesh: Mesh) -> int:
    """The number of devices in ``mesh`` (over all its axes)."""
    return int(math.prod(mesh.shape.values()))


def sharded_tile_size(n_pixels: int, tile_size: int, mesh: Mesh) -> int:
    """Pixels per tile when ``n_pixels`` are split over ``mesh``: at most ``tile_size``,
    and small enough that every device gets at least one tile.

    Tiles are made equal so that, where the device count allows it, the tiles cover
    the image with no padding pixels and every device gets the same number of tiles.
    """
    n_devices = mesh_size(mesh)
    tiles_per_device = -(-n_pixels // (n_devices * tile_size))
    return max(1, -(-n_pixels // (n_devices * tiles_per_device)))


def map_tiles(one_tile: Callable[[jax.Array], Any], n_tiles: int, mesh: Mesh) -> Any:
    """``lax.map(one_tile, arange(n_tiles))``, with the tile axis split over ``mesh``.

    Returns the per-tile outputs stacked along a leading tile axis of length
    ``n_tiles`` rounded up to a multiple of the device count; the extra tiles index
    past the image and wrap around (the caller crops them, as for padding pixels).
    ``one_tile`` may close over traced values (the scene): ``shard_map`` passes them
    to every device whole.
    """
    n_devices = mesh_size(mesh)
    n_padded = -(-n_tiles // n_devices) * n_devices
    tiles_spec = PartitionSpec(mesh.axis_names)

    # check_vma=False: the tracer's scan carries start from constants that the
    # varying-axis checker would want cast by hand inside ray_tree.py; every device
    # runs the same per-pixel code, and gradients of the replicated scene are
    # summed over devices by shard_map's transpose either way (tested against the
    # single-device gradient).
    sharded = jax.shard_map(
        lambda tiles: jax.lax.map(one_tile, tiles),
        mesh=mesh, in_specs=tiles_spec, out_specs=tiles_spec, check_vma=False,
    )
    return sharded(jnp.arange(n_padded))


def replicate(x: Any, mesh: Mesh) -> Any:
    """``x`` (a pytree) with every array leaf replicated over ``mesh``: whole on every
    device. Works inside jit (a sharding constraint) and on concrete arrays."""
    sharding = NamedSharding(mesh, PartitionSpec())

    return jax.tree.map(lambda leaf: jax.device_put(leaf, sharding), x)


def to_host(x: jax.Array) -> np.ndarray:
    """A (possibly multi-process) global array as one NumPy array on this process.

    In a single process this is ``np.asarray``; across processes every process
    gathers the shards it does not hold (a collective: call it on every process).
    """
    if getattr(x, "is_fully_addressable", True):
        return np.asarray(x)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=True))


def _env_int(name: str) -> int | None:
    text = os.environ.get(name)
    if text is None or text.strip() == "":
        return None
    try:
        return int(text)
    except ValueError:
        raise InputError(f"environment variable {name}: expected an integer, "
                         f"got {text!r}") from None


def distributed_settings(
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
) -> dict[str, Any]:
    """The arguments for ``jax.distributed.initialize``: each from its argument, else
    its environment variable (``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``,
    ``JAX_PROCESS_ID``), else left to JAX's cluster auto-detection (SLURM, Open MPI,
    Kubernetes, Cloud TPU), which fills in whatever is still None.
    """
    if coordinator_address is None:
        coordinator_address = os.environ.get(COORDINATOR_ENV) or None
    if num_processes is None:
        num_processes = _env_int(NUM_PROCESSES_ENV)
    if process_id is None:
        process_id = _env_int(PROCESS_ID_ENV)
    if coordinator_address is not None:
        host, sep, port = coordinator_address.rpartition(":")
        if not sep or not host or not port.isdigit():
            raise InputError(f"coordinator address: expected HOST:PORT, "
                             f"got {coordinator_address!r}")
    if num_processes is not None and num_processes < 1:
        raise InputError(f"number of processes: expected an integer >= 1, got {num_processes}")
    if process_id is not None:
        if process_id < 0:
            raise InputError(f"process id: expected an integer >= 0, got {process_id}")
        if num_processes is not None and process_id >= num_processes:
            raise InputError(f"process id: expected 0 to {num_processes - 1} "
                             f"(the number of processes is {num_processes}), got {process_id}")
    return dict(coordinator_address=coordinator_address, num_processes=num_processes,
                process_id=process_id)


def initialize_distributed(
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    *,
    initialization_timeout: float = DEFAULT_TIMEOUT,
) -> None:
    """Join this process to a multi-process JAX run (``jax.distributed.initialize``).

    Call it on every process before any JAX computation; afterwards
    ``jax.devices()`` lists the devices of all processes and :func:`make_mesh` spans
    them. Arguments as in :func:`distributed_settings`. On CPU the processes
    exchange data through JAX's CPU collectives (gloo by default).
    Raises :class:`diffhall.InputError` when the settings are incomplete or wrong, and
    when a process other than 0 gets no answer from the coordinator within
    ``initialization_timeout`` seconds (JAX itself would end the process with a
    crash report, or wait silently).
    """
    settings = distributed_settings(coordinator_address, num_processes, process_id)
    address = settings["coordinator_address"]
    if address is not None and settings["process_id"] not in (None, 0):
        wait_for_coordinator(address, initialization_timeout)
    elif address is not None and settings["process_id"] == 0:
        _check_port_free(address)
    try:
        jax.distributed.initialize(**settings, initialization_timeout=int(
            math.ceil(initialization_timeout)))
    except ValueError as err:  # JAX's word for settings it could not complete
        raise InputError(
            f"distributed setup: {_first_line(err)} (give the coordinator HOST:PORT, the "
            f"number of processes and this process's id, or set {COORDINATOR_ENV}, "
            f"{NUM_PROCESSES_ENV} and {PROCESS_ID_ENV}, or run under SLURM or Open MPI)"
        ) from None


def wait_for_coordinator(address: str, timeout: float) -> None:
    """Return once a TCP connection to ``address`` (HOST:PORT) succeeds; raise
    :class:`diffhall.InputError` naming the address if the host is unknown or nothing
    answers within ``timeout`` seconds."""
    host, _, port = address.rpartition(":")
    host = host.strip("[]")  # an IPv6 address in brackets
    try:
        places = socket.getaddrinfo(host, int(port), type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as err:
        raise InputError(f"coordinator {address}: unknown host {host!r} "
                         f"({getattr(err, 'strerror', None) or err})") from None
    deadline = time.monotonic() + timeout
    while True:
        for family, kind, proto, _, where in places:
            left = deadline - time.monotonic()
            with socket.socket(family, kind, proto) as s:
                s.settimeout(max(0.1, min(2.0, left)))
                try:
                    s.connect(where)
                    return
                except OSError:
                    pass
        if time.monotonic() >= deadline:
            raise InputError(
                f"coordinator {address}: no answer within {timeout:g} s (is process 0 "
                "running there, and the port open? --coordinator-timeout sets the wait)")
        time.sleep(min(0.5, max(0.0, deadline - time.monotonic())))


def _check_port_free(address: str) -> None:
    """Process 0 serves the coordinator on ``address``'s port, on every interface:
    refuse a port another program holds (JAX would end the process with a crash
    report)."""
    port = int(address.rpartition(":")[2])
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("", port))
        except OSError as err:
            raise InputError(f"coordinator {address}: process 0 cannot serve on port "
                             f"{port} ({err.strerror})") from None


def cluster_detected() -> bool:
    """Whether this process runs under a launcher JAX reads its settings from
    (a SLURM step or Open MPI's mpirun)."""
    slurm = ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID",
             "SLURM_LOCALID")
    return all(v in os.environ for v in slurm) or "OMPI_MCA_orte_hnp_uri" in os.environ


def mesh_from_arguments(args: Any) -> Mesh | None:
    """The mesh for a command run with :func:`add_distributed_arguments`' options:
    None without ``--distributed``; otherwise, after joining the other processes
    where there are any, a mesh over every device. Call it before any JAX work."""
    given = {"--coordinator": args.coordinator, "--num-processes": args.num_processes,
             "--process-id": args.process_id}
    if not args.distributed:
        named = [k for k, v in given.items() if v is not None]
        if named:
            raise InputError(f"{', '.join(named)}: only used with --distributed")
        return None
    settings = distributed_settings(args.coordinator, args.num_processes, args.process_id)
    if any(v is not None for v in settings.values()) or cluster_detected():
        initialize_distributed(**settings, initialization_timeout=getattr(
            args, "coordinator_timeout", DEFAULT_TIMEOUT))
    return make_mesh()


def is_writer() -> bool:
    """Whether this process writes output files: process 0 (the only one alone)."""
    return jax.process_index() == 0


def _first_line(err: BaseException) -> str:
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    return lines[0] if lines else type(err).__name__


__all__ = [
    "PIXEL_AXIS",
    "add_distributed_arguments",
    "cluster_detected",
    "distributed_settings",
    "initialize_distributed",
    "is_writer",
    "mesh_from_arguments",
    "make_mesh",
    "map_tiles",
    "mesh_size",
    "replicate",
    "sharded_tile_size",
    "to_host",
    "wait_for_coordinator",
]
