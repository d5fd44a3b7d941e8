"""Images by extension: round trips, sRGB, refusals and atomic writes."""

from __future__ import annotations

import os
import stat

import imageio.v3 as iio
import numpy as np
import pytest

import diffhall as dh
from diffhall import images


@pytest.fixture(scope="module")
def rendered(scene) -> np.ndarray:
    img = np.asarray(dh.render(scene))
    assert img.shape == (16, 16, 3) and img.max() > 0.1  # something to round-trip
    return img


def _random(shape, seed=0, scale=2.0) -> np.ndarray:
    return (np.random.default_rng(seed).random(shape) * scale).astype(np.float32)


@pytest.mark.parametrize("ext", [".exr", ".npy"])
def test_render_round_trip_is_bit_exact(tmp_path, rendered, ext):
    path = tmp_path / f"render{ext}"
    dh.save_image(path, rendered)
    loaded = dh.load_image(path)
    assert loaded.dtype == np.float32 and loaded.shape == rendered.shape
    np.testing.assert_array_equal(loaded, rendered)


def test_render_round_trip_png_within_one_step(tmp_path, rendered):
    path = tmp_path / "render.png"
    dh.save_image(path, rendered)
    loaded = dh.load_image(path)
    assert loaded.dtype == np.float32 and loaded.shape == rendered.shape
    expected = np.clip(dh.srgb_encode(rendered), 0.0, 1.0)
    assert np.max(np.abs(dh.srgb_encode(loaded) - expected)) <= 1 / 255
    # and the file itself is an ordinary 8-bit RGB PNG
    raw = iio.imread(path)
    assert raw.dtype == np.uint8 and raw.shape == (16, 16, 3)


def test_png_clamps_out_of_range(tmp_path):
    img = np.array([[[-1.0, 0.0, 0.5], [1.0, 7.0, np.inf]]], dtype=np.float32)
    dh.save_image(tmp_path / "c.png", img)
    raw = iio.imread(tmp_path / "c.png")
    np.testing.assert_array_equal(raw, [[[0, 0, 188], [255, 255, 255]]])


@pytest.mark.parametrize("C", [1, 2, 5])
@pytest.mark.parametrize("ext", [".exr", ".npy"])
def test_any_channel_count_round_trips_in_float_formats(tmp_path, C, ext):
    img = _random((5, 7, C), seed=C)
    img[0, 0, 0] = 1e6  # full range, no clamping
    dh.save_image(tmp_path / f"img{ext}", img)
    np.testing.assert_array_equal(dh.load_image(tmp_path / f"img{ext}"), img)


def test_exr_channel_names(tmp_path):
    import OpenEXR

    for C, names in [(3, {"R", "G", "B"}), (1, {"Y"}), (4, {"S0", "S1", "S2", "S3"})]:
        dh.save_image(tmp_path / "n.exr", _random((2, 3, C)))
        with OpenEXR.File(str(tmp_path / "n.exr"), separate_channels=True) as f:
            assert set(f.channels()) == names


def test_grey_png(tmp_path):
    img = _random((4, 6, 1), scale=1.0)
    dh.save_image(tmp_path / "grey.png", img)
    assert iio.imread(tmp_path / "grey.png").shape == (4, 6)  # stored as grey
    loaded = dh.load_image(tmp_path / "grey.png")
    assert loaded.shape == (4, 6, 1)
    assert np.max(np.abs(dh.srgb_encode(loaded) - dh.srgb_encode(img))) <= 1 / 255
    dh.save_image(tmp_path / "grey2.png", img[:, :, 0])  # (H, W) is C = 1
    np.testing.assert_array_equal(dh.load_image(tmp_path / "grey2.png"), loaded)


def test_png_of_other_channel_count_is_refused(tmp_path):
    path = tmp_path / "five.png"
    path.write_bytes(b"earlier file")
    with pytest.raises(dh.InputError, match=r"five\.png: a PNG holds 1 channel .* C = 5"):
        dh.save_image(path, _random((4, 4, 5)))
    assert path.read_bytes() == b"earlier file"
    with pytest.raises(dh.InputError, match="C = 2"):
        images.check_image_path(tmp_path / "two.png", 2)


def test_srgb_transfer_function():
    x = np.linspace(0.0, 1.0, 1001)
    np.testing.assert_allclose(dh.srgb_decode(dh.srgb_encode(x)), x, atol=1e-12)
    np.testing.assert_allclose(dh.srgb_encode([0.0, 0.0031308, 0.18, 0.5, 1.0]),
                               [0.0, 0.04045, 0.46135612, 0.73535698, 1.0], atol=1e-6)
    assert np.all(np.diff(dh.srgb_encode(x)) > 0)


def test_png_loads_decode_srgb_and_accept_opaque_alpha_and_16_bit(tmp_path):
    rgba = np.zeros((2, 2, 4), np.uint8)
    rgba[..., :3] = [[[0, 128, 255]]]
    rgba[..., 3] = 255
    iio.imwrite(tmp_path / "rgba.png", rgba)
    loaded = dh.load_image(tmp_path / "rgba.png")
    assert loaded.shape == (2, 2, 3)
    np.testing.assert_allclose(loaded[0, 0], dh.srgb_decode(np.array([0, 128, 255]) / 255),
                               rtol=1e-6)
    rgba[0, 0, 3] = 10
    iio.imwrite(tmp_path / "transparent.png", rgba)
    with pytest.raises(dh.InputError, match="transparent"):
        dh.load_image(tmp_path / "transparent.png")
    deep = np.array([[0, 65535, 32768]], np.uint16)  # Pillow writes 16-bit grey
    iio.imwrite(tmp_path / "deep.png", deep)
    np.testing.assert_allclose(dh.load_image(tmp_path / "deep.png")[0, :, 0],
                               dh.srgb_decode(deep[0] / 65535), rtol=1e-6)


@pytest.mark.parametrize("name", ["broken.png", "broken.exr", "broken.npy"])
def test_unreadable_files_are_input_errors(tmp_path, name):
    (tmp_path / name).write_bytes(b"this is not an image")
    with pytest.raises(dh.InputError, match=rf"{name}: not a readable"):
        dh.load_image(tmp_path / name)


def test_load_errors(tmp_path):
    with pytest.raises(dh.InputError, match="no such image file"):
        dh.load_image(tmp_path / "missing.exr")
    with pytest.raises(dh.InputError, match=r"unknown image type \('\.bmp'\)"):
        dh.load_image(tmp_path / "photo.bmp")
    np.save(tmp_path / "vector.npy", np.zeros(5))
    with pytest.raises(dh.InputError, match=r"shape \(height, width, C\)"):
        dh.load_image(tmp_path / "vector.npy")


def test_save_errors(tmp_path):
    with pytest.raises(dh.InputError, match="unknown image type"):
        dh.save_image(tmp_path / "out.tiff", _random((2, 2, 3)))
    with pytest.raises(dh.InputError, match="does not exist"):
        dh.save_image(tmp_path / "missing" / "out.png", _random((2, 2, 3)))
    with pytest.raises(dh.InputError, match=r"unknown image type \(no extension\)"):
        dh.save_image(tmp_path, _random((2, 2, 3)))
    (tmp_path / "dir.png").mkdir()
    with pytest.raises(dh.InputError, match="is a folder"):
        dh.save_image(tmp_path / "dir.png", _random((2, 2, 3)))
    (tmp_path / "file").write_text("")
    with pytest.raises(dh.InputError, match="not a folder|does not exist"):
        dh.save_image(tmp_path / "file" / "out.npy", _random((2, 2, 3)))
    with pytest.raises(dh.InputError, match="shape"):
        dh.save_image(tmp_path / "flat.npy", np.zeros(3))


def test_check_image_path(tmp_path):
    assert images.check_image_path(tmp_path / "ok.exr", 7) == tmp_path / "ok.exr"
    with pytest.raises(dh.InputError, match="does not exist"):
        images.check_image_path(tmp_path / "no" / "x.png", 3)
    with pytest.raises(dh.InputError, match="unknown image type"):
        images.check_image_path(tmp_path / "x.bmp", 3)
    (tmp_path / "plain").write_text("")
    with pytest.raises(dh.InputError, match="plain is not a folder"):
        images.check_image_path(tmp_path / "plain" / "x.png", 3)
    (tmp_path / "taken.exr").mkdir()
    with pytest.raises(dh.InputError, match="is a folder"):
        images.check_image_path(tmp_path / "taken.exr", 3)


def test_failed_write_leaves_existing_file_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "out.exr"
    dh.save_image(path, _random((3, 3, 3), seed=1))
    before = path.read_bytes()

    def broken_write(self, filename):
        with open(filename, "wb") as f:
            f.write(b"half an ima")
        raise RuntimeError("disk full")

    import OpenEXR

    monkeypatch.setattr(OpenEXR.File, "write", broken_write)
    with pytest.raises(RuntimeError, match="disk full"):
        dh.save_image(path, _random((3, 3, 3), seed=2))
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.exr"]


def test_written_files_get_ordinary_permissions(tmp_path):
    umask = os.umask(0o022)
    try:
        dh.save_image(tmp_path / "p.npy", _random((2, 2, 3)))
    finally:
        os.umask(umask)
    assert stat.S_IMODE((tmp_path / "p.npy").stat().st_mode) == 0o644
