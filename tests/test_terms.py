"""Each Hall term of docs/model.md against closed-form values.

First the term functions of ``diffhall.hall`` (and the refraction helpers of
``diffhall.safe``) at chosen points, then whole renders of three tiny scenes
("rigs") whose pixels are known in closed form. Each rig is compiled once
(``render_terms``, depth 1); the tests change it only with ``scene.set``.

Closed-form pixel values are computed in float64 from the camera formula of
docs/model.md and the analytic ray-sphere / ray-plane hits; diffhall renders in
float32, so values agree to ~1e-6 relative (TOL). Pixels whose sample ray is
within 1e-4 of a discontinuity (a silhouette, a checker edge, the critical angle)
are left out, and each test checks that it still looks at most of the image.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref

import diffhall as dh
from diffhall import hall
from diffhall.safe import fresnel_reflectance, refract

TOL = dict(rtol=2e-5, atol=2e-6)
OFFSET = 1e-4  # docs/model.md: secondary rays start 1e-4 off the surface


def col(*values):
    return jnp.asarray([values], dtype=jnp.float32)  # (1, C)


def vec(*values):
    v = np.asarray(values, dtype=np.float64)
    return jnp.asarray([v / np.linalg.norm(v)], dtype=jnp.float32)  # (1, 3), unit


def scalar(x):
    return jnp.asarray([[x]], dtype=jnp.float32)  # (1, 1)


# ----------------------------------------------------------------- term functions


def test_ambient_term():
    k_dr, I_a, F_dr = scalar(0.6), col(0.2, 0.3, 0.4), col(0.9, 0.5, 0.1)
    np.testing.assert_allclose(hall.ambient(k_dr=k_dr, I_a=I_a, F_dr=F_dr),
                               [[0.6 * 0.2 * 0.9, 0.6 * 0.3 * 0.5, 0.6 * 0.4 * 0.1]], **TOL)


def test_diffuse_term_is_lambert():
    N = vec(0, 0, 1)
    args = dict(k_dr=scalar(0.5), I_l=col(1.0, 0.5, 0.25), F_dr=col(0.8, 0.8, 0.8),
                S=col(1.0, 0.5, 1.0), N=N)
    for angle in (0.0, 30.0, 60.0, 89.0):
        a = math.radians(angle)
        L = vec(math.sin(a), 0, math.cos(a))
        expected = 0.5 * np.array([1.0, 0.25, 0.25]) * 0.8 * math.cos(a)
        np.testing.assert_allclose(hall.diffuse(L=L, **args)[0], expected, **TOL)
    for L in (vec(1, 0, 0), vec(1, 0, -1), vec(0, 0, -1)):  # N·L <= 0: no light
        np.testing.assert_array_equal(hall.diffuse(L=L, **args), 0.0)


def test_blinn_specular_on_and_off_the_normal():
    N = V = vec(0, 0, 1)
    args = dict(k_sr=scalar(0.7), I_l=col(1.0, 0.9, 0.8), F_sr=col(1.0, 0.5, 0.2),
                S=col(1.0, 1.0, 1.0), N=N, V=V, n=scalar(20.0))
    peak = 0.7 * np.array([1.0, 0.45, 0.16])
    # H = normalize(L + V) on the normal: the full lobe
    np.testing.assert_allclose(hall.specular_reflection(L=V, **args)[0], peak, **TOL)
    for angle in (10.0, 40.0, 80.0):  # H at angle/2 from N
        a = math.radians(angle)
        L = vec(math.sin(a), 0, math.cos(a))
        np.testing.assert_allclose(hall.specular_reflection(L=L, **args)[0],
                                   peak * math.cos(a / 2) ** 20, rtol=2e-4, atol=1e-7)
    # light below the surface: no reflection however H lies
    np.testing.assert_array_equal(hall.specular_reflection(L=vec(1, 0, -0.01), **args), 0.0)
    # n = 0 with N·H > 0 is 1, not 0^0 trouble
    a0 = dict(args, n=scalar(0.0))
    np.testing.assert_allclose(hall.specular_reflection(L=vec(1, 0, 1), **a0)[0], peak, **TOL)


def _snell_sines(D, V, H, eta_far, eta_near):
    """eta_far sin(D, H) and eta_near sin(V, H): equal when H refracts D into V."""
    s_in = np.linalg.norm(np.cross(D, H))
    s_out = np.linalg.norm(np.cross(V, H))
    return eta_far * s_in, eta_near * s_out


@pytest.mark.parametrize("eta_near, eta_far", [(1.0, 1.5), (1.5, 1.0), (1.33, 1.0)])
def test_transmitted_highlight_halfway_refracts_the_light_into_V(eta_near, eta_far):
    beta = eta_far / eta_near
    N = np.array([0.0, 0.0, 1.0])
    V = np.array([math.sin(0.3), 0.0, math.cos(0.3)])
    for tilt in (-0.2, 0.0, 0.15):  # light below the surface, nearly behind V
        D = np.array([math.sin(0.3 + tilt), 0.1, math.cos(0.3 + tilt)])
        D /= np.linalg.norm(D)
        assert D @ V >= min(beta, 1 / beta)
        H_t = np.asarray(hall.transmission_halfway(
            D=jnp.asarray([D], jnp.float32), V=jnp.asarray([V], jnp.float32),
            beta=scalar(beta)))[0].astype(np.float64)
        np.testing.assert_allclose(np.linalg.norm(H_t), 1.0, rtol=1e-6)
        # the lecture's form, H' = (V - beta L)/(beta - 1) with L = D, is -H'
        lecture = (V - beta * D) / (beta - 1.0)
        np.testing.assert_allclose(H_t, -lecture / np.linalg.norm(lecture), atol=2e-6)
        # H' is the microfacet normal that refracts D (in eta_far) into V (in eta_near)
        a, b = _snell_sines(D, V, H_t, eta_far, eta_near)
        np.testing.assert_allclose(a, b, atol=2e-6)
        assert H_t @ N > 0 and H_t @ V > 0

        args = dict(k_st=scalar(0.8), I_l=col(1.0, 0.5, 0.25), F_st=col(0.9, 0.9, 0.5),
                    S=col(1.0, 1.0, 0.5), N=jnp.asarray([N], jnp.float32),
                    L=jnp.asarray([-D], jnp.float32), V=jnp.asarray([V], jnp.float32),
                    n_t=scalar(7.0), beta=scalar(beta))
        expected = 0.8 * np.array([0.9, 0.45, 0.0625]) * (H_t @ N) ** 7
        np.testing.assert_allclose(hall.specular_transmission(**args)[0], expected,
                                   rtol=5e-5, atol=1e-7)


def test_transmitted_highlight_zero_at_beta_one_and_past_halls_test():
    N = np.array([0.0, 0.0, 1.0])
    V = np.array([0.0, 0.0, 1.0])
    D = np.array([0.0, 0.0, 1.0])
    base = dict(k_st=scalar(1.0), I_l=col(1.0, 1.0, 1.0), F_st=col(1.0, 1.0, 1.0),
                S=col(1.0, 1.0, 1.0), N=jnp.asarray([N], jnp.float32),
                V=jnp.asarray([V], jnp.float32), n_t=scalar(3.0))
    L = jnp.asarray([-D], jnp.float32)
    out = hall.specular_transmission(L=L, beta=scalar(1.0), **base)
    assert np.isfinite(out).all()
    np.testing.assert_array_equal(out, 0.0)
    # D·V = cos 40° = 0.766 < min(beta, 1/beta) = 0.8: no microfacet refracts D into V
    a = math.radians(40.0)
    L_far = jnp.asarray([[-math.sin(a), 0.0, -math.cos(a)]], jnp.float32)
    for beta in (1.25, 0.8):
        np.testing.assert_array_equal(
            hall.specular_transmission(L=L_far, beta=scalar(beta), **base), 0.0)
    # ... but at cos 35° = 0.819 >= 0.8 it is lit
    a = math.radians(35.0)
    L_near = jnp.asarray([[-math.sin(a), 0.0, -math.cos(a)]], jnp.float32)
    assert float(hall.specular_transmission(L=L_near, beta=scalar(1.25), **base)[0, 0]) > 0
    # a light on V's side gives no transmitted highlight
    np.testing.assert_array_equal(
        hall.specular_transmission(L=jnp.asarray([D], jnp.float32), beta=scalar(1.5), **base),
        0.0)


def test_attenuation_and_surface_terms():
    T, dist = col(0.5, 0.9, 1.0), scalar(2.5)
    hit, miss = jnp.asarray([[True]]), jnp.asarray([[False]])
    np.testing.assert_allclose(hall.attenuation(T=T, dist=dist, hit=hit)[0],
                               [0.5**2.5, 0.9**2.5, 1.0], **TOL)
    np.testing.assert_array_equal(hall.attenuation(T=T, dist=dist, hit=miss), 1.0)
    np.testing.assert_array_equal(hall.attenuation(T=col(0.0, 0.0, 0.0), dist=dist, hit=hit),
                                  0.0)
    args = dict(k_sr=scalar(0.8), F_sr=col(1.0, 0.5, 0.2), I_sr=col(0.3, 0.3, 0.3),
                T_near=T, dist_r=dist)
    np.testing.assert_allclose(
        hall.specular_reflection_from_surfaces(hit_r=hit, **args)[0],
        0.8 * np.array([1.0, 0.5, 0.2]) * 0.3 * np.array([0.5**2.5, 0.9**2.5, 1.0]), **TOL)
    # a miss returns the background, unattenuated
    np.testing.assert_allclose(
        hall.specular_reflection_from_surfaces(hit_r=miss, **args)[0],
        0.8 * np.array([1.0, 0.5, 0.2]) * 0.3, **TOL)
    targs = dict(k_st=scalar(0.5), F_st=col(1.0, 1.0, 1.0), I_st=col(0.4, 0.4, 0.4),
                 T_far=T, dist_t=dist, hit_t=hit)
    np.testing.assert_allclose(
        hall.specular_transmission_from_surfaces(exists=jnp.asarray([[True]]), **targs)[0],
        0.5 * 0.4 * np.array([0.5**2.5, 0.9**2.5, 1.0]), **TOL)
    # total internal reflection: no transmitted ray
    np.testing.assert_array_equal(
        hall.specular_transmission_from_surfaces(exists=jnp.asarray([[False]]), **targs), 0.0)


@pytest.mark.parametrize("eta_r", [1 / 1.52, 1 / 1.33, 1.2, 1.33, 1.52, 2.417])
def test_refraction_obeys_snell(eta_r):
    """Tdir for eta_r = eta_near / eta_far: sin theta_t = eta_r sin theta_i, coplanar."""
    N = np.array([0.0, 1.0, 0.0])
    theta_c = math.degrees(math.asin(1 / eta_r)) if eta_r > 1 else 90.0
    for angle in (0.0, 10.0, 25.0, 40.0, 60.0, theta_c - 1.0):
        if angle >= theta_c:
            continue
        a = math.radians(angle)
        V = np.array([math.sin(a) * math.cos(0.3), math.cos(a), math.sin(a) * math.sin(0.3)])
        Tdir, exists = refract(jnp.asarray([V], jnp.float32), jnp.asarray([N], jnp.float32),
                               jnp.asarray([[eta_r]], jnp.float32))
        Tdir = np.asarray(Tdir[0], dtype=np.float64)
        assert bool(exists[0])
        np.testing.assert_allclose(np.linalg.norm(Tdir), 1.0, rtol=1e-6)
        assert Tdir @ N < 0  # it leaves into the far side
        sin_i = np.linalg.norm(np.cross(V, N))
        sin_t = np.linalg.norm(np.cross(Tdir, N))
        np.testing.assert_allclose(sin_t, eta_r * sin_i, atol=2e-6)
        # in the plane of incidence, on the other side of N from V
        np.testing.assert_allclose(np.cross(V, N) @ Tdir, 0.0, atol=2e-6)
        assert (V - (V @ N) * N) @ (Tdir - (Tdir @ N) * N) <= 1e-7


@pytest.mark.parametrize("eta, critical_deg", [(1.33, 48.75), (1.52, 41.14)])
def test_total_internal_reflection_beyond_critical_angle(eta, critical_deg):
    """water→air at 48.75°, glass→air at 41.1°: no transmitted ray, and R = 1."""
    np.testing.assert_allclose(math.degrees(math.asin(1 / eta)), critical_deg, atol=0.005)
    N = jnp.asarray([[0.0, 1.0, 0.0]], jnp.float32)
    for angle, tir in ((critical_deg - 0.2, False), (critical_deg + 0.2, True),
                       (70.0, True), (89.0, True), (10.0, False)):
        a = math.radians(angle)
        V = jnp.asarray([[math.sin(a), math.cos(a), 0.0]], jnp.float32)
        _, exists = refract(V, N, jnp.asarray([[eta]], jnp.float32))
        assert bool(exists[0]) is (not tir), angle
        R = float(hall.dielectric_reflectance(N=N, V=V, eta_near=scalar(eta),
                                              eta_far=scalar(1.0))[0, 0])
        if tir:
            assert R == 1.0
        else:
            np.testing.assert_allclose(
                R, ref.fresnel_unpolarised(math.cos(a), eta, 1.0), rtol=1e-4, atol=1e-6)
            assert R < 1.0


def test_fresnel_reflectance_against_textbook_values():
    # glass from air at normal incidence: 4.26 %; at Brewster's angle r_p = 0
    np.testing.assert_allclose(float(fresnel_reflectance(jnp.float32(1.0), 1.0, 1.52)),
                               (0.52 / 2.52) ** 2, rtol=1e-5)
    brewster = math.atan(1.52)
    r_s = ((math.cos(brewster) - 1.52 * math.cos(math.pi / 2 - brewster))
           / (math.cos(brewster) + 1.52 * math.cos(math.pi / 2 - brewster)))
    np.testing.assert_allclose(float(fresnel_reflectance(jnp.float32(math.cos(brewster)),
                                                         1.0, 1.52)),
                               0.5 * r_s**2, rtol=1e-4)
    for cos_i in (0.05, 0.3, 0.7, 0.99):
        for eta_near, eta_far in ((1.0, 1.33), (1.33, 1.0), (1.52, 1.0), (1.0, 2.417)):
            np.testing.assert_allclose(
                float(fresnel_reflectance(jnp.float32(cos_i), eta_near, eta_far)),
                ref.fresnel_unpolarised(cos_i, eta_near, eta_far), rtol=2e-4, atol=1e-6)


# ------------------------------------------------------------- closed-form renders


def pixel_rays(camera: dict) -> tuple[np.ndarray, np.ndarray]:
    """(eye, directions (H, W, 3)) of the pixel centres, float64 (docs/model.md)."""
    W, H = camera["width"], camera["height"]
    points = [(c + 0.5, r + 0.5) for r in range(H) for c in range(W)]
    dirs = ref.Reference(dict(camera=camera, materials={}, objects=[])).directions(points)
    return np.asarray(camera["eye"], dtype=np.float64), np.asarray(dirs).reshape(H, W, 3)


def render_terms(scene) -> dict[str, np.ndarray]:
    return {k: np.asarray(v, dtype=np.float64) for k, v in dh.render_terms(scene).items()}


def total(terms: dict[str, np.ndarray]) -> np.ndarray:
    return sum(terms.values())


# Rig 1: the unit sphere at the origin seen from z = 5, one light. The centre
# pixel of a 9 x 9 image looks exactly along -z, so there N = V = (0, 0, 1).
SPHERE_CAMERA = dict(eye=[0.0, 0.0, 5.0], look_at=[0.0, 0.0, 0.0], fov=30.0, width=9,
                     height=9)


@pytest.fixture(scope="module")
def sphere_rig():
    spec = dict(camera=SPHERE_CAMERA, materials={"ball": dict(k_dr=0.5)},
                objects=[dict(type="sphere", center=[0, 0, 0], radius=1.0, material="ball")],
                lights=[dict(position=[0.0, 0.0, 1.0, 0.0], color=1.0)], depth=1)
    scene = ref.scene_from_spec(spec)
    eye, d = pixel_rays(SPHERE_CAMERA)
    b = d @ eye
    disc = b * b - (eye @ eye - 1.0)
    hit = disc > 0
    t = -b - np.sqrt(np.where(hit, disc, 0.0))
    P = eye + t[..., None] * d
    clear = np.abs(disc) > 1e-3  # away from the silhouette
    return scene, dict(hit=hit, N=P, P=P, V=-d, clear=clear)


def _blank(scene):
    """No light, no ambient, black background, a black ball."""
    for path, value in (("lights.0.color", 0.0), ("ambient.color", 0.0), ("background", 0.0),
                        ("materials.ball.k_dr", 0.0), ("materials.ball.k_sr", 0.0),
                        ("materials.ball.k_st", 0.0), ("medium.T", 1.0)):
        scene = scene.set(path, value)
    return scene


def _check_pixels(image, expected, clear):
    assert clear.mean() > 0.8
    np.testing.assert_allclose(image[clear], expected[clear], **TOL)


def test_render_ambient(sphere_rig):
    scene, g = sphere_rig
    I_a, F_dr = np.array([0.2, 0.3, 0.4]), np.array([0.9, 0.5, 0.2])
    bg = np.array([0.01, 0.02, 0.03])
    scene = (_blank(scene).set("materials.ball.k_dr", 0.6).set("materials.ball.F_dr", F_dr)
             .set("ambient.color", I_a).set("background", bg))
    terms = render_terms(scene)
    expected = np.where(g["hit"][..., None], 0.6 * I_a * F_dr, bg)
    _check_pixels(total(terms), expected, g["clear"])
    np.testing.assert_allclose(terms["ambient"][4, 4], 0.6 * I_a * F_dr, **TOL)


@pytest.mark.parametrize("light", [(1.0, 1.0, 2.0, 0.0), (0.5, 0.5, 3.0, 1.0)],
                         ids=["directional", "point"])
def test_render_lambert(sphere_rig, light):
    scene, g = sphere_rig
    I_l, F_dr = np.array([1.0, 0.8, 0.6]), np.array([0.9, 0.5, 0.2])
    scene = (_blank(scene).set("materials.ball.k_dr", 0.7).set("materials.ball.F_dr", F_dr)
             .set("lights.0.color", I_l).set("lights.0.position", light))
    image = total(render_terms(scene))
    pos = np.asarray(light)
    L = pos[:3] - pos[3] * g["P"]
    L /= np.linalg.norm(L, axis=-1, keepdims=True)
    NL = np.sum(g["N"] * L, axis=-1, keepdims=True)
    expected = np.where(g["hit"][..., None], 0.7 * I_l * F_dr * np.maximum(NL, 0.0), 0.0)
    _check_pixels(image, expected, g["clear"])
    assert (NL[g["hit"] & g["clear"]] > 0.1).mean() > 0.5  # most of the ball is lit


@pytest.mark.parametrize("angle", [0.0, 50.0])
def test_render_blinn_specular(sphere_rig, angle):
    """At the centre pixel N = V, so H is on the normal for a light along +z and
    at angle/2 from it otherwise: value k_sr I_l F_sr cos(angle / 2)^n."""
    scene, g = sphere_rig
    a = math.radians(angle)
    F_sr = np.array([1.0, 0.7, 0.4])
    scene = (_blank(scene).set("materials.ball.k_sr", 0.9).set("materials.ball.F_sr", F_sr)
             .set("materials.ball.n", 12.0).set("lights.0.color", 1.5)
             .set("lights.0.position", [math.sin(a), 0.0, math.cos(a), 0.0]))
    terms = render_terms(scene)
    np.testing.assert_allclose(terms["specular_reflection"][4, 4],
                               0.9 * 1.5 * F_sr * math.cos(a / 2) ** 12, rtol=1e-4)
    L = np.array([math.sin(a), 0.0, math.cos(a)])
    H = L + g["V"]
    H /= np.linalg.norm(H, axis=-1, keepdims=True)
    NL = g["N"] @ L
    lobe = np.where((NL > 0) & g["hit"], np.maximum(np.sum(g["N"] * H, -1), 0.0) ** 12, 0.0)
    np.testing.assert_allclose(terms["specular_reflection"][g["clear"]],
                               (0.9 * 1.5 * F_sr * lobe[..., None])[g["clear"]],
                               rtol=5e-4, atol=1e-6)


def test_render_mirror_reflects_background(sphere_rig):
    """k_sr F_sr background on every ball pixel: a convex mirror's reflected rays
    all miss, and the background is not attenuated by the medium's T."""
    scene, g = sphere_rig
    F_sr, bg = np.array([1.0, 0.5, 0.25]), np.array([0.2, 0.4, 0.6])
    scene = (_blank(scene).set("materials.ball.k_sr", 0.8).set("materials.ball.F_sr", F_sr)
             .set("background", bg).set("medium.T", [0.5, 0.6, 0.7]))
    terms = render_terms(scene)
    expected = np.where(g["hit"][..., None], 0.8 * F_sr * bg, bg)
    _check_pixels(total(terms), expected, g["clear"])
    hit = g["hit"] & g["clear"]
    np.testing.assert_allclose(terms["reflection_from_surfaces"][hit],
                               np.broadcast_to(0.8 * F_sr * bg, (hit.sum(), 3)), **TOL)


# Rig 2: a transparent "slab" (the half-space below the plane y = 0) above a
# floor plane y = -1, seen obliquely (incidence 25°..65°) from (0, 2, 0).
SLAB_CAMERA = dict(eye=[0.0, 2.0, 0.0], look_at=[2.0, 0.0, 0.0], fov=40.0, width=6,
                   height=16)
SLAB_LIGHT = [2.5, -0.5, 0.0, 1.0]  # between slab and floor, behind the view of the centre


@pytest.fixture(scope="module")
def slab_rig():
    spec = dict(
        camera=SLAB_CAMERA,
        materials={"slab": dict(k_st=0.9, eta=1.5), "floor": dict(k_dr=0.8)},
        objects=[dict(type="plane", point=[0, 0, 0], normal=[0, 1, 0], material="slab"),
                 dict(type="plane", point=[0, -1, 0], normal=[0, 1, 0], material="floor")],
        lights=[dict(position=SLAB_LIGHT, color=1.0)], depth=1)
    eye, d = pixel_rays(SLAB_CAMERA)
    t = -eye[1] / d[..., 1]
    P = eye + t[..., None] * d
    cos_i = -d[..., 1]
    return ref.scene_from_spec(spec), dict(P=P, V=-d, cos_i=cos_i)


def _slab_expected_transmission(g, eta_r, k_st, F_st, I_st, T):
    """k_st F_st I_st T^dist_t, dist_t by Snell from the slab's offset origin to y = -1."""
    sin_t2 = eta_r**2 * (1.0 - g["cos_i"] ** 2)
    exists = sin_t2 <= 1.0
    cos_t = np.sqrt(np.where(exists, 1.0 - sin_t2, 1.0))
    dist_t = (1.0 - OFFSET) / cos_t
    value = k_st * F_st * I_st * T ** dist_t[..., None]
    return np.where(exists[..., None], value, 0.0), exists, np.abs(1.0 - sin_t2)


def _slab_setup(scene, medium_eta, slab_eta, T, F_st):
    return (scene.set("lights.0.color", 0.0).set("ambient.color", 0.5)
            .set("medium.eta", medium_eta).set("materials.slab.eta", slab_eta)
            .set("materials.slab.k_st", 0.9).set("materials.slab.F_st", F_st)
            .set("materials.slab.T", T).set("materials.floor.k_dr", 0.8)
            .set("materials.floor.F_dr", [0.9, 0.7, 0.5]))


def test_render_refraction_snell_and_T_distance(slab_rig):
    """Through the slab the floor's ambient colour arrives as T^dist_t, dist_t = 1/cos theta_t:
    the refracted direction (Snell) and the attenuation in the slab's interior."""
    scene, g = slab_rig
    T, F_st = np.array([0.5, 0.7, 0.9]), np.array([1.0, 0.8, 0.6])
    terms = render_terms(_slab_setup(scene, 1.0, 1.5, T, F_st))
    I_st = 0.8 * 0.5 * np.array([0.9, 0.7, 0.5])
    expected, exists, _ = _slab_expected_transmission(g, 1.0 / 1.5, 0.9, F_st, I_st, T)
    assert exists.all()
    np.testing.assert_allclose(terms["transmission_from_surfaces"], expected, **TOL)
    np.testing.assert_allclose(total(terms), expected, **TOL)
    # the values do tell the refraction angle: an unbent ray would be far off
    unbent, _, _ = _slab_expected_transmission(g, 1.0, 0.9, F_st, I_st, T)
    assert np.abs(unbent - expected).min() > 100 * TOL["atol"]


@pytest.mark.parametrize("medium_eta, critical_deg", [(1.33, 48.75), (1.52, 41.14)])
def test_render_total_internal_reflection(slab_rig, medium_eta, critical_deg):
    """Camera in water (glass) looking at air: nothing is transmitted beyond the
    critical angle, Snell's law before it."""
    scene, g = slab_rig
    T, F_st = np.array([0.6, 0.8, 1.0]), np.array([1.0, 1.0, 1.0])
    terms = render_terms(_slab_setup(scene, medium_eta, 1.0, T, F_st))
    I_st = 0.8 * 0.5 * np.array([0.9, 0.7, 0.5])
    expected, exists, margin = _slab_expected_transmission(g, medium_eta, 0.9, F_st, I_st, T)
    incidence = np.degrees(np.arccos(g["cos_i"]))
    np.testing.assert_array_equal(exists, incidence < critical_deg)
    clear = margin > 1e-4
    assert clear.mean() > 0.9 and exists[clear].any() and (~exists[clear]).any()
    np.testing.assert_allclose(terms["transmission_from_surfaces"][clear], expected[clear], **TOL)
    got_tir = np.all(terms["transmission_from_surfaces"] == 0.0, axis=-1)
    np.testing.assert_array_equal(got_tir[clear], ~exists[clear])


@pytest.mark.parametrize("medium_eta, slab_eta", [(1.0, 1.5), (1.5, 1.0), (1.2, 1.2)],
                         ids=["beta>1", "beta<1", "beta=1"])
def test_render_transmitted_highlight(slab_rig, medium_eta, slab_eta):
    """A point light under the slab: [N·L < 0] k_st I_l F_st max(0, N·H')^n_t."""
    scene, g = slab_rig
    beta = slab_eta / medium_eta  # eta_far / eta_near: the camera is outside the slab
    scene = (scene.set("ambient.color", 0.0).set("medium.eta", medium_eta)
             .set("materials.slab.eta", slab_eta).set("materials.slab.k_st", 0.7)
             .set("materials.slab.F_st", [1.0, 0.8, 0.6]).set("materials.slab.n_t", 6.0)
             .set("materials.floor.k_dr", 0.0).set("lights.0.color", [2.0, 2.0, 2.0]))
    terms = render_terms(scene)
    highlight = terms["specular_transmission"]
    assert np.isfinite(highlight).all()
    if beta == 1.0:
        np.testing.assert_array_equal(highlight, 0.0)
        return
    D = g["P"] - np.asarray(SLAB_LIGHT[:3])  # the light travels up through the slab
    D /= np.linalg.norm(D, axis=-1, keepdims=True)
    V = g["V"]
    lecture = (V - beta * D) / (beta - 1.0)  # lecture's H'; cos theta_t = -N·H'
    cos_t = -lecture[..., 1] / np.linalg.norm(lecture, axis=-1)
    DV = np.sum(D * V, axis=-1)
    lit = DV >= min(beta, 1 / beta)
    value = np.where(lit & (cos_t > 0), np.maximum(cos_t, 0.0) ** 6, 0.0)
    expected = 0.7 * 2.0 * np.array([1.0, 0.8, 0.6]) * value[..., None]
    clear = np.abs(DV - min(beta, 1 / beta)) > 1e-4
    assert lit[clear].sum() >= 3  # the highlight is really in the picture
    np.testing.assert_allclose(highlight[clear], expected[clear], rtol=2e-4, atol=1e-6)


# Rig 3: a checker floor seen from straight above its point P0 and two transparent
# spheres on the directional light's line from P0.
P0 = np.array([0.2, -0.35, 0.3])  # y = -0.5 cells of 0.7: inside a cell, as docs/model.md asks
LIGHT_DIR = np.array([1.0, 1.0, 0.5]) / 1.5
CHECKER_COLORS = np.array([[0.9, 0.85, 0.8], [0.2, 0.3, 0.4]])
FAR_AWAY = [50.0, 60.0, 70.0]


@pytest.fixture(scope="module")
def shadow_rig():
    camera = dict(eye=(P0 + [0, 5.0, 0]).tolist(), look_at=P0.tolist(), up=[0.0, 0.0, -1.0],
                  fov=30.0, width=9, height=9)
    spec = dict(
        camera=camera,
        materials={
            "ball1": dict(k_st=0.8, F_st=[1.0, 0.6, 0.3]),
            "ball2": dict(k_st=0.5, F_st=[0.4, 1.0, 0.9]),
            "floor": dict(k_dr=0.8, F_dr={"checker": {"colors": CHECKER_COLORS.tolist(),
                                                      "size": 0.7}}),
        },
        objects=[
            dict(type="sphere", center=(P0 + 1.5 * LIGHT_DIR).tolist(), radius=0.4,
                 material="ball1"),
            dict(type="sphere", center=(P0 + 3.0 * LIGHT_DIR).tolist(), radius=0.4,
                 material="ball2"),
            dict(type="plane", point=P0.tolist(), normal=[0, 1, 0], material="floor"),
        ],
        lights=[dict(position=[*LIGHT_DIR, 0.0], color=[1.0, 0.9, 0.8])], depth=1)
    return ref.scene_from_spec(spec), camera


def test_render_shadow_through_transparent_spheres(shadow_rig):
    """S = product of k_st F_st over every crossing: each sphere is entered and left."""
    scene, _ = shadow_rig
    I_l = np.array([1.0, 0.9, 0.8])
    F_dr = CHECKER_COLORS[1]  # floor(0.2/0.7) + floor(-0.5) + floor(0.3/0.7) = -1: odd
    NL = LIGHT_DIR[1]
    one = 0.8 * np.array([1.0, 0.6, 0.3])
    two = 0.5 * np.array([0.4, 1.0, 0.9])

    def centre(s):
        return render_terms(s)["diffuse"][4, 4]

    np.testing.assert_allclose(centre(scene), 0.8 * I_l * F_dr * NL * one**2 * two**2, **TOL)
    one_sphere = scene.set("objects.1.center", FAR_AWAY)
    np.testing.assert_allclose(centre(one_sphere), 0.8 * I_l * F_dr * NL * one**2, **TOL)
    unshadowed = one_sphere.set("objects.0.center", FAR_AWAY)
    np.testing.assert_allclose(centre(unshadowed), 0.8 * I_l * F_dr * NL, **TOL)
    opaque = one_sphere.set("materials.ball1.k_st", 0.0)
    np.testing.assert_array_equal(centre(opaque), 0.0)


def test_render_checker_lookup(shadow_rig):
    """F_dr = colors[(floor(Px/s) + floor(Py/s) + floor(Pz/s)) mod 2], floored mod,
    over a view that spans negative coordinates."""
    scene, camera = shadow_rig
    scene = (scene.set("objects.0.center", FAR_AWAY).set("objects.1.center", FAR_AWAY)
             .set("lights.0.color", 0.0).set("ambient.color", [1.0, 1.0, 1.0]))
    image = total(render_terms(scene))
    eye, d = pixel_rays(camera)
    t = (P0[1] - eye[1]) / d[..., 1]
    q = (eye + t[..., None] * d) / 0.7
    assert (q[..., 0] < 0).any() and (q[..., 2] < 0).any()
    parity = np.floor(q).sum(axis=-1).astype(int) % 2
    expected = 0.8 * CHECKER_COLORS[parity]
    clear = np.min(np.abs(q - np.round(q)), axis=-1) > 1e-4
    assert clear.mean() > 0.9 and len(np.unique(parity[clear])) == 2
    np.testing.assert_allclose(image[clear], expected[clear], **TOL)
