"""Write the example textures of data/textures/, from formulas (no randomness).

    python scripts/make_textures.py

- ``wood.png``: 64 x 64 RGB, sRGB 8-bit: wavy dark rings on light wood with a fine
  grain, every term periodic over the image, so it tiles without a seam.
- ``stripes.png``: 32 x 32 grey, sRGB 8-bit: vertical white and black stripes, four
  texels each, so that what a glass ball disperses shows as colour fringes at their
  edges.
- ``sky.npy``: a 128 x 64 equirectangular environment (linear float32, +y up, the
  centre column seen looking along -z): white at the horizon to blue at the zenith,
  grey below, a broad glow around the sun, and along the horizon a band whose hue turns once around
  it, so that what glass refracts can be told apart.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from diffhall.images import save_image, srgb_decode

OUT = Path(__file__).resolve().parent.parent / "data" / "textures"
TAU = 2.0 * np.pi


def wood(size: int = 64) -> np.ndarray:
    """Linear RGB (size, size, 3): the rings' phase is a sum of whole periods of x and y."""
    y, x = np.mgrid[0:size, 0:size] / size
    phase = (TAU * 3 * x + 1.3 * np.sin(TAU * y) + 0.6 * np.sin(TAU * (2 * y + x))
             + 0.4 * np.cos(TAU * (x - 3 * y)))
    rings = (0.5 + 0.5 * np.cos(phase)) ** 3  # narrow dark bands, wide light ones
    grain = 0.5 + 0.5 * np.sin(TAU * 16 * x + 2.0 * np.sin(TAU * 2 * y))
    light = np.array([0.87, 0.66, 0.42])  # sRGB-encoded colours
    dark = np.array([0.30, 0.15, 0.05])
    encoded = light + (dark - light) * rings[..., None]
    encoded = encoded * (0.92 + 0.08 * grain[..., None])
    return srgb_decode(encoded)


def sky(width: int = 128, height: int = 64) -> np.ndarray:
    """Linear RGB (height, width, 3), texel centres at half-integers of (u w, (1 - v) h)."""
    rows, cols = np.mgrid[0:height, 0:width]
    lat = (0.5 - (rows + 0.5) / height) * np.pi
    lon = ((cols + 0.5) / width - 0.5) * TAU  # 0 looking along -z, pi/2 along +x
    d = np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), -np.cos(lat) * np.cos(lon)], -1)

    up = np.clip(lat / (0.5 * np.pi), 0.0, 1.0)[..., None] ** 0.6
    down = np.clip(-lat / (0.5 * np.pi), 0.0, 1.0)[..., None] ** 0.5
    horizon = np.array([1.0, 1.0, 1.0])
    zenith = np.array([0.12, 0.3, 0.9])
    ground = np.array([0.25, 0.24, 0.22])
    image = np.where(lat[..., None] >= 0, horizon + (zenith - horizon) * up,
                     horizon + (ground - horizon) * down)

    # a band of colour along the horizon whose hue turns once around it, fading away
    # from the horizon: every direction's colour is its own, so what the glass
    # refracts changes one way as eta does (a pattern that repeats around the horizon
    # would match a shifted copy of itself at another eta)
    hue = (lon / TAU) % 1.0
    band = 0.8 * np.exp(-(lat / np.deg2rad(25.0)) ** 2)
    colour = 0.5 + 0.45 * np.cos(TAU * (hue[..., None] + np.array([0.0, 1 / 3, 2 / 3])))
    image = image + (colour - image) * band[..., None]

    sun_dir = np.array([np.cos(0.6) * np.sin(0.7), np.sin(0.6), -np.cos(0.6) * np.cos(0.7)])
    angle = np.arccos(np.clip(d @ sun_dir, -1.0, 1.0))
    sun = 1.5 * np.exp(-(angle / 0.25) ** 2)
    return image + sun[..., None] * np.array([1.0, 0.95, 0.85])


def stripes(size: int = 32, width: int = 4) -> np.ndarray:
    """Linear grey (size, size): columns alternate between white and near-black."""
    white = ((np.arange(size) // width) % 2 == 0).astype(float)
    return np.broadcast_to(0.03 + 0.97 * white, (size, size)).copy()


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    save_image(OUT / "wood.png", wood())
    save_image(OUT / "stripes.png", stripes())
    save_image(OUT / "sky.npy", sky().astype(np.float32))
    print(f"wrote {OUT / 'wood.png'}, {OUT / 'stripes.png'} and {OUT / 'sky.npy'}")


if __name__ == "__main__":
    main()
