"""OBJ/MTL reading and mesh geometry (diffhall.mesh_file), and the generated shapes
(diffhall.mesh_shapes). NumPy only: no rendering."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from diffhall import mesh_shapes
from diffhall.mesh_file import (
    is_closed,
    load_obj,
    reverses_winding,
    signed_volume,
    transform,
    vertex_normals,
    write_obj,
)
from diffhall.scene import SceneError

SQUARE = """\
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
"""


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# -- OBJ faces, indices and statements ------------------------------------------------


def test_triangles(tmp_path):
    m = load_obj(write(tmp_path, "t.obj", SQUARE + "f 1 2 3\nf 1 3 4\n"))
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3]])
    assert m.faces.dtype == np.int64 and m.vertices.dtype == np.float64
    np.testing.assert_array_equal(m.vertices[2], [1, 1, 0])
    assert m.normals is None
    np.testing.assert_array_equal(m.face_material, [-1, -1])
    assert m.material_names == [] and m.materials == {} and m.warnings == []


def test_polygons_split_as_fans(tmp_path):
    text = SQUARE + "v 0.5 1.5 0\nf 1 2 3 4\nf 1 2 3 5 4\n"
    m = load_obj(write(tmp_path, "q.obj", text))
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3],
                                            [0, 1, 2], [0, 2, 4], [0, 4, 3]])
    assert m.warnings == []


def test_folded_fan_warned(tmp_path):
    # an arrow head: the fan from vertex 1 folds over at the notch
    text = "v 0 0 0\nv 2 1 0\nv 1 0 0\nv 2 -1 0\nf 2 3 4 1\n"
    m = load_obj(write(tmp_path, "c.obj", text))
    assert len(m.faces) == 2
    assert len(m.warnings) == 1 and "c.obj:5" in m.warnings[0] and "non-convex" in m.warnings[0]


def test_usemtl_groups(tmp_path):
    text = SQUARE + ("f 1 2 3\nusemtl red\nf 1 3 4\nf 1 2 3 4\nusemtl blue\nf 1 2 4\n"
                     "usemtl red\nf 2 3 4\n")
    m = load_obj(write(tmp_path, "g.obj", text))
    assert m.material_names == ["red", "blue"]
    np.testing.assert_array_equal(m.face_material, [-1, 0, 0, 0, 1, 0])
    assert m.materials == {}  # no mtllib: the scene must define them


def test_normals_and_texcoords(tmp_path):
    text = SQUARE + """\
vt 0 0
vt 1 0
vt 1 1
vn 0 0 2
vn 0 0 -1
f 1/1/1 2/2/1 3/3/1
f 1//2 3//2 4//2
"""
    m = load_obj(write(tmp_path, "n.obj", text))
    # vertices 1 and 3 have normals 1 and 2: split, the second pair appended
    assert m.vertices.shape == (6, 3) and m.normals.shape == (6, 3)
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [4, 5, 3]])
    np.testing.assert_array_equal(m.vertices[4], m.vertices[0])
    np.testing.assert_array_equal(m.vertices[5], m.vertices[2])
    np.testing.assert_allclose(m.normals[[0, 1, 2]], [[0, 0, 1]] * 3)  # normalised
    np.testing.assert_allclose(m.normals[[3, 4, 5]], [[0, 0, -1]] * 3)


def test_corners_without_normals_get_area_weighted_ones(tmp_path):
    text = SQUARE + "v 0 0 1\nvn 1 0 0\nf 1//1 2//1 3//1\nf 1 2 5\n"
    m = load_obj(write(tmp_path, "p.obj", text))
    # vertex 1 and 2 are split: (v, vn 1) and (v, none)
    assert len(m.vertices) == 7
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [5, 6, 4]])
    np.testing.assert_allclose(m.normals[[0, 1, 2]], [[1, 0, 0]] * 3)
    # the area-weighted normal over all the vertex's faces: face 1 (+z) and face 2
    # (at y = 0, counter-clockwise about -y; the same area)
    h = math.sqrt(0.5)
    np.testing.assert_allclose(m.normals[[5, 6, 4]], [[0, -h, h], [0, -h, h], [0, -1, 0]])
    assert np.all(np.isfinite(m.normals))


def test_negative_indices(tmp_path):
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf -3//-1 -2//-1 -1//-1\nv 1 1 0\nf -3 -1 -2\n"
    m = load_obj(write(tmp_path, "r.obj", text))
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [4, 3, 5]])
    # the second face has no normals: vertices 1 and 2 (which have one) are copied
    np.testing.assert_array_equal(m.vertices[m.faces[1]], [[1, 0, 0], [1, 1, 0], [0, 1, 0]])


def test_negative_indices_without_normals(tmp_path):
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\nv 1 1 0\nf -3 -1 -2\n"
    m = load_obj(write(tmp_path, "r.obj", text))
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [1, 3, 2]])


def test_comments_blank_lines_and_continuations(tmp_path):
    text = ("# a comment\n\n   \nv 0 0 0 # trailing comment\nv 1 0 0\n\tv 0 1 0\n"
            "o thing\ng group\ns 1\nf 1 2 \\\n 3\n# end\n")
    m = load_obj(write(tmp_path, "c.obj", text))
    np.testing.assert_array_equal(m.faces, [[0, 1, 2]])
    assert m.warnings == []


def test_unknown_statement_warned_once(tmp_path):
    text = SQUARE + "l 1 2\nl 2 3\nf 1 2 3\n"
    m = load_obj(write(tmp_path, "l.obj", text))
    assert len(m.warnings) == 1 and "'l'" in m.warnings[0] and "1 more" in m.warnings[0]


# -- MTL ------------------------------------------------------------------------------


def load_mtl(tmp_path: Path, mtl: str, names: list[str]):
    write(tmp_path, "m.mtl", mtl)
    body = "".join(f"usemtl {n}\nf 1 2 3\n" for n in names)
    return load_obj(write(tmp_path, "m.obj", "mtllib m.mtl\n" + SQUARE + body))


def test_mtl_colours_split(tmp_path):
    mtl = """\
newmtl plastic
Kd 0.8 0.4 0.2
Ks 0.5 0.5 0.5
Ns 40
illum 2

newmtl black
Kd 0 0 0
Ks 0.25
"""
    m = load_mtl(tmp_path, mtl, ["plastic", "black"])
    p = m.materials["plastic"]
    assert set(p) == {"k_dr", "F_dr", "k_sr", "F_sr", "n"}  # missing keys left out
    assert p["k_dr"] == pytest.approx(0.8)
    np.testing.assert_allclose(p["F_dr"], [1.0, 0.5, 0.25])
    assert p["k_sr"] == pytest.approx(0.5)
    np.testing.assert_allclose(p["F_sr"], [1, 1, 1])
    assert p["n"] == 40.0
    b = m.materials["black"]
    assert b["k_dr"] == 0.0 and b["F_dr"] == [1.0, 1.0, 1.0]
    assert b["k_sr"] == 0.25 and b["F_sr"] == [1.0, 1.0, 1.0]  # one value is grey
    assert m.warnings == []


@pytest.mark.parametrize("illum", range(11))
def test_mtl_tf_by_illum(tmp_path, illum):
    mtl = f"newmtl glass\nKd 0.1 0.1 0.1\nTf 0.9 0.45 0.9\nNi 1.5\nillum {illum}\n"
    m = load_mtl(tmp_path, mtl, ["glass"])
    g = m.materials["glass"]
    assert g["eta"] == 1.5
    if illum in (4, 6, 7, 9):
        assert g["k_st"] == pytest.approx(0.9)
        np.testing.assert_allclose(g["F_st"], [1.0, 0.5, 1.0])
        assert m.warnings == []
    else:
        assert g["k_st"] == 0.0 and "F_st" not in g
        assert len(m.warnings) == 1 and "Tf" in m.warnings[0]
    if illum in (5, 7):
        assert g["fresnel"] == "dielectric"
    else:
        assert "fresnel" not in g


def test_mtl_map_kd(tmp_path):
    (tmp_path / "tex").mkdir()
    (tmp_path / "tex" / "wood.png").write_bytes(b"not read here")
    mtl = "newmtl wood\nKd 0.6 0.6 0.6\nmap_Kd tex/wood.png\n"
    m = load_mtl(tmp_path, mtl, ["wood"])
    w = m.materials["wood"]
    assert w["k_dr"] == pytest.approx(0.6)
    assert w["F_dr"] == {"image": str((tmp_path / "tex" / "wood.png").resolve()),
                         "size": [1.0, 1.0]}
    assert Path(w["F_dr"]["image"]).is_absolute()


def test_mtl_map_kd_options_skipped(tmp_path):
    (tmp_path / "my wood.png").write_bytes(b"")
    mtl = "newmtl wood\nmap_Kd -s 2 2 1 -clamp on my wood.png\n"
    m = load_mtl(tmp_path, mtl, ["wood"])
    assert m.materials["wood"]["F_dr"]["image"] == str((tmp_path / "my wood.png").resolve())
    assert len(m.warnings) == 2 and all("not modelled" in w for w in m.warnings)


def test_mtl_ignored_keys_warned_once(tmp_path):
    mtl = """\
newmtl a
Ka 0.1 0.1 0.1
Kd 1 1 1
d 0.5
newmtl b
Ka 0.2 0.2 0.2
d 0.25
newmtl c
d 1
"""
    m = load_mtl(tmp_path, mtl, ["a", "b", "c", "nowhere"])
    assert set(m.materials) == {"a", "b", "c"}  # only the names the MTL defines
    assert m.material_names == ["a", "b", "c", "nowhere"]
    ka = [w for w in m.warnings if "Ka" in w]
    d = [w for w in m.warnings if "d < 1" in w]
    assert len(ka) == 1 and "m.mtl:2" in ka[0] and "1 more" in ka[0]
    assert len(d) == 1 and "m.mtl:4" in d[0]
    assert len(m.warnings) == 2
    assert m.materials["c"] == {}


# -- errors ---------------------------------------------------------------------------


def raises(path: Path, pattern: str) -> str:
    with pytest.raises(SceneError) as info:
        load_obj(path)
    message = str(info.value)
    assert str(path) in message or path.name in message, message
    assert re.search(pattern, message), message
    return message


def test_missing_obj(tmp_path):
    raises(tmp_path / "absent.obj", "no such file")


def test_missing_mtl(tmp_path):
    path = write(tmp_path, "a.obj", "mtllib absent.mtl\n" + SQUARE + "f 1 2 3\n")
    message = raises(path, r"a\.obj:1: mtllib names 'absent.mtl'")
    assert "absent.mtl" in message


def test_missing_texture(tmp_path):
    write(tmp_path, "m.mtl", "newmtl x\nmap_Kd nothing.png\n")
    path = write(tmp_path, "a.obj", "mtllib m.mtl\n" + SQUARE + "f 1 2 3\n")
    with pytest.raises(SceneError, match=r"m\.mtl:2: map_Kd names .*nothing\.png"):
        load_obj(path)


@pytest.mark.parametrize("face, pattern", [
    ("f 1 2", r"at least 3 vertices, got 2"),
    ("f", r"at least 3 vertices, got 0"),
    ("f 1 2 9", r"vertex index 9 is out of range: the file has 4 vertices"),
    ("f 1 0 2", r"index 0"),
    ("f 1 2 -5", r"index -5 is out of range"),
    ("f 1 2 x", r"not an integer"),
    ("f 1/1 2/1 3/1", r"texture coordinate index 1 is out of range"),
    ("f 1//2 2//2 3//2", r"normal index 2 is out of range"),
    ("f 1/2/3/4 2 3", r"not v, v/vt, v/vt/vn or v//vn"),
])
def test_bad_face(tmp_path, face, pattern):
    path = write(tmp_path, "bad.obj", SQUARE + "f 1 2 3\n" + face + "\n")
    raises(path, r"bad\.obj:6: .*" + pattern)


def test_out_of_range_positive_index_names_its_line(tmp_path):
    path = write(tmp_path, "bad.obj", SQUARE + "f 1 2 3\nf 1 2 5\nf 1 2 4\n")
    raises(path, r"bad\.obj:6: vertex index 5")


@pytest.mark.parametrize("vertex, pattern", [
    ("v 0 nan 0", "not finite"),
    ("v inf 0 0", "not finite"),
    ("v 0 0 -1e999", "not finite"),
    ("v 0 zero 0", "not a number"),
    ("v 0 0", "needs 3 to 7 numbers"),
])
def test_bad_vertex(tmp_path, vertex, pattern):
    path = write(tmp_path, "v.obj", SQUARE + vertex + "\nf 1 2 3\n")
    raises(path, r"v\.obj:5: v .*" + pattern)


def test_bad_mtl_value(tmp_path):
    write(tmp_path, "m.mtl", "newmtl x\nKd 1 nan 1\n")
    path = write(tmp_path, "a.obj", "mtllib m.mtl\n" + SQUARE + "f 1 2 3\n")
    with pytest.raises(SceneError, match=r"m\.mtl:2: Kd .*not finite"):
        load_obj(path)


@pytest.mark.parametrize("text", ["", "# nothing\n", SQUARE, SQUARE + "usemtl a\n"])
def test_empty_mesh(tmp_path, text):
    raises(write(tmp_path, "e.obj", text), r"e\.obj: no faces")


# -- geometry -------------------------------------------------------------------------


def test_transform_against_matrix():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(20, 3))
    n = rng.normal(size=(20, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    scale, rot, t = [2.0, 0.5, -3.0], [30.0, -45.0, 100.0], [1.0, -2.0, 0.5]

    def r(axis, deg):
        c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
        i, j = [(1, 2), (2, 0), (0, 1)][axis]
        m = np.eye(3)
        m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
        return m

    m = r(2, rot[2]) @ r(1, rot[1]) @ r(0, rot[0]) @ np.diag(scale)
    v2, n2 = transform(v, n, t, scale, rot)
    np.testing.assert_allclose(v2, v @ m.T + t, atol=1e-12)
    expect = n @ np.linalg.inv(m)  # (M^-T n) as rows
    expect /= np.linalg.norm(expect, axis=1, keepdims=True)
    np.testing.assert_allclose(n2, expect, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(n2, axis=1), 1.0)
    # the rotation about x comes first: (0, 1, 0) turned 90 about x is (0, 0, 1), and
    # then 90 about y is (1, 0, 0)
    np.testing.assert_allclose(transform([[0, 1, 0]], None, [0, 0, 0], 1.0, [90, 90, 0])[0],
                               [[1, 0, 0]], atol=1e-12)
    assert transform(v, None, t, 1.0, [0, 0, 0])[1] is None
    np.testing.assert_allclose(transform(v, None, [0, 0, 0], 3.0, [0, 0, 0])[0], 3 * v)


def test_transform_keeps_normals_perpendicular():
    v, f = mesh_shapes.icosphere(2)
    args = ([0, 0, 0], [3.0, 1.0, 0.2], [10, 20, 30])
    # the unit sphere's normal at x is x: a tangent t maps to M t, which must stay
    # perpendicular to the transformed normal
    tangent = np.cross(v, [0.3, 0.5, 0.8])
    m_t, _ = transform(tangent, None, *args)
    _, n = transform(v, v, *args)
    assert np.abs(np.einsum("ij,ij->i", m_t, n)).max() < 1e-12
    # and the area-weighted normals of the transformed mesh agree with it
    v2, _ = transform(v, None, *args)
    assert np.einsum("ij,ij->i", vertex_normals(v2, f), n).min() > 0.99


def test_transform_bad_scale():
    with pytest.raises(SceneError, match="non-zero"):
        transform(np.zeros((1, 3)), None, [0, 0, 0], [1, 0, 1], [0, 0, 0])
    assert reverses_winding([1, -1, 1]) and reverses_winding(-2.0)
    assert not reverses_winding([-1, -1, 1]) and not reverses_winding(1.0)


def test_vertex_normals_of_icosphere():
    v, f = mesh_shapes.icosphere(3)
    n = vertex_normals(v, f)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)
    assert np.einsum("ij,ij->i", n, v).min() > 0.999


def test_vertex_normals_degenerate():
    v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0], [5, 5, 5]], np.float64)
    f = np.array([[0, 1, 2], [0, 0, 3], [0, 1, 3]])  # a line, a repeated vertex, one real
    n = vertex_normals(v, f)
    assert np.all(np.isfinite(n))
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)
    np.testing.assert_allclose(n[[0, 1, 3]], [[0, 0, 1]] * 3)
    np.testing.assert_allclose(n[2], [0, 0, 1])  # on no face of non-zero area
    np.testing.assert_allclose(n[4], [0, 0, 1])  # on no face at all


@pytest.mark.parametrize("make", [lambda: mesh_shapes.icosphere(0),
                                  lambda: mesh_shapes.icosphere(2),
                                  mesh_shapes.cube, mesh_shapes.torus_knot,
                                  mesh_shapes.teapot],
                         ids=["icosahedron", "icosphere", "cube", "torus_knot", "teapot"])
def test_shapes_closed_and_outward(make):
    v, f = make()
    assert is_closed(f)
    assert signed_volume(v, f) > 0
    assert f.dtype == np.int64 and v.dtype == np.float64
    assert f.min() >= 0 and f.max() < len(v)


def test_shape_sizes():
    assert [len(mesh_shapes.icosphere(k)[1]) for k in range(5)] == [20, 80, 320, 1280, 5120]
    v, f = mesh_shapes.cube()
    assert len(f) == 12 and signed_volume(v, f) == pytest.approx(8.0)
    v, f = mesh_shapes.torus_knot()
    assert len(f) == 100_000
    v, f = mesh_shapes.teapot()
    assert v[:, 1].min() == pytest.approx(0.0) and v[:, 1].max() == pytest.approx(3.15)


def test_is_closed_false():
    v, f = mesh_shapes.cube()
    assert not is_closed(f[1:])  # a face missing
    flipped = f.copy()
    flipped[0] = flipped[0, ::-1]  # one face wound the other way
    assert not is_closed(flipped)
    assert not is_closed(np.concatenate([f, f]))  # every edge in four faces
    assert not is_closed(np.zeros((0, 3), np.int64))


def test_icosphere_volume_converges():
    volumes = [signed_volume(*mesh_shapes.icosphere(k)) for k in range(6)]
    error = [4 * math.pi / 3 - x for x in volumes]
    assert all(e > 0 for e in error)  # inscribed
    assert all(b < a / 3 for a, b in zip(error, error[1:]))  # about 4x smaller per level
    assert error[-1] < 3e-3


def test_write_and_read_back(tmp_path):
    v, f = mesh_shapes.icosphere(1)
    path = tmp_path / "ico.obj"
    write_obj(path, v, f, comment="a test\nsecond line")
    m = load_obj(path)
    np.testing.assert_array_equal(m.faces, f)
    np.testing.assert_allclose(m.vertices, v, atol=1e-6)
    assert m.normals is None and m.warnings == []
    write_obj(path, v, f, normals=v)
    m = load_obj(path)
    np.testing.assert_array_equal(m.faces, f)
    np.testing.assert_allclose(m.normals, v, atol=2e-6)
    assert is_closed(m.faces)
