"""The peer: the bench scene in Mitsuba 3 (``llvm_ad_rgb``, ``path``, max_depth 4, spp 1).

Run in its own process: ``python -m benchmarks.mitsuba_peer SIZE``; prints one JSON
object on its last line. Without Mitsuba it prints ``{"skipped": REASON}`` and exits 0.

The same geometry, lights and camera as ``data/scenes/bench.toml``; materials are
Mitsuba's nearest equivalents (diffuse, plastic, dielectric, conductor, a
checkerboard floor on a large rectangle). ``forward_s`` is ``mi.render`` evaluated;
``forward_backward_s`` renders with the diffuse sphere's reflectance differentiable
and back-propagates an MSE loss to it. Times are medians after a warm-up (which
also compiles Dr.Jit's kernels; it is reported as ``first_s``).

Mitsuba's CPU backend needs LLVM >= 16 (with 14/15 Dr.Jit fails with "Cannot select
fminimum"): point ``DRJIT_LIBLLVM_PATH`` at e.g. Debian's ``libLLVM-19.so``. If it is
unset, the usual Debian/Ubuntu locations are tried.
"""

from __future__ import annotations

import glob
import json
import os
import statistics
import sys
import time

MAX_DEPTH = 4
# Upper bound on ray queries per pixel of Mitsuba's path tracer at max_depth 4: up to
# 4 path segments (the camera ray and 3 BSDF-sampled rays) and one emitter
# (shadow) ray at each of the first 3 vertices. Paths stop early on misses.
MITSUBA_QUERIES_PER_SAMPLE = 4 + 3


def _find_libllvm() -> str | None:
    for pattern in ("/usr/lib/x86_64-linux-gnu/libLLVM-1[6-9]*.so*",
                    "/usr/lib/x86_64-linux-gnu/libLLVM-2*.so*",
                    "/usr/lib/llvm-1[6-9]/lib/libLLVM*.so*", "/usr/lib/llvm-2*/lib/libLLVM*.so*"):
        hits = sorted(glob.glob(pattern))
        if hits:
            return hits[-1]
    return None


def bench_dict(scene, size: int) -> dict:
    """A Mitsuba scene dict from a diffhall bench Scene (first camera, size x size)."""
    import mitsuba as mi
    import numpy as np

    cam = scene.cameras[0]
    T = mi.ScalarTransform4f
    m = scene.materials

    def rgb(x):
        return {"type": "rgb", "value": [float(v) for v in np.asarray(x)]}

    def bsdf(i: int) -> dict:
        name = m.names[i]
        F_dr = np.asarray(m.F_dr[i]) * float(m.k_dr[i])
        if m.checker[i]:
            s = 1.0 / float(m.checker_size[i])
            return {"type": "diffuse", "reflectance": {
                "type": "checkerboard", "color0": rgb(F_dr[0]), "color1": rgb(F_dr[1]),
                "to_uv": mi.ScalarTransform4f().scale([s, s, 1.0])}}
        if name == "glass" or float(m.k_st[i]) > 0.5:
            return {"type": "dielectric", "int_ior": float(m.eta[i])}
        if name == "mirror" or float(m.k_sr[i]) > 0.8:
            return {"type": "conductor", "material": "none"}
        if float(m.k_sr[i]) > 0:
            return {"type": "plastic", "diffuse_reflectance": rgb(F_dr[0])}
        return {"type": "diffuse", "reflectance": rgb(F_dr[0])}

    d: dict = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": MAX_DEPTH},
        "sensor": {
            "type": "perspective", "fov": float(cam.fov), "fov_axis": "y",
            "to_world": T().look_at(origin=[float(v) for v in cam.eye],
                                    target=[float(v) for v in cam.look_at],
                                    up=[float(v) for v in cam.up]),
            "film": {"type": "hdrfilm", "width": size, "height": size,
                     "rfilter": {"type": "box"}, "pixel_format": "rgb"},
            "sampler": {"type": "independent", "sample_count": 1},
        },
    }
    for j, (kind, k) in enumerate(scene.objects):
        if kind == "sphere":
            mat = scene.spheres.material[k]
            d[f"{m.names[mat]}_sphere_{j}"] = {
                "type": "sphere", "center": [float(v) for v in scene.spheres.center[k]],
                "radius": float(scene.spheres.radius[k]), "bsdf": bsdf(mat)}
        else:
            mat = scene.planes.material[k]
            p = [float(v) for v in scene.planes.point[k]]
            d[f"{m.names[mat]}_plane_{j}"] = {
                "type": "rectangle", "bsdf": bsdf(mat),
                # the rectangle's normal is +z: turned to +y for a y-up floor
                "to_world": T().translate(p).rotate([1, 0, 0], -90).scale([50, 50, 1])}
    for j in range(scene.lights.color.shape[0]):
        pos = np.asarray(scene.lights.position[j])
        d[f"light{j}"] = {"type": "point", "position": [float(v) for v in pos[:3]],
                          "intensity": rgb(scene.lights.color[j])}
    return d


def run(size: int, repeats: int) -> dict:
    if "DRJIT_LIBLLVM_PATH" not in os.environ:
        lib = _find_libllvm()
        if lib:
            os.environ["DRJIT_LIBLLVM_PATH"] = lib
    try:
        import drjit as dr
        import mitsuba as mi

        mi.set_variant("llvm_ad_rgb")
    except Exception as e:  # noqa: BLE001 (any import or backend failure means: skip)
        return {"skipped": f"Mitsuba 3 llvm_ad_rgb unavailable ({type(e).__name__}: {e})"}

    from .cases import load_bench_scene

    scene = load_bench_scene(size)
    ms = mi.load_dict(bench_dict(scene, size))
    key = next(k for k in mi.traverse(ms).keys()
               if k.startswith("diffuse_sphere") and k.endswith("bsdf.reflectance.value"))

    def forward():
        img = mi.render(ms, spp=1, seed=0)
        dr.eval(img)
        dr.sync_thread()
        return img

    t = time.perf_counter()
    target = forward()
    first = time.perf_counter() - t
    forward()
    fwd = []
    for _ in range(repeats):
        t = time.perf_counter()
        forward()
        fwd.append(time.perf_counter() - t)

    params = mi.traverse(ms)

    def forward_backward():
        dr.enable_grad(params[key])
        params.update()
        img = mi.render(ms, params, spp=1, seed=0)
        loss = dr.mean(dr.square(img - target), axis=None)
        dr.backward(loss)
        g = dr.grad(params[key])
        dr.eval(g)
        dr.sync_thread()
        return g

    t = time.perf_counter()
    g = forward_backward()
    first_fb = time.perf_counter() - t
    forward_backward()
    fb = []
    for _ in range(repeats):
        t = time.perf_counter()
        forward_backward()
        fb.append(time.perf_counter() - t)
    return dict(
        size=size, variant="llvm_ad_rgb", integrator="path", max_depth=MAX_DEPTH, spp=1,
        mitsuba=mi.__version__, drjit=dr.__version__,
        libllvm=os.environ.get("DRJIT_LIBLLVM_PATH"), differentiated=key,
        first_s=first, forward_times_s=fwd, forward_s=statistics.median(fwd),
        first_forward_backward_s=first_fb, forward_backward_times_s=fb,
        forward_backward_s=statistics.median(fb), grad_finite=bool(dr.all(dr.isfinite(g))),
        queries_per_sample=MITSUBA_QUERIES_PER_SAMPLE,
        ray_queries=size * size * MITSUBA_QUERIES_PER_SAMPLE,
    )


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    size = int(argv[0]) if argv else 256
    repeats = int(argv[1]) if len(argv) > 1 else 5
    print(json.dumps(run(size, repeats)))


if __name__ == "__main__":
    main()
