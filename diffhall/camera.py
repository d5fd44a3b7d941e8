"""Camera rays (docs/model.md)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from .safe import safe_normalize
from .scene import Camera
from .vec import Vec3, cross


def camera_basis(camera: Camera) -> tuple[Vec3, Vec3, Vec3]:
    """(forward, right, true_up) of the camera."""
    forward = safe_normalize(Vec3.of(camera.look_at - camera.eye))
    right = safe_normalize(cross(forward, Vec3.of(camera.up)))
    true_up = cross(right, forward)
    return forward, right, true_up


def primary_directions(camera: Camera, px: Float[Array, " N"], py: Float[Array, " N"]) -> Vec3:
    """Unit ray directions through image-plane points (px, py)."""
    forward, right, true_up = camera_basis(camera)
    aspect = camera.width / camera.height
    t = jnp.tan(jnp.deg2rad(camera.fov) / 2)
    sx = (2 * px / camera.width - 1) * t * aspect
    sy = (1 - 2 * py / camera.height) * t
    return safe_normalize(forward + right * sx + true_up * sy)


def pixel_spread(camera: Camera, spp: int) -> Array:
    """The spread angle of a camera ray's cone: the angle one of a pixel's spp samples
    subtends at the image's centre, 2 tan(fov / 2) / (height sqrt(spp)) (docs/model.md)."""
    t = jnp.tan(jnp.deg2rad(camera.fov) / 2)
    return 2.0 * t / (camera.height * round(spp**0.5))
