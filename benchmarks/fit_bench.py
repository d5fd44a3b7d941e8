"""Fit problem (b) of tests/test_fitting.py — eta, k_st and F_st of a glass sphere
sunk into a checker floor — with LM, GN and BFGS, and with Adam (optax) on the same
loss for comparison.

For each optimistix solver: steps, renders and Jacobians (gradients for BFGS)
evaluated, wall time (cold: compiling included; warm: the same fit again, compiled),
and the final error (the largest relative error of a fitted value against the truth,
k_st F_st compared in the gauge max(F) = 1). For Adam, a small learning-rate sweep:
the steps and warm time each rate needs to reach LM's final error (or the error it
reaches within --adam-steps).

    python benchmarks/fit_bench.py              # 128 x 128, as in issue 5
    python benchmarks/fit_bench.py --width 64   # quicker
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_fitting import PROBLEMS, expected_values  # noqa: E402

import diffhall as dh  # noqa: E402
import fitting  # noqa: E402
from fitting import _fit, _params  # noqa: E402


def max_rel_error(values: dict, expected: dict) -> float:
    return max(float(np.max(np.abs(np.asarray(values[p]) - expected[p]) / np.abs(expected[p])))
               for p in expected)


def run_optimistix(start, target, free, expected, solver, max_steps):
    cold = fitting.fit(start, target, free, solver=solver, max_steps=max_steps,
                       progress=False)
    warm = fitting.fit(start, target, free, solver=solver, max_steps=max_steps,
                       progress=False)
    return dict(solver=solver, steps=warm.steps, renders=warm.renders,
                jacobians=warm.jacobians, cold_s=cold.wall_time, warm_s=warm.wall_time,
                error=max_rel_error(warm.params, expected), converged=warm.converged,
                message=warm.message)


def run_adam(start, target, free, expected, lr, max_steps, goal, check_every=10):
    """Adam on the mean squared residual in the fit's unconstrained coordinates."""
    params = _params.build_parameters(start, free)
    theta0 = _params.start_values(start, params)
    fn = _fit.Residuals(params, (0,))
    args = (start, (jnp.asarray(target),), theta0)
    y = _params.initial_y(start, params, theta0)
    opt = optax.adam(lr)
    state = opt.init(y)

    @jax.jit
    def step(y, state):
        loss, grad = jax.value_and_grad(lambda v: jnp.mean(fn(v, args)[0] ** 2))(y)
        updates, state = opt.update(grad, state, y)
        return optax.apply_updates(y, updates), state, loss

    report = jax.jit(lambda v: _params.reported_values(start, params, v, theta0))
    y1, s1, _ = step(y, state)  # compile outside the timing
    jax.block_until_ready(y1)
    report(y)
    began = time.perf_counter()
    error, steps, first = float("inf"), 0, {}
    for steps in range(1, max_steps + 1):
        y, state, loss = step(y, state)
        if steps % check_every == 0 or steps == max_steps:
            values = {k: np.asarray(v) for k, v in report(y).items()}
            error = max_rel_error(values, expected)
            for level in (1e-2, 1e-3, 1e-4):
                if error <= level and level not in first:
                    first[level] = steps
            if error <= goal:
                break
    return dict(lr=lr, steps=steps, warm_s=time.perf_counter() - began, error=error,
                reached=error <= goal, first=first)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--max-steps", type=int, default=100)
    parser.add_argument("--adam-steps", type=int, default=300)
    parser.add_argument("--lrs", type=float, nargs="+", default=[1e-2, 3e-2, 1e-1])
    parser.add_argument("--solvers", nargs="*",
                        default=["levenberg-marquardt", "gauss-newton", "bfgs"])
    parser.add_argument("--goal", type=float, default=None,
                        help="Adam's target error (default: LM's final error)")
    args = parser.parse_args()

    build, true, start_values, free, _ = PROBLEMS["b_glass"]
    truth = build(**true, width=args.width)
    start = build(**start_values, width=args.width)
    target = dh.render(truth)
    expected = expected_values(truth, free)
    print(f"problem (b) at {args.width}x{args.width}, {jax.default_backend()}, "
          f"{jnp.dtype(jnp.result_type(float)).name}")
    print(f"{'solver':<22}{'steps':>6}{'renders':>9}{'jacobians':>10}{'cold s':>9}"
          f"{'warm s':>9}{'max rel err':>13}  message")
    results = []
    for solver in args.solvers:
        r = run_optimistix(start, target, free, expected, solver, args.max_steps)
        results.append(r)
        print(f"{solver:<22}{r['steps']:>6}{r['renders']:>9}{r['jacobians']:>10}"
              f"{r['cold_s']:>9.2f}{r['warm_s']:>9.2f}{r['error']:>13.2e}  {r['message']}",
              flush=True)
    if args.goal is not None:
        goal = args.goal
    elif results:
        goal = results[0]["error"]
    else:
        goal = 1e-4
    print(f"\nAdam (optax), goal: max rel err {goal:.2e}, at most {args.adam_steps} steps")
    print(f"{'lr':>8}{'steps':>7}{'warm s':>9}{'max rel err':>13}  reached  "
          "first step (checked every 10) with error <= 1e-2 / 1e-3 / 1e-4")
    for lr in args.lrs:
        r = run_adam(start, target, free, expected, lr, args.adam_steps, goal)
        firsts = " / ".join(str(r["first"].get(level, "-")) for level in (1e-2, 1e-3, 1e-4))
        print(f"{lr:>8.0e}{r['steps']:>7}{r['warm_s']:>9.2f}{r['error']:>13.2e}  "
              f"{'yes' if r['reached'] else 'no':<7}  {firsts}", flush=True)


if __name__ == "__main__":
    main()
