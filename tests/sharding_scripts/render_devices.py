"""Sharded render vs single-device render, in a process with forced host devices.

Run with ``XLA_FLAGS=--xla_force_host_platform_device_count=4``. Prints one JSON
line of measured differences; the test decides what passes.
"""

from __future__ import annotations

import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import numpy as np  # noqa: E402
from _scenes import searched_scene, two_view_scene  # noqa: E402

import diffhall as dh  # noqa: E402
from diffhall import sharding  # noqa: E402


def max_abs_diff(a, b) -> float:
    return float(np.abs(np.asarray(a) - np.asarray(b)).max())


def main() -> None:
    scene = two_view_scene(depth=1)
    out = {"n_devices": jax.device_count(), "scale": 0.0}
    # front, 12 x 10 over 4: equal tiles, no padding; side, 13 x 7 over 2: padding
    # pixels at the image's end
    for camera, n in (("front", 4), ("side", 2)):
        single = dh.render(scene, camera)
        mesh = sharding.make_mesh(n)
        image = dh.render(scene, camera, mesh=mesh)
        key = f"{camera}/{n}"
        out[f"shape/{key}"] = [list(image.shape), list(single.shape)]
        out[f"image_devices/{key}"] = len(image.sharding.device_set)
        out[f"image_diff/{key}"] = max_abs_diff(image, single)
        out["scale"] = max(out["scale"], float(np.abs(np.asarray(single)).max()))

    # a mesh searched through its hierarchy, in each device's program
    searched = searched_scene()
    out["searched"] = searched.triangles.hierarchy is not None
    out["searched_diff"] = max_abs_diff(dh.render(searched, "front", mesh=sharding.make_mesh(4)),
                                        dh.render(searched, "front"))

    mesh = sharding.make_mesh()
    terms = dh.render_terms(scene, "side", mesh=mesh)
    reference = dh.render_terms(scene, "side")
    out["terms_keys_equal"] = sorted(terms) == sorted(reference)
    out["terms_diff"] = max(max_abs_diff(terms[k], reference[k]) for k in reference)

    # reverse mode through shard_map: the replicated scene's cotangents must be
    # summed over the devices (depth 0: the ray tree is not what is tested here)
    scene = scene.replace(depth=0)

    def loss(s, mesh):
        return (dh.render(s, "front", mesh=mesh) ** 2).sum()

    grad_single = jax.grad(loss)(scene, None)
    grad_sharded = jax.grad(loss)(scene, mesh)
    pairs = list(zip(jax.tree.leaves(grad_sharded), jax.tree.leaves(grad_single), strict=True))
    out["grad_diff"] = max(max_abs_diff(a, b) for a, b in pairs)
    out["grad_scale"] = max(float(np.abs(np.asarray(b)).max()) for _, b in pairs)
    out["grad_finite"] = all(bool(np.all(np.isfinite(np.asarray(a)))) for a, _ in pairs)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
