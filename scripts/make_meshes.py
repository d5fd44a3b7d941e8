"""Write the example meshes of data/meshes/, from diffhall.mesh_shapes (no downloads).

    python scripts/make_meshes.py

- ``icosphere_1.obj`` ... ``icosphere_4.obj``: the unit sphere, 80 to 5120 triangles.
- ``cube.obj``: the cube [-1, 1]^3, 12 triangles.
- ``torus_knot.obj``: a tube of radius 0.15 around the (2, 3) torus knot (the trefoil)
  on the torus of radii 1 and 0.4 about z, 1000 x 50 quads: 100,000 triangles.
- ``teapot.obj``: the Utah teapot (y up, on y = 0, height 3.15), its 32 Bézier patches
  at 12 x 12 quads, welded and closed (see ``mesh_shapes.teapot``).

Every mesh is closed and wound counter-clockwise seen from outside (checked here:
``is_closed`` and a positive signed volume). Positions are written with 6 significant
digits, no normals (``smooth = true`` computes area-weighted ones). The output is the
same on every run.
"""

from __future__ import annotations

from pathlib import Path

from diffhall import mesh_shapes
from diffhall.mesh_file import is_closed, signed_volume, write_obj

OUT = Path(__file__).resolve().parent.parent / "data" / "meshes"
MESHES = {
    **{f"icosphere_{level}": (lambda level=level: mesh_shapes.icosphere(level))
       for level in (1, 2, 3, 4)},
    "cube": mesh_shapes.cube,
    "torus_knot": mesh_shapes.torus_knot,
    "teapot": mesh_shapes.teapot,
}


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    for name, make in MESHES.items():
        vertices, faces = make()
        if not is_closed(faces) or signed_volume(vertices, faces) <= 0:
            raise SystemExit(f"{name}: not closed and outward")
        path = OUT / f"{name}.obj"
        write_obj(path, vertices, faces,
                  comment=f"{name}: written by scripts/make_meshes.py from "
                          f"diffhall.mesh_shapes\n{len(vertices)} vertices, "
                          f"{len(faces)} triangles, counter-clockwise from outside")
        print(f"{path.relative_to(OUT.parent.parent)}: {len(faces)} triangles, "
              f"{path.stat().st_size / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
