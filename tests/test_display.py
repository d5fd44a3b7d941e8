"""The notebook display helpers: tone-map, diverging map, grids."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # headless: never open a window in the test run

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import diffhall as dh  # noqa: E402
from diffhall import srgb_encode  # noqa: E402
from diffhall.display import derivative_scale  # noqa: E402


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def test_srgb_encode_known_values():
    # the two branches of IEC 61966-2-1 and their junction
    np.testing.assert_allclose(srgb_encode([0.0, 1.0]), [0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(srgb_encode(0.002), 12.92 * 0.002)
    np.testing.assert_allclose(srgb_encode(0.5), 1.055 * 0.5 ** (1 / 2.4) - 0.055)
    np.testing.assert_allclose(srgb_encode(0.0031308), 12.92 * 0.0031308, rtol=1e-4)
    assert np.all(np.diff(srgb_encode(np.linspace(0, 1, 101))) > 0)


def test_tonemap_clip_and_exposure():
    img = np.array([[[0.0, 0.5, 2.0]]])
    out = dh.tonemap(img)
    assert out.shape == (1, 1, 3)
    np.testing.assert_allclose(out[0, 0], srgb_encode([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(dh.tonemap(img, exposure=2.0)[0, 0], srgb_encode([0, 1, 1]))


def test_tonemap_reinhard_keeps_highlights_apart():
    img = np.array([[[1.0, 2.0, 8.0]]])
    clipped = dh.tonemap(img)
    compressed = dh.tonemap(img, curve="reinhard")
    assert np.ptp(clipped) == 0.0
    assert np.all(np.diff(compressed[0, 0]) > 0) and compressed.max() < 1.0
    np.testing.assert_allclose(compressed[0, 0, 0], srgb_encode(0.5))


@pytest.mark.parametrize("C", [1, 2, 5])
def test_tonemap_other_channel_counts_are_grey(C):
    img = np.random.default_rng(0).uniform(0, 1, (4, 5, C))
    out = dh.tonemap(img)
    assert out.shape == (4, 5, 3)
    np.testing.assert_allclose(out[..., 0], srgb_encode(img.mean(axis=-1)))
    np.testing.assert_array_equal(out[..., 0], out[..., 2])


def test_tonemap_refuses_nonfinite_and_bad_shapes():
    with pytest.raises(ValueError, match="non-finite"):
        dh.tonemap(np.array([[[np.nan, 0.0, 0.0]]]))
    with pytest.raises(ValueError, match="shape"):
        dh.tonemap(np.zeros(3))
    with pytest.raises(ValueError, match="tone curve"):
        dh.tonemap(np.zeros((1, 1, 3)), curve="filmic")


def test_diverging_is_white_at_zero_and_signed():
    d = np.array([[-2.0, 0.0, 1.0, 2.0]])
    rgb = dh.diverging(d)
    assert rgb.shape == (1, 4, 3)
    assert derivative_scale(d) == 2.0
    # white-ish centre, blue for negative, red for positive
    assert np.all(rgb[0, 1] > 0.9)
    assert rgb[0, 0, 2] > rgb[0, 0, 0]
    assert rgb[0, 3, 0] > rgb[0, 3, 2]
    # +1 is half way: lighter than +2, darker than 0
    assert rgb[0, 3].sum() < rgb[0, 2].sum() < rgb[0, 1].sum()
    # an all-zero derivative is all white, not a division by zero
    assert np.all(dh.diverging(np.zeros((2, 2, 3))) > 0.9)
    with pytest.raises(ValueError, match="scale"):
        dh.diverging(d, scale=0.0)


def test_derivative_scale_ignores_a_few_extreme_pixels():
    d = np.ones((10, 100))
    d[0, 0] = -100.0
    assert derivative_scale(d) == pytest.approx(1.0)
    assert derivative_scale(d, quantile=1.0) == 100.0
    d[5:] = 0.0  # zeros (pixels the parameter does not touch) do not lower the limit
    assert derivative_scale(d) == pytest.approx(1.0)
    assert derivative_scale(np.zeros((3, 3))) == 1.0


def test_diverging_averages_channels():
    d = np.zeros((1, 1, 3))
    d[..., 0] = 3.0
    np.testing.assert_allclose(dh.diverging(d, scale=1.0), dh.diverging(np.ones((1, 1)), scale=1.0))


def test_show_and_grid_draw_the_pixels():
    img = np.random.default_rng(1).uniform(0, 1.5, (6, 7, 3))
    fig = dh.show(img, "render")
    (ax,) = fig.axes
    assert ax.get_title() == "render"
    np.testing.assert_allclose(ax.images[0].get_array(), dh.tonemap(img))

    fig = dh.image_grid({"a": img, "b": img * 0.5, "c": img[..., :1]}, ncols=2)
    titles = [ax.get_title() for ax in fig.axes if ax.images]
    assert titles == ["a", "b", "c"]
    assert len(fig.axes) == 4  # 2 x 2, the last one blank


def test_derivative_grid_limits():
    d1 = np.full((3, 3, 3), 0.5)
    d2 = -np.full((3, 3, 3), 4.0)
    fig = dh.image_grid([("d1", d1), ("d2", d2)], derivative=True)
    limits = [ax.images[0].get_clim() for ax in fig.axes if ax.images]
    assert limits == [(-0.5, 0.5), (-4.0, 4.0)]
    fig = dh.image_grid([("d1", d1), ("d2", d2)], derivative=True, scale="shared")
    limits = [ax.images[0].get_clim() for ax in fig.axes if ax.images]
    assert limits == [(-4.0, 4.0), (-4.0, 4.0)]
    fig = dh.show_derivative(d2, "dI/dp")
    assert fig.axes[0].images[0].get_cmap().name == dh.display.DIVERGING_CMAP
    with pytest.raises(ValueError, match="shared"):
        dh.image_grid([("d1", d1)], derivative=True, scale="each")


def test_show_accepts_a_render(scene):
    fig = dh.show(dh.render(scene))
    assert fig.axes[0].images[0].get_array().shape == (16, 16, 3)


def test_tonemap_shows_what_a_png_holds(tmp_path):
    import imageio.v3 as iio

    img = np.random.default_rng(2).uniform(0, 1.3, (5, 6, 3)).astype(np.float32)
    dh.save_image(tmp_path / "img.png", img)
    png = iio.imread(tmp_path / "img.png")[..., :3].astype(float)
    np.testing.assert_allclose(png, np.round(dh.tonemap(img) * 255), atol=1.0)
