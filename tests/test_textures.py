"""diffhall.textures against NumPy references: the box-filtered square wave against
numerical integration, the mip pyramid against supersampled area means, lookups against
a NumPy bilinear/trilinear evaluation; the UV conventions of planes, spheres and the
environment; finite gradients at every degenerate point; reading texture files."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from pngs import png_bytes

from diffhall import textures as tx
from diffhall.images import save_image, srgb_decode
from diffhall.scene import SceneError
from diffhall.vec import Vec3

box = jax.jit(tx.square_wave_box)
checker = jax.jit(tx.checker_weight, static_argnames="filtered")
lookup = jax.jit(tx.filtered_lookup, static_argnames="wrap_v")
mips = jax.jit(tx.mip_levels)
plane_uv = jax.jit(tx.plane_uv)
sphere_uv = jax.jit(tx.sphere_uv)
environment_uv = jax.jit(tx.environment_uv)
environment_lookup = jax.jit(tx.environment_lookup)


def look(levels, u, v, wu=0.0, wv=0.0, wrap_v=True) -> np.ndarray:
    """``lookup`` as an (n, C) array, its arguments padded to one shape (one compile)."""
    u, v, wu, wv = np.broadcast_arrays(*(np.atleast_1d(np.asarray(a, float))
                                         for a in (u, v, wu, wv)))
    n = u.size
    pad = [np.pad(a, (0, 16 - n)) for a in (u, v, wu, wv)]
    return np.stack(lookup(levels, *pad, wrap_v=wrap_v), -1)[:n]


def vec(a) -> Vec3:
    return Vec3.of(jnp.asarray(a))


# --------------------------------------------------------------------------- references


def np_square(x, size):
    return np.where(np.mod(np.floor(x / size), 2.0) == 0.0, 1.0, -1.0)


def np_box(x, size, w, n=20000):
    """Midpoint rule over the window: error below 2 jumps x 2/n per cell boundary."""
    t = (np.arange(n) + 0.5) / n - 0.5
    return np.mean(np_square(x[..., None] + w[..., None] * t, size), axis=-1)


def np_mip(img):
    """Area means by supersampling: level l+1 texel i spans exactly h_l fine rows when
    each level-l row is repeated h_{l+1} times."""
    levels = [img]
    while img.shape[0] > 1 or img.shape[1] > 1:
        h, w = img.shape[:2]
        h2, w2 = max(1, -(-h // 2)), max(1, -(-w // 2))
        fine = np.repeat(np.repeat(img, h2, axis=0), w2, axis=1)
        img = fine.reshape(h2, h, w2, w, -1).mean(axis=(1, 3))
        levels.append(img)
    return levels


def np_bilinear(img, u, v, wrap_v):
    h, w, _ = img.shape
    x = (u % 1.0) * w - 0.5
    y = (1.0 - (v % 1.0 if wrap_v else v)) * h - 0.5
    j0, i0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - j0, y - i0
    rows = [(i0 + k) % h if wrap_v else np.clip(i0 + k, 0, h - 1) for k in (0, 1)]
    cols = [(j0 + k) % w for k in (0, 1)]
    out = 0.0
    for a, wy in zip(rows, (1 - fy, fy)):
        for b, wx in zip(cols, (1 - fx, fx)):
            out = out + (wy * wx)[:, None] * img[a, b]
    return out


def np_trilinear(levels, u, v, wu, wv, wrap_v):
    h0, w0 = levels[0].shape[:2]
    lam = np.minimum(np.log2(np.maximum(np.maximum(wu * w0, wv * h0), 1.0)), len(levels) - 1)
    out = np.zeros((u.size, levels[0].shape[-1]))
    for i in range(u.size):
        l0 = int(np.floor(lam[i]))
        l1 = min(l0 + 1, len(levels) - 1)
        f = lam[i] - l0
        a = np_bilinear(levels[l0], u[i:i + 1], v[i:i + 1], wrap_v)[0]
        b = np_bilinear(levels[l1], u[i:i + 1], v[i:i + 1], wrap_v)[0]
        out[i] = (1 - f) * a + f * b
    return out


# --------------------------------------------------------------------------- checker


def test_square_wave_box_equals_numerical_integration():
    size = 0.7
    x, w = np.meshgrid(np.linspace(-3.3, 3.1, 37),
                       np.array([0.01, 0.3, 0.7, 1.0, 1.39, 1.41, 2.1, 3.7, 10.3]))
    have = np.asarray(box(jnp.asarray(x), size, jnp.asarray(w)))
    np.testing.assert_allclose(have, np_box(x, size, w), atol=2e-3)
    assert np.min(have) < -0.9 and np.max(have) > 0.9  # both signs, not all averaged out


def test_square_wave_box_is_the_point_value_without_derivative_at_zero_width():
    x = jnp.asarray([-1.2, -0.3, 0.1, 0.69, 0.71, 2.5])
    for w in (0.0, 1e-8, -0.2):
        np.testing.assert_array_equal(np.asarray(box(x, 0.7, jnp.full_like(x, w))),
                                      np_square(np.asarray(x), np.float32(0.7)))
    box_grad = jax.jit(jax.grad(lambda x, s, w: jnp.sum(tx.square_wave_box(x, s, w)), (0, 1, 2)))
    grads = box_grad(x, 0.7, jnp.zeros_like(x))
    for g in grads:
        assert np.all(np.asarray(g) == 0.0)
    # just above the threshold it is already (close to) the point value inside a cell
    np.testing.assert_allclose(np.asarray(box(x, 0.7, jnp.full_like(x, 1e-5))),
                               np_square(np.asarray(x), np.float32(0.7)), atol=1e-3)
    # and, in float32, a small window inside one cell has derivative exactly 0 in x, size
    # and w (a difference of the antiderivative would leave rounding noise / w²)
    grads = box_grad(x, 0.7, jnp.full_like(x, 1e-4))
    for g in grads:
        assert np.all(np.asarray(g) == 0.0)


def test_square_wave_box_derivatives_equal_central_differences():
    with jax.enable_x64(True):
        x = jnp.asarray([-1.23, -0.31, 0.12, 0.65, 0.74, 2.5, 1.9, -2.8])
        w = jnp.asarray([0.1, 0.5, 0.03, 0.2, 1.7, 3.1, 0.9, 12.5])
        size = jnp.full_like(x, 0.7)
        f = jax.jit(tx.square_wave_box)
        grads = jax.jit(jax.vmap(jax.grad(tx.square_wave_box, (0, 1, 2))))(x, size, w)
        eps = 1e-6
        for k, g in enumerate(grads):
            args = [x, size, w]
            hi = list(args)
            lo = list(args)
            hi[k] = args[k] + eps
            lo[k] = args[k] - eps
            fd = (f(*hi) - f(*lo)) / (2 * eps)
            np.testing.assert_allclose(np.asarray(g), np.asarray(fd), rtol=1e-6, atol=1e-7)
        # windows that straddle an edge, and windows inside one cell (derivative 0)
        assert 3 <= np.count_nonzero(np.asarray(grads[0])) < x.size
        assert 3 <= np.count_nonzero(np.asarray(grads[2])) < x.size


def test_unfiltered_checker_is_the_point_sample_exactly():
    rng = np.random.default_rng(3)
    P = rng.uniform(-3, 3, (200, 3)).astype(np.float32)
    size = np.float32(0.7)
    have = checker(vec(P), size, 0.1, filtered=False)
    cells = (np.floor(P[:, 0] / size) + np.floor(P[:, 1] / size)
             + np.floor(P[:, 2] / size))
    want = (np.mod(cells, 2.0) == 1.0).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(have), want)
    assert 0 < want.sum() < want.size
    g = jax.jit(jax.grad(lambda P: jnp.sum(tx.checker_weight(vec(P), 0.7, 0.1, False))))(
        jnp.asarray(P))
    assert np.all(np.asarray(g) == 0.0)


def test_filtered_checker_moves_continuously_with_P():
    h, w = 1e-3, 0.05
    t = np.arange(-2.0, 2.0, h)
    P = np.stack([t, 0.3 * t + 0.1, -0.7 * t + 0.2], axis=-1)
    filtered = np.asarray(checker(vec(P), 0.7, w, filtered=True))
    # |d weight / d P_i| <= 1 / w, so a step moves it by at most h (1 + 0.3 + 0.7) / w
    assert np.max(np.abs(np.diff(filtered))) <= 1.01 * h * 2.0 / w
    assert filtered.min() < 0.01 and filtered.max() > 0.99
    point = np.asarray(checker(vec(P), 0.7, w, filtered=False))
    assert np.max(np.abs(np.diff(point))) == 1.0  # the point sample jumps
    # far from the cell edges the two agree
    inside = np.abs(filtered - point) < 1e-6
    assert inside.mean() > 0.7
    # a wide box averages the checker out
    wide = np.asarray(checker(vec(P), 0.7, 70.0, filtered=True))
    np.testing.assert_allclose(wide, 0.5, atol=0.02)


# --------------------------------------------------------------------------- mip maps


@pytest.mark.parametrize("shape", [(5, 3), (4, 6), (7, 1), (2, 9), (1, 1), (13, 17)])
def test_mip_levels_are_area_means(shape):
    rng = np.random.default_rng(sum(shape))
    img = rng.uniform(0, 1, (*shape, 2))
    have = mips(jnp.asarray(img, jnp.float32))
    want = np_mip(img)
    assert [lv.shape for lv in have] == [lv.shape for lv in want]
    for a, b in zip(have, want):
        np.testing.assert_allclose(np.asarray(a), b, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(have[-1])[0, 0], img.mean(axis=(0, 1)), rtol=1e-5)


def test_mip_gradients_reach_every_texel():
    img = jnp.ones((5, 3, 2), jnp.float32)
    g = jax.jit(jax.grad(lambda t: jnp.sum(tx.mip_levels(t)[-1])))(img)
    np.testing.assert_allclose(np.asarray(g), 1.0 / 15.0, rtol=1e-5)


# --------------------------------------------------------------------------- lookup


@pytest.fixture(scope="module")
def image():
    rng = np.random.default_rng(11)
    img = rng.uniform(0, 1, (6, 10, 2))  # C = 2: nothing assumes 3
    return img, np_mip(img), mips(jnp.asarray(img, jnp.float32))


def test_lookup_at_level_zero_is_bilinear_with_wrap(image):
    img, _, levels = image
    u = np.array([0.01, 0.37, 0.999, -0.2, 3.6, 0.0, 0.5])
    v = np.array([0.5, 0.02, 0.97, 1.3, -2.45, 0.75, 1.0])
    have = look(levels, u, v)
    np.testing.assert_allclose(have, np_bilinear(img, u, v, True), rtol=1e-5, atol=1e-6)
    # at u = 0 on a row centre: half of the first column and half of the last
    row = 2
    v_row = 1.0 - (row + 0.5) / 6
    at_edge = look(levels, 0.0, v_row)[0]
    np.testing.assert_allclose(at_edge, 0.5 * (img[row, 0] + img[row, -1]), rtol=1e-5)
    # v = 0 is the bottom edge: with wrap, half of the last row and half of the first
    col_u = (3 + 0.5) / 10
    at_bottom = look(levels, col_u, 0.0)[0]
    np.testing.assert_allclose(at_bottom, 0.5 * (img[0, 3] + img[-1, 3]), rtol=1e-5)
    # a texel centre returns that texel: row 0 is the top
    top = look(levels, col_u, 1.0 - 0.5 / 6)[0]
    np.testing.assert_allclose(top, img[0, 3], rtol=1e-5)


def test_lookup_clamps_v_without_wrap(image):
    img, _, levels = image
    u = np.full(4, (3 + 0.5) / 10)
    v = np.array([1.0, 1.3, 0.0, -0.7])
    have = look(levels, u, v, wrap_v=False)
    np.testing.assert_allclose(have[:2], [img[0, 3]] * 2, rtol=1e-5)
    np.testing.assert_allclose(have[2:], [img[-1, 3]] * 2, rtol=1e-5)
    u = np.array([0.3, 0.99, 0.02])
    v = np.array([0.95, 0.04, 0.5])
    np.testing.assert_allclose(look(levels, u, v, wrap_v=False),
                               np_bilinear(img, u, v, False), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("wrap_v", [True, False])
def test_lookup_is_trilinear_across_levels(image, wrap_v):
    _, ref_levels, levels = image
    n = 9
    u = np.linspace(-0.3, 1.7, n)
    v = np.linspace(0.93, 0.02, n)
    # lambda 0, 0.58, 1 exactly, 1.5, 2.2, 3.9, beyond the last level; width_v wins some
    wu = np.array([0.0, 0.15, 0.2, 0.2 * 2**0.5, 0.0, 1.5, 50.0, 0.05, 0.01])
    wv = np.array([0.0, 0.0, 0.1, 0.0, 0.77, 0.1, 0.0, 0.4, 0.9])
    have = look(levels, u, v, wu, wv, wrap_v=wrap_v)
    np.testing.assert_allclose(have, np_trilinear(ref_levels, u, v, wu, wv, wrap_v),
                               rtol=1e-5, atol=1e-6)
    # beyond the last level: the image's mean
    np.testing.assert_allclose(have[6], ref_levels[0].mean(axis=(0, 1)), rtol=1e-5)


def test_lookup_is_continuous(image):
    _, _, levels = image
    eps = 1e-4
    # across the u seam, across v's wrap, across a whole level (lambda = 1) in the width
    pairs = [((1.0 - eps, 0.3, 0.05), (1.0 + eps, 0.3, 0.05)),
             ((0.4, -eps, 0.0), (0.4, eps, 0.0)),
             ((0.4, 0.6, 0.2 - eps), (0.4, 0.6, 0.2 + eps))]
    a, b = (np.array(side).T for side in zip(*pairs))
    ca, cb = look(levels, *a), look(levels, *b)
    assert np.max(np.abs(ca - cb)) < 0.02


def test_texel_gradients_equal_central_differences():
    with jax.enable_x64(True):
        rng = np.random.default_rng(5)
        texels = jnp.asarray(rng.uniform(0, 1, (3, 5, 2)))
        u = jnp.asarray([0.1, 0.97, -0.4, 0.5, 2.3])
        v = jnp.asarray([0.2, 0.5, 1.1, 0.01, 0.7])
        wu = jnp.asarray([0.0, 0.3, 0.1, 0.7, 0.05])
        wv = jnp.asarray([0.0, 0.1, 0.4, 0.0, 3.0])
        weights = jnp.asarray([1.0, -0.5])

        @jax.jit
        def gradient_and_differences(t):
            eps = 1e-6
            steps = eps * jnp.eye(t.size).reshape(t.size, *t.shape)
            out = []
            for wrap_v in (True, False):
                def f(t):
                    colour = tx.filtered_lookup(tx.mip_levels(t), u, v, wu, wv, wrap_v)
                    return sum(wc * jnp.sum(c * jnp.arange(1.0, 6.0))
                               for wc, c in zip(weights, colour))
                fd = jax.lax.map(lambda e: (f(t + e) - f(t - e)) / (2 * eps), steps)
                out.append((jax.grad(f)(t), fd.reshape(t.shape)))
            return out

        for g, fd in gradient_and_differences(texels):
            g = np.asarray(g)
            np.testing.assert_allclose(g, np.asarray(fd), rtol=1e-6, atol=1e-8)
            assert np.count_nonzero(g) > texels.size // 2  # the coarse levels reach far


# --------------------------------------------------------------------------- UV


def test_plane_uv_follows_u_axis_and_normal_cross_u():
    point = jnp.asarray([0.0, -1.0, 0.0])
    normal = jnp.asarray([0.0, 2.0, 0.0])  # not unit
    u_axis = tx.default_u_axis(normal)
    np.testing.assert_allclose(u_axis, [1.0, 0.0, 0.0])
    np.testing.assert_allclose(np.cross([0.0, 1.0, 0.0], u_axis), [0.0, 0.0, -1.0])
    size = jnp.asarray([2.0, 0.5])
    a, b = np.array([0.3, -1.7, 4.0]), np.array([0.25, 2.0, -0.1])
    P = np.asarray(point) + a[:, None] * [1.0, 0.0, 0.0] + b[:, None] * [0.0, 0.0, -1.0]
    u, v = plane_uv(vec(P), point, normal, jnp.asarray(u_axis), size)
    np.testing.assert_allclose(np.asarray(u), a / 2.0, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(v), b / 0.5, rtol=1e-6)
    # a tilted plane with a u_axis that has a normal component
    n = np.array([0.3, 0.8, -0.5])
    n /= np.linalg.norm(n)
    axis = np.array([1.0, 0.4, 0.2])
    u_hat = axis - np.dot(axis, n) * n
    u_hat /= np.linalg.norm(u_hat)
    v_hat = np.cross(n, u_hat)
    point = np.array([0.5, 1.0, -2.0])
    P = point + a[:, None] * u_hat + b[:, None] * v_hat + 0.7 * n  # off the plane: ignored
    u, v = plane_uv(vec(P), jnp.asarray(point), jnp.asarray(3 * n), jnp.asarray(axis), size)
    np.testing.assert_allclose(np.asarray(u), a / 2.0, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(v), b / 0.5, rtol=1e-5, atol=1e-6)
    # per-ray planes, (N, 3) and (N, 2), give the same
    per_ray = [jnp.tile(jnp.asarray(x), (3, 1)) for x in (point, 3 * n, axis, size)]
    u2, v2 = plane_uv(vec(P), *per_ray)
    np.testing.assert_allclose(np.asarray(u2), np.asarray(u), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(v2), np.asarray(v), rtol=1e-6)


def test_default_u_axis_and_its_validity():
    for normal, want in [((0, 1, 0), (1, 0, 0)), ((0, 0, -1), (1, 0, 0)),
                         ((1, 0, 0), (0, 0, 1)), ((-1, 1e-4, 0), (0, 0, 1))]:
        np.testing.assert_allclose(tx.default_u_axis(normal), want, atol=1e-12)
    for normal in [(1, 0.01, 0), (0.3, -0.2, 0.9), (-1, 0, 2e-3)]:
        a = tx.default_u_axis(normal)
        assert abs(np.dot(a, normal)) < 1e-12 and abs(np.linalg.norm(a) - 1) < 1e-12
        assert a[0] > 0  # x projected, not z
        assert tx.u_axis_is_valid(normal, a)
    assert tx.u_axis_is_valid((0, 1, 0), (1, 5, 0))
    assert not tx.u_axis_is_valid((0, 1, 0), (0, -3, 0))
    assert not tx.u_axis_is_valid((0, 1, 0), (1e-5, 1, 0))
    assert not tx.u_axis_is_valid((0, 1, 0), (0, 0, 0))
    assert not tx.u_axis_is_valid((0, 0, 0), (1, 0, 0))
    assert not tx.u_axis_is_valid((0, 1, 0), (np.nan, 0, 1))


def test_sphere_uv_is_longitude_and_latitude_arcs():
    c, r = np.array([1.0, -0.5, 2.0]), 2.0
    su, sv = 3.0, 5.0
    dirs = np.array([[0, 0, 1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0],
                     [0, 0, -1], [0.5, 0.5**0.5, 0.5]])
    u, v = sphere_uv(vec(c + r * dirs), jnp.asarray(c), r, jnp.asarray([su, sv]))
    q = math.pi / 2
    np.testing.assert_allclose(np.asarray(u)[:5], [0, r * q / su, -r * q / su, 0, 0], atol=1e-6)
    assert abs(abs(float(u[5])) - r * math.pi / su) < 1e-5  # the seam, on -z
    np.testing.assert_allclose(np.asarray(v)[:6], [0, 0, 0, r * q / sv, -r * q / sv, 0],
                               atol=1e-6)
    np.testing.assert_allclose([u[6], v[6]], [r * math.pi / 4 / su, r * math.pi / 4 / sv],
                               rtol=1e-5)
    # per-ray centres and sizes, (N, 3) and (N, 2), give the same
    n = len(dirs)
    u2, v2 = sphere_uv(vec(c + r * dirs), jnp.tile(c, (n, 1)), jnp.full(n, r),
                       jnp.tile(jnp.asarray([su, sv]), (n, 1)))
    np.testing.assert_allclose(np.asarray(u2), np.asarray(u), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(v2), np.asarray(v), rtol=1e-6)


def test_environment_uv_centre_top_and_rotation():
    d = np.array([[0, 0, -1], [0, 1, 0], [0, -1, 0], [1, 0, 0], [-1, 0, 0], [0, 0, 1],
                  [0, 1, -1]]) * 3.0  # any length
    u, v = environment_uv(vec(d), 0.0)
    np.testing.assert_allclose(np.asarray(u)[[0, 3, 4, 6]], [0.5, 0.75, 0.25, 0.5], atol=1e-6)
    assert abs(float(u[5]) - 0.5) > 0.4999  # the seam, behind
    np.testing.assert_allclose(np.asarray(v), [0.5, 1.0, 0.0, 0.5, 0.5, 0.5, 0.75], atol=1e-6)
    # turned by +90 degrees about +y (right-handed), what was seen along -z is along -x
    u, v = environment_uv(vec(np.array([[-1.0, 0, 0], [0, 0, -1], [0, 0.5, 1]])), 90.0)
    np.testing.assert_allclose(np.asarray(u), [0.5, 0.75, 0.25], atol=1e-6)
    np.testing.assert_allclose(np.asarray(v)[:2], [0.5, 0.5], atol=1e-6)


def test_environment_lookup_filters_by_spread(image):
    img, _, levels = image
    d = vec(np.array([[0.2, 0.3, -1.0], [0.0, 1.0, 0.0], [1.0, -0.2, 0.4]]))
    u, v = environment_uv(d, 30.0)
    sharp = np.stack(environment_lookup(levels, d, 30.0, 0.0), -1)
    np.testing.assert_allclose(sharp, np_bilinear(img, np.asarray(u), np.asarray(v), False),
                               rtol=1e-5, atol=1e-6)
    blurred = np.stack(environment_lookup(levels, d, 30.0, 20 * math.pi), -1)
    np.testing.assert_allclose(blurred, np.broadcast_to(img.mean(axis=(0, 1)), (3, 2)),
                               rtol=1e-5)


# --------------------------------------------------------------------------- finite gradients


def _sphere(P, c, r, s):
    return sum(jnp.sum(a) for a in tx.sphere_uv(Vec3.of(P), c, r, s))


def _environment(d, rot, spread, levels):
    return sum(jnp.sum(a) for a in tx.environment_lookup(levels, Vec3.of(d), rot, spread))


def _checker(P, s, w):
    return jnp.sum(tx.checker_weight(Vec3.of(P), s, w, True))


def _plane(P, n, a):
    return sum(jnp.sum(x) for x in tx.plane_uv(Vec3.of(P), jnp.zeros(3), n, a,
                                               jnp.asarray([1.0, 1.0])))


@jax.jit
def _degenerate_gradients(levels):
    # sphere: the poles, the seam, the centre itself, next to a pole
    P = jnp.asarray([[0, 1, 0], [0, -1, 0], [0, 0, -1], [0, 0, 0], [1e-30, 1, 0]], float)
    sphere_args = (P, jnp.zeros(3), 1.0, jnp.asarray([2.0, 1.0]))
    # environment: straight up and down, the zero direction, the seam behind
    d = jnp.asarray([[0, 1, 0], [0, -1, 0], [0, 0, 0], [0, 0, 1]], float)
    # checker: on cell edges and inside, at w = 0, below the point threshold, above it,
    # and at size 0 (refused by the scene)
    Pc = jnp.tile(jnp.asarray([[0.0, 0.7, -1.4], [0.3, 0.2, 0.1]]), (4, 1))
    size = jnp.asarray([0.7] * 6 + [0.0] * 2)
    w = jnp.asarray([0.0, 0.0, 1e-9, 1e-9, 0.1, 0.1, 0.1, 0.1])
    y = jnp.asarray([0.0, 1.0, 0.0])
    out = []
    for diff in (jax.grad, jax.jacfwd):
        out.append(diff(_sphere, (0, 1, 2, 3))(*sphere_args))
        out.append(diff(_environment, (0, 1, 2))(d, 0.0, 0.0, levels))
        out.append(diff(_checker, (0, 1, 2))(Pc, size, w))
        out.append(diff(_plane, (0, 1, 2))(Pc, y, y))  # u_axis along the normal, refused too
    return out


def test_gradients_are_finite_at_the_degenerate_points(image):
    # float32, where the squares next to a pole underflow
    with jax.debug_nans(True):
        dtype = jnp.float32
        grads = _degenerate_gradients(image[2])
        leaves = jax.tree.leaves(grads)
        assert len(leaves) == 2 * (4 + 3 + 3 + 3)
        for g in leaves:
            assert g.dtype == dtype
            assert np.all(np.isfinite(np.asarray(g)))


# --------------------------------------------------------------------------- files


def test_read_texture_decodes_an_srgb_png(tmp_path):
    codes = np.arange(256, dtype=np.uint8)
    pixels = np.stack([codes.reshape(16, 16), codes[::-1].reshape(16, 16),
                       np.full((16, 16), 128, np.uint8)], -1)
    path = tmp_path / "t.png"
    path.write_bytes(png_bytes(pixels))
    texels = tx.read_texture(path, 3, "materials.wood.F_dr")
    assert texels.shape == (16, 16, 3) and texels.dtype == np.float64
    c = pixels / 255.0
    want = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    np.testing.assert_allclose(texels, want, rtol=1e-6, atol=1e-9)
    # the JAX decoding agrees with the NumPy one
    np.testing.assert_allclose(np.asarray(tx.srgb_to_linear(jnp.asarray(c, jnp.float32))),
                               srgb_decode(c), rtol=1e-5, atol=1e-7)
    # a grey image broadcasts to C
    grey = tmp_path / "g.png"
    grey.write_bytes(png_bytes(pixels[:, :, :1]))
    texels = tx.read_texture(grey, 4, "materials.wood.F_dr")
    assert texels.shape == (16, 16, 4)
    np.testing.assert_allclose(texels, np.repeat(want[:, :, :1], 4, -1), rtol=1e-6, atol=1e-9)
    npy = tmp_path / "lin.npy"
    save_image(npy, np.full((2, 3, 5), 0.25))
    np.testing.assert_array_equal(tx.read_texture(npy, 5, "w"), 0.25)  # linear as stored


def test_read_texture_refusals(tmp_path):
    where = "scene.toml: materials.wood.F_dr.image"
    missing = tmp_path / "nope.png"
    with pytest.raises(SceneError, match=r"materials\.wood\.F_dr\.image: .*nope\.png"):
        tx.read_texture(missing, 3, where)
    for K in (2, 4):
        path = tmp_path / f"k{K}.npy"
        np.save(path, np.zeros((3, 3, K), np.float32))
        with pytest.raises(SceneError) as err:
            tx.read_texture(path, 3, where)
        assert str(err.value) == (f"{where}: {path}: the image has {K} channels, expected "
                                  "1 or 3 (the scene's colours have 3 channels)")
    empty = tmp_path / "empty.npy"
    np.save(empty, np.zeros((0, 4, 3), np.float32))
    with pytest.raises(SceneError, match=r"F_dr\.image: .*empty\.npy: .*no pixels"):
        tx.read_texture(empty, 3, where)
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"not a png")
    with pytest.raises(SceneError, match=r"F_dr\.image: .*broken\.png: not a readable PNG"):
        tx.read_texture(broken, 3, where)
