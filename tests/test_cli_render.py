"""The ``diffhall`` command line: ``render`` in process and end to end in subprocesses."""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import diffhall as dh
from diffhall import cli

TINY = """\
[render]
depth = 1
background = [0.05, 0.05, 0.1]

[[cameras]]
name = "front"
eye = [0.0, 1.0, 6.0]
look_at = [0.0, 0.0, 0.0]
fov = 40.0
width = 32
height = 24

[[cameras]]
name = "top"
eye = [0.0, 8.0, 0.5]
look_at = [0.0, 0.0, 0.0]
fov = 30.0
width = 5
height = 7

[ambient]
color = [0.1, 0.1, 0.1]

[[lights]]
position = [4.0, 5.0, 5.0, 1.0]

[materials.red]
k_dr = 0.7
k_sr = 0.3
n = 20.0
F_dr = [0.9, 0.2, 0.1]

[materials.glass]
k_sr = 0.1
k_st = 0.85
n = 50.0
n_t = 50.0
eta = "glass"

[[objects]]
type = "sphere"
center = [-0.8, 0.0, 0.0]
radius = 0.8
material = "red"

[[objects]]
type = "sphere"
center = [0.9, 0.0, 0.5]
radius = 0.7
material = "glass"
"""

SIZE = ["--width", "8", "--height", "8"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cli") / "tiny.toml"
    path.write_text(TINY)
    return path


@pytest.fixture(scope="module")
def tiny_image(tiny) -> np.ndarray:
    """What ``render tiny.toml --width 8 --height 8`` must produce."""
    scene = dh.load_scene(tiny)
    cameras = (dataclasses.replace(scene.cameras[0], width=8, height=8), *scene.cameras[1:])
    return np.asarray(dh.render(scene.replace(cameras=cameras)))


def _command() -> list[str]:
    exe = shutil.which("diffhall")
    return [exe] if exe else [sys.executable, "-m", "diffhall"]


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ)  # carries the suite's DIFFHALL_CACHE_DIR from conftest
    return subprocess.run([*_command(), *args], capture_output=True, text=True, cwd=cwd,
                          env=env, timeout=300)


# ------------------------------------------------------------------------ in process


def test_render_writes_the_rendered_image(tiny, tiny_image, tmp_path, capsys):
    out = tmp_path / "out.npy"
    assert cli.main(["render", str(tiny), "-o", str(out), *SIZE]) == 0
    assert capsys.readouterr().err == ""  # quiet when stderr is not a terminal
    np.testing.assert_array_equal(dh.load_image(out), tiny_image)


class _FakeRender:
    """Stands in for diffhall.render: records what it was asked, returns zeros."""

    def __init__(self, monkeypatch, ticks: int = 0):
        self.calls = []
        self.ticks = ticks
        monkeypatch.setattr(sys.modules["diffhall.render"], "render", self)

    def __call__(self, scene, camera, *, progress=None, **options):
        self.calls.append((scene, camera, progress))
        if progress is not None:
            for done in range(1, self.ticks + 1):
                progress(done, self.ticks)
        cam = scene.cameras[camera]
        return np.zeros((cam.height, cam.width, scene.n_channels), np.float32)


def test_overrides_reach_the_renderer(tiny, tmp_path, monkeypatch):
    fake = _FakeRender(monkeypatch)
    args = ["render", str(tiny), "-o", str(tmp_path / "o.exr"), "--camera", "top",
            "--width", "3", "--spp", "9", "--depth", "0"]
    assert cli.main(args) == 0
    scene, camera, progress = fake.calls[0]
    assert camera == 1 and progress is None
    assert (scene.cameras[1].width, scene.cameras[1].height) == (3, 7)  # height kept
    assert (scene.spp, scene.depth) == (9, 0)
    assert dh.load_image(tmp_path / "o.exr").shape == (7, 3, 3)


def test_progress_shown_on_a_terminal(tiny, tmp_path, monkeypatch, capsys):
    _FakeRender(monkeypatch, ticks=3)
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    assert cli.main(["render", str(tiny), "-o", str(tmp_path / "o.png"), *SIZE]) == 0
    err = capsys.readouterr().err
    assert "tile 1/3" in err and "tile 3/3" in err and "wrote" in err


def test_renderer_reports_progress_per_tile(scene):
    calls = []
    dh.render(scene, tile_size=100, progress=lambda done, total: calls.append(
        (int(done), int(total))))
    assert sorted(calls) == [(1, 3), (2, 3), (3, 3)]  # 16 x 16 pixels in tiles of 100


@pytest.mark.parametrize("args, words", [
    (["--spp", "3"], "perfect square"),
    (["--width", "0"], "argument --width: expected an integer >= 1"),
    (["--height", "tall"], "argument --height"),
    (["--depth", "-1"], "argument --depth"),
    (["--camera", "side"], "no camera 'side' (known: front, top)"),
])
def test_bad_arguments_exit_2(tiny, tmp_path, capsys, args, words, monkeypatch):
    fake = _FakeRender(monkeypatch)
    assert cli.main(["render", str(tiny), "-o", str(tmp_path / "o.png"), *args]) == 2
    assert words in capsys.readouterr().err
    assert fake.calls == [] and not (tmp_path / "o.png").exists()


@pytest.mark.parametrize("out, words", [
    ("o.jpg", "unknown image type ('.jpg')"),
    ("missing/o.png", "does not exist"),
])
def test_bad_output_refused_before_rendering(tiny, tmp_path, capsys, monkeypatch, out, words):
    fake = _FakeRender(monkeypatch)
    assert cli.main(["render", str(tiny), "-o", str(tmp_path / out)]) == 2
    assert words in capsys.readouterr().err and fake.calls == []


def test_png_of_a_spectral_scene_refused_before_rendering(tmp_path, capsys, monkeypatch):
    fake = _FakeRender(monkeypatch)
    path = tmp_path / "spectral.toml"
    path.write_text(TINY.replace("[0.1, 0.1, 0.1]", "[0.1, 0.1, 0.1, 0.1]")
                    .replace("[0.05, 0.05, 0.1]", "[0.05, 0.05, 0.1, 0.1]")
                    .replace("[0.9, 0.2, 0.1]", "[0.9, 0.2, 0.1, 0.5]"))
    assert cli.main(["render", str(path), "-o", str(tmp_path / "o.png")]) == 2
    assert "C = 4" in capsys.readouterr().err and fake.calls == []
    assert cli.main(["render", str(path), "-o", str(tmp_path / "o.exr")]) == 0
    assert dh.load_image(tmp_path / "o.exr").shape == (24, 32, 4)


def test_other_failures_exit_1_with_one_line(tiny, tmp_path, capsys, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("out of device memory\nlong details")

    monkeypatch.setattr(sys.modules["diffhall.render"], "render", broken)
    assert cli.main(["render", str(tiny), "-o", str(tmp_path / "o.png")]) == 1
    err = capsys.readouterr().err
    assert err == "diffhall: error: RuntimeError: out of device memory\n"


def test_help(capsys):
    assert cli.main(["--help"]) == 0
    text = capsys.readouterr().out
    assert "diffhall render" in text and "examples" in text
    assert "fit" in text and "demo" in text
    assert cli.main(["render", "--help"]) == 0
    text = capsys.readouterr().out
    for option in ("--output", "--camera", "--width", "--height", "--spp", "--depth", ".exr"):
        assert option in text
    assert cli.main([]) == 2  # no command: the help, on stderr
    assert "COMMAND" in capsys.readouterr().err


# -------------------------------------------------------------- end to end, subprocess


def test_subprocess_render_writes_a_valid_png(tiny, tiny_image, tmp_path):
    result = _run("render", str(tiny), "-o", "out.png", *SIZE, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert result.stderr == ""
    loaded = dh.load_image(tmp_path / "out.png")
    assert loaded.shape == (8, 8, 3)
    expected = np.clip(dh.srgb_encode(tiny_image), 0, 1)
    assert np.max(np.abs(dh.srgb_encode(loaded) - expected)) <= 1 / 255


def test_subprocess_bad_scene_exit_2_one_line_output_untouched(tiny, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(TINY.replace('eta = "glass"', "eta = -1.5"))
    out = tmp_path / "out.png"
    out.write_bytes(b"an earlier render")
    result = _run("render", str(bad), "-o", str(out), cwd=tmp_path)
    assert result.returncode == 2
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr
    line = TINY.splitlines().index('eta = "glass"') + 1
    assert lines[0].startswith(f"diffhall: {bad}:{line}: materials.glass.eta: expected")
    assert out.read_bytes() == b"an earlier render"
    assert result.stdout == ""


def test_subprocess_unwritable_output(tiny, tmp_path):
    result = _run("render", str(tiny), "-o", str(tmp_path / "no" / "out.png"), cwd=tmp_path)
    assert result.returncode == 2
    assert result.stderr.splitlines() == [
        f"diffhall: -o {tmp_path / 'no' / 'out.png'}: the folder "
        f"{tmp_path / 'no'} does not exist"
    ]
    assert not (tmp_path / "no").exists()
