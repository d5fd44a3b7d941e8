"""Targets as :func:`fitting.fit` compares them: stored values, curves, masks, clipping.

A target is an image array (H, W, C). A float array holds linear values (the
renderer's own images, EXR, NPY): compared as they are, response ``linear`` by
default. An integer array (``uint8`` or ``uint16``, what ``imageio`` reads from a
PNG or JPEG) holds a camera's stored values: divided by 255 or 65535, compared with
the render passed through the response curve (``srgb`` by default), and its clipped
pixels (0 or the largest value in any channel) are left out.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np

import diffhall as dh

from ._camera import Response, Target, clipped_pixels, parse_response
from ._loss import parse_loss

_TOPS = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}


@dataclass(frozen=True)
class Prepared:
    """The targets of a fit, checked: per view its camera, values, curve and counts."""

    cameras: tuple[int, ...]
    names: tuple[str, ...]
    targets: tuple[Target, ...]
    responses: tuple[Response, ...]
    info: dict[str, dict[str, Any]]  # view -> response, pixels fitted, clipped, masked

    @property
    def n_residuals(self) -> int:
        """Residuals that are fitted: fitted pixels times channels."""
        return sum(int(v["pixels"]) * int(v["channels"]) for v in self.info.values())


def _items(value: Any, names: list[str], what: str, scene: dh.Scene) -> dict[str, Any]:
    """A per-view option as view -> value: one value for every view, or a mapping."""
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        return {name: value for name in names}
    out = {}
    for key, item in value.items():
        try:
            name = scene.cameras[scene.camera_index(key)].name
        except dh.SceneError as err:
            raise dh.InputError(f"{what}[{key!r}]: {err}") from None
        if name not in names:
            raise dh.InputError(f"{what}[{key!r}]: camera {name!r} has no target "
                                f"(targets: {', '.join(names)})")
        out[name] = item
    return out


def mask_pixels(mask: Any, shape: tuple[int, int], label: str) -> np.ndarray:
    """(H, W) bool from a mask image: nonzero in any channel = fitted."""
    try:
        array = np.asarray(mask)
        if not (np.issubdtype(array.dtype, np.number) or array.dtype == bool):
            raise TypeError
    except (TypeError, ValueError):
        raise dh.InputError(f"{label}: expected a mask array (H, W) or (H, W, C)") from None
    if array.ndim == 3:
        array = np.any(array != 0, axis=-1)
    if array.shape != tuple(shape):
        got = "x".join(map(str, array.shape[1::-1])) if array.ndim >= 2 else str(array.shape)
        raise dh.InputError(f"{label}: the mask is {got}, the camera's image is "
                            f"{shape[1]}x{shape[0]}")
    return np.asarray(array != 0)


def prepare(
    scene: dh.Scene, targets: Any, *, response: Any = None, masks: Any = None
) -> Prepared:
    """Check the targets, masks and curves of a fit (InputError naming what is wrong)."""
    if isinstance(targets, Mapping):
        items = list(targets.items())
        if not items:
            raise dh.InputError("targets: no target image given")
    else:
        items = [(None, targets)]
    cameras, names, images, tops = [], [], [], []
    for name, image in items:
        index = scene.camera_index(name)  # SceneError naming an unknown camera
        camera = scene.cameras[index]
        label = f"target for camera {camera.name!r}"
        try:
            raw = np.asarray(image)
            top = _TOPS.get(raw.dtype)
            if top is None and np.issubdtype(raw.dtype, np.integer):
                raise dh.InputError(f"{label}: integer images must be uint8 or uint16, "
                                    f"got {raw.dtype}")
            array = raw.astype(float) / (top or 1.0)
        except (TypeError, ValueError):
            raise dh.InputError(f"{label}: expected an image array (H, W, C)") from None
        if array.ndim == 2 and scene.n_channels == 1:
            array = array[:, :, None]
        expected = (camera.height, camera.width, scene.n_channels)
        if array.shape != expected:
            raise dh.InputError(
                f"{label}: expected an image of shape {expected} (height, width, channels "
                f"of the camera and scene), got shape {array.shape}"
            )
        if not np.all(np.isfinite(array)):
            raise dh.InputError(f"{label}: the image has non-finite values (NaN or Inf)")
        if index in cameras:
            raise dh.InputError(f"{label}: given twice")
        cameras.append(index)
        names.append(camera.name)
        images.append(array)
        tops.append(top)

    curves = {k: parse_response(v, f"response[{k!r}]" if isinstance(response, Mapping)
                                else "response")
              for k, v in _items(response, names, "response", scene).items()}
    mask_of = _items(masks, names, "masks", scene)
    dtype = scene.ambient.dtype
    prepared, responses, info = [], [], {}
    for index, name, array, top in zip(cameras, names, images, tops):
        camera = scene.cameras[index]
        curve = curves.get(name, Response("srgb" if top else "linear"))
        fitted = np.ones(array.shape[:2], dtype=bool)
        clipped = clipped_pixels(array, 1.0) if top else np.zeros_like(fitted)
        masked = np.zeros_like(fitted)
        if name in mask_of:
            label = f"masks[{name!r}]" if isinstance(masks, Mapping) else "masks"
            masked = ~mask_pixels(mask_of[name], (camera.height, camera.width), label)
        fitted &= ~clipped & ~masked
        if not fitted.any():
            raise dh.InputError(f"target for camera {name!r}: no pixel left to fit "
                                f"({int(clipped.sum())} clipped, {int(masked.sum())} "
                                "masked out)")
        # cast on the host and put as it is: a cast on the device, or jnp.asarray of a
        # NumPy array, is a program of its own to compile or look up
        prepared.append(Target(jax.device_put(np.asarray(array, dtype)),
                               jax.device_put(np.asarray(fitted[:, :, None], dtype)),
                               curve.as_array(dtype)))
        responses.append(curve)
        info[name] = {"response": curve.label, "pixels": int(fitted.sum()),
                      "clipped": int(clipped.sum()), "masked": int((masked & ~clipped).sum()),
                      "channels": int(array.shape[-1])}
    return Prepared(tuple(cameras), tuple(names), tuple(prepared), tuple(responses), info)


# ---------------------------------------------------------------------- command line


def _split(scene: dh.Scene, spec: str, flag: str) -> tuple[str, str]:
    """(camera name, file) from ``[CAMERA=]FILE``, as ``--target`` reads it."""
    names = [c.name for c in scene.cameras]
    camera, sep, file = spec.partition("=")
    if sep and camera in names:
        return camera, file
    if sep and not Path(spec).exists():
        raise dh.InputError(f"{flag} {spec}: the scene has no camera {camera!r} "
                            f"(known: {', '.join(names)})")
    return names[0], spec


def from_arguments(scene: dh.Scene, args) -> dict[str, Any]:
    """``fitting.fit``'s targets and camera keywords from ``diffhall fit``'s arguments.

    The targets are read as stored (``diffhall.images.load_stored``): PNG and JPEG
    values as integers, so that their curve defaults to srgb and clipping is seen.
    """
    from diffhall.images import load_stored

    response = parse_response(args.response, "--response") if args.response else None
    loss = parse_loss(args.loss, "--loss")
    targets = {}
    for spec in args.target:
        camera, file = _split(scene, spec, "--target")
        values, depth = load_stored(file)
        if depth:
            values = np.round(values * (2**depth - 1)).astype(np.uint8 if depth == 8
                                                              else np.uint16)
        targets[camera] = values
    masks = {}
    for spec in args.mask:
        camera, file = _split(scene, spec, "--mask")
        if camera not in targets:
            raise dh.InputError(f"--mask {spec}: camera {camera!r} has no --target")
        if camera in masks:
            raise dh.InputError(f"--mask {spec}: camera {camera!r} has two masks")
        cam = scene.cameras[scene.camera_index(camera)]
        values, _ = load_stored(file)
        masks[camera] = mask_pixels(values, (cam.height, cam.width), f"--mask {spec}")
    return {"targets": targets, "response": response, "masks": masks or None, "loss": loss,
            "camera": {"exposure": args.exposure, "white_balance": args.white_balance}}
