"""Small scenes for the sharding scripts: cheap to compile, every term exercised."""

from __future__ import annotations

import diffhall as dh


def two_view_scene(depth: int = 0) -> dh.Scene:
    """A shiny sphere on a diffuse floor, seen by two cameras of different sizes.

    13 x 7 pixels do not split evenly over 2 or 4 devices, so that view also
    exercises the padding tiles.
    """
    front = dh.make_camera([0.0, 1.0, 5.0], [0.0, 0.0, 0.0], 40.0, 12, 10, name="front")
    side = dh.make_camera([4.0, 1.5, 3.0], [0.0, 0.0, 0.0], 45.0, 13, 7, name="side")
    return dh.make_scene(
        cameras=[front, side],
        materials={
            "red": dict(k_dr=0.7, k_sr=0.3, n=20.0, F_dr=[0.9, 0.2, 0.1]),
            "floor": dict(k_dr=0.8, k_sr=0.2, F_dr=[0.8, 0.8, 0.7]),
        },
        objects=[
            dict(type="sphere", center=[0.0, 0.0, 0.0], radius=1.0, material="red"),
            dict(type="plane", point=[0.0, -1.0, 0.0], normal=[0.0, 1.0, 0.0],
                 material="floor"),
        ],
        lights=[dict(position=[4.0, 5.0, 5.0, 1.0], color=[1.0, 1.0, 1.0])],
        ambient=0.1,
        background=[0.05, 0.05, 0.1],
        depth=depth,
    )


def searched_scene() -> dh.Scene:
    """The two-view scene with a glass icosphere mesh beside the sphere: 80 triangles,
    searched through their hierarchy (by diffhall._search's kernels on a CPU)."""
    from diffhall import mesh_shapes

    scene = two_view_scene(depth=1)
    v, f = mesh_shapes.icosphere(1)
    objects = [dict(type="sphere", center=[0.0, 0.0, 0.0], radius=1.0, material="red"),
               dict(type="mesh", vertices=v, faces=f, material="glass", smooth=True,
                    translate=[1.4, -0.3, 0.8], scale=[0.6, 0.6, 0.6]),
               dict(type="plane", point=[0.0, -1.0, 0.0], normal=[0.0, 1.0, 0.0],
                    material="floor")]
    return dh.make_scene(
        cameras=list(scene.cameras),
        materials={"red": dict(k_dr=0.7, k_sr=0.3, n=20.0, F_dr=[0.9, 0.2, 0.1]),
                   "floor": dict(k_dr=0.8, k_sr=0.2, F_dr=[0.8, 0.8, 0.7]),
                   "glass": dict(k_dr=0.05, k_sr=0.1, k_st=0.8, n=80.0, n_t=60.0, eta=1.5)},
        objects=objects,
        lights=[dict(position=[4.0, 5.0, 5.0, 1.0], color=[1.0, 1.0, 1.0])],
        ambient=0.1, background=[0.05, 0.05, 0.1], depth=1)
