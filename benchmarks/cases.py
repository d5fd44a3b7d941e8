"""One benchmark case, run in its own process: ``python -m benchmarks.cases CASE SIZE``.

Prints one JSON object on its last line of stdout. Each case runs alone in a fresh
process so that its peak memory is its own:

- ``rss_before_mb``: resident memory after imports, scene loading and compilation;
- ``peak_mb``: the peak resident memory (Linux ``VmHWM``, reset through
  ``/proc/self/clear_refs`` just before the timed runs) while the case runs;
- ``temp_mb`` = ``peak_mb - rss_before_mb``: what the computation itself needed.

``compile_s`` is ``jax.jit(f).lower(...).compile()``: tracing, lowering and XLA
compilation (``compile_cpu_s``: the CPU time it took, less sensitive to other load
on the machine; for the fit, the whole first fit). ``times_s`` are wall-clock
times of the compiled function after one warm-up call; ``median_s`` is their median.

``python -m benchmarks.cases process SIZE`` times whole ``diffhall`` processes
instead (:mod:`benchmarks.process`).

``python -m benchmarks.cases interleaved SIZE`` instead times forward, gradient,
gradient_shading and jacobian side by side in one process (:func:`run_interleaved`);
``python -m benchmarks.cases footprints SIZE`` times forward, gradient and jacobian
with the checker box-filtered over the footprints and point-sampled
(:func:`run_footprints`); ``python -m benchmarks.cases dispersion SIZE`` times the
forward render of data/scenes/dispersion.toml with its glasses' indices laws of the
wavelength and with one index each (:func:`run_dispersion`).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

BENCH_SCENE = Path(__file__).resolve().parent.parent / "data" / "scenes" / "bench.toml"

JACOBIAN_PARAMS = (
    "materials.diffuse.k_dr",
    "materials.plastic.k_dr",
    "materials.plastic.k_sr",
    "materials.plastic.n",
    "materials.glass.k_sr",
    "materials.glass.k_st",
    "materials.glass.eta",
    "materials.mirror.k_sr",
    "materials.floor.k_dr",
    "lights.0.color",  # 3 scalars
)
"""The 12 scalar parameters of the forward-mode Jacobian case."""

FIT_TRUE = {"materials.diffuse.k_dr": 0.9, "materials.plastic.k_sr": 0.35,
            "materials.mirror.k_sr": 0.9}
FIT_START = {"materials.diffuse.k_dr": 0.6, "materials.plastic.k_sr": 0.2,
             "materials.mirror.k_sr": 0.7}
"""The 3-parameter Levenberg–Marquardt fit: true values (those of bench.toml) and start."""

CASES = ("forward", "gradient", "gradient_shading", "gradient_jax", "jacobian", "jacobian_jax",
         "fit", "process")


def _status_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise KeyError(field)


def _reset_peak() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # resets VmHWM to the current RSS (Linux >= 4.0)
        return True
    except OSError:
        return False


def load_bench_scene(size: int, scene_path: Path = BENCH_SCENE):
    import diffhall as dh

    scene = dh.load_scene(scene_path)
    cam = dataclasses.replace(scene.cameras[0], width=size, height=size)
    return scene.replace(cameras=(cam,))


def _timed(fn, args, repeats: int) -> list[float]:
    import jax

    jax.block_until_ready(fn(*args))  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return times


def set_params(scene, theta):
    """The scene with JACOBIAN_PARAMS set from the flat vector theta (12,)."""
    i = 0
    for path in JACOBIAN_PARAMS:
        size = scene.get(path).size
        scene = scene.set(path, theta[i : i + size].reshape(scene.get(path).shape))
        i += size
    return scene


def _materials(scene):
    return scene.materials


def _shading_materials(scene):
    """The material fields that only shade (all but eta and the checker's cell size):
    no ray moves when they change."""
    m = scene.materials
    return m.k_dr, m.k_sr, m.k_st, m.n, m.n_t, m.F_dr, m.F_sr, m.F_st, m.T


def flat_params(scene):
    import jax.numpy as jnp

    return jnp.concatenate([jnp.ravel(scene.get(p)) for p in JACOBIAN_PARAMS])


def case_function(case: str, scene, jit):
    """The jitted function (by ``jit``, e.g. ``jax.jit``) a timed case runs, and its
    arguments."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import diffhall as dh

    if case == "forward":
        return jit(lambda s: dh.render(s)), (scene,)
    if case in ("gradient", "gradient_shading", "gradient_jax"):
        target = dh.render(scene.set("materials.diffuse.k_dr", 0.7))
        if case == "gradient":
            # the MSE and its gradient with respect to the materials, tile by tile
            return jit(lambda s: dh.loss_and_grad(s, target, wrt=_materials)), (scene,)
        if case == "gradient_shading":
            # the same with respect to the fields that only shade: no reverse pass
            # through the rays' geometry
            return jit(lambda s: dh.loss_and_grad(s, target, wrt=_shading_materials)), (scene,)

        # the same gradient, as jax.grad of the loss of dh.render
        def loss(materials):
            s = eqx.tree_at(lambda s: s.materials, scene, materials)
            return jnp.mean((dh.render(s) - target) ** 2)

        return jit(jax.grad(loss)), (scene.materials,)
    if case == "jacobian":
        # the 12 parameters' derivative images, by dh.derivative_images
        return jit(lambda s: dh.derivative_images(s, JACOBIAN_PARAMS)), (scene,)
    if case == "jacobian_jax":
        # the same Jacobian, as jax.jacfwd of dh.render
        fn = jit(jax.jacfwd(lambda theta: dh.render(set_params(scene, theta)).ravel()))
        return fn, (flat_params(scene),)
    raise SystemExit(f"unknown case {case!r} (known: {', '.join(CASES)})")


def run_case(case: str, size: int, repeats: int, scene_path: Path,
             compiler_options: dict | None = None) -> dict:
    import jax
    import jax.numpy as jnp

    import diffhall as dh

    scene = load_bench_scene(size, scene_path)
    # diffhall's own options (as its entry points compile at the top level), then the
    # case's
    options = {**dh.COMPILER_OPTIONS, **(compiler_options or {})}
    out: dict = dict(case=case, size=size, pixels=size * size, depth=scene.depth,
                     spp=scene.spp, lights=int(scene.lights.color.shape[0]),
                     jax=jax.__version__, compiler_options=options)
    jit = functools.partial(jax.jit, compiler_options=options or None)

    if case == "fit":
        import fitting

        target = dh.render(scene)
        start = scene
        for path, value in FIT_START.items():
            start = start.set(path, value)
        free = list(FIT_START)
        t, c = time.perf_counter(), time.process_time()
        first = fitting.fit(start, target, free, progress=False)
        out["compile_s"] = time.perf_counter() - t  # the first fit, compilation included
        out["compile_cpu_s"] = time.process_time() - c
        rss = _status_kb("VmRSS")
        _reset_peak()
        times, result = [], first
        for _ in range(repeats):
            t = time.perf_counter()
            result = fitting.fit(start, target, free, progress=False)
            times.append(time.perf_counter() - t)
        out.update(
            steps=int(result.steps), converged=bool(result.converged), loss=float(result.loss),
            fitted={k: float(v) for k, v in result.params.items()}, true=FIT_TRUE,
            start=FIT_START,
            max_abs_error=max(abs(float(result.params[k]) - FIT_TRUE[k]) for k in FIT_TRUE),
        )
    else:
        fn, args = case_function(case, scene, jit)
        if case in ("jacobian", "jacobian_jax"):
            out["parameters"] = list(JACOBIAN_PARAMS)
            out["n_parameters"] = int(flat_params(scene).size)
        t, c = time.perf_counter(), time.process_time()
        fn = fn.lower(*args).compile()
        out["compile_s"] = time.perf_counter() - t
        out["compile_cpu_s"] = time.process_time() - c
        value = fn(*args)
        out["finite"] = bool(all(jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(value)))
        rss = _status_kb("VmRSS")
        _reset_peak()
        times = _timed(fn, args, repeats)
    out["times_s"] = times
    out["median_s"] = statistics.median(times)
    out["rss_before_mb"] = rss / 1024
    out["peak_mb"] = _status_kb("VmHWM") / 1024
    out["temp_mb"] = out["peak_mb"] - out["rss_before_mb"]
    return out


INTERLEAVED = ("forward", "gradient", "gradient_shading", "jacobian")
"""The cases :func:`run_interleaved` times side by side."""


def _round_robin(runs: dict, repeats: int) -> dict[Any, list[float]]:
    """Wall-clock times of each compiled ``(fn, args)`` of ``runs``, after one warm-up
    call each: ``repeats`` rounds, each running every one of them once."""
    import jax

    for fn, args in runs.values():
        jax.block_until_ready(fn(*args))  # warm-up
    times: dict[Any, list[float]] = {k: [] for k in runs}
    for _ in range(repeats):
        for k, (fn, args) in runs.items():
            t = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times[k].append(time.perf_counter() - t)
    return times


def run_interleaved(size: int, repeats: int, scene_path: Path) -> dict:
    """forward, gradient and gradient_shading (``dh.loss_and_grad``) and jacobian
    (``dh.derivative_images``), compiled in one process and timed round-robin: each
    round runs each case once, so the ratios to the forward compare runs made seconds
    apart, under the same load. ``ratio_median``: the median over rounds of each
    round's time / its forward's."""
    import jax

    import diffhall as dh

    scene = load_bench_scene(size, scene_path)
    runs = {}
    for case in INTERLEAVED:
        fn, args = case_function(
            case, scene, functools.partial(jax.jit, compiler_options=dh.COMPILER_OPTIONS or None))
        runs[case] = (fn.lower(*args).compile(), args)
    times = _round_robin(runs, repeats)
    return dict(case="interleaved", size=size, repeats=repeats,
                compiler_options=dh.COMPILER_OPTIONS, times_s=times,
                median_s={k: statistics.median(v) for k, v in times.items()},
                ratio_median={k: statistics.median(a / b for a, b in zip(v, times["forward"]))
                              for k, v in times.items()})


FOOTPRINT_CASES = ("forward", "gradient", "jacobian")
"""The cases :func:`run_footprints` times with the checker filtered and point-sampled."""


def point_sampled(scene):
    """The scene with every checker point-sampled (filter = "none")."""
    m = scene.materials
    return scene.replace(materials=dataclasses.replace(m, checker_box=(False,) * len(m.names)))


def run_footprints(size: int, repeats: int, scene_path: Path) -> dict:
    """What footprints and the box filter cost: forward, gradient and jacobian of the
    scene as written (its checkers box-filtered over the rays' footprints) and with
    filter = "none", compiled in one process and timed round-robin as
    :func:`run_interleaved` does. ``ratio_median``: per case, the median over rounds of
    the filtered time / the point-sampled one."""
    import jax

    import diffhall as dh

    filtered = load_bench_scene(size, scene_path)
    scenes = {"box": filtered, "none": point_sampled(filtered)}
    jit = functools.partial(jax.jit, compiler_options=dh.COMPILER_OPTIONS or None)
    runs = {}
    for case in FOOTPRINT_CASES:
        for name, scene in scenes.items():
            fn, args = case_function(case, scene, jit)
            runs[case, name] = (fn.lower(*args).compile(), args)
    times = _round_robin(runs, repeats)
    return dict(case="footprints", size=size, repeats=repeats,
                median_s={f"{c}_{n}": statistics.median(v) for (c, n), v in times.items()},
                ratio_median={c: statistics.median(
                    a / b for a, b in zip(times[c, "box"], times[c, "none"]))
                    for c in FOOTPRINT_CASES})


DISPERSION_SCENE = BENCH_SCENE.parent / "dispersion.toml"


def without_dispersion(scene):
    """The scene with each material's index its one value at the d line (587.6 nm):
    the same scene traced once for all channels."""
    m = scene.materials
    return scene.replace(materials=dataclasses.replace(m, eta_law=()))


def run_dispersion(size: int, repeats: int) -> dict:
    """What dispersion costs: the forward render of data/scenes/dispersion.toml (two
    glasses whose indices are laws of the wavelength, C = 8) at width ``size`` (its
    aspect kept, spp 1) and of the same scene with one index per glass, compiled in
    one process and timed round-robin. ``ratio_median``: the median over rounds of
    dispersive / scalar; ``compile_s`` each's."""
    import jax

    import diffhall as dh

    scene = dh.load_scene(DISPERSION_SCENE)
    cam = scene.cameras[0]
    height = max(1, round(size * cam.height / cam.width))
    scene = scene.replace(cameras=(dataclasses.replace(cam, width=size, height=height),),
                          spp=1)
    scenes = {"dispersive": scene, "scalar": without_dispersion(scene)}
    jit = functools.partial(jax.jit, compiler_options=dh.COMPILER_OPTIONS or None)
    runs, compile_s = {}, {}
    for name, sc in scenes.items():
        fn, args = case_function("forward", sc, jit)
        started = time.perf_counter()
        runs[name] = (fn.lower(*args).compile(), args)
        compile_s[name] = time.perf_counter() - started
    times = _round_robin(runs, repeats)
    return dict(case="dispersion", size=size, height=height, channels=scene.n_channels,
                repeats=repeats, compile_s=compile_s,
                median_s={k: statistics.median(v) for k, v in times.items()},
                ratio_median=statistics.median(
                    a / b for a, b in zip(times["dispersive"], times["scalar"])))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("case", choices=(*CASES, "interleaved", "footprints", "dispersion"))
    p.add_argument("size", type=int)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--scene", type=Path, default=BENCH_SCENE)
    p.add_argument("--legacy-emitters", action="store_true",
                   help="compile with xla_cpu_use_fusion_emitters=false (per compilation)")
    a = p.parse_args(argv)
    opts = {"xla_cpu_use_fusion_emitters": False} if a.legacy_emitters else None
    if a.case == "process":
        from .process import run_process

        out = run_process(a.size, a.repeats, a.scene)
    elif a.case == "interleaved":
        out = run_interleaved(a.size, a.repeats, a.scene)
    elif a.case == "footprints":
        out = run_footprints(a.size, a.repeats, a.scene)
    elif a.case == "dispersion":
        out = run_dispersion(a.size, a.repeats)
    else:
        out = run_case(a.case, a.size, a.repeats, a.scene, opts)
    sys.stdout.flush()
    print(json.dumps(out))


if __name__ == "__main__":
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    main()
