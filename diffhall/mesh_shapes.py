"""Closed triangle meshes made from formulas: icosphere, cube, torus knot, Utah teapot.

NumPy only. Each function returns ``(vertices (V, 3) float64, faces (F, 3) int64)``
with faces counter-clockwise seen from outside (positive signed volume), every edge
shared by exactly two faces in opposite directions. ``scripts/make_meshes.py`` writes
them to ``data/meshes/``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["cube", "icosphere", "teapot", "torus_knot"]


def _outward(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``faces``, reversed if their signed volume is negative."""
    p = vertices[faces]
    volume = np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum()
    return faces[:, ::-1].copy() if volume < 0 else faces


def icosphere(level: int) -> tuple[np.ndarray, np.ndarray]:
    """The unit sphere: an icosahedron with each triangle split into four ``level``
    times (20 * 4**level faces), every vertex on the sphere."""
    if level < 0:
        raise ValueError(f"level must be >= 0, got {level}")
    t = (1.0 + 5.0 ** 0.5) / 2.0
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0],
                  [0, -1, t], [0, 1, t], [0, -1, -t], [0, 1, -t],
                  [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], np.float64)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11],
                  [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8],
                  [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
                  [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], np.int64)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(level):
        # one new vertex per undirected edge, shared by the edge's two faces
        edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        edges.sort(axis=1)
        unique, inverse = np.unique(edges, axis=0, return_inverse=True)
        mid = v[unique[:, 0]] + v[unique[:, 1]]
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = len(v) + inverse.reshape(3, -1)  # midpoints of edges 01, 12, 20 per face
        a, b, c = f[:, 0], f[:, 1], f[:, 2]
        f = np.concatenate([np.stack([a, m[0], m[2]], 1), np.stack([b, m[1], m[0]], 1),
                            np.stack([c, m[2], m[1]], 1), np.stack([m[0], m[1], m[2]], 1)])
        v = np.concatenate([v, mid])
    return v, _outward(v, f)


def cube() -> tuple[np.ndarray, np.ndarray]:
    """The cube [-1, 1]^3: 8 vertices, 12 triangles."""
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)],
                 np.float64)  # index 4x + 2y + z with 0/1 for -1/1
    # each side as a quad counter-clockwise seen from outside
    quads = [(0, 1, 3, 2), (4, 6, 7, 5),   # -x, +x
             (0, 4, 5, 1), (2, 3, 7, 6),   # -y, +y
             (0, 2, 6, 4), (1, 5, 7, 3)]   # -z, +z
    f = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))], np.int64)
    return v, _outward(v, f)


def torus_knot(p: int = 2, q: int = 3, segments: int = 1000, sides: int = 50,
               radius: float = 1.0, offset: float = 0.4,
               tube: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    """A tube of radius ``tube`` around the (p, q) torus knot on the torus of radii
    ``radius`` and ``offset`` (p turns about z, q through the hole): ``segments`` x
    ``sides`` quads, 2 * segments * sides triangles.

    The tube's frame is the torus's own normal at the curve (perpendicular to the
    curve, and periodic, unlike a parallel-transported frame)."""
    phi = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    u, w = p * phi, q * phi
    ring = radius + offset * np.cos(w)
    centre = np.stack([ring * np.cos(u), ring * np.sin(u), offset * np.sin(w)], 1)
    d_ring = -offset * q * np.sin(w)
    tangent = np.stack([d_ring * np.cos(u) - ring * p * np.sin(u),
                        d_ring * np.sin(u) + ring * p * np.cos(u),
                        offset * q * np.cos(w)], 1)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.stack([np.cos(w) * np.cos(u), np.cos(w) * np.sin(u), np.sin(w)], 1)
    binormal = np.cross(tangent, normal)
    theta = np.linspace(0.0, 2.0 * np.pi, sides, endpoint=False)
    v = (centre[:, None, :] + tube * (np.cos(theta)[None, :, None] * normal[:, None, :]
                                      + np.sin(theta)[None, :, None] * binormal[:, None, :]))
    v = v.reshape(-1, 3)
    i = np.arange(segments)[:, None]
    j = np.arange(sides)[None, :]
    a = i * sides + j
    b = ((i + 1) % segments) * sides + j
    c = ((i + 1) % segments) * sides + (j + 1) % sides
    d = i * sides + (j + 1) % sides
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                        np.stack([a, c, d], -1).reshape(-1, 3)])
    return v, _outward(v, f)


# The Utah teapot (Newell, 1975), z up, in the classic data's units (height 3.15).
# The rim, body, lid and bottom are surfaces of revolution: each of their 16-point
# patches is a quarter turn of 4 profile points (r, z), each point a quarter circle
# (r, 0), (r, -0.56 r), (0.56 r, -r), (0, -r) of the classic table, turned a quarter
# further for each of the 4 patches. The handle and spout are each 2 patches on the
# y < 0 side (their mirror images in y = 0 complete them), 16 points (x, y, z) each.
_PROFILES = {  # rows of each patch, top to bottom (the table's order)
    "rim": [(1.4, 2.4), (1.3375, 2.53125), (1.4375, 2.53125), (1.5, 2.4)],
    "body_upper": [(1.5, 2.4), (1.75, 1.875), (2.0, 1.35), (2.0, 0.9)],
    "body_lower": [(2.0, 0.9), (2.0, 0.45), (1.5, 0.225), (1.5, 0.15)],
    "lid_upper": [(0.0, 3.15), (0.8, 3.15), (0.0, 2.85), (0.2, 2.7)],
    "lid_lower": [(0.2, 2.7), (0.4, 2.55), (1.3, 2.55), (1.3, 2.4)],
}
_BOTTOM = [(0.0, 0.0), (1.425, 0.0), (1.5, 0.075), (1.5, 0.15)]  # centre outward
_HALF_PATCHES = {
    "handle_upper": [
        [(-1.6, 0.0, 2.025), (-1.6, -0.3, 2.025), (-1.5, -0.3, 2.25), (-1.5, 0.0, 2.25)],
        [(-2.3, 0.0, 2.025), (-2.3, -0.3, 2.025), (-2.5, -0.3, 2.25), (-2.5, 0.0, 2.25)],
        [(-2.7, 0.0, 2.025), (-2.7, -0.3, 2.025), (-3.0, -0.3, 2.25), (-3.0, 0.0, 2.25)],
        [(-2.7, 0.0, 1.8), (-2.7, -0.3, 1.8), (-3.0, -0.3, 1.8), (-3.0, 0.0, 1.8)]],
    "handle_lower": [
        [(-2.7, 0.0, 1.8), (-2.7, -0.3, 1.8), (-3.0, -0.3, 1.8), (-3.0, 0.0, 1.8)],
        [(-2.7, 0.0, 1.575), (-2.7, -0.3, 1.575), (-3.0, -0.3, 1.35), (-3.0, 0.0, 1.35)],
        [(-2.5, 0.0, 1.125), (-2.5, -0.3, 1.125), (-2.65, -0.3, 0.9375),
         (-2.65, 0.0, 0.9375)],
        [(-2.0, 0.0, 0.9), (-2.0, -0.3, 0.9), (-1.9, -0.3, 0.6), (-1.9, 0.0, 0.6)]],
    "spout_lower": [
        [(1.7, 0.0, 1.425), (1.7, -0.66, 1.425), (1.7, -0.66, 0.6), (1.7, 0.0, 0.6)],
        [(2.6, 0.0, 1.425), (2.6, -0.66, 1.425), (3.1, -0.66, 0.825), (3.1, 0.0, 0.825)],
        [(2.3, 0.0, 2.1), (2.3, -0.25, 2.1), (2.4, -0.25, 2.025), (2.4, 0.0, 2.025)],
        [(2.7, 0.0, 2.4), (2.7, -0.25, 2.4), (3.3, -0.25, 2.4), (3.3, 0.0, 2.4)]],
    "spout_upper": [
        [(2.7, 0.0, 2.4), (2.7, -0.25, 2.4), (3.3, -0.25, 2.4), (3.3, 0.0, 2.4)],
        [(2.8, 0.0, 2.475), (2.8, -0.25, 2.475), (3.525, -0.25, 2.49375),
         (3.525, 0.0, 2.49375)],
        [(2.9, 0.0, 2.475), (2.9, -0.15, 2.475), (3.45, -0.15, 2.5125),
         (3.45, 0.0, 2.5125)],
        [(2.8, 0.0, 2.4), (2.8, -0.15, 2.4), (3.2, -0.15, 2.4), (3.2, 0.0, 2.4)]],
}


def _revolved(profile: list[tuple[float, float]]) -> list[np.ndarray]:
    """The 4 patches (4, 4, 3) that turn ``profile`` (4 rows) once about z."""
    quarter = np.array([[1.0, 0.0], [1.0, -0.56], [0.56, -1.0], [0.0, -1.0]])
    patches = []
    for k in range(4):
        c, s = np.cos(-k * np.pi / 2), np.sin(-k * np.pi / 2)
        turned = np.round(quarter @ np.array([[c, s], [-s, c]]), 12)  # exact 0, ±1
        patches.append(np.array([[(r * x, r * y, z) for x, y in turned] for r, z in profile]))
    return patches


def _teapot_patches() -> list[np.ndarray]:
    """The 32 patches (4, 4, 3), each wound (d/du x d/dv) the same way round."""
    patches = []
    for name in ("rim", "body_upper", "body_lower", "lid_upper", "lid_lower"):
        patches += _revolved(_PROFILES[name])
    # the table's bottom runs its quarter circles the other way, which keeps it wound
    # as the body is with its rows going from the centre outward
    patches += [p[:, ::-1] for p in _revolved(_BOTTOM)]
    for name in ("handle_upper", "handle_lower", "spout_lower", "spout_upper"):
        half = np.array(_HALF_PATCHES[name])
        mirror = half[:, ::-1] * np.array([1.0, -1.0, 1.0])
        patches += [half, mirror]
    return patches


def _bezier_grid(patch: np.ndarray, n: int) -> np.ndarray:
    """The bicubic patch at (n + 1) x (n + 1) parameters, (n + 1, n + 1, 3)."""
    t = np.linspace(0.0, 1.0, n + 1)
    b = np.stack([(1 - t) ** 3, 3 * t * (1 - t) ** 2, 3 * t ** 2 * (1 - t), t ** 3], 1)
    return np.einsum("ai,ijk,bj->abk", b, patch, b)


def _boundary_loops(faces: np.ndarray) -> list[list[int]]:
    """The loops of edges used by one face only, each in the faces' direction."""
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    pairs = {(int(a), int(b)) for a, b in directed}
    nxt = {a: b for a, b in pairs if (b, a) not in pairs}
    loops = []
    while nxt:
        start, loop = next(iter(nxt)), []
        a = start
        while True:
            loop.append(a)
            a = nxt.pop(a)
            if a == start:
                break
        loops.append(loop)
    return loops


def teapot(n: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """The Utah teapot, y up, standing on y = 0: its 32 Bézier patches (rim, body,
    lid, bottom, handle and spout) at n x n quads each, welded, then closed: a flat
    ring joins the lid's edge to the rim's (the classic gap) and a fan from the
    centroid closes each end of the handle and of the spout (the ends inside the body,
    and the spout's mouth).

    Closed and consistently wound, but the handle and spout are closed parts of their
    own that pass through the body's surface: an opaque solid, not a valid one for
    refraction."""
    patches = _teapot_patches()
    # the body, rim, lid and bottom (24 patches) are one part; handle and spout are
    # welded apart from it, so that no vertex joins a handle's end to the body's surface
    part = np.array([0] * 24 + [1] * 4 + [2] * 4)
    grids = [_bezier_grid(p, n) for p in patches]
    points = np.concatenate([g.reshape(-1, 3) for g in grids])
    point_part = np.repeat(part, (n + 1) ** 2)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a = (i * (n + 1) + j).ravel()
    quads = np.stack([a, a + (n + 1), a + (n + 2), a + 1], 1)  # (i,j) (i+1,j) (i+1,j+1) (i,j+1)
    quads = np.concatenate([quads + k * (n + 1) ** 2 for k in range(len(grids))])
    # patches evaluate a shared edge from the same control points, so its points agree
    # to rounding: a 1e-9 grid joins them
    key = np.column_stack([point_part, np.round(points * 1e9).astype(np.int64)])
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    v = points[first]
    q = inverse.ravel()[quads]
    f = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    # a patch's degenerate edge (the lid's knob, the bottom's centre) welds to a point
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    v, f = _close_teapot(v, f)
    v = v[:, [0, 2, 1]] * np.array([1.0, 1.0, -1.0])  # z up to y up: (x, y, z) -> (x, z, -y)
    return v, _outward(v, f)


def _close_teapot(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Join the lid's edge circle (r = 1.3, z = 2.4) to the rim's (r = 1.4) with a flat
    ring, and fan-cap every other boundary loop from its centroid."""
    loops = _boundary_loops(f)
    circles = {}
    for k, lp in enumerate(loops):
        p = v[lp]
        if np.allclose(p[:, 2], 2.4) and np.linalg.norm(p[:, :2].mean(0)) < 1e-6:
            circles[round(float(np.hypot(p[:, 0], p[:, 1]).mean()), 1)] = k
    if set(circles) != {1.3, 1.4}:
        raise AssertionError(f"teapot: expected the lid's and rim's edge circles, found "
                             f"circles of radii {sorted(circles)}")
    # both circles are the same quarter-circle curves at the same parameters, so their
    # vertices pair up by angle
    by_angle = lambda lp: np.asarray(lp)[np.argsort(np.arctan2(v[lp, 1], v[lp, 0]))]
    lid, rim = by_angle(loops[circles[1.3]]), by_angle(loops[circles[1.4]])
    if len(lid) != len(rim):
        raise AssertionError("teapot: the lid's and rim's edge circles differ in size")
    m = len(lid)
    ring = []
    for k in range(m):
        a, b = lid[k], lid[(k + 1) % m]
        c, d = rim[k], rim[(k + 1) % m]
        ring += [(b, a, c), (b, c, d)]
    ring = np.array(ring, np.int64)
    used = {(int(x), int(y)) for x, y in np.concatenate([f[:, [0, 1]], f[:, [1, 2]],
                                                        f[:, [2, 0]]])}
    if (int(ring[0, 0]), int(ring[0, 1])) in used:  # the ring must run against the lid
        ring = ring[:, ::-1]
    caps, vertices = [], list(v)
    for k, lp in enumerate(loops):
        if k in circles.values():
            continue
        centre = len(vertices)
        vertices.append(v[lp].mean(axis=0))
        caps += [(lp[(t + 1) % len(lp)], lp[t], centre) for t in range(len(lp))]
    return np.array(vertices), np.concatenate([f, ring, np.array(caps, np.int64)])
