"""Hostile but realistic use of ``diffhall render`` and ``diffhall fit``: signals,
outputs that are inputs, decompression bombs, absurd sizes, long names, huge values,
images that are not what they claim, permissions (docs/robustness.md).

Every case checks the same four things: the exit status, an earlier output left
intact, no temporary file left behind, at most one line on stderr. Most run in
process and are refused before any JAX work; signals, peak memory, warnings and
permissions need a process of their own (a child started by Python, or forked).
"""

from __future__ import annotations

import contextlib
import importlib
import io
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import types
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pngs import lying_png, png_bytes, write_bomb

import diffhall as dh
from diffhall import cli, limits

ROOT = Path(__file__).resolve().parents[1]

TINY = """\
[render]
depth = 1

[camera]
eye = [0.0, 1.0, 6.0]
look_at = [0.0, 0.0, 0.0]
fov = 40.0
width = 8
height = 8

[ambient]
color = [0.1, 0.1, 0.1]

[[lights]]
position = [4.0, 5.0, 5.0, 1.0]
color = [1.0, 1.0, 1.0]

[materials.red]
k_dr = 0.7
k_sr = 0.3
n = 20.0
F_dr = [0.9, 0.2, 0.1]

[[objects]]
type = "sphere"
center = [0.0, 0.0, 0.0]
radius = 1.0
material = "red"
"""

OLD = b"an earlier output, to be kept"


@pytest.fixture
def work(tmp_path):
    """A folder with the tiny scene, a target of its size and an earlier output."""
    (tmp_path / "scene.toml").write_text(TINY)
    dh.save_image(tmp_path / "target.npy", np.full((8, 8, 3), 0.25, np.float32))
    (tmp_path / "old.png").write_bytes(OLD)
    return tmp_path


def temporaries(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob("*") if ".tmp" in p.name)


def run_main(argv, capsys) -> tuple[int, str]:
    rc = cli.main([str(a) for a in argv])
    return rc, capsys.readouterr().err


def assert_refused(rc, err, folder, *words, old=None, status=2):
    """The four properties, and the message's words."""
    assert rc == status, err
    assert len(err.splitlines()) <= 1 and "Traceback" not in err, err
    for word in words:
        assert word in err, err
    assert temporaries(folder) == []
    if old is not None:
        assert old.read_bytes() == OLD


class FakeRender:
    """Stands in for diffhall.render (zeros of the right shape), so that a refusal that
    comes too late shows as a call."""

    def __init__(self, monkeypatch):
        self.calls = 0
        monkeypatch.setattr(importlib.import_module("diffhall.render"), "render", self)

    def __call__(self, scene, camera, **options):
        self.calls += 1
        cam = scene.cameras[camera]
        return np.zeros((cam.height, cam.width, scene.n_channels), np.float32)


def fake_fit(monkeypatch, loss=0.1):
    """Stands in for fitting.fit: a result with ``loss``, counting its calls."""
    import fitting.cli
    import fitting.plot

    calls = []

    def fit(scene, targets, free, **options):
        calls.append(free)
        return types.SimpleNamespace(
            loss=loss, converged=True, message="converged", scene=scene,
            to_json=lambda: json.dumps({"loss": loss}) + "\n", summary=lambda: "fitted")

    def plot_fit(result, targets, path):
        with dh.outputs.atomic_path(path) as tmp:
            tmp.write_bytes(b"a figure")

    monkeypatch.setattr(fitting.cli, "fit", fit)
    monkeypatch.setattr(fitting.plot, "plot_fit", plot_fit)
    return calls


def child_env(**extra) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT), **extra)
    return env


# ------------------------------------------------------------------ 1. signals


def _signal_child(code: str, work: Path, wait_for: str | None, delay: float,
                  signum: int, env: dict | None = None) -> tuple[int, str, float]:
    """Start ``python -c code`` (or the command, for code starting with '-m'), wait for
    a line ``wait_for`` on its stdout (or for ``delay`` seconds), send ``signum``;
    returns its exit status, stderr and the seconds from signal to exit."""
    args = [sys.executable, *code.split()] if code.startswith("-m ") else \
        [sys.executable, "-c", code]
    proc = subprocess.Popen(args, cwd=work, env=env or child_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        if wait_for == "handlers":  # until the kernel says SIGTERM is caught: installed
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and proc.poll() is None:
                status = Path(f"/proc/{proc.pid}/status").read_text()
                caught = int(next(line for line in status.splitlines()
                                  if line.startswith("SigCgt:")).split()[1], 16)
                if caught & (1 << (signal.SIGTERM - 1)):
                    break
                time.sleep(0.005)
        elif wait_for is not None:
            line = proc.stdout.readline()
            assert line.strip() == wait_for, (line, proc.communicate(timeout=60)[1])
        time.sleep(delay)
        assert proc.poll() is None, proc.communicate()
        sent = time.monotonic()
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=60)
        return proc.returncode, err, time.monotonic() - sent
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()  # reaped and its pipes closed, whatever happened above


def test_1_sigint_while_importing_ends_130_output_intact(work):
    """As soon as the handlers are in (diffhall's first import, before JAX's): a signal
    before that, in Python's own start-up, is Python's to handle."""
    rc, err, took = _signal_child("-m diffhall render scene.toml -o old.png", work,
                                  "handlers", 0.0, signal.SIGINT)
    assert rc == 130, err
    assert err == "diffhall: interrupted (SIGINT)\n"
    assert (work / "old.png").read_bytes() == OLD and temporaries(work) == []
    assert took < 10


# the render's compile, made to happen (no compilation cache) and announced
_COMPILING = """
import sys
import diffhall.process, diffhall.cli as cli, diffhall.render
diffhall.process.install()
R = sys.modules["diffhall.render"]
real = R.render
def render(*args, **kwargs):
    print("compiling", flush=True)
    return real(*args, **kwargs)
R.render = render
sys.exit(cli.main(["render", "scene.toml", "-o", "old.png", "--width", "13", "--depth", "2"]))
"""

# the write of an .npy output, held half done
_WRITING = """
import sys, time
import numpy as np
import diffhall.process, diffhall.cli as cli
diffhall.process.install()
def save(f, array, **kwargs):
    f.write(b"half an arr")
    f.flush()
    print("writing", flush=True)
    time.sleep(60)
np.save = save
sys.exit(cli.main(["render", "scene.toml", "-o", "old.npy"]))
"""


def test_1_sigint_while_compiling_ends_130_output_intact(work):
    env = child_env(JAX_ENABLE_COMPILATION_CACHE="false")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    rc, err, took = _signal_child(_COMPILING, work, "compiling", 0.5, signal.SIGINT, env)
    assert rc == 130, err
    assert err == "diffhall: interrupted (SIGINT)\n"
    assert (work / "old.png").read_bytes() == OLD and temporaries(work) == []
    assert took < 10  # not after the compile: at once


def test_1_sigterm_while_writing_ends_143_no_temporary_left(work):
    (work / "old.npy").write_bytes(OLD)
    rc, err, _ = _signal_child(_WRITING, work, "writing", 0.0, signal.SIGTERM)
    assert rc == 143, err
    assert err == "diffhall: interrupted (SIGTERM)\n"
    assert (work / "old.npy").read_bytes() == OLD
    assert temporaries(work) == []


def test_1_interrupt_waits_for_a_rename_in_progress(tmp_path):
    """The lock an interrupt takes is the one renames hold: none is cut in half."""
    from diffhall import outputs, process

    path = tmp_path / "out.txt"
    with outputs.together():
        outputs.write_text(path, "new")
        assert temporaries(tmp_path) and not path.exists()
        assert not process.lock.locked()
    assert path.read_text() == "new" and temporaries(tmp_path) == []


# -------------------------------------------------------- 2. outputs that are inputs


@pytest.mark.parametrize("flags, words", [
    (["-o", "scene.toml"], "is also the scene file"),
    (["-o", "./scene.toml"], "is also the scene file"),
    (["-o", "r.json", "--plot", "target.npy"], "is also the target"),
    (["-o", "r.json", "--save-scene", "r.json"], "is also the -o output"),
    (["-o", "r.json", "--save-scene", "scene.toml"], "is also the scene file"),
    (["-o", "link.toml"], "is also the scene file"),  # a hard link to the scene
])
def test_2_fit_never_overwrites_its_inputs(work, capsys, monkeypatch, flags, words):
    calls = fake_fit(monkeypatch)
    monkeypatch.chdir(work)
    os.link(work / "scene.toml", work / "link.toml")
    before = {p.name: p.read_bytes() for p in work.iterdir()}
    rc, err = run_main(["fit", "scene.toml", "--target", "target.npy", "--free",
                        "materials.red.k_dr", *flags], capsys)
    assert_refused(rc, err, work, words)
    assert calls == []
    assert {p.name: p.read_bytes() for p in work.iterdir()} == before


def test_2_render_output_naming_its_scene_is_refused(work, capsys, monkeypatch):
    fake = FakeRender(monkeypatch)
    (work / "scene.npy").write_text(TINY)  # a scene file with an image's extension
    rc, err = run_main(["render", work / "scene.npy", "-o", work / "scene.npy"], capsys)
    assert_refused(rc, err, work, "is also the scene file")
    assert fake.calls == 0 and (work / "scene.npy").read_text() == TINY


# ---------------------------------------------- 3, 4. bombs and absurd sizes: memory

_SIZES = """
import contextlib, io, json, resource, sys
import diffhall.cli as cli

def peak():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

cases = json.loads(sys.argv[1])
err = io.StringIO()
with contextlib.redirect_stderr(err):
    cli.main(cases[0])  # a refusal, to load what every case uses
base = peak()
for argv in cases[1:]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = cli.main(argv)
    print(json.dumps(dict(argv=argv, rc=rc, err=err.getvalue(), grew=peak() - base)))
"""


def test_3_4_bombs_and_absurd_sizes_refused_from_headers_and_estimates(work):
    """One child process (its peak memory is its own): each case is refused with exit 2
    and one line, and the process's peak memory grows by less than 100 MB over all of
    them; decoding the 4000 x 4000 target alone would take 384 MB in float64, the
    20000 x 20000 one 9.6 GB, and each render would run out of memory or time."""
    size = write_bomb(work / "bomb.png", 4000, 4000)
    assert size < 100_000
    # a header that asks for 20000 x 20000 (9.6 GB in float64) over a tiny IDAT: what
    # is refused is the header, so its pixels need not be real
    (work / "huge.png").write_bytes(lying_png(20000, 20000))
    fit = ["fit", "scene.toml", "--free", "materials.red.k_dr", "-o", "r.json", "--target"]
    render = ["render", "scene.toml", "-o", "old.png"]
    cases = [
        fit + ["missing.png"],
        (fit + ["bomb.png"], "bomb.png: the image is 4000x4000; expected 8x8"),
        (fit + ["huge.png"], "huge.png: the image is 20000x20000"),
        (render + ["--depth", "50"], "depth 50"),
        (render + ["--depth", "26"], "--force"),
        (render + ["--width", "40000", "--height", "40000"], "--force"),
        (render + ["--spp", "100000000"], "spp 100000000"),
        (render + ["--spp", "4000000"], "--force"),
        (["render", "/dev/zero", "-o", "old.png"], "larger than 16 MiB"),
    ]
    proc = subprocess.run([sys.executable, "-c", _SIZES,
                           json.dumps([cases[0], *[c for c, _ in cases[1:]]])],
                          cwd=work, env=child_env(), capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    results = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(results) == len(cases) - 1
    for (_, words), result in zip(cases[1:], results, strict=True):
        assert result["rc"] == 2, result
        assert len(result["err"].splitlines()) == 1, result
        assert words in result["err"], result
        assert result["grew"] < 100e6, result
    assert (work / "old.png").read_bytes() == OLD and temporaries(work) == []


def test_4_estimate_refuses_past_the_machine_and_force_goes_ahead(work, capsys,
                                                                  monkeypatch):
    fake = FakeRender(monkeypatch)
    monkeypatch.setattr(limits, "machine_memory", lambda: 2**20)  # a 1 MiB machine
    argv = ["render", work / "scene.toml", "-o", work / "old.png"]
    rc, err = run_main(argv, capsys)
    assert_refused(rc, err, work, "this render needs about", "this machine has 1 MiB",
                   "depth 1 (3 ray-tree nodes per sample), 8x8 pixels, spp 1, C = 3",
                   old=work / "old.png")
    assert fake.calls == 0
    rc, err = run_main([*argv, "--force"], capsys)
    assert rc == 0 and err == "" and fake.calls == 1
    assert dh.load_image(work / "old.png").shape == (8, 8, 3)


def test_4_a_million_colour_channels_refused_before_tracing():
    """The compiled program holds each channel's arithmetic: 10^6 channels would trace
    for days. (Through a scene file the same is refused, but tomllib's parsing of 10^6
    numbers is too slow for the suite.)"""
    import tracemalloc

    base = dh.loads_scene(TINY)
    tracemalloc.start()
    try:
        wide = dh.make_scene(cameras=base.cameras, materials={"red": dict(k_dr=0.5)},
                             objects=[dict(type="sphere", center=[0.0, 0.0, 0.0],
                                           radius=1.0, material="red")],
                             lights=[dict(position=[4.0, 5.0, 5.0, 1.0], color=1.0)],
                             n_channels=10**6)
        with pytest.raises(dh.InputError, match=r"at least .* days.*C = 1000000.*--force"):
            limits.check_render(wide, 0)
        assert tracemalloc.get_traced_memory()[1] < 200e6  # the scene's own arrays
    finally:
        tracemalloc.stop()


def test_4_estimate_grows_with_the_structure():
    scene = dh.loads_scene(TINY)
    small = limits.estimate_render(scene, [0])
    deeper = limits.estimate_render(scene.replace(depth=12), [0])
    more = limits.estimate_render(scene.replace(spp=64), [0])
    assert deeper.memory > small.memory and deeper.seconds > small.seconds
    assert more.memory > small.memory
    assert "8191 ray-tree nodes" in deeper.why
    # within the machine for what the suite renders every day
    limits.refuse_if_too_big(small, force=False)


# ------------------------------------------------------------------ 5. long names


def test_5_longest_legal_name_is_written_longer_refused_before_work(work, capsys,
                                                                    monkeypatch):
    fake = FakeRender(monkeypatch)
    longest = "x" * (255 - len(".npy")) + ".npy"
    rc, err = run_main(["render", work / "scene.toml", "-o", work / longest], capsys)
    assert rc == 0 and err == "", err
    assert dh.load_image(work / longest).shape == (8, 8, 3) and temporaries(work) == []
    rc, err = run_main(["render", work / "scene.toml", "-o", work / ("y" + longest)],
                       capsys)
    assert_refused(rc, err, work, "256 bytes long", "allows 255")
    assert fake.calls == 1


def test_5_fit_outputs_all_written_or_none(work, capsys, monkeypatch):
    """--save-scene failing at write time leaves result.json as it was (before, it was
    written and the run ended with exit 1)."""
    fake_fit(monkeypatch)
    (work / "r.json").write_bytes(OLD)
    longest = "s" * (255 - len(".toml")) + ".toml"

    def full_disk(scene, path):
        with dh.outputs.atomic_path(path) as tmp:
            tmp.write_text("half a sce")
            raise OSError(28, "No space left on device")

    argv = ["fit", work / "scene.toml", "--target", work / "target.npy", "--free",
            "materials.red.k_dr", "-o", work / "r.json", "--save-scene", work / longest]
    monkeypatch.setattr(dh, "save_scene", full_disk)
    rc, err = run_main(argv, capsys)
    assert_refused(rc, err, work, "No space left", old=work / "r.json", status=1)
    assert not (work / longest).exists()
    monkeypatch.undo()
    fake_fit(monkeypatch)
    rc, err = run_main(argv, capsys)
    assert rc == 0, err
    assert json.loads((work / "r.json").read_text()) == {"loss": 0.1}
    assert dh.load_scene(work / longest).depth == 1 and temporaries(work) == []


# ------------------------------------------------------------ 6. huge finite values


def test_6_target_too_large_for_the_loss_refused_before_the_fit(work, capsys, monkeypatch):
    calls = fake_fit(monkeypatch)
    dh.save_image(work / "bright.npy", np.full((8, 8, 3), 1e30, np.float32))
    rc, err = run_main(["fit", work / "scene.toml", "--target", work / "bright.npy",
                        "--free", "materials.red.k_dr", "-o", work / "old.png"], capsys)
    assert_refused(rc, err, work, "bright.npy", "values up to 1e+30", "overflows",
                   old=work / "old.png")
    assert calls == []


def test_6_fit_with_a_loss_of_inf_writes_nothing(work, capsys, monkeypatch):
    fake_fit(monkeypatch, loss=float("inf"))
    (work / "r.json").write_bytes(OLD)
    rc, err = run_main(["fit", work / "scene.toml", "--target", work / "target.npy",
                        "--free", "materials.red.k_dr", "-o", work / "r.json"], capsys)
    assert_refused(rc, err, work, "loss is inf", "nothing written", old=work / "r.json")


def test_6_render_that_overflows_float32_writes_nothing(work, capsys):
    hot = "[[lights]]\nposition = [4.0, 5.0, 5.0, 1.0]\ncolor = [3e38, 3e38, 3e38]\n"
    text = TINY.replace("color = [1.0, 1.0, 1.0]", "color = [3e38, 3e38, 3e38]")
    (work / "hot.toml").write_text(text.replace("[[lights]]", hot + "\n[[lights]]"))
    rc, err = run_main(["render", work / "hot.toml", "-o", work / "old.png"], capsys)
    assert_refused(rc, err, work, "overflows float32", "3e+38", "nothing written",
                   old=work / "old.png")


@pytest.mark.parametrize("edit, key", [
    (("radius = 1.0", "radius = 1e20"), "objects.0.radius"),
    (("[4.0, 5.0, 5.0, 1.0]", "[7e20, 5.0, 5.0, 1.0]"), "lights.0.position.0"),
])
def test_6_geometry_that_would_vanish_in_float32_is_refused(edit, key):
    with pytest.raises(dh.SceneError) as info:
        dh.loads_scene(TINY.replace(*edit), filename="far.toml")
    assert "far.toml:" in str(info.value) and f" {key}: " in str(info.value)
    assert "at most 1e+18 in float32" in str(info.value)
    with jax.enable_x64(True):  # float64 holds them
        dh.loads_scene(TINY.replace(*edit))


# --------------------------------------------- 7. images that are not what they claim


def test_7_16_bit_png_keeps_16_bits_grey_rgb_alpha_and_interlaced(tmp_path):
    rng = np.random.default_rng(7)
    for C in (1, 2, 3, 4):
        pixels = rng.integers(0, 65536, (9, 11, C), dtype=np.uint16)
        if C in (2, 4):
            pixels[..., -1] = 65535  # opaque alpha
        for interlace in (False, True):
            path = tmp_path / f"deep{C}{interlace}.png"
            path.write_bytes(png_bytes(pixels, interlace=interlace))
            values, bits = dh.load_stored(path)
            expected = pixels[..., :{1: 1, 2: 1, 3: 3, 4: 3}[C]] / 65535.0
            assert bits == 16
            np.testing.assert_array_equal(values, expected)
            np.testing.assert_allclose(dh.load_image(path), dh.srgb_decode(expected),
                                       rtol=1e-6)
    eight = rng.integers(0, 256, (5, 4, 3), dtype=np.uint8)
    (tmp_path / "eight.png").write_bytes(png_bytes(eight))
    values, bits = dh.load_stored(tmp_path / "eight.png")
    assert bits == 8
    np.testing.assert_array_equal(values, eight / 255.0)


def test_7_animated_disguised_and_lying_images_refused(tmp_path):
    from PIL import Image

    frames = [Image.new("RGB", (4, 4), c) for c in ("red", "blue")]
    frames[0].save(tmp_path / "anim.png", save_all=True, append_images=frames[1:])
    with pytest.raises(dh.InputError, match="an animated PNG of 2 frames"):
        dh.load_image(tmp_path / "anim.png")
    frames[0].save(tmp_path / "photo.jpg")
    (tmp_path / "photo.png").write_bytes((tmp_path / "photo.jpg").read_bytes())
    with pytest.raises(dh.InputError, match="photo.png: not a readable PNG image"):
        dh.load_image(tmp_path / "photo.png")
    (tmp_path / "fake.jpg").write_bytes(png_bytes(np.zeros((2, 2, 3), np.uint8)))
    with pytest.raises(dh.InputError, match="fake.jpg: not a readable JPEG image"):
        dh.load_image(tmp_path / "fake.jpg")
    values, bits = dh.load_stored(tmp_path / "photo.jpg")
    assert bits == 8 and values.shape == (4, 4, 3) and values[..., 0].min() > 0.9
    (tmp_path / "lying.png").write_bytes(lying_png(3, 2))
    with pytest.raises(dh.InputError, match="lying.png: not a readable PNG"):
        dh.load_image(tmp_path / "lying.png")


# ------------------------------------------------------- 8. bad input, not exit 1


def test_8_sizes_steps_and_nesting_are_bad_input(work, capsys, monkeypatch):
    fake = FakeRender(monkeypatch)
    calls = fake_fit(monkeypatch)
    scene, out = work / "scene.toml", work / "old.png"
    rc, err = run_main(["fit", scene, "--target", work / "target.npy", "--free",
                        "materials.red.k_dr", "-o", work / "r.json", "--max-steps",
                        "3000000000"], capsys)
    assert_refused(rc, err, work, "--max-steps", "2147483647")
    rc, err = run_main(["render", scene, "-o", out, "--width", "50000", "--height",
                        "50000"], capsys)
    assert_refused(rc, err, work, "2500000000 pixels", "32-bit", old=out)
    rc, err = run_main(["render", scene, "-o", out, "--width", str(10**30)], capsys)
    assert_refused(rc, err, work, "--width", old=out)
    nested = work / "nested.toml"
    nested.write_text("a = " + "[" * 1000 + "]" * 1000 + "\n" + TINY)
    rc, err = run_main(["render", nested, "-o", out], capsys)
    assert_refused(rc, err, work, f"{nested}: ", "nested too deeply", old=out)
    assert fake.calls == 0 and calls == []


def _as_nobody(argv: list[str]) -> tuple[int, str]:
    """cli.main(argv) in a forked child with root's privileges dropped (the suite runs
    as root, which permissions do not stop): its exit status and stderr. Fine before
    any JAX work, which is all these cases reach."""
    read, write = os.pipe()
    with warnings.catch_warnings():  # JAX warns of fork; the child does no JAX work
        warnings.simplefilter("ignore", RuntimeWarning)
        pid = os.fork()
    if pid == 0:  # the child
        rc = 1
        try:
            os.close(read)
            os.setgid(65534)
            os.setuid(65534)
            err = io.StringIO()
            with contextlib.redirect_stderr(err):
                rc = cli.main([str(a) for a in argv])
            os.write(write, err.getvalue().encode())
        finally:
            os._exit(rc)
    os.close(write)
    with os.fdopen(read) as f:
        err = f.read()
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status), err


def test_8_permissions_refused_before_work_as_an_ordinary_user():
    folder = Path(tempfile.mkdtemp(prefix="diffhall-perm-"))
    try:
        os.chmod(folder, 0o777)
        (folder / "scene.toml").write_text(TINY)
        os.chmod(folder / "scene.toml", 0o644)
        for name, mode in (("unsearchable", 0o666), ("readonly", 0o555)):
            (folder / name).mkdir()
            os.chmod(folder / name, mode)
        (folder / "kept.npy").write_bytes(OLD)
        os.chmod(folder / "kept.npy", 0o444)
        (folder / "private.toml").write_text(TINY)
        os.chmod(folder / "private.toml", 0o600)
        scene = folder / "scene.toml"
        for argv, words in [
            (["render", scene, "-o", folder / "unsearchable" / "o.png"],
             "no permission to search the folder"),
            (["render", scene, "-o", folder / "unsearchable" / "in" / "o.png"],
             "no permission to reach the folder"),
            (["render", scene, "-o", folder / "readonly" / "o.png"], "no permission to write"),
            (["render", scene, "-o", folder / "kept.npy"], "read-only"),
            (["render", folder / "private.toml", "-o", folder / "o.png"],
             "cannot read the scene file (Permission denied)"),
            (["fit", scene, "--target", scene, "--free", "materials.red.k_dr", "-o",
              folder / "unsearchable" / "r.json"], "no permission to search the folder"),
        ]:
            rc, err = _as_nobody(argv)
            assert rc == 2 and len(err.splitlines()) == 1, (argv, rc, err)
            assert words in err, err
        assert (folder / "kept.npy").read_bytes() == OLD
        assert temporaries(folder) == []
    finally:
        for name in ("unsearchable", "readonly"):
            os.chmod(folder / name, 0o755)
        import shutil

        shutil.rmtree(folder)


# ------------------------------------------------------------------------ 9. API


def test_9_load_scene_is_for_paths_and_set_checks_as_the_loader(tmp_path, monkeypatch):
    with pytest.raises(dh.SceneError, match="use loads_scene"):
        dh.load_scene(TINY)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "k.txt").write_text("k = 1\n")  # a one-line string is a path, always
    with pytest.raises(dh.SceneError, match=r"^k\.txt:1: k: unknown key"):
        dh.load_scene("k.txt")
    scene = dh.loads_scene(TINY)
    for path, value, text in [
        ("materials.red.k_dr", 5.0, "k_dr = 5.0"),
        ("materials.red.k_dr", float("nan"), "k_dr = nan"),
        ("objects.0.radius", -1.0, "radius = -1.0"),
        ("materials.red.n", "shiny", 'n = "shiny"'),
        ("materials.red.k_dr", True, "k_dr = true"),
        ("materials.red.F_dr", [0.9, -0.2, 0.1], "F_dr = [0.9, -0.2, 0.1]"),
    ]:
        with pytest.raises(dh.SceneError) as by_set:
            scene.set(path, value)
        field = path.split(".")[-1]
        with pytest.raises(dh.SceneError) as by_file:
            dh.loads_scene(TINY.replace(next(line for line in TINY.splitlines()
                                             if line.startswith(f"{field} = ")), text))
        # the same rule and words; the file's message names the channel as .1, set as [1]
        said = str(by_set.value).split(": ", 1)[1]
        assert str(by_file.value).endswith(said), (by_set.value, by_file.value)
    # traced values are not known yet: they pass, and a jit of set compiles once
    out = jax.jit(lambda k: scene.set("materials.red.k_dr", k).materials.k_dr)(5.0)
    assert float(out[0]) == 5.0


# -------------------------------------------------------------- 10. one line only


def test_10_library_chatter_kept_off_stderr(tmp_path, capfd):
    img = np.random.default_rng(0).random((64, 64, 3)).astype(np.float32)
    dh.save_image(tmp_path / "good.exr", img)
    data = (tmp_path / "good.exr").read_bytes()
    (tmp_path / "cut.exr").write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(dh.InputError) as info:
        dh.load_image(tmp_path / "cut.exr")
    assert str(info.value).startswith(f"{tmp_path / 'cut.exr'}: not a readable EXR image (")
    assert capfd.readouterr() == ("", "")  # OpenEXR's own printing caught
    np.save(tmp_path / "big.npy", np.full((2, 2, 3), 1e39))  # float64 beyond float32
    with pytest.raises(dh.InputError, match="big.npy: values up to 1e\\+39 do not fit"):
        dh.load_image(tmp_path / "big.npy")  # and no numpy warning (they are errors here)


def test_10_the_command_prints_one_line_naming_the_file(work):
    img = np.random.default_rng(0).random((8, 8, 3)).astype(np.float32)
    dh.save_image(work / "t.exr", img)
    data = (work / "t.exr").read_bytes()
    (work / "t.exr").write_bytes(data[: len(data) - 40])
    proc = subprocess.run([sys.executable, "-m", "diffhall", "fit", "scene.toml", "--target",
                           "t.exr", "--free", "materials.red.k_dr", "-o", "old.png"],
                          cwd=work, env=child_env(), capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    assert len(proc.stderr.splitlines()) == 1 and "t.exr: not a readable EXR" in proc.stderr
    assert (work / "old.png").read_bytes() == OLD and temporaries(work) == []


def test_10_the_command_ends_with_its_status_its_output_whole(work, capsys):
    """The command ends its process as soon as its work is done (diffhall/cli.py's
    ``run``): what it printed arrives whole, with its status."""
    assert cli.main(["--help"]) == 0
    expected = capsys.readouterr().out
    proc = subprocess.run([sys.executable, "-m", "diffhall", "--help"], cwd=work,
                          env=child_env(), capture_output=True, text=True, timeout=120)
    assert (proc.returncode, proc.stdout, proc.stderr) == (0, expected, "")
    proc = subprocess.run([sys.executable, "-m", "diffhall", "render", "nowhere.toml", "-o",
                           "out.png"],
                          cwd=work, env=child_env(), capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2 and "nowhere.toml" in proc.stderr


# ----------------------------------------------------------- 11. distributed setup


def test_11_unreachable_coordinator_is_named_after_the_timeout(work, capsys, monkeypatch):
    import socket

    fake = FakeRender(monkeypatch)
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    started = time.monotonic()
    rc, err = run_main(["render", work / "scene.toml", "-o", work / "old.png",
                        "--distributed", "--coordinator", f"127.0.0.1:{port}",
                        "--num-processes", "2", "--process-id", "1",
                        "--coordinator-timeout", "1.5"], capsys)
    took = time.monotonic() - started
    assert_refused(rc, err, work, f"coordinator 127.0.0.1:{port}: no answer within 1.5 s",
                   old=work / "old.png")
    assert 1.4 < took < 20 and fake.calls == 0
    with socket.socket() as held:  # process 0 on a port another program holds
        held.bind(("", 0))
        held.listen()
        port = held.getsockname()[1]
        rc, err = run_main(["render", work / "scene.toml", "-o", work / "old.png",
                            "--distributed", "--coordinator", f"127.0.0.1:{port}",
                            "--num-processes", "2", "--process-id", "0"], capsys)
    assert_refused(rc, err, work, f"coordinator 127.0.0.1:{port}: process 0 cannot serve",
                   old=work / "old.png")
    assert fake.calls == 0


# ------------------------------------------------------------------ the CLI, at random

EXTENSIONS = ["", ".png", ".PNG", ".exr", ".npy", ".jpg", ".tmp", ".toml", ".json"]


@st.composite
def command_lines(draw):
    """A render or fit command line: random flag values (valid or not), random output
    names and extensions, inputs that are missing, folders or the wrong kind."""
    scene = draw(st.sampled_from(["scene.toml", "missing.toml", "sub", "target.npy",
                                  "/dev/null", "nested.toml"]))
    def name():
        if draw(st.integers(0, 9)) == 0:  # names no extension is added to
            return draw(st.sampled_from(["/dev/null", "/", "sub/", ".", "sub"]))
        stem = draw(st.sampled_from(["out", "old", "scene", "target", "sub/x", "no/x",
                                     "sub", "x" * 251]))
        return stem + draw(st.sampled_from(EXTENSIONS))

    def number():
        return draw(st.one_of(st.integers(-3, 12).map(str),
                              st.sampled_from(["0", "abc", "1e3", "99999999999", "", "4.0",
                                               str(2**31)])))

    if draw(st.booleans()):
        argv = ["render", scene, "-o", name()]
        for flag in ("--width", "--height", "--spp", "--depth"):
            if draw(st.booleans()):
                argv += [flag, number()]
        if draw(st.booleans()):
            argv += ["--camera", draw(st.sampled_from(["default", "side", ""]))]
    else:
        argv = ["fit", scene, "--target", draw(st.sampled_from(
            ["target.npy", "default=target.npy", "old.png", "missing.exr", "side=x.npy",
             "scene.toml"])), "--free", draw(st.sampled_from(
                 ["materials.red.k_dr", "materials.red.F_dr", "materials.blue.n", "x"])),
            "-o", name()]
        if draw(st.booleans()):
            argv += ["--save-scene", name()]
        if draw(st.booleans()):
            argv += ["--plot", name()]
        if draw(st.booleans()):
            argv += ["--max-steps", number()]
    if draw(st.booleans()):
        argv.append("--force")
    return argv


@pytest.fixture(scope="module")
def arena(tmp_path_factory):
    folder = tmp_path_factory.mktemp("arena")
    (folder / "scene.toml").write_text(TINY)
    (folder / "nested.toml").write_text("a = " + "[" * 2000 + "]" * 2000 + "\n")
    (folder / "sub").mkdir()
    dh.save_image(folder / "target.npy", np.full((8, 8, 3), 0.25, np.float32))
    return folder


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(argv=command_lines())
def test_random_command_lines_keep_the_four_properties(arena, capsys, monkeypatch, argv):
    """Exit status 0 or 2, the earlier output intact when refused, no temporary file,
    at most one line of stderr. The renderer and the fit are stood in for (zeros, a
    fixed result): what is tested is everything the command does around them."""
    with monkeypatch.context() as m:
        m.chdir(arena)
        FakeRender(m)
        fake_fit(m)
        (arena / "old.png").write_bytes(OLD)
        (arena / "scene.toml").write_text(TINY)
        dh.save_image(arena / "target.npy", np.full((8, 8, 3), 0.25, np.float32))
        before = {p.name: p.read_bytes() for p in arena.iterdir() if p.is_file()}
        rc = cli.main(argv)
        err = capsys.readouterr().err
        assert rc in (0, 2), (argv, err)
        assert len(err.splitlines()) <= 1 and "Traceback" not in err, (argv, err)
        assert temporaries(arena) == [], argv
        if rc == 2:
            after = {p.name: p.read_bytes() for p in arena.iterdir() if p.is_file()}
            assert after == before, argv
        for p in arena.iterdir():  # what a success wrote, gone before the next example
            if p.is_file() and p.name not in ("scene.toml", "nested.toml", "target.npy"):
                p.unlink()
        for p in (arena / "sub").iterdir():
            p.unlink()
