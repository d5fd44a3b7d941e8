"""Scenes of many objects: ``python -m benchmarks.objects SIZE [--repeats R]``.

Random small spheres (a third of them glass) over a checker floor, a glass
icosphere mesh (5,120 triangles) and the plastic torus knot (100,000 triangles,
data/meshes/torus_knot.obj) on it, rendered at SIZE², depth 3, spp 1, two lights.
For each scene: ``compile_s``, tracing, lowering and XLA compilation of the render
(``jax.jit(...).lower(...).compile()``, the compilation cache off), and
``forward_s``, the median wall-clock time of the compiled render, as the renderer
chooses (``searched``: whether a kind went through its bounding volume hierarchy,
diffhall/bvh.py), where it is not hopeless the other way (``other``: the hierarchy
built, or left out), and where a kind is searched, searched by the traversals in JAX
instead of diffhall._search's kernels (``in_jax``). Prints one JSON object.

Throughput counts ray queries as ``python -m benchmarks`` does (benchmarks/run.py):
pixels x tree segments (2^(depth + 1) - 1) x (1 + lights) for diffhall, at most
pixels x 7 for Mitsuba 3's path tracer at max_depth 4. ``vs_mitsuba`` is diffhall's
throughput over Mitsuba 3's on the same scene, measured in the same run by
``python -m benchmarks.mitsuba_peer objects`` in a process of its own (``--no-peer``
leaves it out; without Mitsuba, ``mitsuba`` says why it was skipped).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import numpy as np

SPHERE_COUNTS = (1, 64, 256, 1024, 2048)
MESHES = (("icosphere 4 (5,120 triangles), glass", "icosphere", "glass"),
          ("torus knot (100,000 triangles), plastic", "torus_knot", "plastic"))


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


def knot_scene(size: int):
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "data" / "meshes" / "torus_knot.obj"
    return _scene([dict(type="mesh", file=str(path), material="plastic", smooth=True,
                        scale=[0.6, 0.6, 0.6])], size)


def other_way(scene):
    """The scene searched the other way: each kind's hierarchy left out where it has
    one, built where it has none."""
    import dataclasses

    from diffhall import scene as scenes_module

    def flip(group, build):
        if group is None or not len(group.material):
            return group
        return dataclasses.replace(
            group, hierarchy=None if group.hierarchy is not None else build(group))

    # built as scenes build them
    return scene.replace(
        spheres=flip(scene.spheres, lambda s: scenes_module._sphere_hierarchy(s.center,
                                                                               s.radius)),
        triangles=flip(scene.triangles, scenes_module._triangle_hierarchy))


def in_jax(scene):
    """The scene searched by the traversals in JAX instead of diffhall._search's
    kernels (where a kind has a hierarchy)."""
    import dataclasses

    def off(group):
        h = None if group is None else group.hierarchy
        return group if h is None else dataclasses.replace(
            group, hierarchy=dataclasses.replace(h, native=False))

    return scene.replace(spheres=off(scene.spheres), triangles=off(scene.triangles))


def searched(scene) -> dict:
    """Which kinds go through a hierarchy."""
    tri = scene.triangles
    return dict(spheres=scene.spheres.hierarchy is not None,
                triangles=tri is not None and tri.hierarchy is not None)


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


def scenes(size: int, only: str | None = None) -> list:
    """(name, make, both) for each scene: ``make()`` builds it at size²; ``both``: it
    is also timed the other way."""
    out = []
    if only != "meshes":
        out += [(f"{n} spheres", lambda n=n: spheres_scene(n, size), True)
                for n in SPHERE_COUNTS]
    if only != "spheres":
        out += [(MESHES[0][0], lambda: mesh_scene(4, "glass", size), True),
                # by brute force, 100,000 triangles take minutes a render
                (MESHES[1][0], lambda: knot_scene(size), False)]
    return out


def peer(size: int, repeats: int) -> dict:
    """Mitsuba 3's forward times of the same scenes, from its own process."""
    from .run import _subprocess_json

    return _subprocess_json(["benchmarks.mitsuba_peer", "objects", str(size), str(repeats)],
                            timeout=1800)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("size", type=int)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--only", choices=("spheres", "meshes"), default=None)
    p.add_argument("--no-peer", action="store_true", help="leave Mitsuba 3 out")
    a = p.parse_args(argv)
    from .mitsuba_peer import MITSUBA_QUERIES_PER_SAMPLE

    out = {"size": a.size, "scenes": {}}
    if not a.no_peer:
        out["mitsuba"] = peer(a.size, a.repeats)
        print(f"Mitsuba 3: {out['mitsuba']}", flush=True)
    mitsuba = out.get("mitsuba", {}).get("scenes", {})
    for key, make, both in scenes(a.size, a.only):
        scene = make()
        row = dict(searched=searched(scene), **time_scene(scene, a.repeats))
        queries = a.size * a.size * (2 ** (scene.depth + 1) - 1) * (1 + scene.lights.color.shape[0])
        row["mrays_per_s"] = round(queries / row["forward_s"] / 1e6, 2)
        if key in mitsuba:
            theirs = a.size * a.size * MITSUBA_QUERIES_PER_SAMPLE / mitsuba[key]["forward_s"] / 1e6
            row["vs_mitsuba"] = round(row["mrays_per_s"] / theirs, 2)
        if both:
            row["other"] = time_scene(other_way(scene), a.repeats)
        if any(searched(scene).values()):
            row["in_jax"] = time_scene(in_jax(scene), a.repeats)
        out["scenes"][key] = row
        print(f"{key}: {row}", flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    # compile_s is a compilation, not a load from the compilation cache (docs/cache.md)
    os.environ["DIFFHALL_CACHE"] = "0"
    main()
