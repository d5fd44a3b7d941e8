"""Calibrated error bars: with Gaussian noise on the targets, about 95 % of the true
values lie within ±2 reported std_err.

One problem (the plastic sphere of test_fitting, same structure, so one compiled
solver) fitted against 50 independent noise draws; 3 parameters each, 150 checks.
For exact 2-sigma intervals the fraction inside is 0.954 and lies in [0.85, 0.99]
with probability above 0.99 at this sample size.
"""

from __future__ import annotations

import numpy as np
from test_fitting import PROBLEMS

import diffhall as dh
import fitting

SIGMA = 0.01
SEEDS = range(50)


def test_two_std_err_cover_the_truth_about_95_percent_of_the_time():
    build, true, start, free, _ = PROBLEMS["a_plastic"]
    truth = build(**true)
    clean = np.asarray(dh.render(truth))
    true_values = {path: float(truth.get(path)) for path in free}
    inside, sigma_hat = [], []
    for seed in SEEDS:
        noise = np.random.default_rng(seed).normal(0.0, SIGMA, clean.shape)
        result = fitting.fit(build(**start), clean + noise, free, progress=False)
        assert result.converged, (seed, result.message)
        for path in free:
            std = result.std_err[path]
            assert std is not None and std > 0
            inside.append(abs(result.params[path] - true_values[path]) <= 2 * std)
        sigma_hat.append(np.sqrt(result.loss * clean.size / (clean.size - len(free))))
    fraction = float(np.mean(inside))
    assert 0.85 <= fraction <= 0.99, f"{fraction:.3f} of true values inside ±2 std_err"
    # sigma^2 = RSS / (m - p) estimates the noise level itself
    np.testing.assert_allclose(np.mean(sigma_hat), SIGMA, rtol=0.02)
