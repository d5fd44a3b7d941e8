"""Command-line options that several commands share, defined without importing JAX
(so that ``diffhall --help`` stays quick): the cache switch and the options of
:mod:`diffhall.sharding`'s multi-process runs."""

from __future__ import annotations

import argparse
from typing import Any

COORDINATOR_ENV = "JAX_COORDINATOR_ADDRESS"
NUM_PROCESSES_ENV = "JAX_NUM_PROCESSES"
PROCESS_ID_ENV = "JAX_PROCESS_ID"

INT32_MAX = 2**31 - 1
"""The largest count the compiled programs hold (indices and step counters are 32-bit)."""

DEFAULT_TIMEOUT = 300
"""Seconds a process waits for the coordinator and the others (the processes of a job
may start minutes apart)."""


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not 0 < value <= 86400:
        raise argparse.ArgumentTypeError(f"expected seconds from 0 to 86400, got {text}")
    return value


def add_force_argument(parser: Any) -> None:
    """``--force``: go ahead where the estimate says the run exceeds this machine."""
    parser.add_argument("--force", action="store_true",
                        help="run even where the estimated memory or time exceeds this "
                             "machine's (see docs/robustness.md)")


def add_cache_argument(parser: Any, *, in_command: bool = False) -> None:
    """``--no-cache``: compile everything afresh, neither reading nor writing the
    persistent compilation cache (docs/cache.md). ``in_command``: on a command's own
    parser, where it must not reset the main parser's value when left out."""
    parser.add_argument(
        "--no-cache", action="store_true",
        default=argparse.SUPPRESS if in_command else False,
        help="do not use the compilation cache (docs/cache.md; also DIFFHALL_CACHE=0)")


def add_distributed_arguments(parser: Any) -> None:
    """``--distributed`` and the process options, for an argparse (sub)parser."""
    group = parser.add_argument_group(
        "scaling out",
        "With --distributed the pixels of every image are split over all the devices "
        "JAX sees. Several processes (one per host, or several on one machine) are "
        "joined with jax.distributed when a coordinator or process count is given "
        f"(options, or {COORDINATOR_ENV}, {NUM_PROCESSES_ENV}, {PROCESS_ID_ENV}) or "
        "the run is a SLURM step or under mpirun; run the same command in every "
        "process. Only process 0 writes output files.",
    )
    group.add_argument("--distributed", action="store_true",
                       help="split the work over all devices (and processes)")
    group.add_argument("--coordinator", metavar="HOST:PORT",
                       help=f"process 0's address (default: ${COORDINATOR_ENV} or the "
                            "cluster's)")
    group.add_argument("--num-processes", metavar="N", type=int,
                       help=f"how many processes take part (default: ${NUM_PROCESSES_ENV} "
                            "or the cluster's)")
    group.add_argument("--process-id", metavar="I", type=int,
                       help=f"this process's id, 0 to N-1 (default: ${PROCESS_ID_ENV} or "
                            "the cluster's)")
    group.add_argument("--coordinator-timeout", metavar="SECONDS", type=_seconds,
                       default=DEFAULT_TIMEOUT,
                       help="how long to wait for the coordinator and the other processes "
                            f"(default: {DEFAULT_TIMEOUT})")


