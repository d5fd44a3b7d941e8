"""Whole renders of small, varied scenes against the float64 NumPy reference.

Tolerance, from first principles. diffhall renders in float32 (unit roundoff
u = 6e-8); the reference in float64. Hit points of coordinates up to ~10 carry an
absolute error of ~1e-6, normals and directions derived from them ~1e-7 to 1e-6.
Each term is a product of values with such relative errors, except the specular
lobes max(0, x)^n, whose relative error is about n δx / x: with n up to 1000 that is
up to ~5e-4. So a pixel agrees when

    |diffhall - reference| <= ATOL + RTOL |reference|,  ATOL = 3e-5, RTOL = 5e-4,

with ATOL covering sums of ~20 terms near 0 (lobe flanks, Fresnel near 0). Measured
on these scenes: at most 5.3e-6 (1.3e-5 in an earlier framing of the n = 1000
mirrors). A wrong convention (a flipped normal, a wrong eta ratio, a missed
crossing) shows as 1e-2.

Only pixels whose ray tree comes within MARGIN of a discontinuity are exempt (a
silhouette, two surfaces at equal distance, a shadow edge, N·L = 0 with a specular
material, Hall's refraction test, the critical angle, a checker edge), measured in
the reference as the decision's distance from switching relative to the rounding
error of the quantity decided. 1e-4 is ~100x the float32 error of those quantities
even after three bounces, so a pixel beyond it cannot flip; exempt pixels are
counted, and the test fails if they are more than MAX_EXEMPT_FRACTION of the image
(0-4.4 % are, on these scenes).
"""

from __future__ import annotations

import jax
import numpy as np
import pytest
import reference as ref

import diffhall as dh
from diffhall import bvh, mesh_shapes

ATOL = 3e-5
RTOL = 5e-4
MARGIN = 1e-4
MAX_EXEMPT_FRACTION = 0.05

CUBE = mesh_shapes.cube()  # the cube [-1, 1]^3 as data: 8 vertices, 12 faces
CHECKER = {"checker": {"colors": [[0.9, 0.85, 0.8], [0.15, 0.2, 0.25]], "size": 0.7}}

SPECS = {
    # coloured glass and an opaque sphere on a checker floor; a point and a
    # directional light; coloured partial shadows; inside hits through the glass
    "glass_checker_depth3": dict(
        camera=dict(eye=[0.3, 2.6, 5.2], look_at=[0.0, -0.4, 0.0], fov=38.0,
                    width=16, height=14),
        materials={
            "red": dict(k_dr=0.7, k_sr=0.3, n=20.0, F_dr=[0.9, 0.2, 0.1]),
            "glass": dict(k_dr=0.05, k_sr=0.15, k_st=0.8, n=50.0, n_t=30.0, eta=1.52,
                          F_st=[0.6, 0.9, 0.7], T=[0.8, 0.95, 0.9]),
            "floor": dict(k_dr=0.8, k_sr=0.1, n=5.0, F_dr=CHECKER),
        },
        objects=[
            dict(type="sphere", center=[-0.8, 0.0, 0.0], radius=0.8, material="red"),
            dict(type="sphere", center=[0.9, 0.0, 0.5], radius=0.7, material="glass"),
            dict(type="plane", point=[0.0, -1.05, 0.0], normal=[0.0, 1.0, 0.0],
                 material="floor"),
        ],
        lights=[dict(position=[4.0, 5.0, 5.0, 1.0], color=[1.0, 0.9, 0.8]),
                dict(position=[-1.0, 2.0, 0.5, 0.0], color=[0.3, 0.3, 0.4])],
        ambient=[0.1, 0.1, 0.12], background=[0.05, 0.05, 0.1], depth=3,
    ),
    # air bubble (beta < 1 seen from the water) and a dielectric glass ball in a
    # coloured, absorbing water medium; both Fresnel modes; spp = 4
    "water_dielectric_spp4": dict(
        camera=dict(eye=[0.0, 0.5, 5.0], look_at=[0.0, 0.0, 0.0], fov=45.0,
                    width=12, height=12),
        materials={
            "bubble": dict(k_sr=1.0, k_st=1.0, eta=1.0, n=80.0, n_t=10.0,
                           fresnel="dielectric"),
            "glass": dict(k_dr=0.1, k_sr=0.8, k_st=0.9, eta=1.52, n=40.0, n_t=40.0,
                          T=[0.7, 0.8, 0.95], fresnel="dielectric"),
            "wall": dict(k_dr=0.9, F_dr=[0.3, 0.8, 0.4]),
        },
        objects=[
            dict(type="sphere", center=[-0.9, 0.0, 0.0], radius=0.8, material="bubble"),
            dict(type="sphere", center=[0.9, 0.1, -0.3], radius=0.75, material="glass"),
            dict(type="plane", point=[0.0, 0.0, -2.3], normal=[0.1, 0.0, 1.0],
                 material="wall"),
        ],
        lights=[dict(position=[2.0, 3.0, 4.0, 1.0], color=[1.0, 1.0, 1.0]),
                dict(position=[0.0, 0.0, -1.5, 1.0], color=[0.5, 0.4, 0.3])],
        ambient=0.05, background=[0.2, 0.3, 0.4], medium_eta=1.33,
        medium_T=[0.9, 0.95, 0.98], depth=3, spp=4,
    ),
    # the camera and a light inside a big translucent sphere: primary hits from
    # inside, shadow rays leaving P's own object through its far side; a checker ball
    "camera_inside_sphere": dict(
        camera=dict(eye=[0.0, 0.0, 1.5], look_at=[0.0, -0.3, 0.0], fov=70.0,
                    width=14, height=12),
        materials={
            "shell": dict(k_dr=0.4, k_sr=0.3, k_st=0.5, n=10.0, n_t=5.0, eta=1.2,
                          F_dr=[0.7, 0.6, 0.5], T=[0.9, 0.8, 0.7]),
            "ball": dict(k_dr=0.8, k_sr=0.2, n=15.0,
                         F_dr={"checker": {"colors": [[0.2, 0.5, 0.9], [0.9, 0.8, 0.1]],
                                           "size": 0.25}}),
        },
        objects=[
            dict(type="sphere", center=[0.0, 0.0, 0.0], radius=3.0, material="shell"),
            dict(type="sphere", center=[0.3, -0.5, -0.5], radius=0.6, material="ball"),
        ],
        lights=[dict(position=[1.0, 1.5, 0.5, 1.0], color=[1.0, 1.0, 0.9]),
                dict(position=[0.0, -1.0, -0.8, 0.0], color=[0.2, 0.3, 0.2])],
        ambient=0.08, background=[0.1, 0.2, 0.3], depth=2,
    ),
    # C = 1: a glass slab (plane) with a point light beneath it; specular
    # transmission from a light, refraction into the slab, opaque ball below
    "slab_light_below_C1": dict(
        camera=dict(eye=[0.0, 4.0, 1.5], look_at=[0.0, 0.0, 0.0], fov=50.0,
                    width=12, height=10),
        materials={
            "slab": dict(k_dr=0.1, k_sr=0.2, k_st=0.7, n=30.0, n_t=8.0, eta=1.5,
                         T=0.8),
            "ball": dict(k_dr=0.9, F_dr=0.6),
        },
        objects=[
            dict(type="plane", point=[0.0, 0.0, 0.0], normal=[0.0, 1.0, 0.1],
                 material="slab"),
            dict(type="sphere", center=[0.4, -1.2, 0.0], radius=0.5, material="ball"),
        ],
        lights=[dict(position=[0.2, -2.0, 0.3, 1.0], color=1.5),
                dict(position=[0.3, 1.0, 0.2, 0.0], color=0.4)],
        ambient=0.1, background=0.3, depth=1, n_channels=1,
    ),
    # C = 5: two mirrors facing each other through an absorbing coloured medium,
    # exponents at 0 and 1000, a checker on a sphere
    "mirrors_C5": dict(
        camera=dict(eye=[0.0, 0.3, 5.0], look_at=[0.0, 0.0, 0.0], fov=40.0,
                    width=16, height=10),
        materials={
            "mirror": dict(k_dr=0.1, k_sr=0.85, n=1000.0, F_sr=[1.0, 0.9, 0.8, 0.7, 0.6],
                           F_dr=[0.2, 0.4, 0.6, 0.8, 1.0]),
            "matte": dict(k_dr=0.6, k_sr=0.2, n=0.0,
                          F_dr={"checker": {"colors": [[0.9, 0.7, 0.5, 0.3, 0.1], [0.1] * 5],
                                            "size": 0.3}}),
            "ground": dict(k_dr=0.5, k_sr=0.4, n=3.0,
                           F_dr={"checker": {"colors": [[1.0] * 5, [0.1, 0.2, 0.3, 0.4, 0.5]],
                                             "size": 0.9}}),
        },
        objects=[
            dict(type="sphere", center=[-1.0, 0.0, 0.0], radius=0.9, material="mirror"),
            dict(type="sphere", center=[1.0, 0.0, 0.0], radius=0.9, material="mirror"),
            dict(type="sphere", center=[0.0, 1.0, -0.6], radius=0.5, material="matte"),
            dict(type="plane", point=[0.0, -0.95, 0.0], normal=[0.0, 1.0, 0.0],
                 material="ground"),
        ],
        lights=[dict(position=[3.0, 4.0, 3.0, 1.0], color=[1.0, 0.9, 0.8, 0.7, 0.6])],
        ambient=[0.05, 0.06, 0.07, 0.08, 0.09], background=[0.1, 0.2, 0.3, 0.4, 0.5],
        medium_T=[0.95, 0.9, 0.85, 0.8, 0.75], depth=3, n_channels=5,
    ),
    # twelve spheres, more than a handful (diffhall.intersect.FEW_OBJECTS): their
    # values are gathered by index, not selected by a chain; glass among them casts
    # coloured shadows through several spheres at once
    "twelve_spheres": dict(
        camera=dict(eye=[0.0, 3.0, 5.5], look_at=[0.0, -0.4, 0.0], fov=45.0,
                    width=16, height=16),
        materials={
            "red": dict(k_dr=0.7, k_sr=0.3, n=20.0, F_dr=[0.9, 0.2, 0.1]),
            "glass": dict(k_dr=0.05, k_sr=0.1, k_st=0.8, n=50.0, n_t=30.0, eta=1.5,
                          F_st=[0.7, 0.9, 0.8], T=[0.9, 0.95, 0.9]),
            "mirror": dict(k_dr=0.05, k_sr=0.9, n=200.0, F_sr=[0.9, 0.85, 0.7]),
            "floor": dict(k_dr=0.8, k_sr=0.1, n=5.0, F_dr=CHECKER),
        },
        objects=[dict(type="sphere", center=[(k % 4 - 1.5) * 0.95, -0.55 + 0.1 * (k % 3),
                                              (k // 4 - 1.0) * 0.95],
                      radius=0.33 + 0.03 * (k % 2), material=("red", "glass", "mirror")[k % 3])
                 for k in range(12)]
        + [dict(type="plane", point=[0.0, -1.0, 0.0], normal=[0.0, 1.0, 0.0], material="floor")],
        lights=[dict(position=[3.0, 5.0, 4.0, 1.0], color=[1.0, 0.95, 0.9]),
                dict(position=[-0.3, 1.0, 0.2, 0.0], color=[0.3, 0.3, 0.4])],
        ambient=[0.1, 0.1, 0.12], background=[0.05, 0.05, 0.1], depth=3,
    ),
    # triangle meshes: a glass cube (its shadow crosses two faces) and a mirrored,
    # turned plastic cube on the floor, placed by translate, scale and rotate
    "cubes": dict(
        camera=dict(eye=[0.0, 2.2, 5.0], look_at=[0.0, -0.3, 0.0], fov=45.0,
                    width=16, height=16),
        materials={
            "glass": dict(k_dr=0.05, k_sr=0.1, k_st=0.8, n=50.0, n_t=30.0, eta=1.45,
                          F_st=[0.8, 0.9, 0.85], T=[0.9, 0.95, 0.9], fresnel="dielectric"),
            "plastic": dict(k_dr=0.6, k_sr=0.3, n=30.0, F_dr=[0.2, 0.5, 0.9]),
            "floor": dict(k_dr=0.8, k_sr=0.1, n=5.0, F_dr=CHECKER),
        },
        objects=[
            dict(type="mesh", vertices=CUBE[0], faces=CUBE[1], material="glass",
                 translate=[-0.7, -0.35, 0.2], scale=0.6, rotate=[25.0, 40.0, 10.0]),
            dict(type="mesh", vertices=CUBE[0], faces=CUBE[1], material="plastic",
                 translate=[0.9, -0.6, -0.4], scale=[-0.4, 0.4, 0.5], rotate=[0.0, -30.0, 0.0]),
            dict(type="plane", point=[0.0, -1.0, 0.0], normal=[0.0, 1.0, 0.0], material="floor"),
        ],
        lights=[dict(position=[3.0, 5.0, 4.0, 1.0], color=[1.0, 0.95, 0.9]),
                dict(position=[-0.3, 1.0, 0.2, 0.0], color=[0.3, 0.3, 0.4])],
        ambient=[0.1, 0.1, 0.12], background=[0.05, 0.05, 0.1], depth=3,
    ),
}
# depth 0 against the reference: tests/test_properties.py::test_depth_0_is_the_local_terms


def compare(image: np.ndarray, expected: dict[str, np.ndarray]) -> tuple[np.ndarray, int]:
    """Per-pixel agreement mask and the number of exempt (near-discontinuity) pixels."""
    exempt = expected["margin"] < MARGIN
    within = np.abs(image - expected["image"]) <= ATOL + RTOL * np.abs(expected["image"])
    return within.all(axis=-1) | exempt, int(exempt.sum())


@pytest.mark.parametrize("name", sorted(SPECS))
def test_render_matches_reference(name):
    spec = SPECS[name]
    with pytest.MonkeyPatch.context() as patch:
        if name == "cubes":  # brute force in the reference, a hierarchy in the renderer
            patch.setattr(bvh, "MIN_TRIANGLES", 1)
        scene = ref.scene_from_spec(spec)
    assert (name == "cubes") == (scene.triangles is not None
                                 and scene.triangles.hierarchy is not None)
    image = np.asarray(dh.render(scene))
    expected = ref.render(spec)
    H, W = spec["camera"]["height"], spec["camera"]["width"]
    assert image.shape == expected["image"].shape == (H, W, spec.get("n_channels", 3))
    assert np.isfinite(image).all() and (image >= 0).all()
    ok, n_exempt = compare(image, expected)
    assert n_exempt <= MAX_EXEMPT_FRACTION * H * W, f"{n_exempt} of {H * W} pixels exempt"
    bad = np.argwhere(~ok)
    assert bad.size == 0, (
        f"{len(bad)} pixels differ (first {bad[:5].tolist()}): diffhall "
        f"{image[tuple(bad[0])].tolist()} vs reference {expected['image'][tuple(bad[0])].tolist()}"
    )
    # the scene is not trivially dark: the comparison saw real radiance
    assert expected["image"].max() > 0.1


# In float64 the same comparison leaves only float64 rounding: the float32 budget
# above scaled by u64 / u32 = 2^-29 is ~6e-14 absolute and ~1e-12 relative; allow
# ten times that. Agreement this close means the same conventions everywhere, down to
# the 1e-4 ray offsets and where distances are measured from (measured: 1e-14).
ATOL_64 = 1e-12
RTOL_64 = 1e-11
MARGIN_64 = 1e-10


@pytest.mark.parametrize("name", ["water_dielectric_spp4"])
def test_render_matches_reference_in_float64(name):
    spec = SPECS[name]
    with jax.enable_x64(True):
        image = np.asarray(dh.render(ref.scene_from_spec(spec)))
    assert image.dtype == np.float64
    expected = ref.render(spec)
    exempt = expected["margin"] < MARGIN_64
    assert exempt.sum() <= 2
    within = np.abs(image - expected["image"]) <= ATOL_64 + RTOL_64 * np.abs(expected["image"])
    bad = np.argwhere(~(within.all(axis=-1) | exempt))
    assert bad.size == 0, f"{len(bad)} pixels differ (first {bad[:5].tolist()})"
