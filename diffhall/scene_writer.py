"""Scene files written (docs/scene_file.md): a :class:`~diffhall.Scene` out as TOML text
that :func:`diffhall.loads_scene` reads back to the same scene, every float exactly."""

from __future__ import annotations

import json
import os
import re
from typing import Any

import numpy as np

from .outputs import atomic_write
from .scene import MATERIAL_COLOURS, MATERIAL_SCALARS, Scene, SceneError
from .scene_reader import loads_scene


def dumps_scene(scene: Scene) -> str:
    """The TOML text of ``scene``; :func:`~diffhall.loads_scene` reads it back to the
    same scene."""
    return _write_toml(scene)


def save_scene(scene: Scene, path: str | os.PathLike) -> None:
    """Write ``scene`` as a TOML file that :func:`~diffhall.load_scene` reads back to the
    same scene.

    The text is checked by loading it before anything is written (a scene whose
    values a file may not hold, e.g. k_dr = 1.2 after an unconstrained edit, is
    refused with :class:`~diffhall.SceneError`); the file is written whole or not at all.
    """
    text = dumps_scene(scene)
    try:
        loads_scene(text, filename=str(path))
    except SceneError as err:
        raise SceneError(f"not saving {path}: {err}") from None
    atomic_write(path, text.encode("utf-8"))


_BARE_KEY = re.compile(r"^[A-Za-z0-9_\-]+$")


def _string(text: str) -> str:
    # a JSON string is a valid TOML basic string (same escapes, \\uXXXX included)
    return json.dumps(text, ensure_ascii=False)


def _key(name: str) -> str:
    return name if _BARE_KEY.match(name) else _string(name)


def _float(x: Any) -> str:
    """The shortest decimal that reads back to exactly ``x`` in ``x``'s own dtype."""
    x = np.asarray(x)
    text = str(x[()])
    if np.asarray(float(text), dtype=x.dtype) != x:  # never seen; kept as a guarantee
        text = repr(float(x))
    if not any(c in text for c in ".eEn"):
        text += ".0"
    return text


def _floats(values: Any) -> str:
    values = np.asarray(values)
    if values.ndim == 0:
        return _float(values)
    return "[" + ", ".join(_floats(v) for v in values) + "]"


def _write_toml(scene: Scene) -> str:
    out = ["# diffhall scene (docs/scene_file.md), written by diffhall.save_scene", ""]
    out += ["[render]", f"depth = {scene.depth}", f"spp = {scene.spp}",
            f"background = {_floats(scene.background)}", ""]
    single = len(scene.cameras) == 1 and scene.cameras[0].name == "default"
    for cam in scene.cameras:
        out.append("[camera]" if single else "[[cameras]]")
        if not single:
            out.append(f"name = {_string(cam.name)}")
        out += [f"eye = {_floats(cam.eye)}", f"look_at = {_floats(cam.look_at)}",
                f"up = {_floats(cam.up)}", f"fov = {_float(cam.fov)}",
                f"width = {cam.width}", f"height = {cam.height}", ""]
    out += ["[ambient]", f"color = {_floats(scene.ambient)}", ""]
    out += ["[medium]", f"eta = {_float(scene.medium.eta)}",
            f"T = {_floats(scene.medium.T)}", ""]
    for position, color in zip(np.asarray(scene.lights.position),
                               np.asarray(scene.lights.color), strict=True):
        out += ["[[lights]]", f"position = {_floats(position)}",
                f"color = {_floats(color)}", ""]
    m = scene.materials
    for i, name in enumerate(m.names):
        out.append(f"[materials.{_key(name)}]")
        for f in MATERIAL_SCALARS:
            out.append(f"{f} = {_float(getattr(m, f)[i])}")
        if m.checker[i]:
            out.append(f"F_dr = {{ checker = {{ colors = {_floats(m.F_dr[i])}, "
                       f"size = {_float(m.checker_size[i])} }} }}")
        else:
            out.append(f"F_dr = {_floats(m.F_dr[i, 0])}")
        for f in MATERIAL_COLOURS[1:]:
            out.append(f"{f} = {_floats(getattr(m, f)[i])}")
        out += [f"fresnel = \"{'dielectric' if m.dielectric[i] else 'constant'}\"", ""]
    for kind, k in scene.objects:
        out += ["[[objects]]", f'type = "{kind}"']
        if kind == "sphere":
            out += [f"center = {_floats(scene.spheres.center[k])}",
                    f"radius = {_float(scene.spheres.radius[k])}",
                    f"material = {_string(m.names[scene.spheres.material[k]])}"]
        else:
            out += [f"point = {_floats(scene.planes.point[k])}",
                    f"normal = {_floats(scene.planes.normal[k])}",
                    f"material = {_string(m.names[scene.planes.material[k]])}"]
        out.append("")
    return "\n".join(out)




__all__ = ["dumps_scene", "save_scene"]
