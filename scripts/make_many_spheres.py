"""Writes data/scenes/spheres_1000.toml: 1,000 small spheres (plastic, glass, matte,
mirror) scattered over a checker floor under two lights, for scenes-of-many-objects
work and the objects benchmark. Deterministic: the layout comes from a fixed seed.

    python scripts/make_many_spheres.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import diffhall as dh

COUNT = 1000
OUT = Path(__file__).resolve().parent.parent / "data" / "scenes" / "spheres_1000.toml"


def many_spheres(count: int = COUNT, seed: int = 0) -> dh.Scene:
    """``count`` spheres of radius 0.06-0.16 resting on (or floating just above) the
    floor in a 6 x 6 field, in front of the camera; a quarter of each material."""
    rng = np.random.default_rng(seed)
    radius = rng.uniform(0.06, 0.16, count)
    x = rng.uniform(-3.0, 3.0, count)
    z = rng.uniform(-4.0, 2.0, count)
    y = -1.0 + radius + rng.choice([0.0, 0.3], count, p=[0.8, 0.2])
    kinds = ("plastic", "glass", "matte", "mirror")
    objects = [dict(type="sphere", center=[round(float(x[k]), 4), round(float(y[k]), 4),
                                           round(float(z[k]), 4)],
                    radius=round(float(radius[k]), 4), material=kinds[k % 4])
               for k in range(count)]
    objects.append(dict(type="plane", point=[0.0, -1.0, 0.0], normal=[0.0, 1.0, 0.0],
                        material="floor"))
    return dh.make_scene(
        cameras=dh.make_camera([0.0, 2.2, 5.5], [0.0, -0.8, -1.0], 50.0, 256, 256),
        materials={
            "plastic": dict(k_dr=0.6, k_sr=0.35, n=60.0, F_dr=[0.15, 0.45, 0.85]),
            "glass": dict(k_dr=0.02, k_sr=0.1, k_st=0.88, n=200.0, n_t=120.0, eta=1.5),
            "matte": dict(k_dr=0.9, F_dr=[0.85, 0.25, 0.15]),
            "mirror": dict(k_dr=0.05, k_sr=0.9, n=400.0, F_sr=[0.95, 0.9, 0.8]),
            "floor": dict(k_dr=0.8, F_dr={"checker": {"colors": [[0.9, 0.9, 0.85],
                                                                [0.25, 0.25, 0.3]],
                                                     "size": 0.5}}),
        },
        objects=objects,
        lights=[dict(position=[4.0, 6.0, 5.0, 1.0], color=[0.9, 0.85, 0.8]),
                dict(position=[-5.0, 4.0, -3.0, 1.0], color=[0.5, 0.55, 0.7])],
        ambient=0.12, background=[0.05, 0.07, 0.12], depth=3)


def main() -> None:
    header = ("# 1,000 small spheres (plastic, glass, matte, mirror) on a checker floor under\n"
              "# two lights, written by scripts/make_many_spheres.py. Rays search the\n"
              "# spheres through a bounding volume hierarchy (docs/performance.md).\n")
    OUT.write_text(header + dh.dumps_scene(many_spheres()))
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
