"""Image textures, environment maps and filtered checkers in scenes: reading, refusing,
writing back, and derivatives with respect to the texels (docs/scene_file.md,
docs/model.md)."""

from __future__ import annotations

import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffhall as dh
from diffhall import textures
from diffhall.camera import camera_basis
from diffhall.vec import Vec3

ROOT = Path(__file__).resolve().parents[1]
WOOD = ROOT / "data" / "textures" / "wood.png"
SKY = ROOT / "data" / "textures" / "sky.npy"

FLOOR = """
[camera]
eye = [0.0, 3.0, 2.0]
look_at = [0.0, -1.0, 0.0]
fov = 40.0
width = 12
height = 10

[[lights]]
position = [1.0, 5.0, 2.0, 1.0]

[materials.wood]
k_dr = 0.9
F_dr = {F_dr}

[[objects]]
type = "plane"
point = [0.0, -1.0, 0.0]
normal = [0.0, 1.0, 0.0]
material = "wood"
{extra}
"""


def floor_text(F_dr: str = '{ image = "wood.png", size = [1.5, 1.0] }', extra: str = "") -> str:
    return FLOOR.replace("{F_dr}", F_dr).replace("{extra}", extra)


@pytest.fixture()
def folder(tmp_path):
    shutil.copy(WOOD, tmp_path / "wood.png")
    shutil.copy(SKY, tmp_path / "sky.npy")
    return tmp_path


def write(folder: Path, text: str) -> Path:
    path = folder / "scene.toml"
    path.write_text(text)
    return path


def test_an_image_texture_is_read_relative_to_the_scene_and_is_a_parameter(folder):
    scene = dh.load_scene(write(folder, floor_text()))
    texels = np.asarray(scene.get("materials.wood.F_dr"))
    assert texels.shape == (64, 64, 3)
    np.testing.assert_allclose(texels, textures.read_texture(WOOD, 3, "wood"), rtol=1e-6)
    np.testing.assert_allclose(scene.textures[0].size, [1.5, 1.0])
    # setting the texels changes the render, without a new structure
    brighter = scene.set("materials.wood.F_dr", texels * 0.5)
    assert jax.tree.structure(brighter) == jax.tree.structure(scene)
    np.testing.assert_allclose(dh.render(brighter), 0.5 * dh.render(scene), rtol=1e-5,
                               atol=1e-7)


def test_texel_gradients_equal_central_differences(folder):
    with jax.enable_x64(True):
        scene = dh.load_scene(write(folder, floor_text()))
        target = dh.render(scene) * 0.9
        loss, grad = dh.loss_and_grad(scene, target, wrt=lambda s: s.textures)
        g = np.asarray(grad[0].texels)
        texels = np.asarray(scene.get("materials.wood.F_dr"))
        reached = np.argwhere(np.abs(g) > 1e-9)
        assert len(reached) > 20  # the floor's footprints reach many texels
        h = 1e-6
        for i in reached[:: max(1, len(reached) // 6)]:
            i = tuple(i)
            up, down = texels.copy(), texels.copy()
            up[i] += h
            down[i] -= h
            l_up = float(jnp.mean((dh.render(scene.set("materials.wood.F_dr", up)) - target)
                                  ** 2))
            l_down = float(jnp.mean((dh.render(scene.set("materials.wood.F_dr", down))
                                     - target) ** 2))
            np.testing.assert_allclose(g[i], (l_up - l_down) / (2 * h), rtol=1e-5,
                                       atol=1e-12)


def test_plane_u_axis_turns_the_texture(folder):
    along_x = dh.load_scene(write(folder, floor_text()))
    along_z = dh.load_scene(write(folder, floor_text().replace(
        'normal = [0.0, 1.0, 0.0]', 'normal = [0.0, 1.0, 0.0]\nu_axis = [0.0, 0.0, 1.0]')))
    np.testing.assert_allclose(along_x.planes.u_axis[0], [1.0, 0.0, 0.0])
    assert not np.allclose(dh.render(along_x), dh.render(along_z))


def test_the_environment_is_looked_up_along_each_miss(folder):
    text = floor_text().replace("[[objects]]", "[[unused]]").replace("[camera]", """
[render]
background = { image = "sky.npy", rotate = 30.0 }

[camera]""")
    text = text[: text.index("[[unused]]")]
    scene = dh.load_scene(write(folder, text))
    image = np.asarray(dh.render(scene))
    # the centre pixel's ray (an even size: the centre is between pixels, so take one)
    cam = scene.cameras[0]
    forward, right, up = camera_basis(cam)
    t = np.tan(np.deg2rad(float(cam.fov)) / 2)
    px, py = 6.5, 5.5
    d = (np.asarray(forward) + (2 * px / cam.width - 1) * t * cam.width / cam.height
         * np.asarray(right) + (1 - 2 * py / cam.height) * t * np.asarray(up))
    d = d / np.linalg.norm(d)
    spread = 2 * t / cam.height
    # jitted: the same lookup in one compile, not a hundred op by op
    expected = jax.jit(lambda sky, d, rotate, spread: textures.environment_lookup(
        textures.mip_levels(sky), Vec3(*d), rotate, spread))(
        jnp.asarray(np.load(SKY)), jnp.asarray(d), jnp.asarray(30.0), jnp.asarray(spread))
    np.testing.assert_allclose(image[5, 6], [float(c) for c in expected], rtol=1e-4)
    assert scene.get("background").shape == (64, 128, 3)


def test_images_and_checker_filters_round_trip(folder):
    text = floor_text().replace("[materials.wood]", """[materials.tiles]
F_dr = { checker = { colors = [[0.9, 0.9, 0.9], [0.1, 0.1, 0.1]], size = 0.5, filter = "none" } }
F_st = { image = "wood.png" }

[materials.wood]""")
    scene = dh.load_scene(write(folder, text))
    assert scene.materials.checker_box == (False, False)
    out = folder / "out" / "saved.toml"
    out.parent.mkdir()
    dh.save_scene(scene, out)
    again = dh.load_scene(out)
    assert again.materials.checker_box == scene.materials.checker_box
    assert again.materials.F_st_image == scene.materials.F_st_image
    np.testing.assert_array_equal(again.get("materials.wood.F_dr"),
                                  scene.get("materials.wood.F_dr"))
    assert not list(out.parent.glob("*.npy"))  # the file's own texels: referred to
    # fitted texels are written beside the scene, and read back exactly
    fitted = scene.set("materials.wood.F_dr", np.asarray(scene.get("materials.wood.F_dr"))
                       * 0.25)
    dh.save_scene(fitted, out)
    assert [p.name for p in out.parent.glob("*.npy")] == ["saved.texture1.npy"]
    np.testing.assert_array_equal(dh.load_scene(out).get("materials.wood.F_dr"),
                                  fitted.get("materials.wood.F_dr"))
    with pytest.raises(dh.SceneError, match="save_scene writes them"):
        dh.dumps_scene(fitted)


@pytest.mark.parametrize("F_dr, extra, match", [
    ('{ image = "missing.png" }', "", r"F_dr.image: .*missing.png"),
    ('{ image = "two.npy" }', "", r"has 2 channels, expected 1 or 3"),
    ('{ image = "wood.png", size = 0.0 }', "", r"F_dr.size: expected a number > 0"),
    ('{ image = "wood.png", size = [1.0, -2.0] }', "", r"F_dr.size.1: expected a number > 0"),
    ('{ image = "wood.png", size = [1.0, 1.0, 1.0] }', "", r"F_dr.size: expected"),
    ('{ image = 3 }', "", r"F_dr.image: expected the path of an image file"),
    ('{ image = "wood.png", scale = 2 }', "", r"unknown key 'scale'"),
    ('{ checker = { colors = [0.1, 0.9], size = 1.0, filter = "gauss" } }', "",
     r"filter: unknown filter 'gauss' \(expected 'box' or 'none'\)"),
    ('[0.5, 0.5, 0.5]', "u_axis = [0.0, 2.0, 0.0]", r"objects.0.u_axis: .*parallel"),
    ('[0.5, 0.5, 0.5]', "u_axis = [0.0, 0.0, 0.0]", r"objects.0.u_axis: .*zero"),
])
def test_bad_textures_are_refused_with_file_line_and_key(folder, F_dr, extra, match):
    np.save(folder / "two.npy", np.zeros((4, 4, 2)))
    path = write(folder, floor_text(F_dr, extra))
    with pytest.raises(dh.SceneError, match=match) as err:
        dh.load_scene(path)
    assert str(err.value).startswith(f"{path}:")


def test_a_bad_texture_exits_2_from_the_command_line(folder, tmp_path):
    import subprocess
    import sys

    path = write(folder, floor_text('{ image = "missing.png" }'))
    result = subprocess.run([sys.executable, "-m", "diffhall", "render", str(path), "-o",
                             str(tmp_path / "out.png")], capture_output=True, text=True)
    assert result.returncode == 2
    assert "missing.png" in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "out.png").exists()


def test_a_sphere_wears_its_image_by_longitude_and_latitude():
    # left half red, right half blue; su = 2 pi r, sv = pi r: the image once around
    half = np.zeros((8, 16, 3))
    half[:, :8, 0] = 1.0
    half[:, 8:, 2] = 1.0
    r = 1.0
    scene = dh.make_scene(
        cameras=dh.make_camera([0.0, 0.0, 4.0], [0.0, 0.0, 0.0], 30.0, 16, 16),
        materials={"ball": dict(k_dr=1.0, F_dr={"image": half,
                                                "size": [2 * np.pi * r, np.pi * r]})},
        objects=[dict(type="sphere", center=[0.0, 0.0, 0.0], radius=r, material="ball")],
        ambient=1.0)
    image = np.asarray(dh.render(scene))
    # seen from +z: longitude 0 faces the camera; u = phi / (2 pi) wraps, so the right
    # of the sphere (phi > 0, +x) shows u in (0, 0.25): the red half of the image, and
    # the left (phi < 0) shows u in (0.75, 1): the blue half
    right, left = image[8, 11], image[8, 4]
    assert right[0] > 0.9 and right[2] < 0.1, right
    assert left[2] > 0.9 and left[0] < 0.1, left
    assert np.all(np.isfinite(image))
