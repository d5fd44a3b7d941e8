"""Scene files read (docs/scene_file.md): TOML in, a validated :class:`~diffhall.Scene` out.

Every refusal is a :class:`~diffhall.SceneError` whose message reads
``FILE:LINE: KEY: what was expected, got what`` (``LINE`` where it can be found),
so that a user can go straight to the mistake. Nothing is built until the whole
file has been checked. The rules for each value are :mod:`diffhall.values`'s, which
:meth:`diffhall.Scene.set` applies too.
"""

from __future__ import annotations

import math
import os
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from . import values
from .dispersion import GLASSES
from .scene import (
    CHECKER_FILTERS,
    FRESNEL_MODES,
    MATERIAL_FIELDS,
    Scene,
    SceneError,
    make_camera,
    make_scene,
)
from .spectra import check_wavelengths
from .textures import u_axis_is_valid
from .values import Rule, describe

ETA_NAMES: dict[str, float] = {
    "vacuum": 1.0,
    "air": 1.00029,
    "water": 1.33,
    "glass": 1.52,
    "salt": 1.54,
    "sapphire": 1.77,
    "diamond": 2.417,
}
"""Named refractive indices that ``eta`` may be given as (docs/scene_file.md)."""

OBJECT_FIELDS = {"sphere": ("center", "radius"), "plane": ("point", "normal", "u_axis"),
                 "mesh": ("file", "translate", "scale", "rotate", "smooth")}
REQUIRED_FIELDS = {"sphere": ("center", "radius"), "plane": ("point", "normal")}

_TOP_KEYS = ("render", "camera", "cameras", "ambient", "medium", "lights", "materials",
             "objects")
_CAMERA_KEYS = ("eye", "look_at", "up", "fov", "width", "height")
_LARGEST_INT = 2**31 - 1  # sizes, depth and spp beyond this are typos, not scenes
MAX_SCENE_BYTES = 16 * 2**20
"""The largest scene file read: scene files are hand-sized text (large data such as
images live in files of their own), so anything bigger is a wrong path, and reading
stops there (a path such as /dev/zero never ends)."""

Path_ = tuple[str | int, ...]

# ------------------------------------------------------------------------ public API


def load_scene(source: str | os.PathLike | Mapping[str, Any]) -> Scene:
    """A scene from a TOML file (a path: a ``str`` or ``os.PathLike``) or from the dict
    ``tomllib`` would give. For TOML text use :func:`loads_scene`.

    Raises :class:`~diffhall.SceneError` naming the file, key, line and what was
    expected for anything docs/scene_file.md refuses. Floats are JAX's default dtype
    (float64 under ``jax_enable_x64``).
    """
    if isinstance(source, Mapping):
        return _Reader("<dict>", None).scene(source)
    if not isinstance(source, str | os.PathLike):
        raise TypeError(f"load_scene takes a path (str or os.PathLike) or a dict, got "
                        f"{type(source).__name__}; for TOML text use loads_scene")
    if isinstance(source, str) and ("\n" in source or "=" in source or "[" in source) \
            and not os.path.exists(source):
        raise SceneError(f"{describe(source)}: no such scene file (load_scene takes a "
                         "path; for TOML text use loads_scene)")
    path = Path(source)
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_SCENE_BYTES + 1)
    except FileNotFoundError:
        raise SceneError(f"{path}: no such scene file") from None
    except IsADirectoryError:
        raise SceneError(f"{path}: is a folder, expected a scene file (.toml)") from None
    except OSError as err:
        raise SceneError(f"{path}: cannot read the scene file ({err.strerror})") from None
    if len(raw) > MAX_SCENE_BYTES:
        raise SceneError(f"{path}: larger than {MAX_SCENE_BYTES // 2**20} MiB; a scene "
                         "file is TOML text (docs/scene_file.md)")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise SceneError(
            f"{path}: not a TOML scene file (not UTF-8 text at byte {err.start})"
        ) from None
    return loads_scene(text, filename=str(path))


def loads_scene(text: str, *, filename: str = "<string>") -> Scene:
    """A scene from TOML text; ``filename`` is the name its error messages use."""
    if not isinstance(text, str):
        raise TypeError(f"loads_scene takes TOML text (a str), got {type(text).__name__}; "
                        "for a file use load_scene")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        message = str(err)
        where = re.search(r"\(at line (\d+), column (\d+)\)", message)
        if where:
            message = message[: where.start()].strip()
            raise SceneError(
                f"{filename}:{where[1]}:{where[2]}: TOML syntax error: {message}"
            ) from None
        raise SceneError(f"{filename}: TOML syntax error: {message}") from None
    except RecursionError:
        raise SceneError(f"{filename}: arrays or tables nested too deeply to read; a "
                         "scene nests a few levels at most") from None
    try:
        # a file's images are relative to its folder; text's to the working folder
        folder = None if filename.startswith("<") else Path(filename).parent
        return _Reader(filename, _key_lines(text), folder).scene(data)
    except RecursionError:
        raise SceneError(f"{filename}: values nested too deeply; a scene nests a few "
                         "levels at most") from None


# --------------------------------------------------------------------- line numbers

_HEADER = re.compile(r"^\s*(\[\[?)\s*([A-Za-z0-9_\-.\"' ]+?)\s*\]\]?\s*(#.*)?$")
_KEY = re.compile(r"^\s*([A-Za-z0-9_\-.\"' ]+?)\s*=")
_KEY_PART = re.compile(r"\"((?:[^\"\\]|\\.)*)\"|'([^']*)'|([A-Za-z0-9_\-]+)")


def _split_key(text: str) -> tuple[str, ...]:
    return tuple(m[1] if m[1] is not None else m[2] if m[2] is not None else m[3]
                 for m in _KEY_PART.finditer(text))


def _bracket_depth(line: str) -> int:
    """Net open brackets on a line, ignoring strings and comments."""
    depth, quote = 0, None
    for ch in line:
        if quote:
            if ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch == "#":
            break
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
    return depth


def _key_lines(text: str) -> dict[Path_, int]:
    """The line (1-based) where each table or key of a TOML text is written.

    tomllib gives values, not positions; this reads the common layouts of a scene
    file (tables, arrays of tables, ``key = value``) well enough to point at a line.
    Keys it cannot place (inside inline tables) fall back to the enclosing key.
    """
    lines: dict[Path_, int] = {}
    counts: dict[Path_, int] = {}
    prefix: Path_ = ()
    depth = 0
    for number, line in enumerate(text.splitlines(), start=1):
        if depth > 0:  # inside a value that spans lines
            depth += _bracket_depth(line)
            continue
        header = _HEADER.match(line)
        if header:
            name = _split_key(header[2])
            if header[1] == "[[":
                index = counts.get(name, 0)
                counts[name] = index + 1
                prefix = (*name, index)
            else:
                prefix = name
            for k in range(1, len(prefix) + 1):
                lines.setdefault(prefix[:k], number)
            continue
        key = _KEY.match(line)
        if key:
            full = (*prefix, *_split_key(key[1]))
            for k in range(len(prefix) + 1, len(full) + 1):
                lines.setdefault(full[:k], number)
            depth = _bracket_depth(line[key.end():])
    return lines


# --------------------------------------------------------------------------- reading


_describe = describe
_is_number = values.is_number


def _is_list(value: Any) -> bool:
    return isinstance(value, list | tuple)


class _Reader:
    """Checks one scene's data, key by key, and builds the Scene."""

    def __init__(self, filename: str, lines: dict[Path_, int] | None,
                 folder: Path | None = None):
        self.filename = filename
        self.folder = folder  # image paths are relative to it (None: the working folder)
        self.lines = lines or {}
        # image textures to read once the colour length is known: (spec, path)
        self.images: list[tuple[dict, Path_]] = []
        self.dtype = jnp.result_type(float)
        self.C: int | None = None  # the colour length, set by the first colour read
        self.C_from: str = ""

    # ---- errors

    def error(self, path: Path_, message: str) -> SceneError:
        key = ".".join(str(p) for p in path)
        line = next((self.lines[path[:k]] for k in range(len(path), 0, -1)
                     if path[:k] in self.lines), None)
        where = f"{self.filename}:{line}" if line is not None else self.filename
        return SceneError(f"{where}: {key}: {message}" if key else f"{where}: {message}")

    def table(self, value: Any, path: Path_, allowed: tuple[str, ...]) -> Mapping[str, Any]:
        if not isinstance(value, Mapping):
            raise self.error(path, f"expected a table, got {_describe(value)}")
        for key in value:
            if not isinstance(key, str) or key not in allowed:
                raise self.error(
                    (*path, key),
                    f"unknown key {str(key)!r} (expected one of: {', '.join(allowed)})",
                )
        return value

    def required(self, table: Mapping[str, Any], path: Path_, key: str, what: str) -> Any:
        if key not in table:
            raise self.error((*path, key), f"missing: expected {what}")
        return table[key]

    # ---- values

    def number(self, value: Any, path: Path_, rule: Rule) -> float:
        try:
            return values.check_number(value, rule, self.dtype)
        except ValueError as err:
            raise self.error(path, str(err)) from None

    def integer(self, value: Any, path: Path_, *, low: int) -> int:
        if not isinstance(value, int | np.integer) or isinstance(value, bool | np.bool_):
            raise self.error(path, f"expected an integer >= {low}, got {_describe(value)}")
        if value < low:
            raise self.error(path, f"expected an integer >= {low}, got {value}")
        if value > _LARGEST_INT:
            raise self.error(path, f"expected an integer <= {_LARGEST_INT}, got {value}")
        return int(value)

    def vector(self, value: Any, path: Path_, length: int = 3) -> list[float]:
        if not _is_list(value) or len(value) != length:
            raise self.error(
                path, f"expected a list of {length} numbers, got {_describe(value)}"
            )
        return [self.number(v, (*path, i), values.COORDINATE) for i, v in enumerate(value)]

    def colour(self, value: Any, path: Path_) -> float | list[float]:
        """A colour: a list of C numbers >= 0, or one number for a grey."""
        if _is_number(value):
            return self.number(value, path, values.GREY)
        if not _is_list(value) or not value:
            raise self.error(path, f"expected a colour (a list of numbers >= 0), "
                                   f"got {_describe(value)}")
        self.length(value, path, "a colour")
        if len(value) > 16 and all(map(_is_number, value)):
            # a spectrum of many channels: checked at once, one at a time only to word
            # the message for the first refused
            try:
                array = np.asarray(value, dtype=np.float64)
            except (OverflowError, TypeError, ValueError):
                array = None
            if array is not None and values.first_bad(array, values.CHANNEL,
                                                      self.dtype) is None:
                return array.astype(self.dtype).astype(np.float64).tolist()
        return [self.number(v, (*path, i), values.CHANNEL) for i, v in enumerate(value)]

    def eta(self, value: Any, path: Path_) -> float:
        names = ", ".join(ETA_NAMES)
        if isinstance(value, str):
            if value not in ETA_NAMES:
                raise self.error(path, f"unknown refractive index name {value!r} "
                                       f"(expected a number > 0 or one of: {names})")
            return ETA_NAMES[value]
        return self.number(value, path, Rule(f"a number > 0 or one of: {names}", low=0.0,
                                             low_open=True))

    def wavelengths(self, value: Any, path: Path_) -> list[float]:
        """[render] wavelengths: one per channel, which they set the number of."""
        if not _is_list(value) or not value or not all(map(_is_number, value)):
            raise self.error(path, f"expected a list of wavelengths in nm, one per channel, "
                                   f"got {_describe(value)}")
        self.C, self.C_from = len(value), ".".join(map(str, path))
        try:
            return list(check_wavelengths(value, len(value)))
        except ValueError as err:
            raise self.error(path, str(err)) from None

    def length(self, value: list, path: Path_, what: str) -> None:
        """A list of one value per channel: it sets C, or has the length C has."""
        key = ".".join(str(p) for p in path)
        if self.C is None:
            self.C, self.C_from = len(value), key
        elif len(value) != self.C:
            raise self.error(
                path,
                f"expected {what} of length {self.C} (every colour in a scene has the "
                f"length of the first one, {self.C_from}), got length {len(value)}",
            )

    def material_eta(self, value: Any, path: Path_) -> Any:
        """A material's eta: a number or name (:meth:`eta`), a colour of indices, a
        named glass, ``{ n_d, abbe }`` or ``{ sellmeier = { B, C } }``."""
        if isinstance(value, str) and value in GLASSES:
            return value
        if _is_list(value) and value:
            self.length(value, path, "a colour of indices")
            return [self.eta(v, (*path, i)) for i, v in enumerate(value)]
        if isinstance(value, Mapping):
            law = ("a law { n_d = ..., abbe = ... } or { sellmeier = { B = [3 numbers], "
                   "C = [3 numbers] } }")
            if set(value) == {"n_d", "abbe"}:
                return {k: self.number(value[k], (*path, k), Rule("a number > 0", low=0.0,
                                                                  low_open=True))
                        for k in ("n_d", "abbe")}
            if set(value) == {"sellmeier"}:
                table = self.table(value["sellmeier"], (*path, "sellmeier"), ("B", "C"))
                out = {}
                for k in ("B", "C"):
                    coefficients = self.required(table, (*path, "sellmeier"), k,
                                                 "a list of 3 numbers >= 0")
                    if not _is_list(coefficients) or len(coefficients) != 3:
                        raise self.error((*path, "sellmeier", k), "expected a list of 3 "
                                         f"numbers >= 0, got {_describe(coefficients)}")
                    out[k] = [self.number(c, (*path, "sellmeier", k, i), values.CHANNEL)
                              for i, c in enumerate(coefficients)]
                return {"sellmeier": out}
            raise self.error(path, f"expected {law}, got keys "
                                   f"{', '.join(map(str, value)) or 'none'}")
        if isinstance(value, str) and value not in ETA_NAMES:
            names = ", ".join((*ETA_NAMES, *GLASSES))
            raise self.error(path, f"unknown refractive index name {value!r} (expected a "
                                   f"number > 0, a colour, a law or one of: {names})")
        return self.eta(value, path)

    def name(self, value: Any, path: Path_, what: str, *, digits: bool = True) -> str:
        if not isinstance(value, str) or not value:
            raise self.error(path, f"expected {what} (a non-empty string), "
                                   f"got {_describe(value)}")
        if "." in value or (not digits and value.isdigit()):
            rule = "contain '.'" if digits else "contain '.' or be all digits"
            raise self.error(path, f"{what} {value!r} may not {rule} (parameter paths "
                                   "such as materials.NAME.eta are split at '.')")
        return value

    # ---- sections

    def scene(self, data: Mapping[str, Any]) -> Scene:
        data = self.table(data, (), _TOP_KEYS)
        render = self.table(data.get("render", {}), ("render",),
                            ("depth", "spp", "background", "wavelengths"))
        wavelengths = None
        if "wavelengths" in render:
            wavelengths = self.wavelengths(render["wavelengths"], ("render", "wavelengths"))
        depth = self.integer(render.get("depth", 3), ("render", "depth"), low=0)
        spp = self.integer(render.get("spp", 1), ("render", "spp"), low=1)
        if math.isqrt(spp) ** 2 != spp:
            raise self.error(("render", "spp"),
                             f"expected a perfect square (1, 4, 9, 16, ...), got {spp}")
        background = render.get("background", 0.0)
        if isinstance(background, Mapping):
            background = self.environment(background, ("render", "background"))
        else:
            background = self.colour(background, ("render", "background"))

        cameras = self.cameras(data)

        ambient_table = self.table(data.get("ambient", {}), ("ambient",), ("color",))
        ambient = self.colour(ambient_table.get("color", 0.0), ("ambient", "color"))
        medium = self.table(data.get("medium", {}), ("medium",), ("eta", "T"))
        medium_eta = self.eta(medium.get("eta", 1.0), ("medium", "eta"))
        medium_T = self.colour(medium.get("T", 1.0), ("medium", "T"))

        lights = self.lights(data.get("lights", []))
        materials = self.materials(data.get("materials", {}))
        objects = self.objects(data.get("objects", []), materials)
        self.read_images()

        try:
            return make_scene(
                cameras=cameras, materials=materials, objects=objects, lights=lights,
                ambient=ambient, background=background, medium_eta=medium_eta,
                medium_T=medium_T, depth=depth, spp=spp,
                n_channels=self.C if self.C is not None else 3, wavelengths=wavelengths,
            )
        except SceneError as err:  # checked above; kept so nothing escapes unnamed
            raise SceneError(f"{self.filename}: {err}") from None

    def cameras(self, data: Mapping[str, Any]) -> list:
        if "camera" in data and "cameras" in data:
            raise self.error(("cameras",), "give either one [camera] table or "
                                           "[[cameras]] entries, not both")
        if "camera" in data:
            return [self.camera(data["camera"], ("camera",), "default")]
        if "cameras" not in data:
            raise self.error((), "the scene has no camera: expected a [camera] table "
                                 "or [[cameras]] entries with a unique name each")
        entries = data["cameras"]
        if not _is_list(entries) or not entries:
            raise self.error(("cameras",), f"expected one or more [[cameras]] tables, "
                                           f"got {_describe(entries)}")
        out, seen = [], set()
        for i, entry in enumerate(entries):
            path = ("cameras", i)
            if not isinstance(entry, Mapping):
                raise self.error(path, f"expected a table, got {_describe(entry)}")
            name = self.name(self.required(entry, path, "name", "a unique camera name"),
                             (*path, "name"), "a camera name", digits=False)
            if name in seen:
                raise self.error((*path, "name"), f"camera name {name!r} is used twice; "
                                                  "expected a unique name")
            seen.add(name)
            out.append(self.camera(entry, path, name, allow_name=True))
        return out

    def camera(self, value: Any, path: Path_, name: str, *, allow_name: bool = False):
        keys = (*_CAMERA_KEYS, "name") if allow_name else _CAMERA_KEYS
        cam = self.table(value, path, keys)
        eye = self.vector(self.required(cam, path, "eye", "a list of 3 numbers"),
                          (*path, "eye"))
        look_at = self.vector(self.required(cam, path, "look_at", "a list of 3 numbers"),
                              (*path, "look_at"))
        up = self.vector(cam.get("up", [0.0, 1.0, 0.0]), (*path, "up"))
        fov = self.number(self.required(cam, path, "fov", "the vertical field of view"),
                          (*path, "fov"), values.FOV)
        width = self.integer(self.required(cam, path, "width", "an integer >= 1"),
                             (*path, "width"), low=1)
        height = self.integer(self.required(cam, path, "height", "an integer >= 1"),
                              (*path, "height"), low=1)
        with np.errstate(over="ignore"):  # an overflow is reported below, by name
            forward = np.subtract(look_at, eye, dtype=self.dtype)
        if not np.any(forward):
            raise self.error((*path, "look_at"), "equals eye: expected a point the camera "
                                                 "looks at, away from eye")
        if not np.all(np.isfinite(forward)):
            raise self.error((*path, "look_at"), f"is too far from eye for {self.dtype.name}")
        if not np.any(up) or _sine(forward, up) <= 1e-6:
            raise self.error((*path, "up"), f"{up} is parallel to the view direction "
                                            "(look_at - eye): expected a direction across it")
        return make_camera(eye, look_at, fov, width, height, up=up, name=name)

    def lights(self, entries: Any) -> list[dict[str, Any]]:
        if not _is_list(entries):
            raise self.error(("lights",), f"expected [[lights]] tables, got "
                                          f"{_describe(entries)}")
        out = []
        for i, entry in enumerate(entries):
            path = ("lights", i)
            light = self.table(entry, path, ("position", "color"))
            position = self.vector(
                self.required(light, path, "position", "a list (x, y, z, w) with w 0 or 1"),
                (*path, "position"), length=4,
            )
            if position[3] not in (0.0, 1.0):
                raise self.error((*path, "position"), f"w = {position[3]}: expected w = 1 "
                                 "(a point light) or w = 0 (a directional light)")
            if position[3] == 0.0 and not any(position[:3]):
                raise self.error((*path, "position"), "a directional light (w = 0) needs "
                                                      "a non-zero direction (x, y, z)")
            color = self.colour(light.get("color", 1.0), (*path, "color"))
            out.append(dict(position=position, color=color))
        return out

    def materials(self, value: Any) -> dict[str, dict[str, Any]]:
        if not isinstance(value, Mapping):
            raise self.error(("materials",), f"expected [materials.NAME] tables, got "
                                             f"{_describe(value)}")
        out = {}
        for name, spec in value.items():
            path: Path_ = ("materials", name)
            self.name(name, path, "a material name")
            spec = self.table(spec, path, (*MATERIAL_FIELDS, "fresnel", "kappa"))
            mat: dict[str, Any] = {}
            for f in ("k_dr", "k_sr", "k_st"):
                if f in spec:
                    mat[f] = self.number(spec[f], (*path, f), values.COEFFICIENT)
            for f in ("n", "n_t"):
                if f in spec:
                    mat[f] = self.number(spec[f], (*path, f), values.EXPONENT)
            if "eta" in spec and spec.get("fresnel") == "conductor":
                value = spec["eta"]
                mat["eta"] = value if isinstance(value, str) else self.colour(value,
                                                                              (*path, "eta"))
            elif "eta" in spec:
                mat["eta"] = self.material_eta(spec["eta"], (*path, "eta"))
            if "kappa" in spec:
                mat["kappa"] = self.colour(spec["kappa"], (*path, "kappa"))
            if "F_dr" in spec:
                mat["F_dr"] = self.f_dr(spec["F_dr"], (*path, "F_dr"))
            for f in ("F_sr", "F_st"):
                if f in spec:
                    mat[f] = (self.image(spec[f], (*path, f)) if isinstance(spec[f], Mapping)
                              else self.colour(spec[f], (*path, f)))
            if "T" in spec:
                mat["T"] = self.colour(spec["T"], (*path, "T"))
            if "fresnel" in spec:
                mode = spec["fresnel"]
                if mode not in FRESNEL_MODES:
                    raise self.error((*path, "fresnel"), f"unknown fresnel mode "
                                     f"{_describe(mode)} (expected one of: "
                                     f"{', '.join(map(repr, FRESNEL_MODES))})")
                mat["fresnel"] = mode
            out[name] = mat
        return out

    def f_dr(self, value: Any, path: Path_) -> Any:
        if not isinstance(value, Mapping):
            return self.colour(value, path)
        if "image" in value:
            return self.image(value, path)
        table = self.table(value, path, ("checker", "image", "size"))
        checker_path = (*path, "checker")
        checker = self.table(self.required(table, path, "checker", "{ colors, size }"),
                             checker_path, ("colors", "size", "filter"))
        colors = self.required(checker, checker_path, "colors", "a list of two colours")
        if not _is_list(colors) or len(colors) != 2:
            raise self.error((*checker_path, "colors"),
                             f"expected a list of two colours, got {_describe(colors)}")
        colors = [self.colour(c, (*checker_path, "colors", i)) for i, c in enumerate(colors)]
        size = self.number(self.required(checker, checker_path, "size", "a cell size > 0"),
                           (*checker_path, "size"), values.POSITIVE)
        mode = checker.get("filter", "box")
        if mode not in CHECKER_FILTERS:
            raise self.error((*checker_path, "filter"), f"unknown filter {_describe(mode)} "
                                                        "(expected 'box' or 'none')")
        return {"checker": {"colors": colors, "size": size, "filter": mode}}

    def image_path(self, value: Any, path: Path_) -> Path:
        if not isinstance(value, str) or not value:
            raise self.error(path, f"expected the path of an image file (PNG, JPEG, EXR or "
                                   f"NPY), got {_describe(value)}")
        file = Path(value)
        # absolute and normalised: the scene names its images the same way wherever
        # the file that refers to them lies (a saved copy elsewhere included)
        return Path(os.path.abspath(file if self.folder is None else self.folder / file))

    def image(self, value: Any, path: Path_) -> dict[str, Any]:
        """An image texture ``{ image = FILE, size = [su, sv] }``, read later."""
        table = self.table(value, path, ("image", "size"))
        file = self.image_path(self.required(table, path, "image", "an image file"),
                               (*path, "image"))
        size = table.get("size", 1.0)
        if _is_list(size):
            if len(size) != 2:
                raise self.error((*path, "size"), f"expected a number > 0 or a list of two "
                                                  f"(su, sv), got {_describe(size)}")
            size = [self.number(v, (*path, "size", i), values.POSITIVE)
                    for i, v in enumerate(size)]
        else:
            size = self.number(size, (*path, "size"), values.POSITIVE)
        spec = {"image": file, "size": size}
        self.images.append((spec, path))
        return spec

    def environment(self, value: Any, path: Path_) -> dict[str, Any]:
        """An environment map ``{ image = FILE, rotate = degrees }``, read later."""
        table = self.table(value, path, ("image", "rotate"))
        file = self.image_path(self.required(table, path, "image", "an image file"),
                               (*path, "image"))
        rotate = self.number(table.get("rotate", 0.0), (*path, "rotate"), values.COORDINATE)
        spec = {"image": file, "rotate": rotate}
        self.images.append((spec, path))
        return spec

    def read_images(self) -> None:
        """Read every image texture and environment map, now that the scene's colour
        length is known; a refusal names the key and line of its ``image``."""
        from .textures import read_texture  # image decoding: loaded only where used

        C = self.C if self.C is not None else 3
        for spec, path in self.images:
            where = self.error((*path, "image"), "").args[0].rstrip(": ")
            spec["file"] = os.fspath(spec["image"])
            spec["image"] = read_texture(spec["image"], C, where)

    def objects(self, entries: Any, materials: Mapping[str, Any]) -> list[dict[str, Any]]:
        if not _is_list(entries):
            raise self.error(("objects",), f"expected [[objects]] tables, got "
                                           f"{_describe(entries)}")
        known = ", ".join(materials) or "none defined"
        out = []
        for i, entry in enumerate(entries):
            path = ("objects", i)
            if not isinstance(entry, Mapping):
                raise self.error(path, f"expected a table, got {_describe(entry)}")
            kind = self.required(entry, path, "type", "'sphere', 'plane' or 'mesh'")
            if not isinstance(kind, str) or kind not in OBJECT_FIELDS:
                raise self.error((*path, "type"), f"unknown object type {_describe(kind)} "
                                                  "(expected 'sphere', 'plane' or 'mesh')")
            self.table(entry, path, ("type", "material", *OBJECT_FIELDS[kind]))
            if kind == "mesh":
                out.append(self.mesh(entry, path, materials, known))
                continue
            material = self.required(entry, path, "material",
                                     f"the name of a [materials.NAME] table (known: {known})")
            if not isinstance(material, str) or material not in materials:
                raise self.error((*path, "material"), f"unknown material "
                                 f"{_describe(material)} (known: {known})")
            obj: dict[str, Any] = dict(type=kind, material=material)
            if kind == "sphere":
                obj["center"] = self.vector(self.required(entry, path, "center",
                                                          "a list of 3 numbers"),
                                            (*path, "center"))
                obj["radius"] = self.number(self.required(entry, path, "radius",
                                                          "a number > 0"),
                                            (*path, "radius"), values.LENGTH)
            else:
                obj["point"] = self.vector(self.required(entry, path, "point",
                                                         "a list of 3 numbers"),
                                           (*path, "point"))
                normal = self.vector(self.required(entry, path, "normal",
                                                   "a non-zero list of 3 numbers"),
                                     (*path, "normal"))
                if not any(normal):
                    raise self.error((*path, "normal"), "is zero: expected a non-zero "
                                                        "direction (the plane's outside)")
                obj["normal"] = normal
                if "u_axis" in entry:
                    u_axis = self.vector(entry["u_axis"], (*path, "u_axis"))
                    if not u_axis_is_valid(normal, u_axis):
                        raise self.error((*path, "u_axis"), f"{u_axis} is zero or parallel "
                                         "to the normal: expected a direction along the "
                                         "plane (its normal part is dropped)")
                    obj["u_axis"] = u_axis
            out.append(obj)
        return out


    def mesh(self, entry: Mapping[str, Any], path: Path_, materials: Mapping[str, Any],
             known: str) -> dict[str, Any]:
        """A ``type = "mesh"`` object: its OBJ file (relative to the scene's folder) and
        placement; ``material`` may be left to the file's ``usemtl`` names."""
        file = self.required(entry, path, "file", "the path of an OBJ file")
        if not isinstance(file, str) or not file:
            raise self.error((*path, "file"), f"expected the path of an OBJ file, got "
                                              f"{_describe(file)}")
        file = Path(os.path.abspath(Path(file) if self.folder is None else self.folder / file))
        obj: dict[str, Any] = dict(type="mesh", file=file)
        if "material" in entry:
            material = entry["material"]
            if not isinstance(material, str) or material not in materials:
                raise self.error((*path, "material"), f"unknown material "
                                 f"{_describe(material)} (known: {known})")
            obj["material"] = material
        for key in ("translate", "rotate"):
            if key in entry:
                obj[key] = self.vector(entry[key], (*path, key))
        if "scale" in entry:
            scale = entry["scale"]
            scale = (self.vector(scale, (*path, "scale")) if _is_list(scale)
                     else [self.number(scale, (*path, "scale"), values.LENGTH)] * 3)
            if not all(scale):
                raise self.error((*path, "scale"), f"{scale} has a zero factor: expected "
                                                   "non-zero scale factors")
            obj["scale"] = scale
        if "smooth" in entry:
            if not isinstance(entry["smooth"], bool):
                raise self.error((*path, "smooth"), f"expected true or false, got "
                                                    f"{_describe(entry['smooth'])}")
            obj["smooth"] = entry["smooth"]
        return obj


def _sine(a: Any, b: Any) -> float:
    """|sin| of the angle between two non-zero vectors, without overflow."""
    a = np.asarray(a, dtype=np.float64) / np.max(np.abs(a))
    b = np.asarray(b, dtype=np.float64) / np.max(np.abs(b))
    return float(np.linalg.norm(np.cross(a, b)) / (np.linalg.norm(a) * np.linalg.norm(b)))


__all__ = ["ETA_NAMES", "MAX_SCENE_BYTES", "load_scene", "loads_scene"]
