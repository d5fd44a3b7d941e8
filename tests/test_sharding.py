"""Scaling out (issue 7): renders and fits sharded over devices and processes.

The multi-device checks run in subprocesses with forced host devices
(``--xla_force_host_platform_device_count``), so this process keeps its one device;
the subprocess scripts live in ``tests/sharding_scripts/`` and print what they
measured as JSON, which the tests here judge.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import diffhall as dh
from diffhall import cli, sharding

SCRIPTS = Path(__file__).parent / "sharding_scripts"
sys.path.insert(0, str(SCRIPTS))

from _scenes import two_view_scene  # noqa: E402

TIMEOUT_S = 900  # generous: the CI machine's cores are shared


def _env(n_devices: int) -> dict[str, str]:
    env = dict(os.environ)
    flags = [f for f in env.get("XLA_FLAGS", "").split()
             if not f.startswith("--xla_force_host_platform_device_count")]
    env["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={n_devices}"])
    # forced host devices are CPU devices: keep an accelerator, if any, out of it
    env["JAX_PLATFORMS"] = "cpu"
    for name in (sharding.COORDINATOR_ENV, sharding.NUM_PROCESSES_ENV,
                 sharding.PROCESS_ID_ENV):
        env.pop(name, None)
    return env


def _run_script(name: str, n_devices: int) -> dict:
    proc = subprocess.run([sys.executable, str(SCRIPTS / name)], env=_env(n_devices),
                          capture_output=True, text=True, timeout=TIMEOUT_S)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run_processes(commands: list[list[str]], n_devices: int) -> list[subprocess.CompletedProcess]:
    """Start every command at once (they wait for each other) and collect them all."""
    procs = [subprocess.Popen(c, env=_env(n_devices), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for c in commands]
    results = []
    try:
        for c, p in zip(commands, procs, strict=True):
            out, err = p.communicate(timeout=TIMEOUT_S)
            results.append(subprocess.CompletedProcess(c, p.returncode, out, err))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return results


# ----------------------------------------------------------------- in this process


def test_sharded_tile_size_gives_every_device_a_tile():
    for n_pixels in (1, 7, 91, 120, 256, 65536, 65537):
        for n_devices in (1, 2, 3, 4, 8):
            for tile_size in (1, 16, 4096):
                mesh = _FakeMesh(n_devices)
                t = sharding.sharded_tile_size(n_pixels, min(tile_size, n_pixels), mesh)
                n_tiles = -(-n_pixels // t)
                assert 1 <= t <= tile_size
                assert n_tiles * t >= n_pixels
                # every device has work unless there are fewer pixels than devices
                assert n_tiles >= min(n_devices, n_pixels)
    # 256 x 256 over 4 devices: 4 tiles of 4096 each, no padding
    assert sharding.sharded_tile_size(65536, 4096, _FakeMesh(4)) == 4096


class _FakeMesh:
    """Just the mesh shape, which is all the tile arithmetic reads."""

    def __init__(self, n: int):
        self.shape = {sharding.PIXEL_AXIS: n}


def test_make_mesh_counts_and_refuses_bad_counts():
    mesh = sharding.make_mesh()
    assert sharding.mesh_size(mesh) == len(__import__("jax").devices())
    assert mesh.axis_names == (sharding.PIXEL_AXIS,)
    with pytest.raises(dh.InputError, match="devices"):
        sharding.make_mesh(0)
    with pytest.raises(dh.InputError, match="devices"):
        sharding.make_mesh(10_000)
    with pytest.raises(dh.InputError, match="at least one"):
        sharding.make_mesh([])


def test_distributed_settings_from_arguments_then_environment(monkeypatch):
    for name in (sharding.COORDINATOR_ENV, sharding.NUM_PROCESSES_ENV,
                 sharding.PROCESS_ID_ENV):
        monkeypatch.delenv(name, raising=False)
    assert sharding.distributed_settings() == dict(
        coordinator_address=None, num_processes=None, process_id=None)
    monkeypatch.setenv(sharding.COORDINATOR_ENV, "10.0.0.1:1234")
    monkeypatch.setenv(sharding.NUM_PROCESSES_ENV, "4")
    monkeypatch.setenv(sharding.PROCESS_ID_ENV, "3")
    assert sharding.distributed_settings() == dict(
        coordinator_address="10.0.0.1:1234", num_processes=4, process_id=3)
    # arguments win over the environment
    assert sharding.distributed_settings("127.0.0.1:99", 2, 1) == dict(
        coordinator_address="127.0.0.1:99", num_processes=2, process_id=1)
    monkeypatch.setenv(sharding.PROCESS_ID_ENV, "three")
    with pytest.raises(dh.InputError, match="JAX_PROCESS_ID.*'three'"):
        sharding.distributed_settings()


@pytest.mark.parametrize("args, message", [
    (("localhost", 2, 0), "HOST:PORT"),
    (("localhost:port", 2, 0), "HOST:PORT"),
    (("127.0.0.1:1234", 0, 0), "number of processes"),
    (("127.0.0.1:1234", 2, 2), "process id: expected 0 to 1"),
    (("127.0.0.1:1234", 2, -1), "process id"),
])
def test_distributed_settings_refuse_bad_values(monkeypatch, args, message):
    for name in (sharding.COORDINATOR_ENV, sharding.NUM_PROCESSES_ENV,
                 sharding.PROCESS_ID_ENV):
        monkeypatch.delenv(name, raising=False)
    with pytest.raises(dh.InputError, match=message):
        sharding.distributed_settings(*args)


@pytest.mark.parametrize("command", ["render", "fit"])
@pytest.mark.parametrize("extra, message", [
    (["--process-id", "1"], "--process-id: only used with --distributed"),
    (["--distributed", "--coordinator", "127.0.0.1:1", "--num-processes", "2",
      "--process-id", "5"], "process id: expected 0 to 1"),
    (["--distributed", "--coordinator", "nowhere"], "HOST:PORT"),
])
def test_cli_refuses_bad_distributed_options(tmp_path, capsys, command, extra, message):
    scene_path = tmp_path / "scene.toml"
    dh.save_scene(two_view_scene(), scene_path)
    fit_args = ["--target", str(tmp_path / "t.npy"), "--free", "materials.red.k_dr"]
    status = cli.main([command, str(scene_path), "-o", str(tmp_path / "out.npy"), *extra,
                       *(fit_args if command == "fit" else [])])
    err = capsys.readouterr().err
    assert status == 2
    assert message in err
    assert "Traceback" not in err
    assert not (tmp_path / "out.npy").exists()


# ------------------------------------------------------------------- subprocesses


def test_sharded_render_equals_single_device_render():
    out = _run_script("render_devices.py", 4)
    assert out["n_devices"] == 4
    tolerance = 1e-5 * max(1.0, out["scale"])  # float32 round-off, not a fudge
    for key in ("front/4", "side/2"):
        shapes = out[f"shape/{key}"]
        assert shapes[0] == shapes[1]
        assert out[f"image_devices/{key}"] == int(key.split("/")[1])
        assert out[f"image_diff/{key}"] <= tolerance, key
    assert out["searched"] and out["searched_diff"] <= tolerance
    assert out["terms_keys_equal"]
    assert out["terms_diff"] <= tolerance
    assert out["grad_finite"]
    assert out["grad_diff"] <= 1e-5 * out["grad_scale"]


def test_sharded_two_view_fit_equals_single_device_fit():
    out = _run_script("fit_devices.py", 4)
    assert out["n_devices"] == 4
    single, sharded = out["single"], out["sharded"]
    assert single["converged"] and sharded["converged"]
    for path, value in single["params"].items():
        # the valley floor is flat in float32: the two stop within round-off of
        # each other, far inside the fit's own uncertainty
        assert abs(sharded["params"][path] - value) <= max(1e-5, 0.05 * single["std_err"][path])
        assert sharded["std_err"][path] == pytest.approx(single["std_err"][path], rel=1e-3)
        # and both found the truth the noisy targets allow
        assert abs(value - out["truth"][path]) <= 5 * single["std_err"][path]
    assert sharded["loss"] == pytest.approx(single["loss"], rel=1e-5)
    # the same path down: step for step until both reach the round-off floor
    n = min(len(single["history"]), len(sharded["history"]), 6)
    assert n >= 3
    np.testing.assert_allclose(sharded["history"][:n], single["history"][:n], rtol=1e-4)
    assert single["history"][0] > 10 * single["loss"]  # the fit did move


def test_two_processes_render_the_single_process_image(tmp_path):
    """Two processes on 127.0.0.1, two host devices each, joined by
    ``diffhall render --distributed`` (jax.distributed, CPU collectives through
    gloo): one image over four devices, equal to a single-process render."""
    scene_path = tmp_path / "scene.toml"
    dh.save_scene(two_view_scene(depth=1), scene_path)
    port = _free_port()
    base = str(tmp_path / "image")
    script = str(SCRIPTS / "render_processes.py")
    commands = [[sys.executable, script, f"127.0.0.1:{port}", "2", str(i), str(scene_path),
                 base] for i in range(2)]
    results = _run_processes(commands, n_devices=2)
    for r in results:
        assert r.returncode == 0, r.stderr[-4000:]
    reports = [json.loads(r.stdout.strip().splitlines()[-1]) for r in results]
    assert sorted(rep["process_index"] for rep in reports) == [0, 1]
    for rep in reports:
        assert rep["process_count"] == 2
        assert rep["global_devices"] == 4 and rep["local_devices"] == 2
        assert rep["image_devices"] == 4
        assert not rep["fully_addressable"]  # the image really spans both processes

    reference = np.asarray(dh.render(dh.load_scene(scene_path), "side"))
    images = [np.load(f"{base}.cli.npy")] + [np.load(f"{base}.{i}.npy") for i in range(2)]
    for image in images:
        assert image.shape == reference.shape
        np.testing.assert_allclose(image, reference, rtol=0, atol=1e-5)
