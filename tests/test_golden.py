"""The golden image: a 24 x 24 render of scripts/make_golden.py's scene.

The golden was rendered by diffhall in float32 and checked against the float64
reference when it was made; a person looked at tests/golden/hall_24.png (a red
sphere, a dielectric glass sphere refracting the checker floor, a mirror sphere
reflecting sky and floor, under a pale blue background). This test guards it
against unintended change. Another float32 backend (GPU, other CPU) rounds
differently, so the tolerance is the float32 budget of test_reference_images, and
the pixels the generator marked unstable (ray trees within 1e-4 of a silhouette,
a shadow edge or a grazing checker edge: the horizon row and single edge pixels)
are not compared (beyond finite and >= 0).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import reference as ref

import diffhall as dh

ROOT = Path(__file__).resolve().parent.parent


def load_generator():
    path = ROOT / "scripts" / "make_golden.py"
    spec = importlib.util.spec_from_file_location("make_golden", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_golden_image():
    gen = load_generator()
    golden = np.load(gen.IMAGE)
    unstable = np.load(gen.UNSTABLE)
    assert golden.shape == (24, 24, 3) and unstable.shape == (24, 24)
    assert unstable.mean() < 0.1
    image = np.asarray(dh.render(ref.scene_from_spec(gen.GOLDEN_SPEC)))
    assert image.shape == golden.shape and image.dtype == np.float32
    stable = ~unstable
    np.testing.assert_allclose(image[stable], golden[stable], rtol=5e-4, atol=3e-5)
    assert np.isfinite(image).all() and (image >= 0).all()
    # the picture has what a person saw in it: sky at the top, red at the left
    np.testing.assert_allclose(image[0, 0], gen.GOLDEN_SPEC["background"], rtol=1e-6)
    left = image[10:14, 3:7].mean(axis=(0, 1))
    assert left[0] > 2 * left[1] and left[0] > 2 * left[2]
