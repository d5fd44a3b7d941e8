"""diffhall's benchmarks, and Mitsuba 3 as a peer: ``python -m benchmarks``.

Every case (forward render, reverse-mode MSE gradient with respect to the
materials — by ``dh.loss_and_grad`` ("gradient") and by ``jax.grad`` of the loss of
``dh.render`` ("gradient_jax"); by ``dh.loss_and_grad`` with respect to the material
fields that only shade ("gradient_shading") — forward-mode Jacobian for 12 scalar
parameters — by ``dh.derivative_images`` ("jacobian") and by ``jax.jacfwd`` of ``dh.render``
("jacobian_jax") — a 3-parameter Levenberg–Marquardt fit; whole ``diffhall``
processes with a cold and a warm compilation cache ("process",
``benchmarks/process.py``)) runs on
``data/scenes/bench.toml`` in a fresh process (``benchmarks/cases.py``), so its peak
memory is its own. Prints a table and writes everything to JSON (``--out``).

What each figure counts:

- times are medians of ``--repeats`` (>= 5 by default) wall-clock runs after a
  warm-up call; ``compile`` is tracing + lowering + XLA compilation, wall clock
  and (cpu) the process's CPU time for it;
- ray queries = pixels x spp x tree segments x (1 + lights), tree segments =
  2^(depth + 1) - 1 (diffhall traces the full binary tree); throughput = ray
  queries / forward time. Mitsuba's count is an upper bound: pixels x spp x (4
  path segments + 3 emitter rays) at max_depth 4;
- peak = peak resident memory of the process while the timed runs ran (VmHWM reset
  just before them); temp = peak - resident memory before them;
- interleaved (``--interleaved-repeats``, 0 to skip): forward, gradient,
  gradient_shading and jacobian compiled in one process per size and timed
  round-robin, each round's ratios to its own forward run, and their medians.
  Separate processes run minutes apart, and on a shared machine their speed drifts;
  these ratios compare runs seconds apart;
- footprints (``--footprint-repeats``, 0 to skip): forward, gradient and jacobian of
  the scene with its checker box-filtered over the rays' footprints and with
  filter = "none", timed round-robin in one process per size, and the medians of each
  round's ratio;
- dispersion (``--dispersion-repeats``, 0 to skip): the forward render of
  data/scenes/dispersion.toml (C = 8) with its glasses' indices laws of the wavelength
  and with one index each, timed round-robin, and the median of each round's ratio
  (about C where every ray is traced once per channel).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: python benchmarks/run.py
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    __package__ = "benchmarks"

from benchmarks.cases import BENCH_SCENE, CASES  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = ROOT / "benchmarks" / "results.json"

TARGETS = {  # issue 8, on the 2-core reference machine
    "forward_256_s": 0.10,
    "throughput_vs_mitsuba": 0.5,
    "gradient_over_forward": 4.0,
    "jacobian_over_forward": 8.0,
    "compile_forward_s": 5.0,
    "compile_gradient_s": 10.0,
    "fit_128_s": 10.0,
    "gradient_peak_512_over_256": 2.0,
    # issue 22: whole processes (the process case)
    "process_fit_warm_s": 3.0,
    "process_render_warm_s": 1.5,
    "process_fit_cold_s": 10.0,
    "process_help_s": 0.5,
    # issue 19: footprints and the box filter, against the point-sampled checker
    "footprints_forward_ratio": 1.15,
}


def ray_queries(r: dict) -> int:
    segments = 2 ** (r["depth"] + 1) - 1
    return r["pixels"] * r["spp"] * segments * (1 + r["lights"])


def _subprocess_json(args: list[str], timeout: float) -> dict:
    env = dict(os.environ, JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"))
    try:
        p = subprocess.run([sys.executable, "-m", *args], cwd=ROOT, env=env,
                           capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s"}
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode != 0 or not lines:
        tail = (p.stderr or p.stdout).strip().splitlines()[-5:]
        return {"error": f"exit {p.returncode}: " + " | ".join(tail)}
    return json.loads(lines[-1])


def run_all(sizes, cases, repeats, scene, peer, legacy_size, timeout, partial=None,
            interleaved_repeats=0, footprint_repeats=0, dispersion_repeats=0) -> dict:
    results = []

    def keep(r):  # each finished case is on disk at once, so a long run loses nothing
        results.append(r)
        if partial is not None:
            partial.write_text(json.dumps({"results": results, "partial": True}, indent=1))

    plan = [(c, s) for s in sizes for c in cases if c not in ("fit", "process")]
    for case in ("fit", "process"):
        if case in cases:
            # issue 8 asks for the fit at 128²; smaller only when every size is smaller
            plan.append((case, 128 if max(sizes) >= 128 else max(sizes)))
    for case, size in plan:
        args = ["benchmarks.cases", case, str(size), "--repeats", str(repeats),
                "--scene", str(scene)]
        print(f"  running {case} at {size}x{size} ...", file=sys.stderr, flush=True)
        r = _subprocess_json(args, timeout)
        r.setdefault("case", case)
        r.setdefault("size", size)
        r["emitters"] = "default"
        keep(r)
    if legacy_size:
        # the same cases compiled with XLA:CPU's legacy (non-MLIR) fusion emitters
        for case in ("forward", "gradient", "gradient_jax"):
            print(f"  running {case} at {legacy_size}x{legacy_size} (legacy emitters) ...",
                  file=sys.stderr, flush=True)
            r = _subprocess_json(["benchmarks.cases", case, str(legacy_size), "--repeats",
                                  str(repeats), "--scene", str(scene), "--legacy-emitters"],
                                 timeout)
            r.setdefault("case", case)
            r.setdefault("size", legacy_size)
            r["emitters"] = "legacy"
            keep(r)
    def side_by_side(case: str, repeats_: int, what: str, scene_args: list[str]) -> list:
        """One ``benchmarks.cases CASE`` process per size (none where repeats_ is 0)."""
        out = []
        for size in sizes if repeats_ else ():
            print(f"  running {what} at size {size} ...", file=sys.stderr, flush=True)
            out.append(_subprocess_json(["benchmarks.cases", case, str(size), "--repeats",
                                         str(repeats_), *scene_args], timeout))
            out[-1].setdefault("size", size)
        return out

    on_scene = ["--scene", str(scene)]
    interleaved = side_by_side(
        "interleaved", interleaved_repeats,
        "forward, gradient, gradient_shading and jacobian interleaved", on_scene)
    footprints = side_by_side(
        "footprints", footprint_repeats,
        "forward, gradient and jacobian with the checker filtered and point-sampled", on_scene)
    # its own scene, data/scenes/dispersion.toml, SIZE wide
    dispersion = side_by_side("dispersion", dispersion_repeats,
                              "the dispersion scene's forward render, dispersive and not", [])
    peer_result = None
    if peer:
        peer_size = 256 if 256 in sizes else max(sizes)
        print(f"  running Mitsuba 3 at {peer_size}x{peer_size} ...", file=sys.stderr,
              flush=True)
        peer_result = _subprocess_json(["benchmarks.mitsuba_peer", str(peer_size),
                                        str(repeats)], timeout)
    return {"results": results, "interleaved": interleaved, "footprints": footprints,
            "dispersion": dispersion, "peer": peer_result}


def summarise(report: dict) -> dict:
    """Ratios and targets from the raw results (added to the report)."""
    ok = [r for r in report["results"] if "error" not in r]
    by = {(r["case"], r["size"], r["emitters"]): r for r in ok}
    for r in ok:
        if r["case"] not in ("fit", "process"):
            r["ray_queries"] = ray_queries(r)
            fwd = by.get(("forward", r["size"], r["emitters"]))
            if fwd:
                r["over_forward"] = r["median_s"] / fwd["median_s"]
            if r["case"] == "forward":
                r["mrays_per_s"] = r["ray_queries"] / r["median_s"] / 1e6
    peer = report.get("peer") or {}
    if "forward_s" in peer:
        peer["mrays_per_s"] = peer["ray_queries"] / peer["forward_s"] / 1e6
        f = by.get(("forward", peer["size"], "default"))
        if f:
            peer["diffhall_forward_over_mitsuba"] = f["median_s"] / peer["forward_s"]
            peer["throughput_ratio"] = f["mrays_per_s"] / peer["mrays_per_s"]
        g = by.get(("gradient", peer["size"], "default"))
        if g:
            peer["diffhall_gradient_over_mitsuba_forward_backward"] = (
                g["median_s"] / peer["forward_backward_s"])

    def get(case, size, key, emitters="default"):
        r = by.get((case, size, emitters))
        return None if r is None else r.get(key)

    fwd256 = get("forward", 256, "median_s")
    checks = []

    def check(name, value, target, lower_is_better=True):
        met = None if value is None else (value <= target if lower_is_better else
                                          value >= target)
        checks.append(dict(target=name, value=value, limit=target, met=met,
                           better="lower" if lower_is_better else "higher"))

    check("forward 256² [s]", fwd256, TARGETS["forward_256_s"])
    check(f"throughput vs Mitsuba ({peer.get('size', 256)}²)", peer.get("throughput_ratio"),
          TARGETS["throughput_vs_mitsuba"], lower_is_better=False)
    for size in sorted({r["size"] for r in ok if r["case"] == "gradient"}):
        check(f"gradient / forward ({size}²)", get("gradient", size, "over_forward"),
              TARGETS["gradient_over_forward"])
    for size in sorted({r["size"] for r in ok if r["case"] == "gradient_jax"}):
        check(f"gradient by jax.grad / forward ({size}²)",
              get("gradient_jax", size, "over_forward"), TARGETS["gradient_over_forward"])
    for size in sorted({r["size"] for r in ok if r["case"] == "jacobian"}):
        check(f"jacobian / forward ({size}²)", get("jacobian", size, "over_forward"),
              TARGETS["jacobian_over_forward"])
    for size in sorted({r["size"] for r in ok if r["case"] == "jacobian_jax"}):
        check(f"jacobian by jax.jacfwd / forward ({size}²)",
              get("jacobian_jax", size, "over_forward"), TARGETS["jacobian_over_forward"])
    for r in report.get("interleaved", []):
        if "error" not in r:
            for case in (c for c in r["ratio_median"] if f"{c}_over_forward" in TARGETS):
                check(f"{case} / forward, interleaved ({r['size']}²)", r["ratio_median"][case],
                      TARGETS[f"{case}_over_forward"])
    for r in report.get("footprints", []):
        if "error" not in r:
            check(f"forward with footprints / without, interleaved ({r['size']}²)",
                  r["ratio_median"]["forward"], TARGETS["footprints_forward_ratio"])
    compile_size = 256 if get("forward", 256, "compile_s") is not None else min(
        (r["size"] for r in ok), default=None)
    check(f"compile forward ({compile_size}²) [s]",
          get("forward", compile_size, "compile_s"), TARGETS["compile_forward_s"])
    check(f"compile gradient ({compile_size}²) [s]",
          get("gradient", compile_size, "compile_s"), TARGETS["compile_gradient_s"])
    check(f"compile gradient by jax.grad ({compile_size}²) [s]",
          get("gradient_jax", compile_size, "compile_s"), TARGETS["compile_gradient_s"])
    fit = next((r for r in ok if r["case"] == "fit"), None)
    check(f"LM fit, 3 parameters ({fit['size'] if fit else 128}²) after compile [s]",
          fit and fit["median_s"], TARGETS["fit_128_s"])
    proc = next((r for r in ok if r["case"] == "process"), None)
    psize = proc["size"] if proc else 128
    check(f"diffhall fit process, warm cache ({psize}²) [s]", proc and proc["fit_warm_s"],
          TARGETS["process_fit_warm_s"])
    check(f"diffhall render process, warm cache ({proc['render_size'] if proc else 256}²) [s]",
          proc and proc["render_warm_s"], TARGETS["process_render_warm_s"])
    check(f"diffhall fit process, cold cache ({psize}²) [s]", proc and proc["fit_cold_s"],
          TARGETS["process_fit_cold_s"])
    check("diffhall --help [s]", proc and proc["help_s"], TARGETS["process_help_s"])
    for case, name in (("gradient", "gradient"), ("gradient_jax", "gradient by jax.grad")):
        p512, p256 = get(case, 512, "peak_mb"), get(case, 256, "peak_mb")
        check(f"{name} peak memory 512² / 256²", p512 / p256 if p512 and p256 else None,
              TARGETS["gradient_peak_512_over_256"])
    report["targets"] = checks
    return report


def _fmt(x, spec=".3f"):
    return "-" if x is None else format(x, spec)


def print_table(report: dict, file=sys.stdout) -> None:
    rows = [("case", "size", "emitters", "compile s", "(cpu)", "median s", "× fwd", "ray queries",
             "Mrays/s", "peak MB", "temp MB")]
    for r in report["results"]:
        if r["case"] == "process" and "error" not in r:
            continue  # its own lines below
        if "error" in r:
            rows.append((r["case"], f"{r['size']}²", r.get("emitters", ""), "ERROR", "",
                         r["error"][:60], "", "", "", "", ""))
            continue
        rows.append((r["case"], f"{r['size']}²", r["emitters"], _fmt(r["compile_s"], ".2f"),
                     _fmt(r.get("compile_cpu_s"), ".2f"),
                     _fmt(r["median_s"], ".4f"), _fmt(r.get("over_forward"), ".2f"),
                     str(r.get("ray_queries", "-")), _fmt(r.get("mrays_per_s"), ".2f"),
                     _fmt(r["peak_mb"], ".0f"), _fmt(r["temp_mb"], ".0f")))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    for k, row in enumerate(rows):
        print("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)), file=file)
        if k == 0:
            print("  ".join("-" * w for w in widths), file=file)
    fit = next((r for r in report["results"] if r["case"] == "fit" and "error" not in r), None)
    if fit:
        print(f"\nLM fit ({fit['size']}², 3 parameters): {fit['median_s']:.2f} s after "
              f"compilation (first fit {fit['compile_s']:.2f} s), {fit['steps']} steps, "
              f"converged={fit['converged']}, max |fitted - true| = "
              f"{fit['max_abs_error']:.2e}", file=file)
    proc = next((r for r in report["results"] if r["case"] == "process" and "error" not in r),
                None)
    if proc:
        print(f"\nWhole processes (median of {proc['repeats']}, wall s; cpu s): --help "
              f"{proc['help_s']:.2f}; render {proc['render_size']}² cold "
              f"{proc['render_cold_s']:.2f}, warm {proc['render_warm_s']:.2f} "
              f"({proc['render_warm_cpu_s']:.2f}); fit {proc['size']}² cold "
              f"{proc['fit_cold_s']:.2f} ({proc['fit_cold_cpu_s']:.2f}), warm "
              f"{proc['fit_warm_s']:.2f} ({proc['fit_warm_cpu_s']:.2f}); cache "
              f"{proc['cache_entries']} entries, {proc['cache_mb']:.0f} MB", file=file)
    interleaved = report.get("interleaved") or []
    if interleaved:
        print("\nInterleaved in one process (median s; median of each round's ratio to its "
              "forward):", file=file)
    for r in interleaved:
        if "error" in r:
            print(f"  {r['size']}²: ERROR {r['error'][:60]}", file=file)
            continue
        print(f"  {r['size']}², {r['repeats']} rounds: " + ", ".join(
            f"{k} {r['median_s'][k]:.4f}" + ("" if k == "forward" else
                                             f" (× {r['ratio_median'][k]:.2f})")
            for k in r["median_s"]), file=file)
    footprints = report.get("footprints") or []
    if footprints:
        print("\nFootprints: the checker box-filtered (box) and point-sampled (none), "
              "interleaved (median s; median of each round's box / none):", file=file)
    for r in footprints:
        if "error" in r:
            print(f"  {r['size']}²: ERROR {r['error'][:60]}", file=file)
            continue
        print(f"  {r['size']}², {r['repeats']} rounds: " + ", ".join(
            f"{c} {r['median_s'][c + '_box']:.4f} / {r['median_s'][c + '_none']:.4f} "
            f"(× {r['ratio_median'][c]:.3f})" for c in r["ratio_median"]), file=file)
    dispersion = report.get("dispersion") or []
    if dispersion:
        print("\nDispersion: data/scenes/dispersion.toml's forward render with its glasses' "
              "indices laws of the wavelength and with one index each, interleaved "
              "(median s; median of each round's ratio):", file=file)
    for r in dispersion:
        if "error" in r:
            print(f"  {r['size']}: ERROR {r['error'][:60]}", file=file)
            continue
        print(f"  {r['size']}x{r['height']}, C = {r['channels']}, {r['repeats']} rounds: "
              f"dispersive {r['median_s']['dispersive']:.4f}, one index "
              f"{r['median_s']['scalar']:.4f} (× {r['ratio_median']:.2f}); compile "
              f"{r['compile_s']['dispersive']:.1f} s / {r['compile_s']['scalar']:.1f} s",
              file=file)
    peer = report.get("peer")
    print("", file=file)
    if peer is None:
        print("Mitsuba 3: not run (--no-peer)", file=file)
    elif "skipped" in peer or "error" in peer:
        print(f"Mitsuba 3: SKIPPED — {peer.get('skipped') or peer.get('error')}", file=file)
    else:
        print(f"Mitsuba 3 {peer['mitsuba']} ({peer['variant']}, {peer['integrator']} "
              f"max_depth {peer['max_depth']}, spp 1) at {peer['size']}²: forward "
              f"{peer['forward_s']:.4f} s ({peer['mrays_per_s']:.1f} Mrays/s, ≤ "
              f"{peer['queries_per_sample']} queries/pixel), forward+backward "
              f"{peer['forward_backward_s']:.4f} s ({peer['differentiated']})", file=file)
        if "throughput_ratio" in peer:
            print(f"  diffhall/Mitsuba: forward time × "
                  f"{peer['diffhall_forward_over_mitsuba']:.1f}, per-ray throughput × "
                  f"{peer['throughput_ratio']:.2f}"
                  + (f", gradient vs forward+backward × "
                     f"{peer['diffhall_gradient_over_mitsuba_forward_backward']:.1f}"
                     if "diffhall_gradient_over_mitsuba_forward_backward" in peer else ""),
                  file=file)
    print("\nTargets (issue 8 / issue 4):", file=file)
    for c in report["targets"]:
        state = {True: "met", False: "MISSED", None: "not measured"}[c["met"]]
        op = "≤" if c["better"] == "lower" else "≥"
        print(f"  {c['target']:<52} {_fmt(c['value'], '.3f'):>8}  ({op} {c['limit']})  {state}",
              file=file)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks",
                                description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="128,256,512",
                   help="image sizes (square), comma-separated (default 128,256,512)")
    p.add_argument("--cases", default=",".join(CASES),
                   help=f"comma-separated subset of {','.join(CASES)}")
    p.add_argument("--repeats", type=int, default=5, help="timed runs per case (default 5)")
    p.add_argument("--scene", type=Path, default=BENCH_SCENE)
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON output path")
    p.add_argument("--no-peer", action="store_true", help="skip the Mitsuba 3 comparison")
    p.add_argument("--legacy-size", type=int, default=256,
                   help="also run forward and gradient compiled with XLA:CPU's legacy "
                        "fusion emitters at this size (0: don't)")
    p.add_argument("--interleaved-repeats", type=int, default=9,
                   help="rounds of forward, gradient, gradient_shading and jacobian timed "
                        "side by side in one process per size (0: don't)")
    p.add_argument("--footprint-repeats", type=int, default=7,
                   help="rounds of forward, gradient and jacobian with the checker "
                        "box-filtered and point-sampled, side by side per size (0: don't)")
    p.add_argument("--dispersion-repeats", type=int, default=5,
                   help="rounds of the dispersion scene's forward render, dispersive and "
                        "with one index per glass, side by side per size (0: don't)")
    p.add_argument("--timeout", type=float, default=1800, help="seconds per case")
    a = p.parse_args(argv)
    sizes = [int(s) for s in a.sizes.split(",") if s]
    cases = [c for c in a.cases.split(",") if c]
    unknown = set(cases) - set(CASES)
    if unknown:
        p.error(f"unknown cases: {', '.join(sorted(unknown))}")
    started = time.time()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    report = run_all(sizes, cases, a.repeats, a.scene, not a.no_peer, a.legacy_size,
                     a.timeout, partial=a.out, interleaved_repeats=a.interleaved_repeats,
                     footprint_repeats=a.footprint_repeats,
                     dispersion_repeats=a.dispersion_repeats)
    report = summarise(report)
    report["machine"] = dict(platform=platform.platform(), python=platform.python_version(),
                             cpus=os.cpu_count(), load_average=os.getloadavg())
    report["command"] = " ".join(["python -m benchmarks", *(argv if argv is not None
                                                            else sys.argv[1:])])
    report["wall_s"] = time.time() - started
    report["scene"] = str(a.scene)
    print_table(report)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(report, indent=1) + "\n")
    print(f"\nwrote {a.out}")
    return 1 if any("error" in r for r in report["results"] + report["interleaved"]) else 0


if __name__ == "__main__":
    sys.exit(main())
