"""Properties every render must have (docs/model.md), whatever the values.

One scene structure (``SPEC``) is compiled at depths 0, 1 and 2 through
``render_terms``; everything else changes values only (``scene.set``), so no
test here recompiles it.
"""

from __future__ import annotations

import copy
import functools
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

import diffhall as dh
from diffhall import hall

SPEC = dict(
    camera=dict(eye=[0.4, 2.6, 5.2], look_at=[0.0, -0.4, 0.0], fov=42.0, width=16, height=16),
    materials={
        "red": dict(k_dr=0.6, k_sr=0.4, n=20.0, F_dr=[0.9, 0.2, 0.1]),
        "chalk": dict(k_dr=0.9, F_dr=[0.8, 0.8, 0.7]),
        "glass": dict(k_dr=0.05, k_sr=0.2, k_st=0.85, n=50.0, n_t=20.0, eta=1.52,
                      F_st=[0.7, 1.0, 0.8], T=[0.9, 0.95, 0.9], fresnel="dielectric"),
        "floor": dict(k_dr=0.8, F_dr={"checker": {"colors": [[0.9, 0.9, 0.9], [0.2, 0.25, 0.3]],
                                                  "size": 0.7}}),
    },
    objects=[
        dict(type="sphere", center=[-1.1, -0.2, 0.0], radius=0.75, material="red"),
        dict(type="sphere", center=[0.0, -0.45, 1.2], radius=0.5, material="chalk"),
        dict(type="sphere", center=[1.0, 0.0, 0.3], radius=0.7, material="glass"),
        dict(type="plane", point=[0.0, -0.95, 0.0], normal=[0.0, 1.0, 0.0], material="floor"),
    ],
    lights=[dict(position=[4.0, 5.0, 5.0, 1.0], color=[1.0, 0.95, 0.9]),
            dict(position=[-1.0, 2.0, 1.0, 0.0], color=[0.3, 0.3, 0.4])],
    ambient=0.1, background=[0.05, 0.05, 0.1], depth=2,
)
LOCAL = ("ambient", "diffuse", "specular_reflection", "specular_transmission", "background")

# two float32 renders of the same scene, moved: twice the float32 error budget of
# test_reference_images (each differs from the exact image by at most that much)
ATOL, RTOL, MARGIN = 6e-5, 1e-3, 1e-4
# the same float32 formula in two differently compiled programs (XLA fuses and
# contracts to FMA differently per program): a few ulp, amplified by the lobes' pow
SAME_FORMULA = dict(rtol=2e-5, atol=1e-6)


def terms_of(scene) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in dh.render_terms(scene).items()}


def image_of(terms: dict[str, np.ndarray]) -> np.ndarray:
    return sum(terms.values())


@pytest.fixture(scope="module")
def scenes():
    base = ref.scene_from_spec(SPEC)
    return {d: base.replace(depth=d) for d in (0, 1, 2)}


@pytest.fixture(scope="module")
def reference_of():
    return {d: ref.render({**SPEC, "depth": d}) for d in (0, 1, 2)}


# --------------------------------------------------------------------- finite, >= 0

COLOUR = st.lists(st.floats(0.0, 1.0), min_size=3, max_size=3)
K = st.sampled_from([0.0, 1.0]) | st.floats(0.0, 1.0)
EXPONENT = st.sampled_from([0.0, 1e-3, 1.0, 1500.0]) | st.floats(0.0, 200.0)
ETA = st.sampled_from([1.0, 1.33, 2.417]) | st.floats(0.3, 3.0)


@st.composite
def values(draw, clear_of_floor: bool = False):
    """Random values for every material, light and medium parameter of SPEC.

    ``clear_of_floor`` keeps directional lights at least ~6° off the floor's plane:
    a shadow ray parallel to a plane crosses it at t ~ 1/cos or not at all, which
    float32 cannot decide for cos below ~1e-7 (all of the image would be exempt).
    """
    changes = {}
    for name in ("red", "chalk", "glass"):
        for field in ("k_dr", "k_sr", "k_st"):
            changes[f"materials.{name}.{field}"] = draw(K)
        changes[f"materials.{name}.n"] = draw(EXPONENT)
        changes[f"materials.{name}.n_t"] = draw(EXPONENT)
        changes[f"materials.{name}.eta"] = draw(ETA)
        for field in ("F_sr", "F_st", "T"):
            changes[f"materials.{name}.{field}"] = draw(COLOUR)
    changes["materials.floor.F_dr"] = [draw(COLOUR), draw(COLOUR)]
    changes["medium.eta"] = draw(ETA)
    changes["medium.T"] = draw(COLOUR)
    changes["ambient.color"] = draw(COLOUR)
    changes["background"] = draw(COLOUR)
    for i in (0, 1):
        xyz = draw(st.lists(st.floats(-6.0, 6.0), min_size=3, max_size=3))
        w = draw(st.sampled_from([0.0, 1.0]))
        if w == 0.0 and max(map(abs, xyz)) < 0.1:
            xyz = [0.0, 1.0, 0.0]
        if clear_of_floor and w == 0.0 and abs(xyz[1]) < 0.1 * max(map(abs, xyz)):
            xyz[1] = math.copysign(0.1 * max(map(abs, xyz)), xyz[1])
        changes[f"lights.{i}.position"] = [*xyz, w]
        changes[f"lights.{i}.color"] = draw(COLOUR)
    return changes


@settings(max_examples=12, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(changes=values())
def test_every_pixel_finite_and_nonnegative(scenes, changes):
    scene = scenes[2]
    for path, value in changes.items():
        scene = scene.set(path, value)
    terms = terms_of(scene)
    for name, term in terms.items():
        assert np.isfinite(term).all(), name
        assert (term >= 0).all(), name


def spec_with(changes: dict) -> dict:
    """SPEC with the values of ``changes`` (parameter paths, as scene.set takes them),
    rounded to float32 as the float32 scene holds them (a draw like 1e-120 is 0 there),
    subnormals read as 0 as the float32 renderer reads them."""
    spec = copy.deepcopy(SPEC)
    for path, value in changes.items():
        value = np.asarray(value, dtype=np.float32).astype(np.float64)
        # XLA's CPU arithmetic flushes float32 subnormals (below 1.2e-38) to 0
        value = np.where(np.abs(value) < np.finfo(np.float32).tiny, 0.0, value).tolist()
        head, *rest = path.split(".")
        if head == "materials":
            name, field = rest
            if field == "F_dr":
                spec["materials"][name]["F_dr"]["checker"]["colors"] = value
            else:
                spec["materials"][name][field] = value
        elif head == "lights":
            spec["lights"][int(rest[0])][rest[1]] = value
        else:
            key = {"medium.eta": "medium_eta", "medium.T": "medium_T",
                   "ambient.color": "ambient", "background": "background"}[path]
            spec[key] = value
    return spec


# no shrinking: each example costs a reference render, and a failure prints its values
@settings(max_examples=8, deadline=None, derandomize=True,
          phases=[Phase.explicit, Phase.generate],
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(changes=values(clear_of_floor=True))
def test_random_values_match_the_reference(scenes, changes):
    """Any values on this structure render as docs/model.md says (see test_reference_images
    for the tolerance and the exempt pixels)."""
    scene = scenes[2]
    for path, value in changes.items():
        scene = scene.set(path, value)
    image = image_of(terms_of(scene))
    expected = ref.render(spec_with(changes))
    exempt = expected["margin"] < MARGIN
    assert exempt.mean() < 0.1
    within = np.abs(image - expected["image"]) <= 3e-5 + 5e-4 * np.abs(expected["image"])
    bad = np.argwhere(~(within.all(axis=-1) | exempt))
    assert bad.size == 0, (f"{len(bad)} pixels differ, first {bad[:3].tolist()}: "
                           f"{image[tuple(bad[0])]} vs {expected['image'][tuple(bad[0])]}")


def test_degenerate_values_finite_and_nonnegative(scenes):
    """beta = 1 everywhere, exponents 0, T = 0, a light on the floor's plane."""
    scene = scenes[2]
    for path, value in (("materials.glass.eta", 1.0), ("materials.red.n", 0.0),
                        ("materials.glass.n_t", 0.0), ("materials.glass.T", 0.0),
                        ("medium.T", 0.0), ("lights.0.position", [0.3, -0.95, 0.2, 1.0]),
                        ("lights.1.position", [1.0, 0.0, 0.0, 0.0])):
        scene = scene.set(path, value)
    image = image_of(terms_of(scene))
    assert np.isfinite(image).all() and (image >= 0).all()


# ------------------------------------------------------------------------ depth


def test_depth_0_is_the_local_terms(scenes, reference_of):
    local_at_depth2 = sum(terms_of(scenes[2])[k] for k in LOCAL)
    depth0 = image_of(terms_of(scenes[0]))
    np.testing.assert_allclose(depth0, local_at_depth2, **SAME_FORMULA)
    zero = terms_of(scenes[0])
    np.testing.assert_array_equal(zero["reflection_from_surfaces"], 0.0)
    np.testing.assert_array_equal(zero["transmission_from_surfaces"], 0.0)
    # and the local terms are what the reference says they are
    ok = reference_of[0]["margin"] >= MARGIN
    np.testing.assert_allclose(depth0[ok], reference_of[0]["image"][ok], rtol=5e-4, atol=3e-5)


@pytest.mark.parametrize("depth", [0, 1])
def test_raising_depth_changes_only_pixels_reaching_specular_surfaces(
        scenes, reference_of, depth):
    before = image_of(terms_of(scenes[depth]))
    after = image_of(terms_of(scenes[depth + 1]))
    reaches = reference_of[depth]["reaches_specular"]
    # a pixel's tree near a silhouette may reach one in float32 and not in float64
    unsure = reference_of[depth]["margin"] < MARGIN
    unchanged = ~reaches & ~unsure
    changed = np.abs(after - before).max(axis=-1) > 1e-4
    assert unchanged.sum() > 20 and changed.sum() > 10
    np.testing.assert_allclose(after[unchanged], before[unchanged], **SAME_FORMULA)
    assert not (changed & ~reaches & ~unsure).any()


# ------------------------------------------------------------------ rigid motion


def rotation(axis, degrees) -> np.ndarray:
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    a = math.radians(degrees)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


def moved(scene, Rot, t):
    """The scene and its camera moved by x -> Rot x + t."""
    def point(p):
        return Rot @ np.asarray(p, dtype=float) + t

    def direction(v):
        return Rot @ np.asarray(v, dtype=float)

    for i, obj in enumerate(SPEC["objects"]):
        if obj["type"] == "sphere":
            scene = scene.set(f"objects.{i}.center", point(obj["center"]))
        else:
            scene = scene.set(f"objects.{i}.point", point(obj["point"]))
            scene = scene.set(f"objects.{i}.normal", direction(obj["normal"]))
    for i, light in enumerate(SPEC["lights"]):
        xyz, w = light["position"][:3], light["position"][3]
        xyz = point(xyz) if w == 1.0 else direction(xyz)
        scene = scene.set(f"lights.{i}.position", [*xyz, w])
    cam = SPEC["camera"]
    scene = scene.set("cameras.default.eye", point(cam["eye"]))
    scene = scene.set("cameras.default.look_at", point(cam["look_at"]))
    return scene.set("cameras.default.up", direction(cam.get("up", [0.0, 1.0, 0.0])))


# The checker is fixed to the world's axes. A quarter turn about y, then a shift
# of one cell along z, maps cells to cells of the same parity:
# floor(-x/s + 1) = -floor(x/s) for x/s not an integer.
QUARTER_TURN = rotation([0, 1, 0], 90.0)
CELL = 0.7


@pytest.mark.parametrize("motion", ["general", "checker_lattice"])
def test_rigid_motion_of_scene_and_camera_leaves_image_unchanged(scenes, reference_of, motion):
    scene = scenes[2]
    if motion == "general":
        # a uniform floor, so that the world-fixed checker does not matter
        scene = scene.set("materials.floor.F_dr", [[0.6, 0.5, 0.4], [0.6, 0.5, 0.4]])
        Rot, t = rotation([0.3, -1.0, 0.5], 37.0), np.array([1.5, -2.0, 0.7])
    else:
        Rot, t = QUARTER_TURN, np.array([2 * CELL, -4 * CELL, CELL])
    before = image_of(terms_of(scene))
    after = image_of(terms_of(moved(scene, Rot, t)))
    ok = reference_of[2]["margin"] >= MARGIN
    assert ok.mean() > 0.95
    np.testing.assert_allclose(after[ok], before[ok], rtol=RTOL, atol=ATOL)
    # not vacuous: the same motion without moving the camera changes the image
    fixed_camera = moved(scene, Rot, t)
    for field in ("eye", "look_at", "up"):
        fixed_camera = fixed_camera.set(f"cameras.default.{field}",
                                        SPEC["camera"].get(field, [0.0, 1.0, 0.0]))
    assert np.abs(image_of(terms_of(fixed_camera)) - before).max() > 0.1


# ------------------------------------------------------------- dielectric Fresnel


@pytest.mark.parametrize("eta", [1.33, 1.52, 2.417, 0.75])
def test_dielectric_R_at_normal_incidence(eta):
    N = V = jnp.asarray([[0.0, 0.0, 1.0]], jnp.float32)
    expected = ((eta - 1) / (eta + 1)) ** 2
    for near, far in ((1.0, eta), (eta, 1.0)):
        R = hall.dielectric_reflectance(N=N, V=V, eta_near=jnp.asarray([[near]], jnp.float32),
                                        eta_far=jnp.asarray([[far]], jnp.float32))
        np.testing.assert_allclose(float(R[0, 0]), expected, rtol=1e-5)
    # matched indices are no interface: R = 0 at every angle
    for cos_i in (1.0, 0.5, 0.01, 0.0):  # also exactly grazing, where sin_t² = 1
        V_i = jnp.asarray([[math.sqrt(1 - cos_i**2), 0.0, cos_i]], jnp.float32)
        same = hall.dielectric_reflectance(
            N=N, V=V_i, eta_near=jnp.asarray([[eta]], jnp.float32),
            eta_far=jnp.asarray([[eta]], jnp.float32))
        assert float(same[0, 0]) == 0.0, cos_i


PLANE_SPEC = dict(
    camera=dict(eye=[0.0, 3.0, 0.0], look_at=[0.0, 0.0, 0.0], up=[0.0, 0.0, -1.0], fov=100.0,
                width=9, height=9),
    materials={"water": dict(k_sr=1.0, k_st=1.0, eta=1.33, fresnel="dielectric")},
    objects=[dict(type="plane", point=[0, 0, 0], normal=[0, 1, 0], material="water")],
    background=[0.3, 0.6, 0.9], depth=1,
)


@pytest.fixture(scope="module")
def dielectric_plane():
    return ref.scene_from_spec(PLANE_SPEC)


@pytest.mark.parametrize("medium_eta, eta", [(1.0, 1.33), (1.0, 2.417), (1.52, 1.0)])
def test_dielectric_R_plus_one_minus_R_is_one(dielectric_plane, medium_eta, eta):
    """k_sr = k_st = F = T = 1 and both child rays see the background: the surface
    returns R bg + (1 - R) bg = bg at every angle, TIR (R = 1) included; the
    reflected share is R, ((eta - 1)/(eta + 1))² at the centre pixel (normal incidence)."""
    scene = dielectric_plane.set("medium.eta", medium_eta).set("materials.water.eta", eta)
    terms = terms_of(scene)
    bg = np.asarray(PLANE_SPEC["background"])
    np.testing.assert_allclose(image_of(terms), np.broadcast_to(bg, (9, 9, 3)), rtol=2e-6)
    R = terms["reflection_from_surfaces"] / bg
    np.testing.assert_allclose(R[4, 4], ((eta - medium_eta) / (eta + medium_eta)) ** 2,
                               rtol=1e-5)
    np.testing.assert_allclose(R + terms["transmission_from_surfaces"] / bg, 1.0, rtol=2e-6)
    expected = ref.render({**PLANE_SPEC, "medium_eta": medium_eta,
                           "materials": {"water": {**PLANE_SPEC["materials"]["water"],
                                                   "eta": eta}}})
    ok = expected["margin"] >= MARGIN
    np.testing.assert_allclose(terms["reflection_from_surfaces"][ok],
                               expected["reflection_from_surfaces"][ok], rtol=1e-4, atol=1e-6)
    assert np.ptp(R[..., 0]) > 0.01  # the wide view spans many angles
    if medium_eta > eta:  # beyond the critical angle: nothing transmitted, R = 1
        tir = (terms["transmission_from_surfaces"] == 0.0).all(axis=-1)
        assert tir.any()
        np.testing.assert_allclose(R[tir], 1.0, rtol=2e-6)


# ----------------------------------------------------------- spectrum axis, spp


def grey_spec(C: int, width: int, height: int, spp: int) -> dict:
    return dict(
        camera=dict(eye=[0.0, 0.5, 4.0], look_at=[0.0, 0.0, 0.0], fov=45.0, width=width,
                    height=height),
        materials={"ball": dict(k_dr=0.6, k_sr=0.5, k_st=0.3, n=10.0, eta=1.4, T=0.8),
                   "ground": dict(k_dr=0.7, F_dr={"checker": {"colors": [0.9, 0.3],
                                                              "size": 0.6}})},
        objects=[dict(type="sphere", center=[0.0, 0.0, 0.0], radius=1.0, material="ball"),
                 dict(type="plane", point=[0, -1.1, 0], normal=[0, 1, 0], material="ground")],
        lights=[dict(position=[2.0, 3.0, 2.0, 1.0], color=1.0)],
        ambient=0.1, background=0.25, depth=1, spp=spp, n_channels=C,
    )


@functools.cache
def grey_render(C: int, width: int, height: int, spp: int) -> np.ndarray:
    return np.asarray(dh.render(ref.scene_from_spec(grey_spec(C, width, height, spp))))


def test_spectrum_axis_of_any_length():
    """A grey scene rendered with C = 1 and C = 5 gives the same grey image."""
    images = {C: grey_render(C, 12, 10, 1) for C in (1, 5)}
    for C, image in images.items():
        assert image.shape == (10, 12, C) and np.isfinite(image).all()
        np.testing.assert_allclose(image, np.broadcast_to(images[1], image.shape), rtol=1e-6,
                                   atol=1e-7)
    assert images[1].max() > 0.3
    # channels are independent: a colour in one band shows in that band only
    five = ref.scene_from_spec(grey_spec(5, 12, 10, 1)).set("lights.0.color",
                                                            [1.0, 0.0, 0.0, 0.0, 2.0])
    image = np.asarray(dh.render(five))
    expected = ref.render({**grey_spec(5, 12, 10, 1),
                           "lights": [dict(position=[2.0, 3.0, 2.0, 1.0],
                                           color=[1.0, 0.0, 0.0, 0.0, 2.0])]})
    ok = expected["margin"] >= MARGIN
    np.testing.assert_allclose(image[ok], expected["image"][ok], rtol=5e-4, atol=3e-5)


def test_spp4_averages_the_2x2_subpixel_points():
    """With spp = 4, pixel (c, r) averages the points (c + 1/4 or 3/4, r + 1/4 or 3/4):
    exactly the pixel centres of the same view at twice the resolution."""
    fine = grey_render(1, 12, 10, 1)
    coarse = grey_render(1, 6, 5, 4)
    assert coarse.shape == (5, 6, 1)
    blocks = fine.reshape(5, 2, 6, 2, 1).mean(axis=(1, 3))
    np.testing.assert_allclose(coarse, blocks, rtol=1e-5, atol=1e-6)
    assert np.abs(coarse - fine[::2, ::2]).max() > 1e-3  # it is not one point per pixel


# ------------------------------------------------------------------ no retracing


def test_changing_any_value_does_not_retrace(scenes):
    """Every parameter path of the scene (materials, lights, medium, ambient,
    background, objects, camera) takes a new value without a new trace."""
    scene = eqx.tree_at(lambda s: s.cameras, scenes[0],
                        (dh.make_camera(SPEC["camera"]["eye"], SPEC["camera"]["look_at"],
                                        SPEC["camera"]["fov"], 4, 4),))

    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def render(s):
        return dh.render(s)

    render(scene)
    paths = scene.paths()
    kinds = {p.split(".")[0] for p in paths} | {p.split(".")[-1] for p in paths}
    assert {"materials", "lights", "ambient", "medium", "background", "objects", "cameras",
            "F_dr", "T", "eta", "position", "normal", "fov"} <= kinds
    for path in paths:
        old = np.asarray(scene.get(path))
        new = old * 0.93 + 0.031
        if path.endswith(".position"):
            new[3] = old[3]  # w stays 0 or 1
        changed = scene.set(path, new)
        assert not np.array_equal(np.asarray(changed.get(path)), old), path
        assert np.isfinite(np.asarray(render(changed))).all(), path
        # a Python scalar, broadcast where the leaf is a colour
        if old.ndim <= 1 and not path.endswith((".position", ".center", ".point", ".normal",
                                                ".eye", ".look_at", ".up")):
            render(scene.set(path, 0.5))
    assert eqx.debug.get_num_traces(render) == 1
