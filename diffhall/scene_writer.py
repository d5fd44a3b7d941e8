"""Scene files written (docs/scene_file.md): a :class:`~diffhall.Scene` out as TOML text
that :func:`diffhall.loads_scene` reads back to the same scene, every float exactly."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from .outputs import atomic_path, atomic_write, together
from .scene import IMAGE_FIELDS, MATERIAL_COLOURS, MATERIAL_SCALARS, Scene, SceneError
from .scene_reader import loads_scene


def dumps_scene(scene: Scene) -> str:
    """The TOML text of ``scene``; :func:`~diffhall.loads_scene` reads it back to the
    same scene. Image textures and environment maps are referred to by the files they
    were read from (absolute paths); one whose texels are not that file's (fitted, or
    made in Python) is refused: :func:`save_scene` writes those to files of their own."""
    return _write_toml(scene, _image_files(scene, None))


def _eta_law(m, i: int) -> str:
    """Material i's eta written as its law (diffhall.dispersion)."""
    law = m.law(i)
    if law == "colour":
        return _floats(m.eta_channels[i])
    if law == "abbe":
        return f"{{ n_d = {_float(m.n_d[i])}, abbe = {_float(m.abbe[i])} }}"
    return (f"{{ sellmeier = {{ B = {_floats(m.sellmeier_B[i])}, "
            f"C = {_floats(m.sellmeier_C[i])} }} }}")


def save_scene(scene: Scene, path: str | os.PathLike) -> None:
    """Write ``scene`` as a TOML file that :func:`~diffhall.load_scene` reads back to the
    same scene.

    The text is checked by loading it before anything is written (a scene whose
    values a file may not hold, e.g. k_dr = 1.2 after an unconstrained edit, is
    refused with :class:`~diffhall.SceneError`); the file is written whole or not at all.
    """
    path = Path(path)
    files = _image_files(scene, path)
    text = _write_toml(scene, {k: name for k, (name, _) in files.items()})
    new_images = {k: (name, texels) for k, (name, texels) in files.items()
                  if texels is not None}
    try:
        _check_readable(scene, path, files)
    except SceneError as err:
        raise SceneError(f"not saving {path}: {err}") from None
    with together():
        for name, texels in new_images.values():
            with atomic_path(path.parent / name) as tmp:
                with open(tmp, "wb") as f:
                    np.save(f, texels)
        atomic_write(path, text.encode("utf-8"))


def _check_readable(scene: Scene, path: Path, files: dict[Any, Any]) -> None:
    """Load the text :func:`save_scene` writes at ``path`` as it would be loaded, with
    its images' absolute paths and its new images read from a temporary folder."""
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        where = {}
        for key, (name, texels) in files.items():
            if texels is None:
                where[key] = os.path.abspath(path.parent / name)
            else:
                where[key] = os.path.join(folder, name)
                np.save(where[key], texels)
        loads_scene(_write_toml(scene, where), filename=str(path))


def _images(scene: Scene) -> dict[Any, Any]:
    """Each image of the scene, ``{texture index or "environment": (texels, file)}``."""
    out: dict[Any, Any] = {k: (t.texels, t.file) for k, t in enumerate(scene.textures)}
    if scene.environment is not None:
        out["environment"] = (scene.environment.texels, scene.environment.file)
    return out


def _image_files(scene: Scene, path: Path | None) -> dict[Any, Any]:
    """What the file names each image: its own file where its texels are that file's;
    else (only with a scene ``path``) a new NPY file beside it, ``(name, texels)``
    then. Without ``path``: ``{key: absolute file}``."""
    from .textures import read_texture  # image decoding: loaded only where used

    out: dict[Any, Any] = {}
    for key, (texels, file) in _images(scene).items():
        texels = np.asarray(texels)
        same = False
        if file:
            try:
                same = np.array_equal(read_texture(file, texels.shape[-1], file)
                                      .astype(texels.dtype), texels)
            except SceneError:
                same = False
        if same:
            where = os.path.abspath(file)
            out[key] = where if path is None else (
                os.path.relpath(where, os.path.abspath(path.parent)), None)
        elif path is None:
            raise SceneError(f"{'render.background' if key == 'environment' else 'a texture'}"
                             ": its texels are not those of a file; save_scene writes them "
                             "to a file of their own")
        else:
            label = "environment" if key == "environment" else f"texture{key}"
            out[key] = (f"{path.stem}.{label}.npy", texels)
    return out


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


def _write_toml(scene: Scene, files: dict[Any, str]) -> str:
    """The scene's TOML text, each image referred to by ``files[key]`` (see
    :func:`_images` for the keys)."""
    if scene.environment is not None:
        background = (f"{{ image = {_string(files['environment'])}, "
                      f"rotate = {_float(scene.environment.rotate)} }}")
    else:
        background = _floats(scene.background)
    out = ["# diffhall scene (docs/scene_file.md), written by diffhall.save_scene", ""]
    out += ["[render]", f"depth = {scene.depth}", f"spp = {scene.spp}",
            f"background = {background}"]
    if scene.wavelengths is not None:
        out.append(f"wavelengths = {_floats(scene.wavelengths)}")
    out.append("")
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
        conductor = m.fresnel(i) == "conductor"
        for f in MATERIAL_SCALARS:
            if f == "eta" and conductor:  # a colour, with kappa
                out += [f"eta = {_floats(m.eta_channels[i])}", f"kappa = {_floats(m.kappa[i])}"]
                continue
            if f == "eta" and m.law(i) != "scalar":
                out.append(f"eta = {_eta_law(m, i)}")
                continue
            out.append(f"{f} = {_float(getattr(m, f)[i])}")
        def image(field):
            k = m.image(field, i)
            size = _floats(scene.textures[k].size)
            return f"{field} = {{ image = {_string(files[k])}, size = {size} }}"

        if m.checker[i]:
            mode = "box" if m.checker_box[i] else "none"
            out.append(f"F_dr = {{ checker = {{ colors = {_floats(m.F_dr[i])}, "
                       f"size = {_float(m.checker_size[i])}, filter = \"{mode}\" }} }}")
        elif m.image("F_dr", i) >= 0:
            out.append(image("F_dr"))
        else:
            out.append(f"F_dr = {_floats(m.F_dr[i, 0])}")
        for f in MATERIAL_COLOURS[1:]:
            out.append(image(f) if f in IMAGE_FIELDS and m.image(f, i) >= 0
                       else f"{f} = {_floats(getattr(m, f)[i])}")
        out += [f"fresnel = \"{m.fresnel(i)}\"", ""]
    for i, (kind, k) in enumerate(scene.objects):
        out += ["[[objects]]", f'type = "{kind}"']
        if kind == "sphere":
            out += [f"center = {_floats(scene.spheres.center[k])}",
                    f"radius = {_float(scene.spheres.radius[k])}",
                    f"material = {_string(m.names[scene.spheres.material[k]])}"]
        elif kind == "mesh":
            source = dict(scene.triangles.sources[k]) if scene.triangles.sources else {}
            if not source:
                raise SceneError(f"objects.{i}: a mesh given as arrays (make_scene's "
                                 "vertices and faces) has no file to name: write it as an "
                                 "OBJ file and give that")
            tri = scene.triangles
            out += [f"file = {_string(source['file'])}",
                    f"translate = {_floats(tri.translate[k])}",
                    f"scale = {_floats(tri.scale[k])}",
                    f"rotate = {_floats(tri.rotate[k])}",
                    f"smooth = {'true' if source['smooth'] else 'false'}"]
            if source.get("material") is not None:
                out.append(f"material = {_string(source['material'])}")
        else:
            out += [f"point = {_floats(scene.planes.point[k])}",
                    f"normal = {_floats(scene.planes.normal[k])}",
                    f"u_axis = {_floats(scene.planes.u_axis[k])}",
                    f"material = {_string(m.names[scene.planes.material[k]])}"]
        out.append("")
    return "\n".join(out)




__all__ = ["dumps_scene", "save_scene"]
