"""The ``process`` case: diffhall as a user runs it, whole processes timed from the
outside (``python -m benchmarks.cases process 128``).

With an empty compilation cache of its own (docs/cache.md), in this order:

- ``help``: ``diffhall --help``;
- ``render_cold`` / ``render_warm``: ``diffhall render bench.toml`` at its own size
  (256²), the first run, then ``--repeats`` more (the cache filled by the first);
- ``fit_cold`` / ``fit_warm``: ``diffhall fit`` of the 3-parameter Levenberg–Marquardt
  problem of the ``fit`` case at SIZE² (target rendered beforehand by ``diffhall
  render``, start values in a scene file), the first run, then ``--repeats`` more.

Each figure is wall-clock seconds of the whole process (interpreter start, imports,
tracing, compiling or loading from the cache, the work, writing the outputs);
``*_cpu_s`` is the CPU time the process used (user + system), less sensitive to
other load on the machine.
"""

from __future__ import annotations

import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .cases import BENCH_SCENE, FIT_START, load_bench_scene

ROOT = Path(__file__).resolve().parent.parent


def _timed(args: list[str], env: dict, cwd: Path) -> tuple[float, float]:
    """(wall, cpu) seconds of ``python -m diffhall ARGS``; raises on failure."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "diffhall", *args], cwd=cwd, env=env,
                       capture_output=True, text=True)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        tail = " | ".join((p.stderr or p.stdout).strip().splitlines()[-3:])
        raise RuntimeError(f"diffhall {args[0]}: exit {p.returncode}: {tail}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def _series(name: str, args, env, cwd, repeats: int, out: dict) -> None:
    runs = [_timed(args, env, cwd) for _ in range(repeats)]
    out[f"{name}_times_s"] = [w for w, _ in runs]
    out[f"{name}_s"] = statistics.median(w for w, _ in runs)
    out[f"{name}_min_s"] = min(w for w, _ in runs)
    out[f"{name}_cpu_s"] = statistics.median(c for _, c in runs)


def run_process(size: int, repeats: int, scene_path: Path = BENCH_SCENE) -> dict:
    import diffhall as dh

    out: dict = dict(case="process", size=size, render_size=None, repeats=repeats)
    with tempfile.TemporaryDirectory(prefix="diffhall-process-") as tmp:
        work = Path(tmp)
        env = dict(os.environ, DIFFHALL_CACHE_DIR=str(work / "cache"),
                   PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
        env.pop("DIFFHALL_CACHE", None)
        env.pop("JAX_COMPILATION_CACHE_DIR", None)  # would replace diffhall's cache
        scene = dh.load_scene(scene_path)
        out["render_size"] = scene.cameras[0].width
        _series("help", ["--help"], env, work, repeats, out)
        render = ["render", str(scene_path), "-o", str(work / "render.png")]
        _series("render_cold", render, env, work, 1, out)
        _series("render_warm", render, env, work, repeats, out)

        _timed(["render", str(scene_path), "-o", str(work / "target.npy"), "--width",
                str(size), "--height", str(size)], env, work)
        start = load_bench_scene(size, scene_path)
        for path, value in FIT_START.items():
            start = start.set(path, value)
        dh.save_scene(start, work / "start.toml")
        fit = ["fit", str(work / "start.toml"), "--target", str(work / "target.npy"),
               "-o", str(work / "result.json"), "--free", *FIT_START]
        _series("fit_cold", fit, env, work, 1, out)
        _series("fit_warm", fit, env, work, repeats, out)
        out["cache_entries"] = len(list((work / "cache").glob("*-cache")))
        out["cache_mb"] = sum(f.stat().st_size for f in (work / "cache").iterdir()) / 2**20
    out["median_s"] = out["fit_warm_s"]  # the headline figure, as other cases'
    return out

