"""Shared fixtures. The suite renders in float32 (the default users get); tests that
compare with finite differences switch to float64 with ``jax.enable_x64(True)``."""

from __future__ import annotations

import gc
import os
import shutil
import tempfile

import jax
import pytest

# The suite's compilation cache (docs/cache.md) is its own, never the user's: one
# folder per run, made here by the controlling process before it starts the xdist
# workers, which inherit it, as do the CLI tests' subprocesses; all of them share
# what any of them compiled. DIFFHALL_TEST_CACHE_DIR names a folder to keep across
# runs instead (CI can keep it between runs of the same checkout).
if "PYTEST_XDIST_WORKER" not in os.environ:
    _KEEP = os.environ.get("DIFFHALL_TEST_CACHE_DIR")
    os.environ["DIFFHALL_CACHE_DIR"] = _KEEP or tempfile.mkdtemp(prefix="diffhall-test-cache-")
    os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)  # JAX's own would take precedence

import diffhall as dh  # noqa: E402


def pytest_unconfigure(config):
    if not hasattr(config, "workerinput") and not os.environ.get("DIFFHALL_TEST_CACHE_DIR"):
        shutil.rmtree(os.environ["DIFFHALL_CACHE_DIR"], ignore_errors=True)


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_programs():
    """Drops every compiled program after each test file. XLA:CPU maps three memory
    regions per compiled kernel and frees them only with the executable; a worker
    that keeps all its files' programs reaches the kernel's limit on mappings
    (vm.max_map_count, 65,530 by default) and aborts in the middle of a compilation.
    Files rarely share a program, and those that do find it in the suite's
    compilation cache."""
    yield
    jax.clear_caches()
    gc.collect()


def small_scene(width: int = 16, height: int = 16, depth: int = 2) -> dh.Scene:
    """A diffuse sphere, a glass sphere and a checker floor under one point light."""
    return dh.make_scene(
        cameras=dh.make_camera([0.0, 1.0, 6.0], [0.0, 0.0, 0.0], 40.0, width, height),
        materials={
            "red": dict(k_dr=0.7, k_sr=0.3, n=20.0, F_dr=[0.9, 0.2, 0.1]),
            "glass": dict(k_dr=0.05, k_sr=0.1, k_st=0.85, n=50.0, n_t=50.0, eta=1.52,
                          T=[0.9, 0.95, 0.9]),
            "floor": dict(k_dr=0.8, F_dr={"checker": {"colors": [[0.9, 0.9, 0.9],
                                                                [0.2, 0.2, 0.2]],
                                                     "size": 0.7}}),
        },
        objects=[
            dict(type="sphere", center=[-0.8, 0.0, 0.0], radius=0.8, material="red"),
            dict(type="sphere", center=[0.9, 0.0, 0.5], radius=0.7, material="glass"),
            dict(type="plane", point=[0.0, -1.05, 0.0], normal=[0.0, 1.0, 0.0],
                 material="floor"),
        ],
        lights=[dict(position=[4.0, 5.0, 5.0, 1.0], color=[1.0, 1.0, 1.0])],
        ambient=0.1,
        background=[0.05, 0.05, 0.1],
        depth=depth,
    )


@pytest.fixture(scope="session")
def scene() -> dh.Scene:
    return small_scene()
