"""Scenes of many objects: ``python -m benchmarks.objects SIZE [--repeats R]``.

Random small spheres (a third of them glass) over a checker floor, and icosphere
meshes on it (plastic and glass), rendered at SIZE², depth 3, spp 1, two lights. For
each scene: ``compile_s``, tracing, lowering and XLA compilation of the render
(``jax.jit(...).lower(...).compile()``), and ``forward_s``, the median wall-clock time
of the compiled render. Prints one JSON object.

Objects are tested by brute force (every ray against every object, as arrays): the
compiled program does not grow with the count, the forward time grows linearly with
it. There is no acceleration structure yet.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import numpy as np

SPHERE_COUNTS = (1, 5, 17, 65, 257)
ICOSPHERE_LEVELS = (2, 3)


def spheres_scene(n: int, size: int, seed: int = 0):

    rng = np.random.default_rng(seed)
    objects = [dict(type="sphere", center=[rng.uniform(-2.5, 2.5), rng.uniform(-0.8, 0.8),
                                           rng.uniform(-2.5, 1.0)],
                    radius=rng.uniform(0.1, 0.3), material=("plastic", "glass", "matte")[k % 3])
               for k in range(n)]
    return _scene(objects, size)


def mesh_scene(level: int, material: str, size: int):
    from diffhall import mesh_shapes

    v, f = mesh_shapes.icosphere(level)
    return _scene([dict(type="mesh", vertices=v, faces=f, material=material, smooth=True)],
                  size)


def _scene(objects: list, size: int):
    import diffhall as dh

    return dh.make_scene(
        cameras=dh.make_camera([0.0, 2.0, 6.0], [0.0, -0.3, 0.0], 45.0, size, size),
        materials={
            "plastic": dict(k_dr=0.6, k_sr=0.35, n=60.0, F_dr=[0.15, 0.45, 0.85]),
            "glass": dict(k_dr=0.02, k_sr=0.1, k_st=0.88, n=200.0, n_t=120.0, eta=1.5),
            "matte": dict(k_dr=0.9, F_dr=[0.85, 0.25, 0.15]),
            "floor": dict(k_dr=0.8, F_dr={"checker": {"colors": [[0.9, 0.9, 0.85],
                                                                [0.25, 0.25, 0.3]],
                                                     "size": 0.8}}),
        },
        objects=[*objects, dict(type="plane", point=[0.0, -1.0, 0.0], normal=[0.0, 1.0, 0.0],
                                material="floor")],
        lights=[dict(position=[4.0, 6.0, 5.0, 1.0], color=[0.9, 0.85, 0.8]),
                dict(position=[-5.0, 4.0, -3.0, 1.0], color=[0.5, 0.55, 0.7])],
        ambient=0.08, background=[0.05, 0.07, 0.12], depth=3)


def time_scene(scene, repeats: int) -> dict:
    import jax

    import diffhall as dh

    t = time.perf_counter()
    fn = jax.jit(lambda s: dh.render(s)).lower(scene).compile()
    compile_s = time.perf_counter() - t
    jax.block_until_ready(fn(scene))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(scene))
        times.append(time.perf_counter() - t)
    return dict(compile_s=round(compile_s, 2), forward_s=round(statistics.median(times), 4))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("size", type=int)
    p.add_argument("--repeats", type=int, default=3)
    a = p.parse_args(argv)
    out = {"size": a.size, "spheres": {}, "icospheres": {}}
    for n in SPHERE_COUNTS:
        out["spheres"][n] = time_scene(spheres_scene(n, a.size), a.repeats)
        print(f"{n} spheres: {out['spheres'][n]}", flush=True)
    for level in ICOSPHERE_LEVELS:
        for material in ("plastic", "glass"):
            key = f"level {level} ({20 * 4 ** level} triangles), {material}"
            out["icospheres"][key] = time_scene(mesh_scene(level, material, a.size), a.repeats)
            print(f"{key}: {out['icospheres'][key]}", flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    main()
