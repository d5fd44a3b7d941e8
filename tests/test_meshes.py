"""Triangle meshes: ray–triangle intersection against NumPy, interpolated normals,
inside and outside, what a mesh object refuses, meshes against the analytic sphere,
gradients of vertex positions, and meshes read from OBJ files through scene files."""

from __future__ import annotations

import functools
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffhall as dh
import fitting
from diffhall import intersect, mesh_file, mesh_shapes, shading
from diffhall.scene import SceneError
from diffhall.vec import Vec3

MATERIALS = {
    "red": dict(k_dr=0.7, k_sr=0.3, n=20.0, F_dr=[0.9, 0.2, 0.1]),
    "glass": dict(k_dr=0.05, k_sr=0.1, k_st=0.85, n=50.0, n_t=50.0, eta=1.5,
                  T=[0.9, 0.95, 0.9]),
    "floor": dict(k_dr=0.8, F_dr={"checker": {"colors": [[0.9, 0.9, 0.9], [0.2, 0.2, 0.2]],
                                             "size": 0.7}}),
}


def one_object_scene(obj: dict, size: int = 24, depth: int = 2, floor: bool = True
                     ) -> dh.Scene:
    floor = [dict(type="plane", point=[0.0, -1.05, 0.0], normal=[0.0, 1.0, 0.0],
                  material="floor")] if floor else []
    return dh.make_scene(
        cameras=dh.make_camera([0.0, 1.5, 5.0], [0.0, 0.0, 0.0], 40.0, size, size),
        materials=MATERIALS,
        objects=[obj, *floor],
        lights=[dict(position=[4.0, 5.0, 5.0, 1.0], color=[1.0, 1.0, 1.0])],
        ambient=0.1, background=[0.05, 0.05, 0.1], depth=depth)


def _numpy_hit(o, d, v0, v1, v2):
    """o + t d = v0 + b1 (v1 - v0) + b2 (v2 - v0), solved as a 3x3 linear system."""
    A = np.stack([-d, v1 - v0, v2 - v0], axis=1)
    if abs(np.linalg.det(A)) < 1e-12:
        return None
    t, b1, b2 = np.linalg.solve(A, o - v0)
    return t, b1, b2


def test_ray_triangle_roots_match_a_linear_solve():
    """t and the barycentric coordinates of random rays against random triangles equal
    NumPy's solution of the linear system, and the hit test is b1, b2 >= 0, b1 + b2 <= 1
    (back faces included)."""
    rng = np.random.default_rng(3)
    n = 2000
    v = rng.normal(size=(n, 3, 3))
    o = rng.normal(size=(n, 3)) * 2
    # half the rays aimed at a point of the triangle's plane near it, half anywhere
    target = v[:, 0] + rng.uniform(-0.3, 1.0, (n, 1)) * (v[:, 1] - v[:, 0]) \
        + rng.uniform(-0.3, 1.0, (n, 1)) * (v[:, 2] - v[:, 0])
    d = np.where(np.arange(n)[:, None] % 2 == 0, target - o, rng.normal(size=(n, 3)))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    with jax.enable_x64(True):
        vv = [Vec3.of(jnp.asarray(v[:, k])) for k in range(3)]
        t, b1, b2, ok = intersect.triangle_root(Vec3.of(jnp.asarray(o)), Vec3.of(jnp.asarray(d)),
                                                vv[0], vv[1] - vv[0], vv[2] - vv[0])
    hits = 0
    for k in range(n):
        want = _numpy_hit(o[k], d[k], *v[k])
        assert want is not None
        np.testing.assert_allclose([t[k], b1[k], b2[k]], want, rtol=1e-8, atol=1e-9)
        inside = want[1] >= 0 and want[2] >= 0 and want[1] + want[2] <= 1
        margin = min(abs(want[1]), abs(want[2]), abs(1 - want[1] - want[2]))
        if margin > 1e-9:
            assert bool(ok[k]) == inside
        hits += inside
    assert 300 < hits < n - 300


def test_edges_and_vertices_are_hit_and_parallel_rays_miss():
    v = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    points = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0],  # vertices
                       [0.5, 0.0, 0.0], [0.5, 0.5, 0.0], [0.0, 0.5, 0.0],  # edges
                       [0.25, 0.25, 0.0],  # inside
                       [0.6, 0.6, 0.0], [-0.1, 0.5, 0.0]])  # outside
    want = [True] * 7 + [False] * 2
    o = points + np.array([0.0, 0.0, 2.0])
    d = np.tile([0.0, 0.0, -1.0], (len(points), 1))
    vv = [Vec3.of(jnp.asarray(v[k], jnp.float32)) for k in range(3)]
    t, _, _, ok = intersect.triangle_root(Vec3.of(jnp.asarray(o, jnp.float32)),
                                          Vec3.of(jnp.asarray(d, jnp.float32)),
                                          vv[0], vv[1] - vv[0], vv[2] - vv[0])
    assert np.asarray(ok).tolist() == want
    np.testing.assert_allclose(np.asarray(t)[:7], 2.0, rtol=1e-6)
    # from below (the back face) too, and a ray in the triangle's plane misses
    t, _, _, ok = intersect.triangle_root(Vec3.of(jnp.asarray(points[6] - [0, 0, 2.0])),
                                          Vec3.of(jnp.asarray([0.0, 0.0, 1.0])),
                                          vv[0], vv[1] - vv[0], vv[2] - vv[0])
    assert bool(ok) and float(t) == pytest.approx(2.0)
    t, _, _, ok = intersect.triangle_root(Vec3.of(jnp.asarray([-1.0, 0.25, 0.0])),
                                          Vec3.of(jnp.asarray([1.0, 0.0, 0.0])),
                                          vv[0], vv[1] - vv[0], vv[2] - vv[0])
    assert not bool(ok) and np.isfinite(float(t))


def test_hits_on_a_smooth_mesh_interpolate_the_normals_and_know_the_inside():
    """surface_at on a smooth icosphere: N is the corners' normals interpolated by the
    hit's barycentric coordinates (NumPy), facing the ray; a ray from the centre is
    inside by the geometric normal, and reads the glass's index on its near side."""
    v, f = mesh_shapes.icosphere(1)
    with jax.enable_x64(True):
        scene = one_object_scene(dict(type="mesh", vertices=v, faces=f, material="glass",
                                      smooth=True), floor=False)
        rng = np.random.default_rng(0)
        d = rng.normal(size=(200, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = np.where(np.arange(200)[:, None] < 100, -3.0 * d, 0.0)  # outside in; centre out
        # one compiled program, not some hundred eager ops each compiled on its own
        index, P, N, eta_near = (np.asarray(x) for x in _surface(scene, jnp.asarray(o),
                                                                  jnp.asarray(d)))
        index = index.astype(int)  # no sphere or plane: the triangle
        assert np.all(index >= 0)
        normals = mesh_file_normals(v, f)
        for k in range(200):
            tri = f[index[k]]
            b1, b2 = _barycentric(P[k], *v[tri])
            n = (1 - b1 - b2) * normals[tri[0]] + b1 * normals[tri[1]] + b2 * normals[tri[2]]
            n /= np.linalg.norm(n)
            n = n if n @ (-d[k]) >= 0 else -n
            np.testing.assert_allclose(N[k], n, atol=1e-9)
        assert np.all(eta_near[:100] == 1.0) and np.all(eta_near[100:] == 1.5)


@jax.jit
def _surface(scene, o, d):
    """surface_at's index, P, N and eta_near for rays (o, d) of zero cone."""
    zero = jnp.zeros(o.shape[0], o.dtype)
    s = shading.surface_at(scene, intersect.primitives(scene), shading.object_materials(scene),
                           Vec3.of(o), Vec3.of(d), (zero, zero))
    return s.index, s.P.array(), s.N.array(), s.eta_near


def mesh_file_normals(v, f):
    from diffhall import mesh_file

    return mesh_file.vertex_normals(v, f)


def _barycentric(P, v0, v1, v2):
    A = np.stack([v1 - v0, v2 - v0], axis=1)
    b, *_ = np.linalg.lstsq(A, P - v0, rcond=None)
    return b


def test_a_transparent_mesh_must_be_closed():
    v, f = mesh_shapes.cube()
    with pytest.raises(SceneError, match="not closed"):
        one_object_scene(dict(type="mesh", vertices=v, faces=f[:-1], material="glass"))
    one_object_scene(dict(type="mesh", vertices=v, faces=f[:-1], material="red"))  # opaque
    with pytest.raises(SceneError, match="faces"):
        one_object_scene(dict(type="mesh", vertices=v, faces=f + 100, material="red"))
    with pytest.raises(SceneError, match="not finite"):
        one_object_scene(dict(type="mesh", vertices=v * np.nan, faces=f, material="red"))
    with pytest.raises(SceneError, match="unknown field"):
        one_object_scene(dict(type="mesh", vertices=v, faces=f, material="red", spin=1))


def test_an_icosphere_renders_like_the_sphere_closer_as_it_is_subdivided():
    """A smooth glass icosphere (refraction, total internal reflection inside, its
    shadow) against the analytic glass sphere it is inscribed in."""
    material = "glass"
    sphere = np.asarray(dh.render(one_object_scene(
        dict(type="sphere", center=[0.0, 0.0, 0.0], radius=1.0, material=material))))
    errors = []
    for level in (1, 2, 3):
        v, f = mesh_shapes.icosphere(level)
        image = np.asarray(dh.render(one_object_scene(
            dict(type="mesh", vertices=v, faces=f, material=material, smooth=True))))
        assert np.isfinite(image).all() and (image >= 0).all()
        errors.append(float(np.abs(image - sphere).mean()))
    # each subdivision brings it closer: the silhouette's (inscribed facets) error
    # falls fastest; through glass, what the facets refract converges more slowly
    assert errors[1] < 0.85 * errors[0] and errors[2] < 0.85 * errors[1], errors


_PLACEMENT = ("vertices", "translate", "scale", "rotate")


def _moved(scene, directions, h):
    """``scene`` with each placement field n moved by h[i] * directions[n]."""
    tri = scene.triangles
    tri = eqx.tree_at(lambda t: tuple(getattr(t, n) for n in _PLACEMENT), tri,
                      tuple(getattr(tri, n) + h[i] * directions[n]
                            for i, n in enumerate(_PLACEMENT)))
    return eqx.tree_at(lambda s: s.triangles, scene, tri)


@functools.partial(jax.jit, compiler_options=dh.COMPILER_OPTIONS or None)
def _image_and_tangents(scene, directions, h):
    """The render at h and its derivative images along each h[i] (jacfwd's layout):
    one program for the forward derivative and for every central difference."""
    def render(h):
        image = dh.render(_moved(scene, directions, h))
        return image, image  # the image once, from the primal of jacfwd's JVPs

    tangents, image = jax.jacfwd(render, has_aux=True)(h)
    return image, tangents


def test_vertex_and_placement_gradients_match_central_differences():
    """The derivative images of a flat (faceted) cube's vertex positions and of its
    placement (translate, scale, rotate), each moved along a random direction, in
    forward mode and by loss_and_grad's reverse pass, against float64 central
    differences at the pixels where those are smooth."""
    v, f = mesh_shapes.cube()
    names = _PLACEMENT
    with jax.enable_x64(True):
        scene = one_object_scene(dict(type="mesh", vertices=v * 0.7, faces=f, material="red",
                                      translate=[0.1, 0.0, -0.1], scale=[1.0, 0.9, 1.1],
                                      rotate=[20.0, 30.0, 0.0]), size=20)
        rng = np.random.default_rng(5)
        directions = {n: jnp.asarray(rng.normal(size=getattr(scene.triangles, n).shape))
                      for n in names}
        directions["scale"] = 0.3 * directions["scale"]
        directions["rotate"] = 20.0 * directions["rotate"]  # degrees

        def render_at(h):
            return np.asarray(_image_and_tangents(scene, directions, jnp.asarray(h))[0])

        tangents = np.asarray(_image_and_tangents(scene, directions, jnp.zeros(4))[1])
        assert np.isfinite(tangents).all()
        h = 1e-5
        for i, name in enumerate(names):
            step = np.eye(4)[i]

            def difference(h):
                return (render_at(h * step) - render_at(-h * step)) / (2 * h)

            fd, fd_half = difference(h), difference(h / 2)
            smooth = np.all(np.abs(fd - fd_half) < 1e-4, axis=-1)
            assert smooth.mean() > 0.9, name
            tangent = tangents[..., i]
            assert np.abs(tangent[smooth]).max() > 1e-2, name  # the cube's pixels move
            np.testing.assert_allclose(tangent[smooth], fd[smooth], atol=1e-6, rtol=1e-5,
                                       err_msg=name)
        # reverse mode: the gradient of a loss along all four directions at once
        target = render_at(np.full(4, 0.02))
        _, grad = dh.loss_and_grad(scene, target, wrt=lambda s: s.triangles)

        def loss(h):
            return float(np.mean((render_at(np.full(4, h)) - target) ** 2))

        slope = sum(float(jnp.sum(getattr(grad, n) * directions[n])) for n in names)
        fd_loss = (loss(h) - loss(-h)) / (2 * h)
        assert slope == pytest.approx(fd_loss, rel=1e-3)


def test_a_mesh_is_placed_by_its_translate_scale_and_rotate():
    v, f = mesh_shapes.cube()
    placement = dict(translate=[0.2, 0.1, -0.3], scale=[0.6, 0.8, 0.7], rotate=[20.0, 35.0, 10.0])
    placed = one_object_scene(dict(type="mesh", vertices=v, faces=f, material="red",
                                   **placement), size=16)
    baked_v, _ = mesh_file.transform(v, None, placement["translate"], placement["scale"],
                                     placement["rotate"])
    baked = one_object_scene(dict(type="mesh", vertices=baked_v, faces=f, material="red"),
                             size=16)
    np.testing.assert_allclose(placed.triangles.placed_vertices(),
                               baked.triangles.vertices, atol=1e-6)
    np.testing.assert_array_equal(baked.triangles.placed_vertices(),
                                  baked.triangles.vertices)
    a, b = np.asarray(dh.render(placed)), np.asarray(dh.render(baked))
    assert np.mean(np.all(np.abs(a - b) < 1e-4, axis=-1)) > 0.98
    # the placement is a parameter path of the object
    assert {"objects.0.translate", "objects.0.scale", "objects.0.rotate"} <= set(placed.paths())
    moved = placed.set("objects.0.translate", [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(moved.get("objects.0.translate"), [0.0, 0.0, 0.0])
    assert not np.array_equal(dh.render(moved), a)
    with pytest.raises(SceneError, match="mirrors the mesh"):
        placed.set("objects.0.scale", [-0.6, 0.8, 0.7])
    with pytest.raises(SceneError, match="scale must be non-zero"):
        placed.set("objects.0.scale", [0.0, 0.8, 0.7])
    # a mirroring scale reverses the faces once, when the mesh is read: still closed,
    # still counter-clockwise from outside
    mirrored = one_object_scene(dict(type="mesh", vertices=v, faces=f, material="glass",
                                     scale=[-0.6, 0.8, 0.7]), size=16)
    w = np.asarray(mirrored.triangles.placed_vertices())
    outward = np.cross(w[:, 1] - w[:, 0], w[:, 2] - w[:, 0])
    assert np.all(np.sum(outward * w.mean(axis=1), axis=-1) > 0)


SCENE_TOML = """
[render]
depth = 2
[camera]
eye = [0.0, 2.0, 6.0]
look_at = [0.0, 0.0, 0.0]
fov = 40.0
width = 16
height = 16
[[lights]]
position = [4.0, 5.0, 5.0, 1.0]
color = [1.0, 1.0, 1.0]
[materials.floor]
k_dr = 0.8
[[objects]]
type = "mesh"
file = "box.obj"
translate = [0.0, 0.2, 0.0]
scale = 0.8
rotate = [0.0, 35.0, 0.0]
[[objects]]
type = "plane"
point = [0.0, -1.0, 0.0]
normal = [0.0, 1.0, 0.0]
material = "floor"
"""


def test_a_scene_file_reads_a_mesh_and_its_mtl_materials(tmp_path):
    v, f = mesh_shapes.cube()
    lines = ["mtllib box.mtl", *(f"v {a} {b} {c}" for a, b, c in v), "usemtl blue"]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f[:6]]
    lines += ["usemtl green"] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f[6:]]
    (tmp_path / "box.obj").write_text("\n".join(lines) + "\n")
    (tmp_path / "box.mtl").write_text("newmtl blue\nKd 0.1 0.2 0.8\nNs 30\n"
                                      "newmtl green\nKd 0.1 0.7 0.2\n")
    (tmp_path / "scene.toml").write_text(SCENE_TOML)
    scene = dh.load_scene(tmp_path / "scene.toml")
    assert scene.triangles.vertices.shape == (12, 3, 3)
    names = scene.materials.names
    assert [names[m] for m in scene.triangles.material] == ["blue"] * 6 + ["green"] * 6
    blue = names.index("blue")
    assert float(scene.materials.k_dr[blue]) == pytest.approx(0.8)
    np.testing.assert_allclose(scene.materials.F_dr[blue, 0], [0.125, 0.25, 1.0])
    assert float(scene.materials.n[blue]) == 30.0
    image = np.asarray(dh.render(scene))
    assert np.isfinite(image).all()
    # the scene writer names the file and its placement: the copy renders the same
    dh.save_scene(scene, tmp_path / "copy.toml")
    np.testing.assert_array_equal(dh.render(dh.load_scene(tmp_path / "copy.toml")), image)
    # a placement set (or fitted) is the one written
    turned = scene.set("objects.0.rotate", [0.0, 50.0, 5.0])
    dh.save_scene(turned, tmp_path / "turned.toml")
    np.testing.assert_array_equal(dh.load_scene(tmp_path / "turned.toml").get("objects.0.rotate"),
                                  [0.0, 50.0, 5.0])
    centre = image[8, 8]
    assert centre[2] > centre[0] or centre[1] > centre[0]  # the box is blue or green there
    # a scene's own material of the same name overrides the file's
    (tmp_path / "scene.toml").write_text(SCENE_TOML + "[materials.blue]\nk_dr = 0.3\n")
    overridden = dh.load_scene(tmp_path / "scene.toml").materials
    assert float(overridden.k_dr[overridden.names.index("blue")]) == pytest.approx(0.3)
    # errors name the file and the line
    (tmp_path / "box.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 7\n")
    with pytest.raises(SceneError, match="box.obj:3"):
        dh.load_scene(tmp_path / "scene.toml")


TEAPOT_TOML = """
[render]
depth = 1
[[cameras]]
name = "front"
eye = [0.0, 1.2, 4.0]
look_at = [0.0, 0.1, 0.0]
fov = 30.0
width = 16
height = 16
[[cameras]]
name = "side"
eye = [3.6, 2.0, -1.0]
look_at = [0.0, 0.1, 0.0]
fov = 30.0
width = 16
height = 16
[ambient]
color = 0.2
[[lights]]
position = [4.0, 6.0, 5.0, 1.0]
color = [0.9, 0.85, 0.8]
[[lights]]
position = [-3.0, 2.0, -4.0, 1.0]
color = 0.4
[materials.plastic]
k_dr = 0.6
k_sr = 0.35
n = 60.0
F_dr = [0.75, 0.2, 0.12]
[[objects]]
type = "mesh"
file = "../meshes/teapot.obj"
material = "plastic"
scale = 0.55
rotate = [0.0, -30.0, 0.0]
translate = [0.0, -0.4, 0.0]
smooth = true
"""


def test_a_fit_recovers_the_teapots_material_from_two_views():
    """The Utah teapot (9,312 smooth triangles) seen from the front and the side, 16 x 16
    pixels each: a plastic's k_dr, k_sr and n, 25-35 % off at the start, from both
    views at once."""
    scenes = Path(__file__).resolve().parents[1] / "data" / "scenes"
    truth = dh.loads_scene(TEAPOT_TOML, filename=str(scenes / "teapot.toml"))
    assert truth.triangles.vertices.shape == (9312, 3, 3)
    targets = {c.name: dh.render(truth, c.name) for c in truth.cameras}
    free = ["materials.plastic.k_dr", "materials.plastic.k_sr", "materials.plastic.n"]
    true = {p: float(truth.get(p)) for p in free}
    start = truth.set(free[0], 0.45).set(free[1], 0.5).set(free[2], 40.0)
    result = fitting.fit(start, targets, free, progress=False)
    assert result.converged, result.message
    for p in free:
        assert abs(result.params[p] / true[p] - 1) <= 1e-4, (p, result.params[p])
