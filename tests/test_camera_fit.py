"""Fitting images as cameras make them (docs/photographs.md): gains, curves, clipping,
masks and robust losses.

The fits share compiled programs: every fit of data/photo/ frees the same paths, so
the ones with the camera's gains (the photo-like target, the clipped highlight) are
one program and the ones without (the fit without the flags, the l2 fit with
outliers) another; changing a target, a mask, which pixels are clipped or the
response curve changes data, not the program.
"""

from __future__ import annotations

import json
from pathlib import Path

import imageio.v3 as iio
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffhall as dh
import fitting
from diffhall.cli import main
from fitting._camera import Response, parse_response
from fitting._loss import Loss, parse_loss

PHOTO = Path(__file__).resolve().parent.parent / "data" / "photo"
FLAGS = ["--exposure", "--white-balance", "--response", "srgb"]


@pytest.fixture(scope="module")
def photo():
    free = (PHOTO / "FREE").read_text().split()
    truth = dh.load_scene(PHOTO / "truth.toml")
    true = {p: float(truth.get(p)) for p in free}
    return free, truth, dh.load_scene(PHOTO / "start.toml"), true


def _fit_cli(tmp_path, capsys, free, *flags):
    out = tmp_path / "result.json"
    rc = main(["fit", str(PHOTO / "start.toml"), "--target", str(PHOTO / "target.png"),
               "--free", *free, "-o", str(out), *flags])
    assert rc == 0, capsys.readouterr().err
    return json.loads(out.read_text())


def _errors(params, true):
    return {p: abs(params[p] - v) / v for p, v in true.items()}


# ------------------------------------------------------------------ photo-like target


def test_photo_target_recovers_materials_with_the_camera_flags(photo, tmp_path, capsys):
    free, _, _, true = photo
    data = _fit_cli(tmp_path, capsys, free, *FLAGS, "--mask", str(PHOTO / "mask.png"))
    errors = _errors(data["params"], true)
    print("relative errors with the flags:", {p: f"{e:.2e}" for p, e in errors.items()})
    assert max(errors.values()) <= 1e-2, errors
    gains = data["camera"]["default"]
    assert gains["exposure"] == pytest.approx(0.7, rel=1e-2)
    np.testing.assert_allclose(gains["white_balance"], [0.9, 1.0, 1.25], rtol=1e-2)
    assert gains["white_balance"][1] == 1.0  # the middle channel's gain is the convention
    assert gains["std_err"]["exposure"] > 0
    assert gains["std_err"]["white_balance"][0] > 0
    view = data["targets"]["default"]
    assert view["response"] == "srgb" and view["masked"] > 0
    assert view["pixels"] == 48 * 48 - view["masked"] - view["clipped"]


def test_photo_target_without_the_camera_flags_is_visibly_wrong(photo, tmp_path, capsys):
    free, _, _, true = photo
    data = _fit_cli(tmp_path, capsys, free)
    errors = _errors(data["params"], true)
    print("relative errors without the flags:", {p: f"{e:.2e}" for p, e in errors.items()})
    assert data["camera"] == {}
    assert max(errors.values()) > 0.05, errors
    # the missing exposure goes into the diffuse coefficients
    assert data["params"]["materials.floor.k_dr"] < 0.95 * true["materials.floor.k_dr"]


def test_clipped_pixels_are_left_out(photo):
    free, truth, start, true = photo
    # over-exposed: the glossy sphere's highlight saturates the 8-bit file
    linear = np.asarray(dh.render(truth), dtype=float) * 1.8 * np.array([0.9, 1.0, 1.25])
    stored = np.round(np.clip(dh.srgb_encode(linear), 0, 1) * 255).astype(np.uint8)
    assert (stored == 255).any(axis=-1).sum() >= 4
    camera = {"exposure": True, "white_balance": True}
    result = fitting.fit(start, stored, free, camera=camera, progress=False)
    assert result.targets["default"]["clipped"] == int((stored == 255).any(axis=-1).sum())
    errors = _errors(result.params, true)
    print("relative errors, clipped pixels left out:",
          {p: f"{e:.2e}" for p, e in errors.items()})
    for p in ("materials.plastic.k_sr", "materials.plastic.n"):
        assert errors[p] <= 1e-2, (p, errors[p])
    # the same stored values as floats: nothing is clipped out, and the highlight's
    # 255s pull its k_sr and n off
    as_float = fitting.fit(start, stored / 255.0, free, camera=camera, response="srgb",
                           progress=False)
    assert as_float.targets["default"]["clipped"] == 0
    wrong = _errors(as_float.params, true)
    print("relative errors, clipped pixels fitted:", {p: f"{e:.2e}" for p, e in wrong.items()})
    assert max(wrong[p] for p in ("materials.plastic.k_sr", "materials.plastic.n")) > 2e-2


def test_robust_loss_recovers_where_l2_does_not(photo):
    free, truth, start, true = photo
    clean = np.asarray(dh.srgb_encode(np.asarray(dh.render(truth), dtype=float)))
    rng = np.random.default_rng(1)
    target = clean.copy()
    H, W, _ = target.shape
    bad = rng.choice(H * W, size=int(round(0.02 * H * W)), replace=False)
    target.reshape(H * W, -1)[bad] = rng.uniform(0.0, 1.0, (bad.size, 3))
    l2 = fitting.fit(start, target, free, response="srgb", progress=False)
    huber = fitting.fit(start, target, free, response="srgb", loss="huber:0.005",
                        progress=False)
    e_l2, e_huber = _errors(l2.params, true), _errors(huber.params, true)
    print("l2:", {p: f"{e:.2e}" for p, e in e_l2.items()})
    print("huber:", {p: f"{e:.2e}" for p, e in e_huber.items()})
    assert max(e_huber.values()) <= 1e-3, e_huber
    assert max(e_l2.values()) > 1e-3, e_l2
    assert huber.loss_function == "huber:0.005"
    assert any("huber:0.005" in n and "std_err" in n for n in huber.notes)


# ---------------------------------------------------------------------------- gauge


def _lit_sphere(color, width=16):
    """One sphere lit by one light alone: no ambient, a black background."""
    return dh.make_scene(
        cameras=dh.make_camera([0.0, 0.5, 5.0], [0.0, 0.0, 0.0], 30.0, width, width),
        materials={"red": dict(k_dr=0.7, k_sr=0.4, n=20.0, F_dr=[0.8, 0.5, 0.3])},
        objects=[dict(type="sphere", center=[0.0, 0.0, 0.0], radius=1.0, material="red")],
        lights=[dict(position=[4.0, 4.0, 5.0, 1.0], color=color)],
        ambient=0.0, background=[0.0, 0.0, 0.0], depth=0,
    )


def test_white_balance_and_a_light_colour_report_their_product():
    light, wb = np.array([0.9, 0.8, 0.6]), np.array([0.9, 1.0, 1.25])
    target = np.asarray(dh.render(_lit_sphere(light)), dtype=float) * wb
    start = _lit_sphere([0.5, 0.5, 0.5]).set("materials.red.n", 30.0)
    result = fitting.fit(start, target, ["lights.0.color", "materials.red.n"],
                         camera={"white_balance": True}, progress=False)
    data = json.loads(result.to_json())
    name = "camera.default.white_balance*lights.0.color"
    assert set(data["gauge"]) == {name}
    np.testing.assert_allclose(data["gauge"][name]["value"], wb * light, rtol=1e-4)
    assert all(s is not None and s >= 0 for s in data["gauge"][name]["std_err"])
    assert data["params"]["materials.red.n"] == pytest.approx(20.0, rel=1e-4)
    # the identifiability report names the product, per channel, and what it held
    for c in (0, 2):
        assert any(f"camera.default.white_balance[{c}]" in n and f"lights.0.color[{c}]" in n
                   and "product" in n for n in data["notes"]), data["notes"]
        assert f"camera.default.white_balance[{c}]" in data["undetermined"]
    assert any(name in n for n in data["notes"])


# ------------------------------------------------------------------------ bad input


@pytest.mark.parametrize("suffix", [".png", ".jpg"])
def test_bad_camera_options_exit_2_naming_the_flag(tmp_path, capsys, suffix):
    small = tmp_path / "small.png"
    iio.imwrite(small, np.full((8, 8), 255, np.uint8))
    target = tmp_path / f"target{suffix}"
    iio.imwrite(target, iio.imread(PHOTO / "target.png"))
    base = ["fit", str(PHOTO / "start.toml"), "--target", str(target),
            "--free", "materials.clay.k_dr", "-o", str(tmp_path / "r.json")]
    cases = [
        (["--mask", str(small)], ["--mask", "8x8", "48x48"]),
        (["--mask", f"side={PHOTO / 'mask.png'}"], ["--mask", "side"]),
        (["--response", "filmic"], ["--response", "filmic"]),
        (["--response", "gamma:-1"], ["--response", "gamma"]),
        (["--loss", "tukey:0.1"], ["--loss", "tukey"]),
        (["--loss", "huber"], ["--loss", "huber"]),
    ]
    for extra, expected in cases:
        rc = main(base + extra)
        err = capsys.readouterr().err
        assert rc == 2, (extra, err)
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
        for text in expected:
            assert text in err, (extra, err)
    assert not (tmp_path / "r.json").exists()


# ------------------------------------------------------------ curves and losses alone


@pytest.mark.parametrize("spec", ["linear", "srgb", "gamma:2.2"])
def test_response_curves_match_their_definitions_and_stay_finite(spec):
    curve = parse_response(spec)
    x = jnp.linspace(0.0, 1.5, 301)
    y = np.asarray(curve(x))
    if spec == "srgb":
        np.testing.assert_allclose(y, dh.srgb_encode(np.asarray(x)), rtol=1e-6, atol=1e-7)
    elif spec == "gamma:2.2":
        above = np.asarray(x) > 1e-3
        np.testing.assert_allclose(y[above], np.asarray(x)[above] ** (1 / 2.2), rtol=1e-6)
    else:
        np.testing.assert_array_equal(y, np.asarray(x))
    slope = jax.vmap(jax.grad(curve))(x)
    assert np.all(np.isfinite(slope)) and np.all(np.asarray(slope) > 0)
    assert curve == Response(*{"linear": ("linear",), "srgb": ("srgb",),
                               "gamma:2.2": ("gamma", 2.2)}[spec])


@pytest.mark.parametrize("spec", ["l2", "huber:0.1", "cauchy:0.1"])
def test_rewritten_residuals_give_the_loss_and_finite_slopes(spec):
    loss = parse_loss(spec)
    assert isinstance(loss, Loss) and loss.label == spec
    r = jnp.concatenate([jnp.linspace(-2.0, 2.0, 401), jnp.zeros(1)])
    rt = loss.residuals(r)
    np.testing.assert_allclose(0.5 * np.asarray(rt) ** 2, loss.rho(np.asarray(r)),
                               rtol=1e-5, atol=1e-9)
    slope = np.asarray(jax.vmap(jax.grad(loss.residuals))(r))
    assert np.all(np.isfinite(slope)) and slope[-1] == pytest.approx(1.0)
    if loss.robust:  # large residuals weigh less than in l2
        assert slope[0] < 0.5 and slope[200] == pytest.approx(1.0)


# -------------------------------------------------------------------- reading targets


def test_png_targets_are_read_as_stored_8_and_16_bit(tmp_path):
    from diffhall.images import load_stored
    from fitting._targets import prepare

    scene = _lit_sphere([1.0, 1.0, 1.0], width=8)
    rng = np.random.default_rng(0)
    for dtype, depth in ((np.uint8, 8), (np.uint16, 16)):
        top = np.iinfo(dtype).max
        pixels = rng.integers(1, top, (8, 8, 3)).astype(dtype)
        pixels[2, 3, 1] = top  # one clipped pixel, one black one
        pixels[5, 5, 0] = 0
        path = tmp_path / f"t{depth}.png"
        # Pillow writes 16-bit PNGs in grey only
        iio.imwrite(path, pixels if depth == 8 else pixels[:, :, 1])
        values, bits = load_stored(path)
        assert bits == depth and values.dtype == np.float64
        stored = pixels if depth == 8 else pixels[:, :, 1:2]
        np.testing.assert_array_equal(values, stored / top)  # not decoded from sRGB
        as_read = np.round(values * top).astype(dtype)
        as_read = as_read if depth == 8 else np.repeat(as_read, 3, axis=-1)
        pixels = as_read
        prepared = prepare(scene, as_read, masks=np.ones((8, 8)))
        info = prepared.info["default"]
        clipped = ((pixels == 0) | (pixels == top)).any(axis=-1)
        assert clipped[2, 3] and info["response"] == "srgb"
        assert info["clipped"] == clipped.sum() and info["pixels"] == 64 - clipped.sum()
        assert prepared.n_residuals == 3 * info["pixels"]
        weight = np.asarray(prepared.targets[0].weight)[:, :, 0]
        np.testing.assert_array_equal(weight, ~clipped)
    jpeg = tmp_path / "t.jpg"
    iio.imwrite(jpeg, np.full((8, 8, 3), 128, np.uint8))
    values, bits = load_stored(jpeg)
    assert bits == 8 and values.shape == (8, 8, 3)
    np.testing.assert_allclose(values, 128 / 255, atol=2 / 255)  # JPEG is lossy
    npy = tmp_path / "t.npy"
    np.save(npy, np.zeros((8, 8, 3), np.float32))
    assert load_stored(npy)[1] is None
    linear = prepare(scene, np.zeros((8, 8, 3)))
    assert linear.info["default"]["response"] == "linear"
    assert linear.info["default"]["clipped"] == 0  # float targets are never clipped
    with pytest.raises(dh.InputError, match="masks.*side"):
        prepare(scene, np.zeros((8, 8, 3)), masks={"side": np.ones((8, 8))})
    with pytest.raises(dh.InputError, match="masks.*4x4"):
        prepare(scene, np.zeros((8, 8, 3)), masks=np.ones((4, 4)))
    with pytest.raises(dh.InputError, match="response"):
        prepare(scene, np.zeros((8, 8, 3)), response="log")
