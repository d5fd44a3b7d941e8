"""Render and Jacobian time with the pixels split over 1, 2 and 4 devices, and the
parts of a fit step that do not scale with devices.

The device counts are forced host devices (``--xla_force_host_platform_device_count``),
so each count runs in its own worker process; on a machine with few cores the
devices share them and little speed-up is expected: what this measures is what the
split costs. Per count, on the benchmark scene (data/scenes/bench.toml, 256 x 256,
depth 3 unless overridden):

- render: compile time and warm time (median of --repeats), against the plain
  single-device render (``mesh=None``) in the 1-device worker;
- Jacobian: the fit's own forward-mode Jacobian of both views' residuals with
  respect to --free (compile, warm);
- the parts of a fit step that do not scale: the normal equations (J^T J, J^T r and
  a p x p solve, the reductions across devices included), and the host side of a
  fit (gathering J and r to one process, the SVD behind identifiability and
  std_err); and one whole warm Levenberg-Marquardt fit of --steps steps, whose
  time less the Jacobians and residual evaluations ``fit`` counts is left to the
  solver's own work and the evaluations it does not count.

    python benchmarks/sharding_bench.py                     # 256 x 256, 1/2/4 devices
    python benchmarks/sharding_bench.py --size 64 --depth 1 # quicker
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "data" / "scenes" / "bench.toml"
FREE = ("materials.plastic.k_dr", "materials.plastic.k_sr", "materials.diffuse.k_dr")


def _timed(fn, repeats: int) -> tuple[float, float]:
    """(first call, median of ``repeats`` further calls), in seconds."""
    import jax

    start = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - start
    warm = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        warm.append(time.perf_counter() - start)
    return first, statistics.median(warm)


def worker(n_devices: int, size: int, depth: int | None, repeats: int, steps: int) -> dict:
    import dataclasses

    import jax
    import jax.numpy as jnp
    import numpy as np

    import diffhall as dh
    import fitting
    from diffhall import sharding
    from fitting import _fit, _params

    assert jax.device_count() == n_devices, (jax.device_count(), n_devices)
    scene = dh.load_scene(SCENE)
    cam = dataclasses.replace(scene.cameras[0], width=size, height=size, name="front")
    side = dataclasses.replace(cam, eye=jnp.asarray([4.5, 1.8, 5.5], cam.eye.dtype),
                               name="side")
    scene = scene.replace(cameras=(cam, side))
    if depth is not None:
        scene = scene.replace(depth=depth)
    mesh = sharding.make_mesh(n_devices)
    out: dict = {"devices": n_devices, "size": size, "depth": scene.depth,
                 "device_kind": jax.devices()[0].device_kind}

    if n_devices == 1:
        out["render_plain_compile_s"], out["render_plain_s"] = _timed(
            lambda: dh.render(scene, "front"), repeats)
    out["render_compile_s"], out["render_s"] = _timed(
        lambda: dh.render(scene, "front", mesh=mesh), repeats)

    # the fit's residuals and Jacobian: both views, pixels over the mesh
    truth = scene
    targets = tuple(jnp.asarray(dh.render(truth, c.name)) for c in truth.cameras)
    start = truth.set(FREE[0], 0.45).set(FREE[1], 0.25).set(FREE[2], 0.7)
    params = _params.build_parameters(start, FREE)
    theta0 = _params.start_values(start, params)
    args = (start, targets, theta0)
    fn = _fit.Residuals(params, (0, 1), mesh)
    y0 = _params.initial_y(start, params, theta0)
    residuals = jax.jit(lambda y, args: fn(y, args)[0])
    out["residual_compile_s"], out["residual_s"] = _timed(lambda: residuals(y0, args), repeats)
    out["jacobian_compile_s"], out["jacobian_s"] = _timed(
        lambda: _fit._jacobian(fn, y0, args), repeats)
    r, J = _fit._jacobian(fn, y0, args)
    out["residuals"], out["free"] = int(J.shape[0]), int(J.shape[1])

    @jax.jit
    def normal_step(J, r):
        JtJ = J.T @ J
        return jnp.linalg.solve(JtJ + 1e-3 * jnp.eye(JtJ.shape[0], dtype=J.dtype), J.T @ r)

    _, out["normal_equations_s"] = _timed(lambda: normal_step(J, r), repeats)

    def host_side():
        J_host, r_host = sharding.to_host(J), sharding.to_host(r)
        np.linalg.svd(J_host, compute_uv=False)
        return r_host

    _, out["host_gather_svd_s"] = _timed(host_side, repeats)

    targets_by_name = {c.name: np.asarray(t) for c, t in zip(truth.cameras, targets,
                                                             strict=True)}

    def one_fit():
        return fitting.fit(start, targets_by_name, FREE, max_steps=steps, rtol=0.0,
                           atol=0.0, progress=False, mesh=mesh)

    t0 = time.perf_counter()
    one_fit()
    out["fit_cold_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    result = one_fit()
    out["fit_warm_s"] = time.perf_counter() - t0
    out["fit_steps"] = result.steps
    out["fit_jacobians"] = result.jacobians
    out["fit_renders"] = result.renders
    out["fit_overhead_s"] = (out["fit_warm_s"] - result.jacobians * out["jacobian_s"]
                             - result.renders * out["residual_s"])
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--size", type=int, default=256, help="image width and height")
    parser.add_argument("--depth", type=int, default=None,
                        help="ray-tree depth (default: the scene's, 3)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--steps", type=int, default=3, help="steps of the timed fit")
    parser.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.worker is not None:
        print(json.dumps(worker(args.worker, args.size, args.depth, args.repeats, args.steps)))
        return 0

    rows = []
    for n in args.devices:
        env = dict(os.environ)
        flags = [f for f in env.get("XLA_FLAGS", "").split()
                 if not f.startswith("--xla_force_host_platform_device_count")]
        env["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={n}"])
        env.setdefault("JAX_PLATFORMS", "cpu")  # forced host devices are CPU devices
        command = [sys.executable, __file__, "--worker", str(n), "--size", str(args.size),
                   "--repeats", str(args.repeats), "--steps", str(args.steps)]
        if args.depth is not None:
            command += ["--depth", str(args.depth)]
        proc = subprocess.run(command, env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            print(proc.stderr[-3000:], file=sys.stderr)
            return 1
        rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), file=sys.stderr)

    first = rows[0]
    print(f"sharding benchmark: bench.toml at {first['size']}x{first['size']}, depth "
          f"{first['depth']}, {os.cpu_count()} CPU cores, {first['device_kind']} devices; "
          f"{first['residuals']} residuals (2 views), {first['free']} free; "
          f"warm = median of {args.repeats}")
    if "render_plain_s" in first:
        print(f"plain render (mesh=None): {first['render_plain_s']:.3f} s "
              f"(compile {first['render_plain_compile_s']:.1f} s)")
    header = ("devices", "render s", "compile s", "residuals s", "jacobian s", "compile s",
              "J^T J solve s", "gather+SVD s", "fit warm s", "steps", "rest of fit s")
    print(" | ".join(header))
    for row in rows:
        print(" | ".join([
            f"{row['devices']}", f"{row['render_s']:.3f}", f"{row['render_compile_s']:.1f}",
            f"{row['residual_s']:.3f}",
            f"{row['jacobian_s']:.3f}", f"{row['jacobian_compile_s']:.1f}",
            f"{row['normal_equations_s'] * 1e3:.2f}e-3",
            f"{row['host_gather_svd_s'] * 1e3:.2f}e-3",
            f"{row['fit_warm_s']:.2f}", f"{row['fit_steps']}",
            f"{row['fit_overhead_s']:.2f}",
        ]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
