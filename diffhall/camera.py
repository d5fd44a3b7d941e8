"""Camera rays (SPEC.md §2)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from .safe import safe_normalize
from .scene import Camera


def camera_basis(camera: Camera) -> tuple[Array, Array, Array]:
    """(forward, right, true_up) of the camera."""
    forward = safe_normalize(camera.look_at - camera.eye)
    right = safe_normalize(jnp.cross(forward, camera.up))
    true_up = jnp.cross(right, forward)
    return forward, right, true_up


def primary_directions(camera: Camera, points: Float[Array, "N 2"]) -> Float[Array, "N 3"]:
    """Unit ray directions through image-plane points (px, py)."""
    forward, right, true_up = camera_basis(camera)
    aspect = camera.width / camera.height
    t = jnp.tan(jnp.deg2rad(camera.fov) / 2)
    points = jnp.asarray(points, dtype=camera.eye.dtype)
    sx = (2 * points[:, 0:1] / camera.width - 1) * t * aspect
    sy = (1 - 2 * points[:, 1:2] / camera.height) * t
    return safe_normalize(forward + sx * right + sy * true_up)
