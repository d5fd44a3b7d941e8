"""Three-vectors stored as three arrays (structure of arrays).

The renderer keeps every vector of a batch of rays as one array per component,
``Vec3(x, y, z)`` with each of shape (N,) (or any common broadcast shape), rather
than as one (N, 3) array. XLA on the CPU compiles a reduction over a short
trailing axis (every dot product and norm of an (N, 3) layout) into a separate,
slow kernel; with one array per component a dot product is two fused
multiply-adds, and whole chains of vector math fuse into one loop over the rays.

``Vec3`` is a ``NamedTuple``, hence a JAX pytree. Arithmetic is per component;
a scalar factor is an array that broadcasts against each component.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array


class Vec3(NamedTuple):
    """A batch of 3-vectors, one array per component."""

    x: Array  # first component
    y: Array  # second component
    z: Array  # third component

    # a NumPy array on the left of an operator defers to Vec3 instead of reading the
    # tuple as an array of three rows
    __array_ufunc__ = None

    def __add__(self, other: Vec3) -> Vec3:  # type: ignore[override]
        return Vec3(self.x + other.x, self.y + other.y, self.z + other.z)

    def __sub__(self, other: Vec3) -> Vec3:
        return Vec3(self.x - other.x, self.y - other.y, self.z - other.z)

    def __neg__(self) -> Vec3:
        return Vec3(-self.x, -self.y, -self.z)

    def __mul__(self, k) -> Vec3:  # type: ignore[override]
        return Vec3(self.x * k, self.y * k, self.z * k)

    __rmul__ = __mul__  # type: ignore[assignment]

    def __truediv__(self, k) -> Vec3:
        return Vec3(self.x / k, self.y / k, self.z / k)

    @staticmethod
    def of(a: Array) -> Vec3:
        """The vectors of an array with a trailing axis of length 3."""
        a = jnp.asarray(a)
        return Vec3(a[..., 0], a[..., 1], a[..., 2])

    def array(self) -> Array:
        """Back to one array with a trailing axis of length 3."""
        x, y, z = jnp.broadcast_arrays(self.x, self.y, self.z)
        return jnp.stack([x, y, z], axis=-1)


def select(cond: Array, a: Vec3, b: Vec3) -> Vec3:
    """``jnp.where`` per component."""
    return Vec3(jnp.where(cond, a.x, b.x), jnp.where(cond, a.y, b.y), jnp.where(cond, a.z, b.z))


def cross(a: Vec3, b: Vec3) -> Vec3:
    """The cross product a × b."""
    return Vec3(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x)
