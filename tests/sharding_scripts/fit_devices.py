"""A two-view fit on one device and sharded over all forced host devices.

Run with ``XLA_FLAGS=--xla_force_host_platform_device_count=4``. Prints one JSON
line with both fits' results; the test compares them.
"""

from __future__ import annotations

import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import numpy as np  # noqa: E402
from _scenes import two_view_scene  # noqa: E402

import diffhall as dh  # noqa: E402
import fitting  # noqa: E402
from diffhall import sharding  # noqa: E402

FREE = ("materials.red.k_dr", "materials.floor.k_dr")


def main() -> None:
    truth = two_view_scene()
    # noise keeps the minimum away from zero residual, where float32 round-off
    # alone would decide when each fit stops
    rng = np.random.default_rng(0)
    targets = {}
    for cam in truth.cameras:
        clean = np.asarray(dh.render(truth, cam.name))
        targets[cam.name] = clean + 0.01 * rng.standard_normal(clean.shape)
    start = truth.set(FREE[0], 0.4).set(FREE[1], 0.5)
    mesh = sharding.make_mesh()
    out = {"n_devices": len(mesh.devices.ravel())}
    for label, m in (("single", None), ("sharded", mesh)):
        result = fitting.fit(start, targets, FREE, max_steps=30, progress=False, mesh=m)
        out[label] = dict(params=result.params, std_err=result.std_err, loss=result.loss,
                          steps=result.steps, converged=result.converged,
                          history=list(result.history))
    out["truth"] = {p: float(truth.get(p)) for p in FREE}
    out["start"] = {p: float(start.get(p)) for p in FREE}
    out["jax_devices"] = jax.device_count()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
