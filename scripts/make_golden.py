"""Regenerate the golden image of tests/test_golden.py.

    python scripts/make_golden.py

Renders GOLDEN_SPEC with diffhall (float32, the default), checks it against the
independent float64 reference of tests/reference.py, and writes to tests/golden/:

- ``hall_24.npy``: the image, (24, 24, 3) linear float32;
- ``hall_24_unstable.npy``: (24, 24) bool, pixels whose ray tree passes within
  1e-4 of a discontinuity (silhouettes, shadow and checker edges), where another
  float32 backend may legitimately differ;
- ``hall_24.png``: the image sRGB-encoded and enlarged 8x, for a person to look at.

Only regenerate after a change of the renderer that docs/model.md asks for, and look at
the PNG before committing it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
GOLDEN_DIR = ROOT / "tests" / "golden"
IMAGE = GOLDEN_DIR / "hall_24.npy"
UNSTABLE = GOLDEN_DIR / "hall_24_unstable.npy"
PNG = GOLDEN_DIR / "hall_24.png"
MARGIN = 1e-4

GOLDEN_SPEC = dict(
    camera=dict(eye=[0.0, 1.4, 5.5], look_at=[0.0, -0.1, 0.0], fov=45.0, width=24, height=24),
    materials={
        "red": dict(k_dr=0.75, k_sr=0.25, n=30.0, F_dr=[0.9, 0.15, 0.1]),
        "glass": dict(k_dr=0.02, k_sr=1.0, k_st=1.0, n=80.0, n_t=40.0, eta=1.52,
                      T=[0.85, 0.95, 0.9], fresnel="dielectric"),
        "mirror": dict(k_dr=0.05, k_sr=0.9, n=200.0, F_sr=[0.95, 0.9, 0.8]),
        "floor": dict(k_dr=0.85, k_sr=0.05, n=10.0,
                      F_dr={"checker": {"colors": [[0.9, 0.9, 0.85], [0.15, 0.2, 0.35]],
                                        "size": 0.6}}),
    },
    objects=[
        dict(type="sphere", center=[-1.25, -0.35, 0.2], radius=0.65, material="red"),
        dict(type="sphere", center=[0.25, -0.2, 0.9], radius=0.8, material="glass"),
        dict(type="sphere", center=[1.3, 0.1, -0.9], radius=1.1, material="mirror"),
        dict(type="plane", point=[0.0, -1.0, 0.0], normal=[0.0, 1.0, 0.0], material="floor"),
    ],
    lights=[dict(position=[3.0, 4.5, 4.0, 1.0], color=[1.0, 0.95, 0.85]),
            dict(position=[-1.0, 1.5, 0.5, 0.0], color=[0.25, 0.3, 0.4])],
    ambient=[0.08, 0.08, 0.1], background=[0.35, 0.5, 0.75], depth=3,
)


def srgb(linear: np.ndarray) -> np.ndarray:
    x = np.clip(linear, 0.0, 1.0)
    encoded = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
    return np.round(encoded * 255).astype(np.uint8)


def main() -> None:
    sys.path.insert(0, str(ROOT / "tests"))
    import reference as ref

    import diffhall as dh

    image = np.asarray(dh.render(ref.scene_from_spec(GOLDEN_SPEC)))
    expected = ref.render(GOLDEN_SPEC)
    unstable = expected["margin"] < MARGIN
    err = np.abs(image - expected["image"])
    bad = (err > 3e-5 + 5e-4 * np.abs(expected["image"])).any(axis=-1) & ~unstable
    if bad.any():
        raise SystemExit(f"diffhall disagrees with the reference at {np.argwhere(bad).tolist()}")
    GOLDEN_DIR.mkdir(parents=True, exist_ok=True)
    np.save(IMAGE, image.astype(np.float32))
    np.save(UNSTABLE, unstable)
    iio.imwrite(PNG, np.kron(srgb(image), np.ones((8, 8, 1), dtype=np.uint8)))
    print(f"wrote {IMAGE.name}, {UNSTABLE.name} ({int(unstable.sum())} unstable pixels), "
          f"{PNG.name}; max |diffhall - reference| on stable pixels "
          f"{err[~unstable].max():.2e}")


if __name__ == "__main__":
    main()
