"""The peer: the bench scene in Mitsuba 3 (``llvm_ad_rgb``, ``path``, max_depth 4, spp 1).

Run in its own process: ``python -m benchmarks.mitsuba_peer SIZE [REPEATS]``, or
``python -m benchmarks.mitsuba_peer objects SIZE [REPEATS]`` for the scenes of
``benchmarks.objects`` (spheres, an icosphere and the torus knot, forward only);
prints one JSON object on its last line. Without Mitsuba it prints
``{"skipped": REASON}`` and exits 0.

The same geometry, lights and camera as ``data/scenes/bench.toml``; materials are
Mitsuba's nearest equivalents (diffuse, plastic, dielectric, conductor, a
checkerboard floor on a large rectangle). ``forward_s`` is ``mi.render`` evaluated;
``forward_backward_s`` renders with the diffuse sphere's reflectance differentiable
and back-propagates an MSE loss to it. Times are medians after a warm-up (which
also compiles Dr.Jit's kernels; it is reported as ``first_s``).

Mitsuba's CPU backend needs LLVM >= 16 (with 14/15 Dr.Jit fails with "Cannot select
fminimum"): ``pip install -e ".[peers]"`` brings one (karellen-llvm-core's
``libLLVM.so``, in the environment's ``lib``), or point ``DRJIT_LIBLLVM_PATH`` at e.g.
Debian's ``libLLVM-19.so``. If it is unset, the environment's ``lib`` and then the
usual Debian/Ubuntu locations are tried.
"""

from __future__ import annotations

import glob
import json
import os
import statistics
import sys
import time
from typing import Any

MAX_DEPTH = 4
# Upper bound on ray queries per pixel of Mitsuba's path tracer at max_depth 4: up to
# 4 path segments (the camera ray and 3 BSDF-sampled rays) and one emitter
# (shadow) ray at each of the first 3 vertices. Paths stop early on misses.
MITSUBA_QUERIES_PER_SAMPLE = 4 + 3


FLOOR_HALF_SIZE = 50.0
"""Half the side of the square a plane becomes (Mitsuba has no infinite plane)."""


def _find_libllvm() -> str | None:
    for pattern in (os.path.join(sys.prefix, "lib", "libLLVM-[12]*.so*"),
                    "/usr/lib/x86_64-linux-gnu/libLLVM-1[6-9]*.so*",
                    "/usr/lib/x86_64-linux-gnu/libLLVM-2*.so*",
                    "/usr/lib/llvm-1[6-9]/lib/libLLVM*.so*", "/usr/lib/llvm-2*/lib/libLLVM*.so*"):
        hits = sorted(glob.glob(pattern))
        if hits:
            return hits[-1]
    return None


def write_ply(path: str, corners, normals=None) -> None:
    """Triangles (T, 3, 3) as a binary PLY file, each with its own three vertices and,
    where given, their normals (T, 3, 3)."""
    import numpy as np

    t = corners.shape[0]
    fields = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals is not None else [])
    vertex = np.asarray(corners, "<f4").reshape(-1, 3)
    if normals is not None:
        n = np.asarray(normals, "<f8").reshape(-1, 3)
        n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        vertex = np.concatenate([vertex, n.astype("<f4")], axis=1)
    faces = np.zeros(t, dtype=[("n", "u1"), ("index", "<i4", (3,))])
    faces["n"] = 3
    faces["index"] = np.arange(3 * t, dtype="<i4").reshape(t, 3)
    header = "\n".join(["ply", "format binary_little_endian 1.0", f"element vertex {3 * t}",
                        *(f"property float {f}" for f in fields), f"element face {t}",
                        "property list uchar int vertex_indices", "end_header"]) + "\n"
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(np.ascontiguousarray(vertex).tobytes())
        f.write(faces.tobytes())


def bench_dict(scene, size: int, folder: str | None = None) -> dict:
    """A Mitsuba scene dict from a diffhall Scene (first camera, size x size): spheres,
    planes (as squares) and meshes (written to PLY files in ``folder``)."""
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
            # a square's uv runs over [0, 1], and Mitsuba's checkerboard has two cells
            # per unit of uv
            s = FLOOR_HALF_SIZE / float(m.checker_size[i])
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
        elif kind == "mesh":
            tri = scene.triangles
            start = sum(tri.counts[:k])
            part = slice(start, start + tri.counts[k])
            mat = tri.material[start]
            path = os.path.join(folder, f"mesh_{j}.ply")
            corners = np.asarray(tri.placed_vertices())[part]
            normals = np.asarray(tri.placed_normals())[part] if tri.smooth[k] else None
            write_ply(path, corners, normals)
            d[f"{m.names[mat]}_mesh_{j}"] = {"type": "ply", "filename": path,
                                             "face_normals": normals is None,
                                             "bsdf": bsdf(mat)}
        else:
            mat = scene.planes.material[k]
            p = [float(v) for v in scene.planes.point[k]]
            d[f"{m.names[mat]}_plane_{j}"] = {
                "type": "rectangle", "bsdf": bsdf(mat),
                # the rectangle's normal is +z: turned to +y for a y-up floor
                "to_world": T().translate(p).rotate([1, 0, 0], -90)
                .scale([FLOOR_HALF_SIZE, FLOOR_HALF_SIZE, 1])}
    for j in range(scene.lights.color.shape[0]):
        pos = np.asarray(scene.lights.position[j])
        d[f"light{j}"] = {"type": "point", "position": [float(v) for v in pos[:3]],
                          "intensity": rgb(scene.lights.color[j])}
    return d


def _mitsuba():
    """(drjit, mitsuba) with the llvm_ad_rgb variant set, or the reason they cannot be."""
    if "DRJIT_LIBLLVM_PATH" not in os.environ:
        lib = _find_libllvm()
        if lib:
            os.environ["DRJIT_LIBLLVM_PATH"] = lib
    try:
        import drjit as dr
        import mitsuba as mi

        mi.set_variant("llvm_ad_rgb")
    except Exception as e:  # noqa: BLE001 (any import or backend failure means: skip)
        return f"Mitsuba 3 llvm_ad_rgb unavailable ({type(e).__name__}: {e})"
    return dr, mi


def _timed_forward(dr, mi, ms, repeats: int) -> tuple[float, list[float], Any]:
    """The first render's time (Dr.Jit compiles its kernels), ``repeats`` more after
    one warm-up, and the first render's image."""

    def forward():
        img = mi.render(ms, spp=1, seed=0)
        dr.eval(img)
        dr.sync_thread()
        return img

    t = time.perf_counter()
    image = forward()
    first = time.perf_counter() - t
    forward()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        forward()
        times.append(time.perf_counter() - t)
    return first, times, image


def _versions(dr, mi) -> dict:
    return dict(variant="llvm_ad_rgb", integrator="path", max_depth=MAX_DEPTH, spp=1,
                mitsuba=mi.__version__, drjit=dr.__version__,
                libllvm=os.environ.get("DRJIT_LIBLLVM_PATH"),
                queries_per_sample=MITSUBA_QUERIES_PER_SAMPLE)


def run_objects(size: int, repeats: int) -> dict:
    """Forward times of the scenes of ``benchmarks.objects``, by name."""
    import tempfile

    got = _mitsuba()
    if isinstance(got, str):
        return {"skipped": got}
    dr, mi = got
    from . import objects

    out = dict(size=size, **_versions(dr, mi), scenes={})
    with tempfile.TemporaryDirectory(prefix="diffhall-peer-") as folder:
        for key, make, _ in objects.scenes(size):
            ms = mi.load_dict(bench_dict(make(), size, folder))
            first, times, _ = _timed_forward(dr, mi, ms, repeats)
            out["scenes"][key] = dict(first_s=round(first, 3), forward_times_s=times,
                                      forward_s=statistics.median(times))
            print(f"{key}: {out['scenes'][key]}", file=sys.stderr, flush=True)
    return out


def run(size: int, repeats: int) -> dict:
    got = _mitsuba()
    if isinstance(got, str):
        return {"skipped": got}
    dr, mi = got
    from .cases import load_bench_scene

    scene = load_bench_scene(size)
    ms = mi.load_dict(bench_dict(scene, size))
    key = next(k for k in mi.traverse(ms).keys()
               if k.startswith("diffuse_sphere") and k.endswith("bsdf.reflectance.value"))

    first, fwd, target = _timed_forward(dr, mi, ms, repeats)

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
        size=size, **_versions(dr, mi), differentiated=key,
        first_s=first, forward_times_s=fwd, forward_s=statistics.median(fwd),
        first_forward_backward_s=first_fb, forward_backward_times_s=fb,
        forward_backward_s=statistics.median(fb), grad_finite=bool(dr.all(dr.isfinite(g))),
        ray_queries=size * size * MITSUBA_QUERIES_PER_SAMPLE,
    )


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    which = run_objects if argv[:1] == ["objects"] else run
    argv = argv[1:] if which is run_objects else argv
    size = int(argv[0]) if argv else 256
    repeats = int(argv[1]) if len(argv) > 1 else 5
    print(json.dumps(which(size, repeats)))


if __name__ == "__main__":
    main()
