"""Triangle meshes from Wavefront OBJ/MTL files, and the geometry the scene reader needs.

NumPy only. :func:`load_obj` parses the OBJ and its MTL files itself rather than through
trimesh: trimesh's loader (4.x and 5.x) regroups faces per material and re-indexes the
vertices of each group, or with one mesh forced drops the per-face material, mixes
computed normals into vertices whose faces gave none, and fails on a bad index with a
bare IndexError (no file, no line). Here the faces keep the file's order, each face
keeps its ``usemtl`` material, and every error names the file and line.

Conventions: faces wind counter-clockwise seen from outside; indices are 0-based;
``vt`` coordinates are checked for range but not kept.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .scene import SceneError

__all__ = [
    "MeshData",
    "is_closed",
    "load_obj",
    "reverses_winding",
    "signed_volume",
    "transform",
    "vertex_normals",
    "write_obj",
]

# The illum models whose transmission filter Tf is used, and those that are Fresnel
# dielectrics (MTL: 4 glass, 6 refraction, 7 Fresnel refraction, 9 glass; 5 and 7 Fresnel).
_TRANSMITTING_ILLUM = (4, 6, 7, 9)
_FRESNEL_ILLUM = (5, 7)

# OBJ statements that carry nothing a triangle mesh needs; others are warned about.
_OBJ_SILENT = frozenset({"o", "g", "s", "mg", "vp", "lod", "shadow_obj", "trace_obj",
                         "usemap", "maplib", "c_interp", "d_interp", "bevel"})

_PLURAL = {"vertex": "vertices", "texture coordinate": "texture coordinates",
           "normal": "normals"}

# map_Kd options and how many arguments each takes (-o, -s, -t: one to three numbers).
_MAP_OPTIONS = {"-blendu": 1, "-blendv": 1, "-bm": 1, "-boost": 1, "-cc": 1, "-clamp": 1,
                "-imfchan": 1, "-mm": 2, "-texres": 1, "-type": 1,
                "-o": 3, "-s": 3, "-t": 3}


@dataclasses.dataclass
class MeshData:
    """A triangle mesh read from an OBJ file.

    ``vertices`` (V, 3) float64; ``faces`` (F, 3) int64, counter-clockwise from
    outside; ``normals`` (V, 3) unit float64 where the file gives ``vn`` (a vertex
    whose faces give it different normals is split into copies; a corner without
    ``vn`` gets the vertex's area-weighted normal over all its faces), else None;
    ``face_material`` (F,) int64 index into ``material_names`` (-1 before the first
    ``usemtl``); ``materials`` the MTL's
    materials, in diffhall's keys, for the names the MTL defines; ``warnings`` each
    said once, for the caller to print.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None
    face_material: np.ndarray
    material_names: list[str]
    materials: dict[str, dict]
    warnings: list[str]


class _Warnings:
    """Warnings said once per kind: the first place, and how many more there were."""

    def __init__(self) -> None:
        self.first: dict[str, str] = {}
        self.more: dict[str, int] = {}

    def add(self, kind: str, message: str) -> None:
        if kind in self.first:
            self.more[kind] += 1
        else:
            self.first[kind] = message
            self.more[kind] = 0

    def messages(self) -> list[str]:
        return [m if self.more[k] == 0 else f"{m} (and {self.more[k]} more)"
                for k, m in self.first.items()]


def _lines(path: Path):
    """(line number, keyword, rest) of each statement: comments, blanks and ``\\``
    continuations handled; the line number is the statement's first line."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise SceneError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise SceneError(f"{path}: is a directory, not a file") from None
    except OSError as e:
        raise SceneError(f"{path}: cannot be read ({e.strerror or e})") from None
    pending, start = "", 0
    for number, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0]
        if line.rstrip().endswith("\\"):
            if not pending:
                start = number
            pending += line.rstrip()[:-1] + " "
            continue
        if pending:
            line, number, pending = pending + line, start, ""
        parts = line.split(None, 1)
        if parts:
            yield number, parts[0], (parts[1].strip() if len(parts) > 1 else "")
    if pending.split():
        parts = pending.split(None, 1)
        yield start, parts[0], (parts[1].strip() if len(parts) > 1 else "")


def _numbers(rest: str, where: str, what: str, least: int, most: int) -> list[float]:
    """``least`` to ``most`` finite numbers."""
    words = rest.split()
    if not least <= len(words) <= most:
        count = str(least) if least == most else f"{least} to {most}"
        raise SceneError(f"{where}: {what} needs {count} numbers, got {len(words)}: "
                         f"{rest!r}")
    try:
        values = [float(w) for w in words]
    except ValueError:
        raise SceneError(f"{where}: {what} has a value that is not a number: "
                         f"{rest!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise SceneError(f"{where}: {what} has a value that is not finite: {rest!r}")
    return values


def _index(word: str, count: int, where: str, what: str) -> int:
    """A 0-based index from an OBJ index: 1-based, or negative (relative to the
    ``count`` read so far). Positive ones are checked against the final count later,
    so that is not checked here."""
    try:
        i = int(word)
    except ValueError:
        raise SceneError(f"{where}: {what} index {word!r} is not an integer") from None
    if i == 0:
        raise SceneError(f"{where}: {what} index 0: OBJ indices start at 1 (or count back "
                         f"from -1)")
    if i > 0:
        return i - 1
    if count + i < 0:
        raise SceneError(f"{where}: {what} index {i} is out of range: only {count} "
                         f"{_PLURAL[what]} before this line")
    return count + i


def _split_colour(k_key: str, f_key: str, colour: list[float]) -> dict:
    """K = k F with k the largest channel (k = 0 and F white when K is zero)."""
    k = max(colour)
    if k <= 0.0:
        return {k_key: 0.0, f_key: [1.0, 1.0, 1.0]}
    return {k_key: k, f_key: [c / k for c in colour]}


def _map_file(rest: str, where: str, warnings: _Warnings, key: str) -> str:
    """The file name of a ``map_*`` statement, its options skipped (and warned about)."""
    words = rest.split()
    i = 0
    while i < len(words) and words[i].lower() in _MAP_OPTIONS:
        option = words[i].lower()
        most = _MAP_OPTIONS[option]
        i += 1
        taken = 0
        while taken < most and i < len(words) - 1:
            if option in ("-o", "-s", "-t", "-mm", "-boost", "-texres"):
                try:
                    float(words[i])
                except ValueError:
                    break
            i, taken = i + 1, taken + 1
        warnings.add(f"mtl-option{option}", f"{where}: {key} option {option} is not "
                                            f"modelled (ignored)")
    name = " ".join(words[i:])
    if not name:
        raise SceneError(f"{where}: {key} names no file")
    return name


def _mtl_material(name: str, raw: dict, where: str, warnings: _Warnings) -> dict:
    """The diffhall material of one MTL material's statements."""
    mat: dict = {}
    illum = raw.get("illum")
    if "Kd" in raw:
        mat.update(_split_colour("k_dr", "F_dr", raw["Kd"]))
    if "Ks" in raw:
        mat.update(_split_colour("k_sr", "F_sr", raw["Ks"]))
    if "Tf" in raw:
        if illum in _TRANSMITTING_ILLUM:
            mat.update(_split_colour("k_st", "F_st", raw["Tf"]))
        else:
            mat["k_st"] = 0.0
            if max(raw["Tf"]) > 0.0:
                warnings.add("mtl-tf-illum",
                             f"{where}: material {name!r}: Tf is used only with illum 4, "
                             f"6, 7 or 9, not {illum if illum is not None else 'none'}: "
                             f"k_st = 0")
    if "Ns" in raw:
        mat["n"] = raw["Ns"]
    if "Ni" in raw:
        mat["eta"] = raw["Ni"]
    if illum in _FRESNEL_ILLUM:
        mat["fresnel"] = "dielectric"
    if "map_Kd" in raw:
        if "F_dr" in mat and any(abs(c - 1.0) > 1e-12 for c in mat["F_dr"]):
            warnings.add("mtl-map-kd-colour",
                         f"{where}: material {name!r}: map_Kd replaces the colour of Kd "
                         f"(k_dr is Kd's largest channel)")
        mat["F_dr"] = {"image": raw["map_Kd"], "size": [1.0, 1.0]}
    return mat


def _read_mtl(path: Path, warnings: _Warnings) -> dict[str, dict]:
    """The materials of one MTL file, in diffhall's keys."""
    materials: dict[str, dict] = {}
    raw: dict | None = None
    name, start = "", 0

    def finish() -> None:
        if raw is not None:
            materials[name] = _mtl_material(name, raw, f"{path}:{start}", warnings)

    for number, key, rest in _lines(path):
        where = f"{path}:{number}"
        if key == "newmtl":
            finish()
            if not rest:
                raise SceneError(f"{where}: newmtl names no material")
            if rest in materials:
                warnings.add(f"mtl-twice-{rest}", f"{where}: material {rest!r} is defined "
                                                  f"again: the later one is used")
            raw, name, start = {}, rest, number
            continue
        if raw is None:
            raise SceneError(f"{where}: {key} before any newmtl")
        lower = key.lower()
        if lower in ("kd", "ks", "tf"):
            canonical = {"kd": "Kd", "ks": "Ks", "tf": "Tf"}[lower]
            first = rest.split()[0].lower() if rest else ""
            if first in ("spectral", "xyz"):
                warnings.add(f"mtl-{first}", f"{where}: {canonical} {first} is not "
                                             f"modelled (ignored)")
                continue
            colour = _numbers(rest, where, canonical, 1, 3)
            if len(colour) == 2:
                raise SceneError(f"{where}: {canonical} needs 1 or 3 numbers, got 2: "
                                 f"{rest!r}")
            if min(colour) < 0.0:
                raise SceneError(f"{where}: {canonical} has a negative value: {rest!r}")
            raw[canonical] = colour * 3 if len(colour) == 1 else colour
        elif lower in ("ns", "ni"):
            raw["Ns" if lower == "ns" else "Ni"] = _numbers(rest, where, key, 1, 1)[0]
        elif lower == "illum":
            value = _numbers(rest, where, "illum", 1, 1)[0]
            if value != int(value) or not 0 <= value <= 10:
                raise SceneError(f"{where}: illum must be an integer 0 to 10, got {rest!r}")
            raw["illum"] = int(value)
        elif lower == "d":
            words = rest.split()
            if words and words[0] == "-halo":
                rest = " ".join(words[1:])
            if _numbers(rest, where, "d", 1, 1)[0] < 1.0:
                warnings.add("mtl-d", f"{where}: d < 1 (dissolve) is not modelled: the "
                                      f"material is opaque")
        elif lower == "tr":
            if _numbers(rest, where, "Tr", 1, 1)[0] > 0.0:
                warnings.add("mtl-d", f"{where}: Tr > 0 (dissolve) is not modelled: the "
                                      f"material is opaque")
        elif lower == "map_kd":
            file = Path(_map_file(rest, where, warnings, key))
            file = (path.parent / file).resolve()
            if not file.is_file():
                raise SceneError(f"{where}: map_Kd names {file}, which does not exist")
            raw["map_Kd"] = os.fspath(file)
        else:
            warnings.add(f"mtl-key-{lower}", f"{where}: {key} is not modelled (ignored)")
    finish()
    return materials


def _mtl_paths(rest: str, folder: Path, where: str) -> list[Path]:
    """The files of ``mtllib``: the whole rest as one name if it exists (names with
    spaces), else one name per word."""
    if not rest:
        raise SceneError(f"{where}: mtllib names no file")
    whole = folder / rest
    names = [rest] if whole.is_file() else rest.split()
    paths = []
    for name in names:
        p = folder / name
        if not p.is_file():
            raise SceneError(f"{where}: mtllib names {name!r}, but {p} does not exist")
        paths.append(p)
    return paths


def load_obj(path: str | os.PathLike) -> MeshData:
    """Read a Wavefront OBJ file (and the MTL files its ``mtllib`` names).

    Polygons are split into triangles as fans from their first vertex (right for
    convex polygons; a warning where a fan folds over). Raises :class:`SceneError`
    naming the file (and line) for a missing file, a bad statement, an index out of
    range or 0, a non-finite coordinate, or a file without faces.
    """
    path = Path(path)
    folder = path.parent
    warnings = _Warnings()
    positions: list[list[float]] = []
    file_normals: list[list[float]] = []
    n_texcoords = 0
    corner_v: list[int] = []
    corner_t: list[int] = []
    corner_n: list[int] = []
    poly_size: list[int] = []
    poly_line: list[int] = []
    poly_material: list[int] = []
    material_names: list[str] = []
    material_index: dict[str, int] = {}
    current = -1
    materials: dict[str, dict] = {}

    for number, key, rest in _lines(path):
        where = f"{path}:{number}"
        if key == "v":
            # x y z, optionally w or r g b: only x y z are positions
            values = _numbers(rest, where, "v", 3, 7)
            positions.append(values[:3])
        elif key == "vn":
            file_normals.append(_numbers(rest, where, "vn", 3, 3))
        elif key == "vt":
            _numbers(rest, where, "vt", 1, 3)
            n_texcoords += 1
        elif key == "f":
            words = rest.split()
            if len(words) < 3:
                raise SceneError(f"{where}: a face needs at least 3 vertices, got "
                                 f"{len(words)}")
            for word in words:
                refs = word.split("/")
                if len(refs) > 3 or not refs[0]:
                    raise SceneError(f"{where}: {word!r} is not v, v/vt, v/vt/vn or v//vn")
                corner_v.append(_index(refs[0], len(positions), where, "vertex"))
                has_t = len(refs) > 1 and refs[1] != ""
                has_n = len(refs) > 2 and refs[2] != ""
                corner_t.append(_index(refs[1], n_texcoords, where, "texture coordinate")
                                if has_t else -1)
                corner_n.append(_index(refs[2], len(file_normals), where, "normal")
                                if has_n else -1)
            poly_size.append(len(words))
            poly_line.append(number)
            poly_material.append(current)
        elif key == "usemtl":
            if not rest:
                raise SceneError(f"{where}: usemtl names no material")
            if rest not in material_index:
                material_index[rest] = len(material_names)
                material_names.append(rest)
            current = material_index[rest]
        elif key == "mtllib":
            for p in _mtl_paths(rest, folder, where):
                for name, mat in _read_mtl(p, warnings).items():
                    if name in materials:
                        warnings.add(f"obj-mtl-twice-{name}",
                                     f"{p}: material {name!r} is also in an earlier "
                                     f"mtllib: the later one is used")
                    materials[name] = mat
        elif key in _OBJ_SILENT:
            pass
        else:
            warnings.add(f"obj-key-{key}", f"{where}: OBJ statement {key!r} is not "
                                           f"supported (ignored)")

    if not poly_size:
        raise SceneError(f"{path}: no faces (an OBJ mesh needs at least one 'f' line)")
    cv = np.asarray(corner_v, np.int64)
    ct = np.asarray(corner_t, np.int64)
    cn = np.asarray(corner_n, np.int64)
    sizes = np.asarray(poly_size, np.int64)
    lines = np.asarray(poly_line, np.int64)
    corner_poly = np.repeat(np.arange(len(sizes)), sizes)
    for idx, count, what in ((cv, len(positions), "vertex"),
                             (ct, n_texcoords, "texture coordinate"),
                             (cn, len(file_normals), "normal")):
        bad = np.flatnonzero(idx >= count)
        if bad.size:
            line = lines[corner_poly[bad[0]]]
            raise SceneError(f"{path}:{line}: {what} index {idx[bad[0]] + 1} is out of "
                             f"range: the file has {count} {_PLURAL[what]}")

    vertices = np.asarray(positions, np.float64).reshape(-1, 3)
    # fan triangulation: triangle j of a polygon is corners (0, j + 1, j + 2)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    n_tri = sizes - 2
    tri_poly = np.repeat(np.arange(len(sizes)), n_tri)
    j = np.arange(tri_poly.size) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri)
    first = starts[tri_poly]
    tri_corners = np.stack([first, first + j + 1, first + j + 2], axis=1)
    faces = cv[tri_corners]
    face_material = np.asarray(poly_material, np.int64)[tri_poly]

    if np.any(sizes > 3):
        # a fan folds over where one of its triangles faces against the polygon's
        # (Newell) normal, the sum of its fan triangles' cross products
        p = vertices[faces]
        cross = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        poly_normal = np.zeros((len(sizes), 3))
        np.add.at(poly_normal, tri_poly, cross)
        folded = np.flatnonzero(np.einsum("ij,ij->i", cross, poly_normal[tri_poly]) < 0)
        if folded.size:
            polys = np.unique(tri_poly[folded])
            warnings.add("obj-concave", f"{path}:{lines[polys[0]]}: a non-convex polygon, "
                                        f"split as a fan, folds over"
                         + (f" ({polys.size - 1} more such polygons)"
                            if polys.size > 1 else ""))

    normals = None
    if np.any(cn >= 0):
        vertices, faces, normals = _split_by_normal(
            vertices, faces, cn[tri_corners], np.asarray(file_normals, np.float64),
            path, warnings)
    return MeshData(vertices=vertices, faces=faces, normals=normals,
                    face_material=face_material, material_names=material_names,
                    materials=materials, warnings=warnings.messages())


def _split_by_normal(vertices, faces, face_normal_index, file_normals, path, warnings):
    """Give each (vertex, normal) pair of the faces' corners its own vertex.

    The first pair seen for a vertex keeps its index; later pairs are appended. Corners
    without a normal (and zero-length ``vn``) get the vertex's area-weighted normal
    over all its faces."""
    n_v, n_n = len(vertices), len(file_normals) + 1
    flat_v = faces.ravel()
    key = flat_v * n_n + (face_normal_index.ravel() + 1)
    unique, first_seen, inverse = np.unique(key, return_index=True, return_inverse=True)
    order = np.argsort(first_seen, kind="stable")  # unique keys in order of first use
    key_v = unique // n_n
    key_n = unique % n_n - 1
    ordered_v = key_v[order]
    _, first_of_v = np.unique(ordered_v, return_index=True)
    is_first = np.zeros(len(order), bool)
    is_first[first_of_v] = True
    new_index = np.empty(len(unique), np.int64)
    new_index[order[is_first]] = ordered_v[is_first]
    extra = order[~is_first]
    new_index[extra] = n_v + np.arange(extra.size)

    area = vertex_normals(vertices, faces)
    out_vertices = np.concatenate([vertices, vertices[key_v[extra]]])
    out_normals = np.concatenate([area, area[key_v[extra]]])
    given = key_n >= 0
    n = file_normals[key_n[given]]
    length = np.linalg.norm(n, axis=1)
    ok = length > 0
    if not np.all(ok):
        warnings.add("obj-zero-vn", f"{path}: a zero-length vn: the vertex's area-weighted "
                                    f"normal is used")
    targets = new_index[given][ok]
    out_normals[targets] = n[ok] / length[ok, None]
    out_faces = new_index[inverse].reshape(faces.shape)
    return out_vertices, out_faces, out_normals


def _rotation(rotate_degrees: Sequence[float]) -> np.ndarray:
    """R = Rz Ry Rx: about x first, then y, then z (fixed axes, right-handed)."""
    ax, ay, az = np.deg2rad(np.asarray(rotate_degrees, np.float64))
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _scale3(scale: float | Sequence[float]) -> np.ndarray:
    s = np.broadcast_to(np.asarray(scale, np.float64), (3,)).copy()
    if not np.all(np.isfinite(s)) or np.any(s == 0.0):
        raise SceneError(f"mesh scale must be finite and non-zero, got {scale}")
    return s


def transform(vertices: np.ndarray, normals: np.ndarray | None,
              translate: Sequence[float], scale: float | Sequence[float],
              rotate_degrees: Sequence[float]) -> tuple[np.ndarray, np.ndarray | None]:
    """(vertices, normals) scaled (a number or [sx, sy, sz]), then rotated about x, y
    and z (degrees, in that order), then translated; normals by the inverse transpose,
    renormalised. A mirroring scale (see :func:`reverses_winding`) leaves the faces to
    be reversed by the caller."""
    s = _scale3(scale)
    r = _rotation(rotate_degrees)
    m = r * s  # R @ diag(s)
    v = np.asarray(vertices, np.float64) @ m.T + np.asarray(translate, np.float64)
    if normals is None:
        return v, None
    # (R S)^-T = R S^-1 since R is orthogonal
    n = np.asarray(normals, np.float64) @ (r / s).T
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return v, n / np.where(length > 0, length, 1.0)


def reverses_winding(scale: float | Sequence[float]) -> bool:
    """Whether ``scale`` mirrors (an odd number of negative factors), so that the faces
    must be reversed to stay counter-clockwise from outside."""
    return bool(np.prod(np.sign(_scale3(scale))) < 0)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit normals (V, 3): each vertex's sum of its faces' cross
    products, normalised. A vertex on no face of non-zero area gets (0, 0, 1)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    p = v[f]
    cross = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])  # twice the area, outward
    total = np.zeros_like(v)
    for c in range(3):
        for k in range(3):
            total[:, k] += np.bincount(f[:, c], cross[:, k], minlength=len(v))
    length = np.linalg.norm(total, axis=1, keepdims=True)
    ok = np.isfinite(length) & (length > 0)
    return np.where(ok, total / np.where(ok, length, 1.0), np.array([0.0, 0.0, 1.0]))


def is_closed(faces: np.ndarray) -> bool:
    """Whether every undirected edge is shared by exactly two faces that use it in
    opposite directions (a closed, consistently wound surface)."""
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if f.size == 0:
        return False
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    if np.any(directed[:, 0] == directed[:, 1]):
        return False
    lo = directed.min(axis=1)
    hi = directed.max(axis=1)
    forward = directed[:, 0] < directed[:, 1]
    _, inverse, counts = np.unique(lo * (hi.max() + 1) + hi, return_inverse=True,
                                   return_counts=True)
    if np.any(counts != 2):
        return False
    n_forward = np.bincount(inverse, forward.astype(np.int64), minlength=counts.size)
    return bool(np.all(n_forward == 1))


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """The volume enclosed by a closed mesh: positive where it winds counter-clockwise
    from outside."""
    p = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)


def write_obj(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray,
              normals: np.ndarray | None = None, fmt: str = "%.6g",
              comment: str = "") -> None:
    """Write ``v`` (and ``vn``, one per vertex) and ``f`` lines; ``comment`` lines
    first, each prefixed with ``#``."""
    out = [f"# {line}".rstrip() for line in comment.splitlines()]
    v = np.asarray(vertices, np.float64)
    out.extend(f"v {fmt} {fmt} {fmt}" % tuple(p) for p in v)
    if normals is not None:
        out.extend(f"vn {fmt} {fmt} {fmt}" % tuple(n) for n in np.asarray(normals))
        out.extend(f"f {a}//{a} {b}//{b} {c}//{c}"
                   for a, b, c in (np.asarray(faces, np.int64) + 1).tolist())
    else:
        out.extend(f"f {a} {b} {c}" for a, b, c in (np.asarray(faces, np.int64) + 1).tolist())
    Path(path).write_text("\n".join(out) + "\n", encoding="utf-8")
