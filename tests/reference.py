"""An independent plain-NumPy (float64) implementation of docs/model.md.

Written from docs/model.md and docs/scene_file.md alone, not from diffhall's code: a
straightforward recursive tracer, one ray at a time, slow and obvious. It reads a
*spec*: the keyword arguments of ``diffhall.make_scene`` with the camera given as a
dict of ``make_camera``'s arguments (``scene_from_spec`` turns a spec into a diffhall
Scene; that glue is the only place this module touches diffhall).

Besides the image it reports, per pixel, the smallest *decision margin* met
anywhere in the pixel's ray tree: how close a discontinuous choice (which surface
is nearest, a silhouette, a shadow edge, N·L = 0, the critical angle, Hall's
refraction test, a checker cell edge) came to going the other way. Pixels with a
small margin may legitimately differ between a float32 and a float64 renderer.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

OFFSET = 1e-4  # docs/model.md: secondary and shadow rays start at P + 1e-4 (±N)

TERM_NAMES = (
    "ambient",
    "diffuse",
    "specular_reflection",
    "specular_transmission",
    "reflection_from_surfaces",
    "transmission_from_surfaces",
)


def normalize(v: np.ndarray) -> np.ndarray:
    return v / math.sqrt(float(v @ v))


def max0_pow(x: float, n: float) -> float:
    """max(0, x)^n: 0 wherever x <= 0, for every n >= 0, with docs/model.md's guards: a
    base in (0, 1e-30) is read as 1e-30, and a power above e^40 is e^40."""
    if x <= 0:
        return 0.0
    return math.exp(min(n * math.log(max(x, 1e-30)), 40.0))


def attenuation(T: np.ndarray, dist: float) -> np.ndarray:
    """T^dist per channel (docs/model.md), by :func:`max0_pow`."""
    return np.array([max0_pow(float(t), dist) for t in T])


def fresnel_unpolarised(cos_i: float, eta_1: float, eta_2: float) -> float:
    """Unpolarised Fresnel reflectance from index eta_1 into eta_2 (Fresnel equations).

    Written with Snell's law through the sines, so TIR shows up as sin_t > 1.
    """
    if eta_1 == eta_2:
        return 0.0
    sin_i = math.sqrt(max(0.0, 1.0 - cos_i * cos_i))
    sin_t = eta_1 / eta_2 * sin_i
    if sin_t >= 1.0:
        return 1.0
    cos_t = math.sqrt(1.0 - sin_t * sin_t)
    r_s = (eta_1 * cos_i - eta_2 * cos_t) / (eta_1 * cos_i + eta_2 * cos_t)
    r_p = (eta_2 * cos_i - eta_1 * cos_t) / (eta_2 * cos_i + eta_1 * cos_t)
    return 0.5 * (r_s * r_s + r_p * r_p)


class Reference:
    """docs/model.md for one spec; ``render()`` gives the image and per-pixel margins."""

    def __init__(self, spec: dict[str, Any]):
        C = int(spec.get("n_channels", 3))
        self.C = C

        def colour(x):
            a = np.asarray(x, dtype=np.float64)
            return np.full(C, float(a)) if a.ndim == 0 else a.copy()

        defaults = dict(k_dr=0.0, k_sr=0.0, k_st=0.0, n=1.0, n_t=1.0, eta=1.0,
                        F_dr=1.0, F_sr=1.0, F_st=1.0, T=1.0, fresnel="constant")
        self.materials = {}
        for name, fields in spec["materials"].items():
            m = {**defaults, **fields}
            mat = {k: float(m[k]) for k in ("k_dr", "k_sr", "k_st", "n", "n_t", "eta")}
            if isinstance(m["F_dr"], dict):
                if m["F_dr"]["checker"].get("filter", "none") != "none":
                    raise ValueError("the reference samples checkers at a point: "
                                     "filter = 'none' only")
                mat["checker"] = ([colour(c) for c in m["F_dr"]["checker"]["colors"]],
                                  float(m["F_dr"]["checker"]["size"]))
                mat["F_dr"] = None
            else:
                mat["checker"] = None
                mat["F_dr"] = colour(m["F_dr"])
            for k in ("F_sr", "F_st", "T"):
                mat[k] = colour(m[k])
            if m["fresnel"] not in ("constant", "dielectric"):
                raise ValueError(f"the reference knows the constant and dielectric Fresnel "
                                 f"modes, not {m['fresnel']!r}")
            mat["dielectric"] = m["fresnel"] == "dielectric"
            self.materials[name] = mat
        self.objects = []
        for obj in spec["objects"]:
            if obj["type"] == "mesh":
                self.objects += triangles(obj, self.materials[obj["material"]])
                continue
            o = {"type": obj["type"], "material": self.materials[obj["material"]]}
            if obj["type"] == "sphere":
                o["center"] = np.asarray(obj["center"], dtype=np.float64)
                o["radius"] = float(obj["radius"])
            else:
                o["point"] = np.asarray(obj["point"], dtype=np.float64)
                o["normal"] = normalize(np.asarray(obj["normal"], dtype=np.float64))
            self.objects.append(o)
        self.lights = [(np.asarray(lt["position"], dtype=np.float64), colour(lt["color"]))
                       for lt in spec.get("lights", ())]
        self.I_a = colour(spec.get("ambient", 0.0))
        self.background = colour(spec.get("background", 0.0))
        self.medium_eta = float(spec.get("medium_eta", 1.0))
        self.medium_T = colour(spec.get("medium_T", 1.0))
        self.depth = int(spec.get("depth", 3))
        self.spp = int(spec.get("spp", 1))
        self.camera = dict(spec["camera"])

    # ------------------------------------------------------------------ geometry

    def _roots(self, obj, o, d):
        """Sorted ray parameters where the line o + t d meets the surface, and a margin."""
        if obj["type"] == "sphere":
            oc = o - obj["center"]
            b = float(oc @ d)
            c = float(oc @ oc) - obj["radius"] ** 2
            disc = b * b - c
            # how far the ray is from tangent, relative to the rounding error of disc
            margin = abs(disc) / max(obj["radius"] ** 2, float(oc @ oc))
            if disc <= 0:
                return [], margin
            s = math.sqrt(disc)
            return [-b - s, -b + s], margin
        if obj["type"] == "triangle":
            return triangle_root(obj, o, d)
        denom = float(d @ obj["normal"])
        # a ray (nearly) parallel to the plane: a crossing at a huge t, or none
        margin = abs(denom)
        if denom == 0:
            return [], margin
        return [float((obj["point"] - o) @ obj["normal"]) / denom], margin

    def _nearest(self, o, d):
        """(t, object, outward normal) of the nearest hit at t > 0, or None."""
        candidates = []
        for obj in self._all:
            roots, margin = self._roots(obj, o, d)
            self._note(margin)
            ahead = [t for t in roots if t > 0]
            if ahead:
                candidates.append((ahead[0], obj))
        if not candidates:
            return None
        candidates.sort(key=lambda c: c[0])
        t, obj = candidates[0]
        if len(candidates) > 1:
            self._note((candidates[1][0] - t) / max(1.0, t))
        P = o + t * d
        if obj["type"] == "sphere":
            N_out = (P - obj["center"]) / obj["radius"]
        else:
            N_out = obj["normal"]
        return t, obj, P, N_out

    def _shadow(self, P, N, L, dist):
        """S: product of k_st F_st over every crossing strictly between P and the light."""
        o = P + OFFSET * (1.0 if float(N @ L) >= 0 else -1.0) * N
        S = np.ones(self.C)
        for obj in self._all:
            roots, margin = self._roots(obj, o, L)
            self._note(margin)
            mat = obj["material"]
            for t in roots:
                if math.isfinite(dist):
                    self._note(abs(dist - t) / max(1.0, dist))
                if 0 < t < dist:
                    S = S * (mat["k_st"] * mat["F_st"])
        return S

    def _note(self, margin):
        self._margin = min(self._margin, margin)

    # ------------------------------------------------------------------ shading

    def radiance(self, o, d, level):
        """(I, terms at this hit or None on a miss, distance travelled or None)."""
        hit = self._nearest(o, d)
        if hit is None:
            return self.background.copy(), None, None
        t, obj, P, N_out = hit
        mat = obj["material"]
        if mat["k_sr"] > 0 or mat["k_st"] > 0:
            self._reaches_specular = True
        V = -d
        inside = float(N_out @ d) > 0
        N = -N_out if inside else N_out
        if inside:
            eta_near, eta_far = mat["eta"], self.medium_eta
            T_near, T_far = mat["T"], self.medium_T
        else:
            eta_near, eta_far = self.medium_eta, mat["eta"]
            T_near, T_far = self.medium_T, mat["T"]
        if mat["checker"] is not None:
            colors, size = mat["checker"]
            q = P / size
            cell = sum(math.floor(x) for x in q)
            # distance to the nearest cell edge, relative to the error of P / size: from
            # rounding P itself, and from the ray's direction, magnified t / |cos| times
            # along the surface at a grazing hit
            edge = min(min(x - math.floor(x), math.ceil(x) - x) for x in q)
            grazing = t / (size * max(abs(float(d @ N_out)), 1e-12))
            self._note(edge / max(1.0, grazing, *(abs(x) for x in q)))
            F_dr = colors[cell % 2]  # Python's % is the floored mod
        else:
            F_dr = mat["F_dr"]
        NV = float(N @ V)
        F_sr, F_st = mat["F_sr"], mat["F_st"]
        if mat["dielectric"]:
            R = fresnel_unpolarised(NV, eta_near, eta_far)
            F_sr, F_st = F_sr * R, F_st * (1.0 - R)
        k_dr, k_sr, k_st = mat["k_dr"], mat["k_sr"], mat["k_st"]

        terms = {k: np.zeros(self.C) for k in TERM_NAMES}
        terms["ambient"] = k_dr * self.I_a * F_dr
        beta = eta_far / eta_near
        for position, I_l in self.lights:
            if position[3] == 1.0:
                to_light = position[:3] - P
                dist = math.sqrt(float(to_light @ to_light))
                L = to_light / dist
            else:
                L, dist = normalize(position[:3]), math.inf
            NL = float(N @ L)
            if k_sr > 0 or k_st > 0:
                self._note(abs(NL))  # the specular terms jump where N·L changes sign
            S = self._shadow(P, N, L, dist)
            if NL > 0:
                terms["diffuse"] += S * k_dr * I_l * F_dr * NL
                H = normalize(L + V)
                terms["specular_reflection"] += S * k_sr * I_l * F_sr * max0_pow(
                    float(N @ H), mat["n"])
            elif NL < 0 and beta != 1.0 and k_st > 0:
                D = -L
                threshold = min(beta, 1.0 / beta)
                self._note(abs(float(D @ V) - threshold))
                if float(D @ V) >= threshold:
                    H_t = normalize((beta * D - V) / (beta - 1.0))
                    terms["specular_transmission"] += S * k_st * I_l * F_st * max0_pow(
                        float(N @ H_t), mat["n_t"])

        if level < self.depth and k_sr > 0:
            R_dir = 2.0 * NV * N - V
            I_sr, _, dist_r = self.radiance(P + OFFSET * N, R_dir, level + 1)
            att = attenuation(T_near, dist_r) if dist_r is not None else 1.0
            terms["reflection_from_surfaces"] = k_sr * F_sr * I_sr * att
        if level < self.depth and k_st > 0:
            eta_r = eta_near / eta_far
            radicand = 1.0 - eta_r**2 * (1.0 - NV**2)
            self._note(abs(radicand))
            if radicand >= 0:
                T_dir = (eta_r * NV - math.sqrt(radicand)) * N - eta_r * V
                I_st, _, dist_t = self.radiance(P - OFFSET * N, T_dir, level + 1)
                att = attenuation(T_far, dist_t) if dist_t is not None else 1.0
                terms["transmission_from_surfaces"] = k_st * F_st * I_st * att
        return sum(terms.values()), terms, t

    # ------------------------------------------------------------------ camera

    def directions(self, points):
        cam = self.camera
        eye = np.asarray(cam["eye"], dtype=np.float64)
        forward = normalize(np.asarray(cam["look_at"], dtype=np.float64) - eye)
        right = normalize(np.cross(forward, np.asarray(cam.get("up", (0, 1, 0)), float)))
        true_up = np.cross(right, forward)
        W, H = cam["width"], cam["height"]
        aspect = W / H
        t = math.tan(math.radians(cam["fov"]) / 2)
        return [normalize(forward + (2 * px / W - 1) * t * aspect * right
                          + (1 - 2 * py / H) * t * true_up) for px, py in points]

    def render(self):
        """dict: ``image`` (H, W, C), the six terms and ``background`` at the primary
        hit (each (H, W, C)), ``margin`` (H, W) and ``reaches_specular`` (H, W)."""
        self._all = self.objects
        W, H = self.camera["width"], self.camera["height"]
        k = int(round(math.sqrt(self.spp)))
        eye = np.asarray(self.camera["eye"], dtype=np.float64)
        out = {name: np.zeros((H, W, self.C)) for name in (*TERM_NAMES, "background")}
        margin = np.full((H, W), math.inf)
        reaches = np.zeros((H, W), dtype=bool)
        for r in range(H):
            for c in range(W):
                points = [(c + (a + 0.5) / k, r + (b + 0.5) / k)
                          for a in range(k) for b in range(k)]
                self._margin = math.inf
                self._reaches_specular = False
                for d in self.directions(points):
                    I, terms, _ = self.radiance(eye, d, 0)
                    if terms is None:
                        out["background"][r, c] += I / self.spp
                    else:
                        for name in TERM_NAMES:
                            out[name][r, c] += terms[name] / self.spp
                margin[r, c] = self._margin
                reaches[r, c] = self._reaches_specular
        out["image"] = sum(out[name] for name in (*TERM_NAMES, "background"))
        out["margin"] = margin
        out["reaches_specular"] = reaches
        return out


def rotation(degrees) -> np.ndarray:
    """About x, then y, then z (fixed axes), right-handed."""
    out = np.eye(3)
    for axis, angle in enumerate(np.radians(np.asarray(degrees, dtype=np.float64))):
        c, s = math.cos(angle), math.sin(angle)
        i, j = [k for k in range(3) if k != axis]
        turn = np.eye(3)
        turn[i, i], turn[i, j], turn[j, i], turn[j, j] = c, -s, s, c
        if axis == 1:  # about y: z turns towards x
            turn[i, j], turn[j, i] = s, -s
        out = turn @ out
    return out


def triangles(obj: dict[str, Any], material: dict) -> list[dict]:
    """A mesh spec (vertices, faces, translate, scale, rotate; flat) as triangle
    objects in world space: scaled, rotated, translated; a mirroring scale reverses
    the faces, so that they stay counter-clockwise from outside."""
    v = np.asarray(obj["vertices"], dtype=np.float64)
    faces = np.asarray(obj["faces"], dtype=int)
    scale = np.broadcast_to(np.asarray(obj.get("scale", 1.0), dtype=np.float64), (3,))
    world = (v * scale) @ rotation(obj.get("rotate", (0.0, 0.0, 0.0))).T + np.asarray(
        obj.get("translate", (0.0, 0.0, 0.0)), dtype=np.float64)
    if np.prod(np.sign(scale)) < 0:
        faces = faces[:, ::-1]
    out = []
    for a, b, c in faces:
        p0, p1, p2 = world[a], world[b], world[c]
        out.append({"type": "triangle", "material": material, "corners": (p0, p1, p2),
                    "normal": normalize(np.cross(p1 - p0, p2 - p0))})
    return out


def triangle_root(obj: dict, o: np.ndarray, d: np.ndarray) -> tuple[list[float], float]:
    """The ray parameter where o + t d meets the triangle (o + t d = p0 + u e1 + v e2
    with u, v >= 0 and u + v <= 1), and a margin: how far the meeting point is from the
    triangle's edges, in barycentric units (a ray parallel to it: how parallel)."""
    p0, p1, p2 = obj["corners"]
    e1, e2 = p1 - p0, p2 - p0
    q = np.cross(d, e2)
    det = float(e1 @ q)
    scale = math.sqrt(float(np.cross(e1, e2) @ np.cross(e1, e2)))
    if abs(det) <= 1e-12 * scale:
        return [], abs(det) / scale
    s = o - p0
    u = float(s @ q) / det
    r = np.cross(s, e1)
    v = float(d @ r) / det
    t = float(e2 @ r) / det
    margin = min(abs(u), abs(v), abs(1.0 - u - v), abs(det) / scale)
    if u < 0 or v < 0 or u + v > 1:
        return [], margin
    return [t], margin


def render(spec: dict[str, Any]) -> dict[str, np.ndarray]:
    """Reference render of a spec; see :meth:`Reference.render`."""
    return Reference(spec).render()


def point_sampled(material: dict[str, Any]) -> dict[str, Any]:
    """A material spec whose checker, if any, is point-sampled (filter = "none")."""
    F_dr = material.get("F_dr")
    if not isinstance(F_dr, dict):
        return material
    return {**material, "F_dr": {"checker": {**F_dr["checker"], "filter": "none"}}}


def scene_from_spec(spec: dict[str, Any]):
    """The diffhall Scene for a spec (glue: the reference itself never uses diffhall)."""
    import diffhall as dh

    kw = dict(spec)
    # the reference samples a checker at the hit point: filter = "none" (docs/model.md)
    kw["materials"] = {name: point_sampled(m) for name, m in kw["materials"].items()}
    cam = dict(kw.pop("camera"))
    camera = dh.make_camera(cam.pop("eye"), cam.pop("look_at"), cam.pop("fov"),
                            cam.pop("width"), cam.pop("height"), **cam)
    return dh.make_scene(cameras=camera, **kw)
