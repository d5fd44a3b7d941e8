"""``diffhall fit`` and ``diffhall demo`` (docs/cli.md), registered as the
``diffhall.commands`` entry points ``fit`` and ``demo`` (pyproject.toml), which
``diffhall.cli`` finds.

Bad input raises :class:`diffhall.InputError` (``diffhall.cli.main`` turns it into a
one-line message and exit status 2). Outputs are checked before the fit starts and
written atomically after it, so a failed run leaves no partial file.
"""

from __future__ import annotations

import argparse
import sys
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

import diffhall as dh
from diffhall.cli_args import INT32_MAX, add_distributed_arguments, add_force_argument

from ._solvers import SOLVERS

# Only what defines the options is imported here: `diffhall --help` loads this module to
# list its commands, so numpy, JAX, optimistix and the fit come in the commands' bodies.
if TYPE_CHECKING:
    import numpy as np


def fit(*args, **kwargs):
    """:func:`fitting.fit`, imported when a fit runs."""
    from ._fit import fit as fit_

    return fit_(*args, **kwargs)

_FIT_DESCRIPTION = """\
Fit scene parameters to target images.

SCENE.toml holds the starting guess. Each --target is IMAGE (for the scene's first
camera) or CAMERA=IMAGE; several views are fitted jointly. Each --free names a
parameter path: materials.NAME.FIELD (k_dr, k_sr, k_st, n, n_t, eta, F_dr, F_sr,
F_st, T), lights.I.color, ambient.color, medium.T, ... A colour path frees all its
channels. Where both a k and its F colour are freed, only their product is
determined: it is reported with max(F) = 1. Parameters the images do not determine
are named and held at their start values.
"""

_FIT_EPILOG = """\
examples:
  diffhall fit start.toml --target photo.exr --free materials.red.k_dr materials.red.n -o fit.json
  diffhall fit start.toml --target front=a.png side=b.png --free materials.glass.eta \\
      -o fit.json --save-scene fitted.toml --plot fit.png
"""

_DEMO_DESCRIPTION = """\
Render the bundled example scene, perturb its materials, fit them back, and print
the true, start and fitted values side by side. Images, the plot, RESULT.json and
the fitted scene go into a folder (default ./diffhall-demo).
"""


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    if value > INT32_MAX:  # the solver counts steps in 32 bits
        raise argparse.ArgumentTypeError(f"expected an integer from 1 to {INT32_MAX}, "
                                         f"got {value}")
    return value


def add_commands(subparsers) -> None:
    """Add ``fit`` and ``demo`` to an argparse subparsers object."""
    add_fit_command(subparsers)
    add_demo_command(subparsers)


def add_fit_command(subparsers) -> None:
    """Add ``fit`` to an argparse subparsers object (entry point ``fit``)."""
    p = subparsers.add_parser(
        "fit", help="fit scene parameters to target images",
        description=_FIT_DESCRIPTION, epilog=_FIT_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scene", metavar="SCENE.toml", help="the scene file: the starting guess")
    p.add_argument("--target", metavar="[CAMERA=]IMAGE", nargs="+", action="extend",
                   required=True, help="target image(s): .png, .exr or .npy")
    p.add_argument("--free", metavar="PATH", nargs="+", action="extend", required=True,
                   help="parameter path(s) to fit")
    p.add_argument("-o", "--output", metavar="RESULT.json", required=True,
                   help="where to write the result (JSON)")
    p.add_argument("--solver", choices=SOLVERS, default="levenberg-marquardt",
                   help="the optimistix solver (default: levenberg-marquardt)")
    p.add_argument("--max-steps", metavar="N", type=_positive_int, default=100,
                   help="most solver steps (default: 100)")
    p.add_argument("--save-scene", metavar="FITTED.toml", help="write the fitted scene file")
    p.add_argument("--plot", metavar="FIT.png",
                   help="write a figure: target, fit, |difference|, loss per step")
    add_force_argument(p)
    _add_camera_arguments(p)
    add_distributed_arguments(p)
    p.set_defaults(func=fit_command)


def _add_camera_arguments(p) -> None:
    """``diffhall fit``'s camera options (docs/photographs.md)."""
    g = p.add_argument_group("camera images (docs/photographs.md)")
    g.add_argument("--exposure", action="store_true", help="fit a gain per target view")
    g.add_argument("--white-balance", action="store_true",
                   help="fit a gain per view and channel (the middle channel's is 1)")
    g.add_argument("--response", metavar="linear|srgb|gamma:G",
                   help="the camera's curve, applied to the render before it is compared "
                        "with the stored values (default: srgb for PNG, linear for EXR/NPY)")
    g.add_argument("--mask", metavar="[CAMERA=]MASK.png", nargs="+", action="extend",
                   default=[], help="fit only the mask's nonzero pixels")
    g.add_argument("--loss", metavar="l2|huber:D|cauchy:D", default="l2",
                   help="the loss on each residual (default: l2)")


def add_demo_command(subparsers) -> None:
    """Add ``demo`` to an argparse subparsers object (entry point ``demo``)."""
    d = subparsers.add_parser(
        "demo", help="fit the bundled example scene back from its own renders",
        description=_DEMO_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    d.add_argument("--output-dir", metavar="FOLDER", default="diffhall-demo",
                   help="where to write the demo's files (default: ./diffhall-demo)")
    d.set_defaults(func=demo_command)


def _targets(scene: dh.Scene, specs: list[str]) -> dict[str, np.ndarray]:
    """Camera name -> loaded image, from ``[CAMERA=]IMAGE`` arguments."""
    from diffhall import limits

    names = [c.name for c in scene.cameras]
    out: dict[str, np.ndarray] = {}
    unnamed = 0
    for spec in specs:
        camera, sep, image = spec.partition("=")
        if not sep or camera not in names:
            if sep and not Path(spec).exists():
                raise dh.InputError(
                    f"--target {spec}: the scene has no camera {camera!r} "
                    f"(known: {', '.join(names)})")
            camera, image = names[0], spec
            unnamed += 1
        if unnamed > 1:
            raise dh.InputError(
                f"--target {spec}: several targets need CAMERA=IMAGE for each "
                f"(cameras: {', '.join(names)})")
        if camera in out:
            raise dh.InputError(f"--target {spec}: camera {camera!r} has two targets")
        cam = scene.cameras[names.index(camera)]
        # the header's size is checked before decoding; InputError naming the file
        img = dh.load_image(image, expected_shape=(cam.height, cam.width))
        limits.check_target_values(img, f"--target {spec}")
        expected = (cam.height, cam.width, scene.n_channels)
        if img.shape != expected:
            raise dh.InputError(
                f"--target {spec}: the image is {img.shape[1]}x{img.shape[0]} with "
                f"{img.shape[2]} channel(s); camera {camera!r} needs {cam.width}x{cam.height} "
                f"with {scene.n_channels}")
        out[camera] = img
    return out


def _inputs(args: argparse.Namespace) -> list[tuple[str, str]]:
    """The files a fit reads, as (what, path), for :func:`diffhall.outputs.check_outputs`:
    a ``CAMERA=IMAGE`` target counts both ways (the whole text may be a file name)."""
    out = [("the scene file", args.scene)]
    for spec in args.target:
        out += [(f"the target {spec}", p) for p in {spec, spec.partition("=")[2]} if p]
    return out


def _print_result(result) -> None:
    print(result.summary())


def fit_command(args: argparse.Namespace) -> int:
    """``diffhall fit``: load, check every input and output, fit, write the outputs."""
    from diffhall import limits, sharding
    from diffhall.outputs import check_outputs, together, write_text

    from . import _targets as camera_images

    # every output against every input and each other, before any work
    output, save_scene, plot = check_outputs(
        [("-o", args.output), ("--save-scene", args.save_scene), ("--plot", args.plot)],
        _inputs(args))
    if plot is not None and plot.suffix.lower() not in (".png", ".pdf", ".svg"):
        raise dh.InputError(f"--plot {plot}: expected a .png, .pdf or .svg file name")
    mesh = sharding.mesh_from_arguments(args)  # joins other processes before any JAX work
    scene = dh.load_scene(args.scene)
    for path in args.free:
        try:
            scene.get(path)
        except dh.SceneError as err:
            raise dh.SceneError(f"--free {path}: {err}") from None
    limits.check_fit(scene, len(args.target), args.free, force=args.force)
    targets = _targets(scene, args.target)
    stored = camera_images.from_arguments(scene, args)  # --response, --mask, --loss, ...
    result = fit(scene, stored.pop("targets"), args.free, solver=args.solver,
                 max_steps=args.max_steps, mesh=mesh, **stored)
    if not sharding.is_writer():
        return 0
    limits.check_fit_result(result)
    _print_result(result)
    with together():  # all of the outputs, or none
        write_text(output, result.to_json())
        if save_scene is not None:
            dh.save_scene(result.scene, save_scene)
        if plot is not None:
            from .plot import plot_fit

            plot_fit(result, targets, plot)
    if not result.converged:
        print(f"warning: the fit did not converge: {result.message}", file=sys.stderr)
    return 0


# ---------------------------------------------------------------------------- demo

DEMO_FREE = [
    "materials.plastic.k_dr", "materials.plastic.F_dr", "materials.plastic.k_sr",
    "materials.plastic.n", "materials.metal.k_sr", "materials.metal.F_sr",
]
"""What the demo fits: both a k and its F for the plastic's diffuse colour and the
metal's reflection, so the result shows the gauge max(F) = 1."""

_DEMO_FACTORS = {"k_dr": 0.7, "k_sr": 1.2, "n": 1.5, "F_dr": [1.1, 1.6, 1.4],
                 "F_sr": [0.8, 1.1, 1.3]}


def demo_scene() -> dh.Scene:
    """The bundled example scene (diffhall/data/demo.toml)."""
    text = resources.files("diffhall").joinpath("data/demo.toml").read_text("utf-8")
    return dh.loads_scene(text, filename="demo.toml")


def _perturbed(scene: dh.Scene) -> dh.Scene:
    import numpy as np

    for path in DEMO_FREE:
        field = path.split(".")[-1]
        value = np.asarray(scene.get(path)) * np.asarray(_DEMO_FACTORS[field])
        if field.startswith("k_"):
            value = np.minimum(value, 0.95)
        scene = scene.set(path, value)
    return scene


def demo_command(args: argparse.Namespace) -> int:
    """``diffhall demo``."""
    import numpy as np

    from diffhall.outputs import check_output, together, write_text

    from ._result import format_value

    folder = Path(args.output_dir)
    if folder.exists() and not folder.is_dir():
        raise dh.InputError(f"--output-dir {folder}: exists and is not a folder")
    # a folder that can take the files, or be made (in its first existing parent):
    # checked before the work
    made = folder
    while not made.parent.exists() and made.parent != made:
        made = made.parent
    check_output(folder / "result.json" if folder.is_dir() else made, "--output-dir")
    truth = demo_scene()
    start = _perturbed(truth)
    target = np.asarray(dh.render(truth))
    print(f"diffhall demo: fitting {len(DEMO_FREE)} material parameters of demo.toml "
          f"back from its own {truth.cameras[0].width}x{truth.cameras[0].height} render")
    result = fit(start, target, DEMO_FREE)
    folder.mkdir(parents=True, exist_ok=True)

    true_values = {p: np.asarray(truth.get(p), dtype=float) for p in DEMO_FREE}
    for k, F in (("k_dr", "F_dr"), ("k_sr", "F_sr")):
        for m in ("plastic", "metal"):
            kp, Fp = f"materials.{m}.{k}", f"materials.{m}.{F}"
            if kp in true_values and Fp in true_values:
                product = true_values[kp] * true_values[Fp]
                true_values[kp] = np.asarray(product.max())
                true_values[Fp] = product / product.max()
    width = max(len(p) for p in DEMO_FREE)
    print(f"\n{'parameter':<{width}}  {'true':<24}  {'start':<24}  fitted ± std_err")
    for path in DEMO_FREE:
        print(f"{path:<{width}}  {format_value(true_values[path].tolist()):<24}  "
              f"{format_value(result.start[path]):<24}  {format_value(result.params[path])} "
              f"± {format_value(result.std_err[path])}")
    print("(true values of a k and its F are shown in the fit's gauge, max(F) = 1)")
    for note in result.notes:
        print(f"note: {note}")
    print(f"{result.solver}: {result.steps} steps, loss {result.loss:.3g}, "
          f"{'converged' if result.converged else 'not converged'}")

    from .plot import plot_fit

    with together():
        dh.save_image(folder / "target.png", target)
        dh.save_image(folder / "start.png", np.asarray(dh.render(start)))
        dh.save_image(folder / "fitted.png", np.asarray(dh.render(result.scene)))
        plot_fit(result, target, folder / "fit.png")
        write_text(folder / "result.json", result.to_json())
        dh.save_scene(result.scene, folder / "fitted.toml")
    print(f"\nwrote target.png, start.png, fitted.png, fit.png, result.json and "
          f"fitted.toml to {folder}/")
    return 0
