"""Scene files: loading, defaults, round trips and every bad-input class of docs/scene_file.md."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import diffhall as dh

SCENES = Path(__file__).resolve().parent.parent / "data" / "scenes"

# Every feature of the format in one small file; the bad-input tests edit it.
VALID = """\
[render]
depth = 2
spp = 4
background = [0.0, 0.1, 0.2]

[[cameras]]
name = "front"
eye = [0.0, 1.0, 6.0]
look_at = [0.0, 0.0, 0.0]
fov = 40.0
width = 8
height = 6

[[cameras]]
name = "top"
eye = [0.0, 8.0, 0.5]
look_at = [0.0, 0.0, 0.0]
up = [0.0, 0.0, -1.0]
fov = 30.0
width = 4
height = 4

[ambient]
color = [0.1, 0.1, 0.1]

[medium]
eta = "air"
T = [0.99, 0.99, 1.0]

[[lights]]
position = [5.0, 5.0, 5.0, 1.0]
color = [1.0, 0.9, 0.8]

[[lights]]
position = [0.0, 1.0, 0.0, 0.0]

[materials.red]
k_dr = 0.7
k_sr = 0.3
n = 20.0
F_dr = [0.9, 0.2, 0.1]

[materials.glass]
k_sr = 0.1
k_st = 0.85
n = 50.0
n_t = 40.0
eta = "glass"
T = [0.9, 0.95, 0.9]
fresnel = "dielectric"

[materials.floor]
k_dr = 0.8
F_dr = { checker = { colors = [[0.9, 0.9, 0.9], [0.2, 0.2, 0.2]], size = 0.7 } }

[[objects]]
type = "sphere"
center = [-0.8, 0.0, 0.0]
radius = 0.8
material = "red"

[[objects]]
type = "sphere"
center = [0.9, 0.0, 0.5]
radius = 0.7
material = "glass"

[[objects]]
type = "plane"
point = [0.0, -1.05, 0.0]
normal = [0.0, 1.0, 0.0]
material = "floor"
"""

MINIMAL = """\
[camera]
eye = [0.0, 0.0, 5.0]
look_at = [0.0, 0.0, 0.0]
fov = 40.0
width = 8
height = 8
"""


def assert_same_scene(a: dh.Scene, b: dh.Scene) -> None:
    """Same structure (static fields included) and bit-identical leaves of one dtype."""
    leaves_a, tree_a = jax.tree_util.tree_flatten(a)
    leaves_b, tree_b = jax.tree_util.tree_flatten(b)
    assert tree_a == tree_b
    for x, y in zip(leaves_a, leaves_b, strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def edit(old: str, new: str, text: str = VALID) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def line_of(text: str, fragment: str) -> int:
    return next(i for i, line in enumerate(text.splitlines(), 1) if fragment in line)


@pytest.fixture(scope="module")
def valid() -> dh.Scene:
    return dh.loads_scene(VALID, filename="valid.toml")


# --------------------------------------------------------------------------- loading


def test_values_and_defaults(valid):
    s = valid
    assert (s.depth, s.spp, s.n_channels) == (2, 4, 3)
    assert [c.name for c in s.cameras] == ["front", "top"]
    assert (s.cameras[0].width, s.cameras[0].height) == (8, 6)
    np.testing.assert_array_equal(s.cameras[0].up, [0.0, 1.0, 0.0])  # default up
    np.testing.assert_array_equal(s.cameras[1].up, [0.0, 0.0, -1.0])
    assert s.materials.names == ("red", "glass", "floor")
    assert s.materials.checker == (False, False, True)
    assert s.materials.dielectric == (False, True, False)
    np.testing.assert_allclose(s.get("materials.glass.eta"), 1.52)  # named index
    np.testing.assert_allclose(s.get("medium.eta"), 1.00029)
    # every material field has docs/scene_file.md's default where the file gives none
    np.testing.assert_array_equal(s.get("materials.red.k_st"), 0.0)
    np.testing.assert_array_equal(s.get("materials.floor.n"), 1.0)
    np.testing.assert_array_equal(s.get("materials.floor.n_t"), 1.0)
    np.testing.assert_array_equal(s.get("materials.red.eta"), 1.0)
    np.testing.assert_array_equal(s.get("materials.red.F_sr"), [1.0, 1.0, 1.0])
    np.testing.assert_array_equal(s.get("materials.red.T"), [1.0, 1.0, 1.0])
    np.testing.assert_allclose(s.get("materials.floor.F_dr"),
                               [[0.9, 0.9, 0.9], [0.2, 0.2, 0.2]], rtol=1e-7)
    np.testing.assert_allclose(s.materials.checker_size[2], 0.7)
    np.testing.assert_array_equal(s.get("lights.1.color"), [1.0, 1.0, 1.0])  # default
    np.testing.assert_array_equal(s.get("lights.1.position"), [0.0, 1.0, 0.0, 0.0])
    assert s.objects == (("sphere", 0), ("sphere", 1), ("plane", 0))
    assert s.spheres.material == (0, 1) and s.planes.material == (2,)


def test_minimal_file_defaults():
    s = dh.loads_scene(MINIMAL)
    assert (s.depth, s.spp, s.n_channels) == (3, 1, 3)
    assert s.cameras[0].name == "default"
    np.testing.assert_array_equal(s.ambient, [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(s.background, [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(s.medium.T, [1.0, 1.0, 1.0])
    assert float(s.medium.eta) == 1.0
    assert s.lights.color.shape == (0, 3) and s.objects == ()


@pytest.mark.parametrize("name, eta", sorted(dh.ETA_NAMES.items()))
def test_named_refractive_indices(name, eta):
    s = dh.loads_scene(MINIMAL + f'[materials.m]\neta = "{name}"\n[medium]\neta = "{name}"\n')
    assert float(s.get("materials.m.eta")) == np.float32(eta)
    assert float(s.medium.eta) == np.float32(eta)


def test_spectral_colours_broadcast_defaults():
    text = MINIMAL + """
[ambient]
color = [0.1, 0.2, 0.3, 0.4, 0.5]
[materials.m]
k_dr = 0.5
F_sr = 0.5
[[lights]]
position = [1.0, 2.0, 3.0, 1.0]
"""
    s = dh.loads_scene(text)
    assert s.n_channels == 5
    assert s.materials.F_dr.shape == (1, 2, 5) and s.medium.T.shape == (5,)
    np.testing.assert_array_equal(s.get("materials.m.F_sr"), [0.5] * 5)  # a grey scalar
    assert s.lights.color.shape == (1, 5) and s.background.shape == (5,)


def test_float_dtype_follows_jax_default():
    assert dh.loads_scene(VALID).ambient.dtype == np.float32
    with jax.enable_x64(True):
        s = dh.loads_scene(VALID)
        leaves = jax.tree_util.tree_leaves(s)
        assert {x.dtype for x in leaves} == {np.dtype(np.float64)}
        assert float(s.get("materials.floor.F_dr")[0, 0]) == 0.9  # no float32 rounding


def test_load_from_path_and_dict(tmp_path, valid):
    path = tmp_path / "scene.toml"
    path.write_text(VALID)
    assert_same_scene(dh.load_scene(path), valid)
    assert_same_scene(dh.load_scene(str(path)), valid)
    assert_same_scene(dh.load_scene(tomllib.loads(VALID)), valid)


def test_load_scene_takes_paths_and_loads_scene_text(tmp_path, monkeypatch):
    """A str given to load_scene is always a path (untrusted text never opens a file
    it names); the message says to use loads_scene for text."""
    with pytest.raises(dh.SceneError, match="no such scene file .*use loads_scene"):
        dh.load_scene(VALID)
    with pytest.raises(TypeError, match="loads_scene"):
        dh.load_scene(VALID.encode())
    with pytest.raises(TypeError, match="load_scene"):
        dh.loads_scene(tmp_path)
    # a one-line string naming a file is that file, even when it is not TOML
    monkeypatch.chdir(tmp_path)
    (tmp_path / "notes").write_text("secret = [1, 2]\n")
    with pytest.raises(dh.SceneError, match=r"^notes:1: secret: unknown key"):
        dh.load_scene("notes")


@pytest.mark.parametrize("path", sorted(SCENES.glob("*.toml")), ids=lambda p: p.name)
def test_example_scenes_load_and_round_trip(path, tmp_path):
    scene = dh.load_scene(path)
    dh.save_scene(scene, tmp_path / path.name)
    assert_same_scene(dh.load_scene(tmp_path / path.name), scene)


def test_bench_scene_is_as_specified():
    s = dh.load_scene(SCENES / "bench.toml")
    cam = s.cameras[0]
    assert (cam.width, cam.height, s.depth, s.spp) == (256, 256, 3, 1)
    assert s.spheres.radius.shape == (4,) and s.planes.point.shape == (1, 3)
    assert s.lights.position.shape == (2, 4) and np.all(s.lights.position[:, 3] == 1.0)
    assert s.materials.checker[s.planes.material[0]]
    kinds = {name: s.materials.names.index(name) for name in s.materials.names}
    sphere_materials = {s.materials.names[m] for m in s.spheres.material}
    assert sphere_materials == {"diffuse", "plastic", "glass", "mirror"}
    assert float(s.materials.k_st[kinds["glass"]]) > 0.5
    assert float(s.materials.k_sr[kinds["mirror"]]) > 0.5


# ------------------------------------------------------------------------ round trips


def test_round_trip_all_features(tmp_path, valid):
    path = tmp_path / "out.toml"
    dh.save_scene(valid, path)
    assert_same_scene(dh.load_scene(path), valid)
    assert_same_scene(dh.loads_scene(dh.dumps_scene(valid)), valid)


def test_round_trip_edited_values_exactly(valid):
    # values that have no short decimal in float32 must still come back bit for bit
    s = valid.set("materials.red.k_dr", np.float32(1 / 3)).set("lights.0.color",
                                                               [0.1, 1e-7, 12345.678])
    s = s.set("objects.0.radius", np.nextafter(np.float32(0.8), np.float32(1)))
    assert_same_scene(dh.loads_scene(dh.dumps_scene(s)), s)


def test_round_trip_x64(valid):
    with jax.enable_x64(True):
        s = dh.loads_scene(VALID).set("materials.glass.n", 1 / 3)
        assert_same_scene(dh.loads_scene(dh.dumps_scene(s)), s)


def test_round_trip_spectral_and_odd_names():
    s = dh.make_scene(
        cameras=[dh.make_camera([0, 0, 5], [0, 0, 0], 30, 4, 3, name="wide shot"),
                 dh.make_camera([1, 0, 5], [0, 0, 0], 20, 5, 5, name="c2")],
        materials={'my "odd" material': dict(k_dr=0.5, F_dr=[0.1, 0.2]),
                   "checks": dict(k_dr=0.2, fresnel="dielectric", eta=1.33,
                                  F_dr={"checker": {"colors": [[1, 0], [0, 1]], "size": 0.3}})},
        objects=[dict(type="plane", point=[0, -1, 0], normal=[0, 2, 0], material="checks"),
                 dict(type="sphere", center=[0, 0, 0], radius=1, material='my "odd" material')],
        lights=[dict(position=[1, 1, 1, 0], color=[0.5, 0.25])],
        ambient=[0.1, 0.0], medium_T=[0.9, 0.8], n_channels=2, depth=1, spp=9,
    )
    text = dh.dumps_scene(s)
    assert_same_scene(dh.loads_scene(text), s)


def test_save_refuses_scene_a_file_may_not_hold(tmp_path, valid):
    path = tmp_path / "out.toml"
    path.write_text("old contents")
    with pytest.raises(dh.SceneError, match=r"materials\.red\.k_dr"):
        dh.save_scene(valid.set("materials.red.k_dr", 1.5), path)
    assert path.read_text() == "old contents"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.toml"]  # no temp file left


def test_save_into_missing_folder_is_input_error(tmp_path, valid):
    with pytest.raises(dh.InputError, match="does not exist"):
        dh.save_scene(valid, tmp_path / "nope" / "out.toml")


# ------------------------------------------------------------------ bad input, by class

# (id, edited file text, key the message must name, words it must contain)
BAD = [
    ("unknown top-level key", VALID + "\n[rendr]\ndepth = 1\n", "rendr", "unknown key"),
    ("unknown render key", edit("spp = 4", "spp = 4\nsamples = 4"), "render.samples",
     "unknown key"),
    ("unknown material field", edit("k_dr = 0.7", "k_dx = 0.7"), "materials.red.k_dx",
     "unknown key"),
    ("unknown object field", edit("radius = 0.8", "radious = 0.8"), "objects.0.radious",
     "unknown key"),
    ("unknown light field", edit("color = [1.0, 0.9, 0.8]", "colour = [1.0, 0.9, 0.8]"),
     "lights.0.colour", "unknown key"),
    ("unknown camera field", edit("fov = 30.0", "fov = 30.0\nzoom = 2"), "cameras.1.zoom",
     "unknown key"),
    ("unknown checker field", edit("size = 0.7", "size = 0.7, offset = 1"),
     "materials.floor.F_dr.checker.offset", "unknown key"),
    ("wrong type string for number", edit("fov = 40.0", 'fov = "wide"'), "cameras.0.fov",
     "expected"),
    ("wrong type float for integer", edit("width = 8", "width = 8.5"), "cameras.0.width",
     "integer"),
    ("wrong type bool for number", edit("radius = 0.7", "radius = true"), "objects.1.radius",
     "expected"),
    ("wrong type string for colour", edit("F_dr = [0.9, 0.2, 0.1]", 'F_dr = "red"'),
     "materials.red.F_dr", "colour"),
    ("wrong type table for vector", edit("center = [-0.8, 0.0, 0.0]", "center = {x = 1}"),
     "objects.0.center", "list of 3 numbers"),
    ("vector of wrong length", edit("center = [-0.8, 0.0, 0.0]", "center = [-0.8, 0.0]"),
     "objects.0.center", "list of 3 numbers"),
    ("colour of wrong length", edit("T = [0.9, 0.95, 0.9]", "T = [0.9, 0.95]"),
     "materials.glass.T", "length 3"),
    ("checker colour of wrong length", edit("[0.2, 0.2, 0.2]]", "[0.2, 0.2]]"),
     "materials.floor.F_dr.checker.colors.1", "length 3"),
    ("nan", edit("radius = 0.8", "radius = nan"), "objects.0.radius", "finite"),
    ("inf", edit("k_dr = 0.7", "k_dr = inf"), "materials.red.k_dr", "finite"),
    ("too large for float32", edit("fov = 40.0", "fov = 1e39"), "cameras.0.fov", "finite"),
    ("k above 1", edit("k_sr = 0.3", "k_sr = 1.5"), "materials.red.k_sr", "[0, 1]"),
    ("k below 0", edit("k_st = 0.85", "k_st = -0.1"), "materials.glass.k_st", "[0, 1]"),
    ("negative colour", edit("color = [0.1, 0.1, 0.1]", "color = [0.1, -0.1, 0.1]"),
     "ambient.color.1", ">= 0"),
    ("negative light colour", edit("color = [1.0, 0.9, 0.8]", "color = [1.0, 0.9, -0.8]"),
     "lights.0.color.2", ">= 0"),
    ("n below 0", edit("n = 20.0", "n = -1.0"), "materials.red.n", ">= 0"),
    ("n_t below 0", edit("n_t = 40.0", "n_t = -2"), "materials.glass.n_t", ">= 0"),
    ("eta zero", edit('eta = "glass"', "eta = 0.0"), "materials.glass.eta", "> 0"),
    ("medium eta negative", edit('eta = "air"', "eta = -1.0"), "medium.eta", "> 0"),
    ("unknown eta name", edit('eta = "glass"', 'eta = "glas"'), "materials.glass.eta",
     "'glas'"),
    ("radius zero", edit("radius = 0.7", "radius = 0.0"), "objects.1.radius", "> 0"),
    ("radius negative", edit("radius = 0.7", "radius = -1"), "objects.1.radius", "> 0"),
    ("checker size zero", edit("size = 0.7", "size = 0"),
     "materials.floor.F_dr.checker.size", "> 0"),
    ("zero normal", edit("normal = [0.0, 1.0, 0.0]", "normal = [0.0, 0.0, 0.0]"),
     "objects.2.normal", "zero"),
    ("up parallel to view", edit("up = [0.0, 0.0, -1.0]", "up = [0.0, 2.0, 0.125]"),
     "cameras.1.up", "parallel"),
    ("up zero", edit("up = [0.0, 0.0, -1.0]", "up = [0.0, 0.0, 0.0]"), "cameras.1.up",
     "parallel"),
    ("eye equals look_at", edit("eye = [0.0, 1.0, 6.0]", "eye = [0.0, 0.0, 0.0]"),
     "cameras.0.look_at", "equals eye"),
    ("fov out of range", edit("fov = 40.0", "fov = 180.0"), "cameras.0.fov", "0 < fov < 180"),
    ("missing material", edit('material = "red"\n', ""), "objects.0.material", "missing"),
    ("unknown material", edit('material = "red"', 'material = "blue"'), "objects.0.material",
     "'blue'"),
    ("spp not a perfect square", edit("spp = 4", "spp = 3"), "render.spp", "perfect square"),
    ("spp zero", edit("spp = 4", "spp = 0"), "render.spp", ">= 1"),
    ("width below 1", edit("width = 8", "width = 0"), "cameras.0.width", "1"),
    ("height below 1", edit("height = 4", "height = -3"), "cameras.1.height", "1"),
    ("negative depth", edit("depth = 2", "depth = -1"), "render.depth", ">= 0"),
    ("missing camera field", edit("fov = 40.0\n", ""), "cameras.0.fov", "missing"),
    ("missing camera name", edit('name = "top"\n', ""), "cameras.1.name", "missing"),
    ("duplicate camera name", edit('name = "top"', 'name = "front"'), "cameras.1.name",
     "twice"),
    ("camera name with a dot", edit('name = "top"', 'name = "top.view"'), "cameras.1.name",
     "'.'"),
    ("camera and cameras", MINIMAL + VALID, "cameras", "not both"),
    ("unknown object type", edit('type = "plane"', 'type = "cube"'), "objects.2.type",
     "'cube'"),
    ("missing object type", edit('type = "plane"\n', ""), "objects.2.type", "missing"),
    ("unknown fresnel mode", edit('fresnel = "dielectric"', 'fresnel = "schlick"'),
     "materials.glass.fresnel", "'schlick'"),
    ("light w not 0 or 1", edit("[5.0, 5.0, 5.0, 1.0]", "[5.0, 5.0, 5.0, 0.5]"),
     "lights.0.position", "w = 0.5"),
    ("directional light with no direction", edit("[0.0, 1.0, 0.0, 0.0]",
                                                 "[0.0, 0.0, 0.0, 0.0]"),
     "lights.1.position", "non-zero direction"),
    ("light without position", edit("position = [5.0, 5.0, 5.0, 1.0]\n", ""),
     "lights.0.position", "missing"),
    ("lights not an array of tables", "lights = 3\n" + MINIMAL, "lights", "[[lights]]"),
]


@pytest.mark.parametrize("text, key, words", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_input_is_refused_naming_the_key(text, key, words):
    with pytest.raises(dh.SceneError) as info:
        dh.loads_scene(text, filename="bad.toml")
    message = str(info.value)
    assert message.startswith("bad.toml"), message
    assert f" {key}:" in message, message
    assert words in message, message
    assert "\n" not in message


def test_message_has_the_line_of_the_key():
    text = edit("k_sr = 0.3", "k_sr = 1.5")
    with pytest.raises(dh.SceneError) as info:
        dh.loads_scene(text, filename="s.toml")
    assert str(info.value).startswith(f"s.toml:{line_of(text, 'k_sr = 1.5')}: ")
    # the second [[objects]] entry, and a key inside an inline table (its line)
    text = edit("radius = 0.7", "radius = -0.7")
    with pytest.raises(dh.SceneError, match=rf"^s\.toml:{line_of(text, 'radius = -0.7')}: "):
        dh.loads_scene(text, filename="s.toml")
    text = edit("size = 0.7", "size = -1")
    with pytest.raises(dh.SceneError, match=rf"^s\.toml:{line_of(text, 'size = -1')}: "):
        dh.loads_scene(text, filename="s.toml")


def test_no_camera():
    with pytest.raises(dh.SceneError, match=r"^empty\.toml: the scene has no camera"):
        dh.loads_scene("[render]\ndepth = 1\n", filename="empty.toml")


@pytest.mark.parametrize("text, line", [
    ("[camera]\neye = [0.0, 1.0\nfov = 3\n", 3),
    ("[camera]\nfov == 40\n", 2),
    ("[render]\ndepth = 1\n[render]\n", 3),
])
def test_syntax_error_shows_line_and_column(text, line):
    with pytest.raises(tomllib.TOMLDecodeError) as parser:
        tomllib.loads(text)
    column = re.search(r"column (\d+)", str(parser.value))[1]
    with pytest.raises(dh.SceneError) as info:
        dh.loads_scene(text, filename="syntax.toml")
    assert str(info.value).startswith(f"syntax.toml:{line}:{column}: TOML syntax error: ")


def test_file_errors(tmp_path):
    with pytest.raises(dh.SceneError, match="no such scene file"):
        dh.load_scene(tmp_path / "missing.toml")
    with pytest.raises(dh.SceneError, match="is a folder"):
        dh.load_scene(tmp_path)
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(dh.SceneError, match=r"binary\.toml: not a TOML scene file"):
        dh.load_scene(binary)


def test_error_classes():
    assert issubclass(dh.SceneError, dh.InputError) and issubclass(dh.InputError, ValueError)


# ------------------------------------------------------------ property: random mutations

_VALID_DATA = tomllib.loads(VALID)


def _paths(node, prefix=()):
    """Every (container path, key) in the parsed scene, tables and lists alike."""
    items = node.items() if isinstance(node, dict) else enumerate(node)
    for key, value in items:
        yield prefix, key
        if isinstance(value, dict | list):
            yield from _paths(value, (*prefix, key))


_PATHS = list(_paths(_VALID_DATA))

_junk = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(10**40), max_value=10**40),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, -1, 0.0, -0.0, 1e-45, 1e39, float("nan"), float("-inf"), 2, 3]),
    st.text(max_size=6),
    st.sampled_from(["glass", "sphere", "plane", "dielectric", "red", "front", ""]),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=5),
    st.lists(st.integers(-3, 3), max_size=5),
    st.dictionaries(st.sampled_from(["checker", "colors", "size", "x"]),
                    st.integers(-1, 2), max_size=2),
    st.just([]),
    st.just({}),
)


def _mutate(data, target, operation, junk, new_key):
    import copy

    data = copy.deepcopy(data)
    prefix, key = target
    container = data
    for p in prefix:
        container = container[p]
    if operation == "delete":
        del container[key]
    elif operation == "rename" and isinstance(container, dict):
        container[new_key] = container.pop(key)
    else:
        container[key] = junk
    return data


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    target=st.sampled_from(_PATHS),
    operation=st.sampled_from(["delete", "rename", "replace", "replace"]),
    junk=_junk,
    new_key=st.sampled_from(["k_dr", "eta", "Eta", "colour", "", "type", "name", "radius"]),
)
def test_mutated_scene_data_loads_or_is_refused(target, operation, junk, new_key):
    data = _mutate(_VALID_DATA, target, operation, junk, new_key)
    try:
        scene = dh.load_scene(data)
    except dh.SceneError as err:
        assert str(err).startswith("<dict>") and "\n" not in str(err)
    else:
        assert isinstance(scene, dh.Scene)


_LINES = VALID.splitlines(keepends=True)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    edits=st.lists(
        st.tuples(
            st.sampled_from(["delete", "insert", "drop line", "repeat line"]),
            st.integers(0, len(VALID) - 1),
            st.integers(1, 12),
            st.text(alphabet='[]{}="\'.,#-+ \n0123456789eainfxtrul_', max_size=8),
        ),
        min_size=1, max_size=3,
    )
)
def test_randomly_edited_scene_text_loads_or_is_refused(edits):
    text = VALID
    for operation, at, length, insert in edits:
        at = min(at, len(text))
        if operation == "delete":
            text = text[:at] + text[at + length:]
        elif operation == "insert":
            text = text[:at] + insert + text[at:]
        else:
            lines = text.splitlines(keepends=True)
            if lines:
                i = at % len(lines)
                lines[i:i + 1] = [] if operation == "drop line" else [lines[i]] * 2
                text = "".join(lines)
    try:
        scene = dh.loads_scene(text, filename="edited.toml")
    except dh.SceneError as err:
        assert str(err).startswith("edited.toml") and "\n" not in str(err)
    else:
        assert isinstance(scene, dh.Scene)


@pytest.mark.parametrize("path", sorted(SCENES.glob("*.toml")), ids=lambda p: p.name)
def test_example_scenes_render_finite_and_lit(path):
    """Every shipped scene renders (tiny, here) without NaN and is not black."""
    import dataclasses

    scene = dh.load_scene(path)
    camera = scene.cameras[0]
    small = dataclasses.replace(camera, width=12, height=round(12 * camera.height
                                                                / camera.width))
    img = np.asarray(dh.render(scene.replace(cameras=(small,), spp=1)))
    assert np.all(np.isfinite(img)) and img.min() >= 0.0
    assert img.mean() > 0.05
