"""The compiled part of diffhall: the hierarchy searches as XLA CPU kernels
(diffhall/_search.cpp). Everything else is in pyproject.toml.

The kernels are built against the XLA FFI headers that jaxlib ships, so jax is a
build requirement. Where no C++ compiler is found, the package installs without them
and searches in JAX (diffhall/bvh.py), with the same results, more slowly."""

import jax.ffi
from setuptools import Extension, setup

search = Extension(
    "diffhall._search",
    sources=["diffhall/_search.cpp"],
    depends=["diffhall/_search_core.h"],
    include_dirs=[jax.ffi.include_dir()],
    language="c++",
    # -ffp-contract=off: the kernels fuse products and sums where XLA's own loops do
    # and nowhere else (their roots must round as the traversal in JAX rounds them;
    # diffhall/_search.cpp)
    extra_compile_args=["-std=c++17", "-O3", "-ffp-contract=off", "-pthread",
                        "-Wno-attributes", "-Wno-return-type"],
    extra_link_args=["-pthread"],
    optional=True,
)

setup(ext_modules=[search])
