"""Make the photo-like target of docs/photographs.md in data/photo/.

    python scripts/make_photo_target.py

A 48 x 48 scene (a clay sphere, a glossy blue sphere, a grey floor, one light) is
rendered with a foreign object in it that the scene file does not have (a small
yellow ball), and passed through a camera as a photograph would be: exposure x 0.7,
white balance (0.9, 1.0, 1.25), sensor noise, the sRGB curve, clipping and 8-bit
quantisation. Writes to data/photo/:

- ``truth.toml``: the scene without the foreign object, with the true materials;
- ``start.toml``: the same scene with the materials off by 25 to 50 % (the fit's start);
- ``target.png``: the photograph, 8-bit sRGB;
- ``mask.png``: 255 where the scene explains the photograph, 0 where the foreign
  object changes it (itself, its shadow, its reflection);
- ``FREE``: the paths ``diffhall fit`` frees, one a line.

Deterministic (a fixed seed): running it again writes the same files.
"""

from __future__ import annotations

from pathlib import Path

import imageio.v3 as iio
import numpy as np

import diffhall as dh

ROOT = Path(__file__).resolve().parent.parent
FOLDER = ROOT / "data" / "photo"

SIZE = 48
EXPOSURE = 0.7
WHITE_BALANCE = (0.9, 1.0, 1.25)
NOISE = 0.004  # linear, before the curve: about one 8-bit level in the mid-tones
SEED = 0

TRUE = {
    "clay": dict(k_dr=0.75, k_sr=0.2, n=12.0, F_dr=[0.8, 0.4, 0.25]),
    "plastic": dict(k_dr=0.55, k_sr=0.45, n=30.0, F_dr=[0.2, 0.35, 0.8]),
    "floor": dict(k_dr=0.6, F_dr=[0.75, 0.75, 0.7]),
}
START = {"clay": dict(k_dr=0.5, k_sr=0.3, n=20.0),
         "plastic": dict(k_dr=0.8, k_sr=0.3, n=20.0),
         "floor": dict(k_dr=0.8)}
FREE = [f"materials.{m}.{f}" for m, fields in START.items() for f in fields]

FOREIGN = dict(type="sphere", center=[0.55, -0.75, 1.1], radius=0.3, material="foreign")


def scene(materials: dict, *, foreign: bool = False) -> dh.Scene:
    materials = {k: dict(v) for k, v in materials.items()}
    objects = [
        dict(type="sphere", center=[-0.7, -0.1, 0.0], radius=0.85, material="clay"),
        dict(type="sphere", center=[0.9, -0.3, -0.3], radius=0.65, material="plastic"),
        dict(type="plane", point=[0.0, -0.95, 0.0], normal=[0.0, 1.0, 0.0], material="floor"),
    ]
    if foreign:
        materials["foreign"] = dict(k_dr=0.9, k_sr=0.3, n=20.0, F_dr=[0.95, 0.85, 0.1])
        objects.append(FOREIGN)
    return dh.make_scene(
        cameras=dh.make_camera([0.0, 1.2, 5.5], [0.0, -0.2, 0.0], 38.0, SIZE, SIZE),
        materials=materials, objects=objects,
        lights=[dict(position=[3.0, 5.0, 4.0, 1.0], color=[1.0, 1.0, 1.0])],
        ambient=[0.12, 0.12, 0.12], background=[0.3, 0.32, 0.35], depth=1,
    )


def start_materials() -> dict:
    out = {k: dict(v) for k, v in TRUE.items()}
    for name, fields in START.items():
        out[name].update(fields)
    return out


def photograph(linear: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The camera: gains, noise, the sRGB curve, clipping, 8-bit quantisation."""
    exposed = linear * EXPOSURE * np.asarray(WHITE_BALANCE)
    noisy = exposed + rng.normal(0.0, NOISE, exposed.shape)
    encoded = np.clip(dh.srgb_encode(np.maximum(noisy, 0.0)), 0.0, 1.0)
    return np.round(encoded * 255.0).astype(np.uint8)


def main() -> None:
    FOLDER.mkdir(parents=True, exist_ok=True)
    truth = scene(TRUE)
    clean = np.asarray(dh.render(truth), dtype=np.float64)
    with_foreign = np.asarray(dh.render(scene(TRUE, foreign=True)), dtype=np.float64)
    # wherever the foreign object changes the image: itself, its shadow, its reflection
    foreign = np.any(np.abs(with_foreign - clean) > 1e-6, axis=-1)
    target = photograph(with_foreign, np.random.default_rng(SEED))
    iio.imwrite(FOLDER / "target.png", target)
    iio.imwrite(FOLDER / "mask.png", np.where(foreign, 0, 255).astype(np.uint8))
    dh.save_scene(truth, FOLDER / "truth.toml")
    dh.save_scene(scene(start_materials()), FOLDER / "start.toml")
    (FOLDER / "FREE").write_text("\n".join(FREE) + "\n")
    print(f"wrote {FOLDER}: target.png ({SIZE}x{SIZE}, {int(foreign.sum())} pixels masked "
          f"out), mask.png, truth.toml, start.toml, FREE")


if __name__ == "__main__":
    main()
