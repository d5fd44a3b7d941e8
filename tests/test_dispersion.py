"""Dispersion (docs/model.md): indices of refraction per channel and laws of the
wavelength, each channel traced with its own index, their derivatives, the scene
file's forms, spectral PNGs and a fit of n_d and the Abbe number."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffhall as dh
import fitting
from diffhall import cli
from diffhall.dispersion import FRAUNHOFER_NM, GLASSES, abbe_index, channel_indices, sellmeier_index
from diffhall.metals import METALS, RGB_WAVELENGTHS_NM, TABLES, metal_index
from diffhall.spectra import spectrum_to_srgb
from fitting._fit import column_scale

SCENES = Path(__file__).resolve().parents[1] / "data" / "scenes"


def glass_scene(eta, *, medium_eta: float = 1.0, width: int = 16, height: int = 16,
                wavelengths=None, flint=None) -> dh.Scene:
    """A glass sphere over a box-filtered checker floor, and a diffuse sphere (or, with
    ``flint``, a second glass of that eta)."""
    C = 3 if wavelengths is None else len(wavelengths)
    red = dict(k_dr=0.7, F_dr=np.linspace(0.9, 0.1, C)) if flint is None else dict(
        k_sr=0.1, k_st=0.85, n=60.0, n_t=30.0, eta=flint, fresnel="dielectric")
    return dh.make_scene(
        cameras=dh.make_camera([0.0, 0.8, 4.5], [0.0, -0.2, 0.0], 40.0, width, height),
        materials={
            "glass": dict(k_sr=0.1, k_st=0.85, n=60.0, n_t=30.0, eta=eta,
                          fresnel="dielectric"),
            "floor": dict(k_dr=0.8, F_dr={"checker": {"colors": [0.9, 0.15], "size": 0.5}}),
            "red": red,
        },
        objects=[
            dict(type="sphere", center=[0.0, 0.0, 0.0], radius=1.0, material="glass"),
            dict(type="sphere", center=[1.6, -0.5, -1.0], radius=0.5, material="red"),
            dict(type="plane", point=[0.0, -1.0, 0.0], normal=[0.0, 1.0, 0.0],
                 material="floor"),
        ],
        lights=[dict(position=[-2.0, 4.0, 3.0, 1.0], color=1.0)],
        ambient=0.3, background=0.4, medium_eta=medium_eta, depth=3,
        wavelengths=wavelengths,
    )


def forced_colour_law(scene: dh.Scene) -> dh.Scene:
    """The scene with its glass's eta taken as a colour (one index per channel) even
    where its channels are equal: the dispersive path."""
    laws = tuple("colour" if name == "glass" else scene.materials.law(m)
                 for m, name in enumerate(scene.materials.names))
    return dataclasses.replace(scene, materials=dataclasses.replace(scene.materials,
                                                                    eta_law=laws))


# ------------------------------------------------------------------------------ laws


def test_sellmeier_bk7_has_its_catalogue_n_d_and_abbe_number():
    B, C = (np.asarray(x) for x in GLASSES["BK7"])
    n_F, n_d, n_C = (float(sellmeier_index(B, C, FRAUNHOFER_NM[k])) for k in "FdC")
    assert abs(n_d - 1.5168) < 5e-5
    assert abs((n_d - 1.0) / (n_F - n_C) - 64.17) < 0.1
    B, C = (np.asarray(x) for x in GLASSES["F2"])
    n_F, n_d, n_C = (float(sellmeier_index(B, C, FRAUNHOFER_NM[k])) for k in "FdC")
    assert abs(n_d - 1.6200) < 5e-4
    assert abs((n_d - 1.0) / (n_F - n_C) - 36.37) < 0.1


@pytest.mark.parametrize("n_d, abbe", [(1.5168, 64.17), (1.62, 36.37), (1.33, 55.0)])
def test_abbe_law_reproduces_n_d_and_the_abbe_number(n_d, abbe):
    n_F, n, n_C = (float(abbe_index(jnp.asarray(n_d), jnp.asarray(abbe),
                                    jnp.asarray(FRAUNHOFER_NM[k]))) for k in "FdC")
    assert abs(n - n_d) < 1e-6
    assert abs((n - 1.0) / (n_F - n_C) - abbe) < 1e-3 * abbe
    assert n_F > n > n_C  # normal dispersion: blue bends more


def test_every_law_per_channel():
    wavelengths = [450.0, 550.0, 650.0, 700.0]
    laws = {"a": 1.5, "b": [1.3, 1.4, 1.5, 1.6], "c": {"n_d": 1.6, "abbe": 40.0}, "d": "F2"}
    scene = dh.make_scene(
        cameras=dh.make_camera([0, 0, 5], [0, 0, 0], 30.0, 8, 8),
        materials={k: dict(eta=v, k_st=0.5) for k, v in laws.items()}, objects=[],
        wavelengths=wavelengths)
    assert scene.materials.eta_law == ("scalar", "colour", "abbe", "sellmeier")
    got = np.asarray(channel_indices(scene.materials, scene.channel_wavelengths()))
    w = np.asarray(wavelengths)
    np.testing.assert_allclose(got[0], 1.5)
    np.testing.assert_allclose(got[1], laws["b"])
    np.testing.assert_allclose(got[2], abbe_index(1.6, 40.0, w), rtol=1e-6)
    np.testing.assert_allclose(got[3], sellmeier_index(np.asarray(GLASSES["F2"][0]),
                                                       np.asarray(GLASSES["F2"][1]), w),
                               rtol=1e-6)
    assert np.all(np.diff(got[2:], axis=1) < 0)  # the index falls towards the red


# ------------------------------------------------------------------------- rendering


@pytest.fixture(scope="module")
def colour_scene() -> dh.Scene:
    return forced_colour_law(glass_scene([1.3, 1.5, 1.7]))


def test_equal_indices_in_every_channel_render_what_one_index_renders(colour_scene):
    scalar = glass_scene(1.52)
    assert not scalar.dispersive
    # a colour of equal indices is read as the scalar: it costs what the scalar does
    assert glass_scene([1.52] * 3).materials.eta_law == ()
    dispersive = colour_scene.set("materials.glass.eta", [1.52] * 3)
    assert dispersive.dispersive
    np.testing.assert_array_equal(np.asarray(dh.render(dispersive)),
                                  np.asarray(dh.render(scalar)))


@pytest.mark.parametrize("indices, medium_eta", [
    ([1.3, 1.5, 1.7], 1.0),
    # inside a denser medium: the sphere's edge reflects totally in some channels only
    ([1.0, 1.25, 1.45], 1.5),
])
def test_each_channel_is_traced_with_its_own_index(colour_scene, indices, medium_eta):
    scene = colour_scene.set("materials.glass.eta", indices).set("medium.eta", medium_eta)
    image = np.asarray(dh.render(scene))
    assert np.all(np.isfinite(image))
    for c, eta in enumerate(indices):
        alone = np.asarray(dh.render(glass_scene(eta, medium_eta=medium_eta)))
        np.testing.assert_array_equal(image[..., c], alone[..., c])
    # the channels see different things through the glass
    assert np.max(np.abs(image[..., 0] - image[..., 2])) > 0.05


def test_total_internal_reflection_per_channel():
    """From a denser medium, rays meet the sphere past the critical angle of the
    channels of lower index over a wider ring: fewer of its pixels transmit."""
    medium_eta, indices = 1.5, [1.0, 1.25, 1.45]
    scene = forced_colour_law(glass_scene(indices, medium_eta=medium_eta, width=32,
                                          height=32))
    transmitted = np.asarray(dh.render_terms(scene)["transmission_from_surfaces"])
    # only the glass transmits, and what it transmits is lit (ambient, background)
    counts = [int((transmitted[..., c] > 0).sum()) for c in range(3)]
    assert 0 < counts[0] < counts[1] < counts[2]


# ------------------------------------------------------------------------ derivatives


WAVELENGTHS_4 = [420.0, 500.0, 580.0, 660.0]
LAW_PATHS = ["materials.glass.eta", "materials.red.eta.n_d", "materials.red.eta.abbe"]


def two_glasses(medium_eta: float, indices) -> dh.Scene:
    """A glass of one index per channel and one of the Abbe law, at four wavelengths:
    one structure for both derivative tests (their programs compile once)."""
    return forced_colour_law(glass_scene(indices, medium_eta=medium_eta,
                                         wavelengths=WAVELENGTHS_4,
                                         flint={"n_d": 1.62, "abbe": 36.4}))


def _central_difference(scene, path, step):
    value = np.asarray(scene.get(path), float)
    plus, minus = scene.set(path, value + step), scene.set(path, value - step)
    h = float(np.max(np.abs(step)))
    return (np.asarray(dh.render(plus)) - np.asarray(dh.render(minus))) / (2 * h), plus, minus


def _agrees_at_smooth_pixels(got, difference):
    assert np.max(np.abs(difference)) > 1e-5  # the Abbe number's is ~1e-4
    # pixels away from edges: where the difference and the derivative agree in scale
    # (an edge crossed by the step makes the difference jump)
    smooth = np.abs(difference) < 100 * np.max(np.abs(got))
    assert smooth.mean() > 0.97
    np.testing.assert_allclose(got[smooth], difference[smooth], rtol=1e-4,
                               atol=1e-5 * np.max(np.abs(got)))


def test_derivatives_of_indices_and_laws_equal_central_differences():
    with jax.enable_x64(True):
        base = two_glasses(1.0, [1.45, 1.5, 1.55, 1.6])
        images = dh.derivative_images(base, LAW_PATHS)
        target = dh.render(base.set(LAW_PATHS[2], 20.0).set(LAW_PATHS[0], [1.5] * 4))
        _, grad = dh.loss_and_grad(base, target)
        names = base.materials.names
        glass, flint = names.index("glass"), names.index("red")
        leaves = (grad.materials.eta_channels[glass, 1], grad.materials.n_d[flint],
                  grad.materials.abbe[flint])

        def loss(s):
            return float(jnp.mean((dh.render(s) - target) ** 2))

        for path, leaf, h in zip(LAW_PATHS, leaves, (1e-6, 1e-6, 1e-4)):
            colour = path == LAW_PATHS[0]
            step = np.asarray([0.0, h, 0.0, 0.0]) if colour else h
            got = np.asarray(images[path])
            got = got[1] if colour else got
            assert np.all(np.isfinite(got)) and np.isfinite(float(leaf))
            difference, plus, minus = _central_difference(base, path, step)
            _agrees_at_smooth_pixels(got, difference)
            want = (loss(plus) - loss(minus)) / (2 * h)
            np.testing.assert_allclose(float(leaf), want, rtol=1e-3)
        # an index changes its own channel only
        for c in range(4):
            others = [k for k in range(4) if k != c]
            assert np.max(np.abs(images[LAW_PATHS[0]][c][..., c])) > 1e-3
            assert np.max(np.abs(images[LAW_PATHS[0]][c][..., others])) == 0.0


def test_derivatives_are_finite_under_total_internal_reflection_per_channel():
    with jax.enable_x64(True):
        # in a denser medium: past each channel's own critical angle at the first
        # glass's rim, the Abbe glass's channels at theirs
        scene = two_glasses(1.5, [1.0, 1.2, 1.35, 1.45])
        images = dh.derivative_images(scene, LAW_PATHS)
        for path in LAW_PATHS:
            assert np.all(np.isfinite(np.asarray(images[path]))), path
        got = np.asarray(images[LAW_PATHS[0]])[1]
        difference, _, _ = _central_difference(scene, LAW_PATHS[0],
                                               np.asarray([0.0, 1e-6, 0.0, 0.0]))
        _agrees_at_smooth_pixels(got, difference)


# ------------------------------------------------------------------------ scene file


def test_the_scene_file_reads_and_writes_every_form(tmp_path):
    scene = dh.load_scene(SCENES / "dispersion.toml")
    assert scene.n_channels == 8 and scene.dispersive
    assert scene.materials.eta_law == ("sellmeier", "sellmeier", "scalar")
    assert "materials.crown.eta.sellmeier.B" in scene.paths()
    assert "materials.crown.eta" not in scene.paths()
    text = (SCENES / "dispersion.toml").read_text()
    text = text.replace('eta = "BK7"', "eta = { n_d = 1.5168, abbe = 64.17 }").replace(
        'eta = "F2"', "eta = [1.64, 1.635, 1.63, 1.625, 1.62, 1.617, 1.615, 1.613]")
    edited = dh.loads_scene(text, filename=str(SCENES / "edited.toml"))
    assert edited.materials.eta_law == ("abbe", "colour", "scalar")
    assert edited.get("materials.crown.eta.abbe") == pytest.approx(64.17)
    np.testing.assert_allclose(edited.get("materials.flint.eta")[0], 1.64)
    for original in (scene, edited):
        dh.save_scene(original, tmp_path / "again.toml")
        again = dh.load_scene(tmp_path / "again.toml")
        assert again.materials.eta_law == original.materials.eta_law
        np.testing.assert_array_equal(np.asarray(again.wavelengths),
                                      np.asarray(original.wavelengths))
        for a, b in zip(jax.tree.leaves(original.materials), jax.tree.leaves(again.materials)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


BAD = [
    ("wavelengths = [400.0, 440.0", "wavelengths = [400.0, 380.0", "strictly increasing"),
    ("wavelengths = [400.0,", "wavelengths = [900.0,", "outside 360..830"),
    ("color = 0.6", "color = [0.6, 0.6]", "expected a colour of length 8"),
    ('eta = "BK7"', 'eta = "BK8"', "unknown refractive index name 'BK8'"),
    ('eta = "F2"', "eta = { n_d = 1.6 }", "expected a law"),
    ('eta = "F2"', "eta = { n_d = 1.6, abbe = -3.0 }", "abbe: expected a number > 0"),
    ('eta = "F2"', "eta = { sellmeier = { B = [1.0, 2.0, 3.0] } }", "sellmeier.C: missing"),
    ('eta = "F2"', "eta = { sellmeier = { B = [1.0, 2.0], C = [1.0, 2.0, 3.0] } }",
     "sellmeier.B: expected a list of 3"),
    ('eta = "F2"', "eta = [1.6, 1.6]", "expected a colour of indices of length 8"),
]


@pytest.mark.parametrize("old, new, words", BAD, ids=range(len(BAD)))
def test_bad_dispersion_input_is_refused_with_its_line(old, new, words):
    text = (SCENES / "dispersion.toml").read_text()
    assert old in text
    with pytest.raises(dh.SceneError, match=words) as err:
        dh.loads_scene(text.replace(old, new, 1), filename="d.toml")
    assert str(err.value).startswith("d.toml:")


def test_laws_and_named_metals_need_wavelengths():
    cam = dh.make_camera([0, 0, 5], [0, 0, 0], 30.0, 8, 8)
    with pytest.raises(dh.SceneError, match="needs the channels' wavelengths"):
        dh.make_scene(cameras=cam, materials={"g": dict(eta="BK7")}, objects=[],
                      n_channels=5)
    gold = {"m": dict(eta="gold", fresnel="conductor", k_sr=1.0)}
    with pytest.raises(dh.SceneError, match="named metal needs the channels' wavelengths"):
        dh.make_scene(cameras=cam, materials=gold, objects=[], n_channels=5)
    # at other wavelengths, the published tables interpolated; at R, G, B's the same
    # values to their rounding
    for wavelengths in ([400.0, 500.0, 600.0, 700.0, 800.0], list(RGB_WAVELENGTHS_NM)):
        scene = dh.make_scene(cameras=cam, materials=gold, objects=[], wavelengths=wavelengths)
        n, k = (np.asarray(scene.get(f"materials.m.{f}")) for f in ("eta", "kappa"))
        table = TABLES["gold"]
        np.testing.assert_allclose(n, np.interp(np.asarray(wavelengths) / 1e3, table[:, 0],
                                                table[:, 1]), rtol=1e-6)
        np.testing.assert_allclose(k, np.interp(np.asarray(wavelengths) / 1e3, table[:, 0],
                                                table[:, 2]), rtol=1e-6)
    for name, (n, k) in METALS.items():
        got = metal_index(name, RGB_WAVELENGTHS_NM)
        np.testing.assert_allclose(got[0], n, atol=6e-5)
        np.testing.assert_allclose(got[1], k, atol=6e-5)
    # gold reflects red more than blue
    n, k = metal_index("gold", [450.0, 650.0])
    R = ((n - 1) ** 2 + k**2) / ((n + 1) ** 2 + k**2)
    assert R[1] > R[0] + 0.3
    # three channels without wavelengths stand for R, G, B
    scene = dh.make_scene(cameras=cam, materials={"g": dict(eta="BK7")}, objects=[])
    np.testing.assert_array_equal(np.asarray(scene.channel_wavelengths()), [650, 550, 450])


def test_law_paths_are_parameters():
    scene = glass_scene({"n_d": 1.5, "abbe": 50.0}, wavelengths=[450.0, 550.0, 650.0])
    moved = scene.set("materials.glass.eta.abbe", 30.0)
    assert float(moved.get("materials.glass.eta.abbe")) == 30.0
    with pytest.raises(dh.SceneError, match="expected a number > 0"):
        scene.set("materials.glass.eta.abbe", 0.0)
    with pytest.raises(dh.SceneError, match="its parameters are materials.glass.eta.n_d"):
        scene.get("materials.glass.eta")
    with pytest.raises(dh.SceneError, match="unknown parameter path"):
        scene.get("materials.glass.eta.sellmeier.B")


# ---------------------------------------------------------------------------- images


def test_a_spectral_png_is_its_spectrum_in_srgb(tmp_path):
    wavelengths = list(np.linspace(400.0, 700.0, 8))
    flat = np.ones((2, 3, 8))
    dh.save_image(tmp_path / "white.png", flat, wavelengths=wavelengths)
    np.testing.assert_array_equal(dh.load_stored(tmp_path / "white.png")[0], 1.0)
    with pytest.raises(dh.InputError, match="a PNG holds 1 channel"):
        dh.save_image(tmp_path / "no.png", flat)
    dh.save_image(tmp_path / "all.npy", flat * 0.5, wavelengths=wavelengths)
    assert np.load(tmp_path / "all.npy").shape == (2, 3, 8)


def test_render_writes_a_spectral_scene_as_png_and_npy(tmp_path):
    size = ["--width", "16", "--height", "9", "--spp", "1", "--depth", "2"]
    scene = str(SCENES / "dispersion.toml")
    assert cli.main(["render", scene, "-o", str(tmp_path / "d.npy"), *size]) == 0
    assert cli.main(["render", scene, "-o", str(tmp_path / "d.png"), *size]) == 0
    spectrum = np.load(tmp_path / "d.npy")
    assert spectrum.shape == (9, 16, 8)
    png = dh.load_stored(tmp_path / "d.png")[0]
    assert png.shape == (9, 16, 3)
    want = np.clip(dh.srgb_encode(spectrum_to_srgb(
        spectrum, np.asarray(dh.load_scene(scene).wavelengths))), 0, 1)
    np.testing.assert_allclose(png, want, atol=0.6 / 255)


# ------------------------------------------------------------------------------- fits


def test_a_fit_recovers_n_d_and_the_abbe_number_of_a_bk7_sphere():
    truth = dh.load_scene(SCENES / "bk7_on_checker.toml")
    c = truth.cameras[0]
    camera = dh.make_camera(np.asarray(c.eye), np.asarray(c.look_at), float(c.fov), 32, 24,
                            up=np.asarray(c.up))
    truth = truth.replace(cameras=(camera,))
    target = dh.render(truth)
    free = ["materials.glass.eta.n_d", "materials.glass.eta.abbe"]
    true = {p: float(truth.get(p)) for p in free}
    for factors in ((1.03, 0.97), (0.97, 1.03)):
        start = truth
        for p, f in zip(free, factors):
            start = start.set(p, true[p] * f)
        result = fitting.fit(start, target, free, progress=False)
        assert result.converged, result.message
        for p in free:
            rel = abs(result.params[p] - true[p]) / true[p]
            assert rel <= 1e-3, (factors, p, result.params[p], rel)
            assert result.std_err[p] is not None and result.std_err[p] < 1e-3 * true[p]


def test_column_scale_lifts_only_the_weak_columns():
    J = np.asarray([[1.0, 0.5, 1e-4, 0.0], [0.0, 0.5, 1e-4, 0.0]])
    s = column_scale(J)
    assert s[0] == 1.0 and s[1] == 1.0 and s[3] == 1.0
    assert np.log2(s[2]) == round(np.log2(s[2]))  # a power of two
    ratio = np.linalg.norm(J[:, 2]) * s[2] / np.linalg.norm(J[:, 0])
    assert 0.7e-2 < ratio < 1.5e-2
    np.testing.assert_array_equal(column_scale(np.ones((4, 3))), 1.0)
