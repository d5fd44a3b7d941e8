"""The ``diffhall`` command line (docs/cli.md): ``render`` here; other commands
(``fit`` and ``demo``, from the ``fitting`` package) are found through the
``diffhall.commands`` entry points of the installed packages, so that the core
knows nothing of its users.

An entry point is named by its command and names a function that adds the command
to an argparse subparsers object (``fitting.cli:add_fit_command``). Only the
command run is loaded (every one for ``diffhall --help``). Nothing here imports
JAX until a command runs: ``diffhall --help`` stays quick.

Exit status 0 on success, 2 for bad input (a one-line message on stderr, no
traceback), 1 for anything else (also one line).
"""

from __future__ import annotations

import argparse
import atexit
import dataclasses
import importlib.metadata
import math
import os
import sys
import time
import warnings
from collections.abc import Callable, Sequence

from . import process
from .cli_args import add_cache_argument, add_distributed_arguments, add_force_argument

PROG = "diffhall"
_INT32_MAX = 2**31 - 1

COMMANDS_GROUP = "diffhall.commands"
"""The entry-point group other packages register their commands in."""

_DESCRIPTION = """\
A differentiable ray tracer of the Hall illumination model.

Scenes are TOML files (see docs/scene_file.md and the examples in data/scenes/).
Images are written by extension: .png (sRGB, 8-bit), .exr or .npy (linear float32).
"""

_EPILOG = """\
examples:
  diffhall render data/scenes/still_life.toml -o still_life.png
  diffhall render data/scenes/bench.toml -o bench.exr --width 64 --height 64 --depth 1

exit status: 0 success, 2 bad input (message on stderr), 1 any other failure.
run 'diffhall COMMAND --help' for a command's options.
"""

_RENDER_DESCRIPTION = """\
Render a scene file to an image.

The image is linear radiance; .png files are sRGB-encoded and clamped to [0, 1],
.exr and .npy files keep the full range in float32. The output is written whole
or not at all: a failed run leaves an existing file untouched. Options override
the scene file's camera size, samples per pixel and ray-tree depth.
"""

_RENDER_EPILOG = """\
examples:
  diffhall render data/scenes/mirror_checker.toml -o mirror.png
  diffhall render scene.toml -o closeup.exr --camera closeup --spp 4
  diffhall render scene.toml -o preview.png --width 64 --height 48 --depth 1
"""


class _Parser(argparse.ArgumentParser):
    """An argument error on one line of stderr, like every other refusal (the usage is
    in --help)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: {message} (see '{self.prog} --help')\n")


def _at_least(low: int, what: str) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"expected {what}, got {value}")
        if value > _INT32_MAX:  # the renderer's sizes and counts are 32-bit
            raise argparse.ArgumentTypeError(f"expected {what} up to {_INT32_MAX}, got {value}")
        return value

    return parse


def _perfect_square(text: str) -> int:
    value = _at_least(1, "a perfect square >= 1 (1, 4, 9, ...)")(text)
    if math.isqrt(value) ** 2 != value:
        raise argparse.ArgumentTypeError(
            f"expected a perfect square (1, 4, 9, 16, ...), got {value}"
        )
    return value


def _add_render(subparsers) -> None:
    p = subparsers.add_parser(
        "render", help="render a scene file to an image",
        description=_RENDER_DESCRIPTION, epilog=_RENDER_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scene", metavar="SCENE.toml", help="the scene file")
    p.add_argument("-o", "--output", metavar="OUT", required=True,
                   help="the image to write: OUT.png, OUT.exr or OUT.npy")
    p.add_argument("--camera", metavar="NAME",
                   help="the camera to render, by name (default: the file's first camera)")
    p.add_argument("--width", metavar="W", type=_at_least(1, "an integer >= 1"),
                   help="image width in pixels (default: the camera's)")
    p.add_argument("--height", metavar="H", type=_at_least(1, "an integer >= 1"),
                   help="image height in pixels (default: the camera's)")
    p.add_argument("--spp", metavar="S", type=_perfect_square,
                   help="samples per pixel, a perfect square (default: the file's [render] spp)")
    p.add_argument("--depth", metavar="D", type=_at_least(0, "an integer >= 0"),
                   help="ray-tree depth; 0 renders the local terms only "
                        "(default: the file's [render] depth)")
    add_force_argument(p)
    add_distributed_arguments(p)
    p.set_defaults(func=render_command)


def _progress(width: int, height: int) -> Callable[[int, int], None]:
    """Tiles done, on one self-overwriting stderr line."""
    start = time.perf_counter()

    def show(done, total) -> None:
        done, total = int(done), int(total)
        if total <= 1:
            return
        elapsed = time.perf_counter() - start
        end = "\n" if done >= total else ""
        sys.stderr.write(f"\rrendering {width}x{height}: tile {done}/{total} "
                         f"({elapsed:.1f} s){end}")
        sys.stderr.flush()

    return show


def render_command(args: argparse.Namespace) -> int:
    """``diffhall render``: load, override, check the output path, render, save."""
    from . import limits, sharding
    from .images import check_image_path, save_image
    from .render import render
    from .scene import InputError, SceneError
    from .scene_reader import load_scene

    inputs = [("the scene file", args.scene)]
    check_image_path(args.output, what="-o", inputs=inputs)  # before any work
    mesh = sharding.mesh_from_arguments(args)  # joins other processes before any JAX work
    scene = load_scene(args.scene)
    if args.camera is None:
        index = 0
    else:
        try:
            index = scene.camera_index(args.camera)
        except SceneError:
            known = ", ".join(c.name for c in scene.cameras)
            raise InputError(f"--camera: {args.scene} has no camera {args.camera!r} "
                             f"(known: {known})") from None
    camera = scene.cameras[index]
    changes = {k: v for k, v in (("width", args.width), ("height", args.height))
               if v is not None}
    if changes:
        camera = dataclasses.replace(camera, **changes)
        cameras = list(scene.cameras)
        cameras[index] = camera
        scene = scene.replace(cameras=tuple(cameras))
    if args.spp is not None:
        scene = scene.replace(spp=args.spp)
    if args.depth is not None:
        scene = scene.replace(depth=args.depth)
    # a spectrum of more than three channels is written to a PNG as sRGB
    wavelengths = None if scene.wavelengths is None else scene.wavelengths.tolist()
    output = check_image_path(args.output, scene.n_channels, what="-o", inputs=inputs,
                              wavelengths=wavelengths)
    limits.check_render(scene, index, force=args.force)

    progress = _progress(camera.width, camera.height) if sys.stderr.isatty() else None
    image = sharding.to_host(render(scene, index, progress=progress, mesh=mesh))
    if not sharding.is_writer():
        return 0
    limits.check_rendered(image, scene)
    save_image(output, image, wavelengths=wavelengths)
    if sys.stderr.isatty():
        print(f"wrote {output} ({camera.width}x{camera.height}, C = {scene.n_channels})",
              file=sys.stderr)
    return 0


def _unavailable(name: str, reason: str) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        print(f"{PROG} {name}: not available ({reason})", file=sys.stderr)
        return 1

    return run


def _command_entry_points(only: str | None = None) -> list:
    """The ``diffhall.commands`` entry points (only the one named ``only``, if given),
    one per command name."""
    found = importlib.metadata.entry_points(group=COMMANDS_GROUP)
    seen, out = {"render"}, []
    for ep in found:
        if ep.name not in seen and (only is None or ep.name == only):
            seen.add(ep.name)
            out.append(ep)
    return out


def _add_registered(subparsers, only: str | None = None) -> None:
    """The installed packages' commands (every one where none is named ``only``, so
    that a mistyped command is told the choices); a placeholder that says why where
    one fails to load."""
    for ep in _command_entry_points(only) or _command_entry_points():
        try:
            ep.load()(subparsers)
        except Exception as err:  # a broken plug-in must not take the others down
            reason = _one_line(err) or type(err).__name__
            p = subparsers.add_parser(ep.name, help=f"(not available: {reason})",
                                      add_help=False)
            p.add_argument("rest", nargs=argparse.REMAINDER)
            p.set_defaults(func=_unavailable(ep.name, reason))


def build_parser(*, command: str | None = None) -> argparse.ArgumentParser:
    """The ``diffhall`` argument parser: ``render`` and the registered commands (only
    ``command``'s, when given: the one to run)."""
    try:
        version = importlib.metadata.version("diffhall")
    except importlib.metadata.PackageNotFoundError:  # run from a source tree
        version = "unknown version"
    parser = _Parser(
        prog=PROG, description=_DESCRIPTION, epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {version}")
    add_cache_argument(parser)
    subparsers = parser.add_subparsers(title="commands", metavar="COMMAND")
    _add_render(subparsers)
    if command != "render":
        _add_registered(subparsers, command)
    for sub in subparsers.choices.values():
        if not any("--no-cache" in a.option_strings for a in sub._actions):
            add_cache_argument(sub, in_command=True)
    return parser


def _one_line(err: BaseException) -> str:
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    return lines[0] if lines else ""


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    # the command to run, where it is the first argument: only its parser is built
    command = argv[0] if argv and not argv[0].startswith("-") else None
    parser = build_parser(command=command)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:  # argparse has printed usage and the error (or --help)
        return exit_.code if isinstance(exit_.code, int) else 0
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help(sys.stderr)
        return 2

    from . import cache

    with warnings.catch_warnings():
        # the cache's warning (a folder it cannot use) is one line, and the run goes on
        shown = warnings.showwarning

        def show(message, category, *rest, **kw):
            if issubclass(category, cache.CacheWarning):
                print(f"{PROG}: warning: {message}", file=sys.stderr)
            else:
                shown(message, category, *rest, **kw)

        warnings.showwarning = show
        # shown although the command keeps other library warnings off stderr (process.py)
        warnings.simplefilter("always", cache.CacheWarning)
        if getattr(args, "no_cache", False):
            cache.disable()
        else:
            cache.enable()
        # a command is a process's one render or fit: its traced programs are kept
        # beside the compiled ones, so that the next run traces nothing, and the same
        # command run again loads them while it starts (docs/cache.md)
        from . import traced

        with traced.kept(hint="\0".join([os.getcwd(), *argv])):
            return _run(func, args)


def run() -> None:
    """The ``diffhall`` command: :func:`main`, and the process ends with its status."""
    status = main()
    # every output is whole on disk by now; the interpreter's own teardown (freeing
    # XLA's programs and every module's objects) would keep the user waiting a third
    # of a second for nothing they can see
    with process.lock:  # (an interrupt now ends the process with its own status)
        atexit._run_exitfuncs()
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                status = status or 120  # what Python's exit gives an unflushable stdout
        os._exit(status)


def _run(func: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    from .scene import InputError

    try:
        return int(func(args) or 0)
    except InputError as err:
        print(f"{PROG}: {_one_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:
        print(f"{PROG}: error: {type(err).__name__}: {_one_line(err)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
