"""Fits of a glass's eta and k_st where what decides eta is a texture seen through the
glass: a checker floor, an image-textured floor and an environment map, each filtered
over the rays' footprints (docs/model.md). Noise-free targets rendered at the true
values; several starts, both sides, share each scene's compiled fit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import diffhall as dh
import fitting

SCENES = Path(__file__).resolve().parents[1] / "data" / "scenes"
FREE = ["materials.glass.eta", "materials.glass.k_st"]
TRUE = {"materials.glass.eta": 1.52, "materials.glass.k_st": 0.85}


def small(name: str, width: int = 32, height: int = 24) -> dh.Scene:
    """A bundled scene at a small size (its camera otherwise as written)."""
    scene = dh.load_scene(SCENES / name)
    c = scene.cameras[0]
    camera = dh.make_camera(np.asarray(c.eye), np.asarray(c.look_at), float(c.fov), width,
                            height, up=np.asarray(c.up))
    return scene.replace(cameras=(camera,))


# (scene, starts as factors of the true (eta, k_st)): up to 10 % off in eta, 25 % in k_st
# (k_st at most 1), both sides
STARTS = [(0.9, 0.75), (1.1, 1.16), (0.9, 1.16), (1.1, 0.75)]
SCENE_NAMES = ["glass_on_checker.toml", "textured_floor.toml", "environment.toml"]


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_levenberg_marquardt_recovers_eta_and_k_st(name):
    truth = small(name)
    for path, value in TRUE.items():
        truth = truth.set(path, value)
    target = dh.render(truth)
    for f_eta, f_k in STARTS:
        start = truth.set(FREE[0], 1.52 * f_eta).set(FREE[1], 0.85 * f_k)
        result = fitting.fit(start, target, FREE, progress=False)
        assert result.converged, (name, f_eta, f_k, result.message)
        for path, value in TRUE.items():
            rel = abs(result.params[path] - value) / value
            assert rel <= 1e-4, f"{name} from {(f_eta, f_k)}: {path} = " \
                                f"{result.params[path]} ({rel:.1e} off)"
