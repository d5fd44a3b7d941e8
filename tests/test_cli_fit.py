"""``diffhall fit`` and ``diffhall demo`` end to end (docs/cli.md)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import diffhall as dh
from diffhall.cli import main


def _scene(k_dr=0.7, n=30.0):
    return dh.make_scene(
        cameras=dh.make_camera([0.0, 0.5, 5.0], [0.0, 0.0, 0.0], 30.0, 16, 16),
        materials={"red": dict(k_dr=k_dr, k_sr=0.4, n=n, F_dr=[0.8, 0.3, 0.2])},
        objects=[dict(type="sphere", center=[0.0, 0.0, 0.0], radius=1.0, material="red")],
        lights=[dict(position=[4.0, 4.0, 5.0, 1.0], color=[1.0, 1.0, 1.0])],
        ambient=0.1, depth=0,
    )


@pytest.fixture
def files(tmp_path):
    start = tmp_path / "start.toml"
    dh.save_scene(_scene(k_dr=0.5, n=45.0), start)
    target = tmp_path / "target.npy"
    dh.save_image(target, np.asarray(dh.render(_scene())))
    return tmp_path, start, target


def test_fit_writes_result_json_and_the_fitted_scene_round_trips(files, capsys):
    folder, start, target = files
    out, fitted, plot = folder / "result.json", folder / "fitted.toml", folder / "fit.png"
    rc = main(["fit", str(start), "--target", str(target),
               "--free", "materials.red.k_dr", "materials.red.n", "-o", str(out),
               "--save-scene", str(fitted), "--plot", str(plot)])
    assert rc == 0, capsys.readouterr().err
    data = json.loads(out.read_text())
    assert set(data) >= {"params", "std_err", "loss", "steps", "converged", "solver",
                         "history"}
    assert data["converged"] and data["solver"] == "levenberg-marquardt"
    assert data["params"]["materials.red.k_dr"] == pytest.approx(0.7, rel=1e-4)
    assert data["params"]["materials.red.n"] == pytest.approx(30.0, rel=1e-4)
    assert isinstance(data["std_err"]["materials.red.n"], float)
    assert len(data["history"]) == data["steps"]
    back = dh.load_scene(fitted)
    for path, value in data["params"].items():
        assert float(back.get(path)) == pytest.approx(value, rel=1e-6)
    assert plot.stat().st_size > 0
    assert "materials.red.k_dr" in capsys.readouterr().out


def test_camera_named_target_and_gauge_note(files, capsys):
    folder, start, target = files
    out = folder / "r.json"
    rc = main(["fit", str(start), "--target", f"default={target}",
               "--free", "materials.red.k_dr", "materials.red.F_dr", "-o", str(out),
               "--solver", "gauss-newton", "--max-steps", "30"])
    assert rc == 0, capsys.readouterr().err
    data = json.loads(out.read_text())
    assert max(data["params"]["materials.red.F_dr"]) == pytest.approx(1.0)
    assert any("max(F_dr) = 1" in n for n in data["notes"])
    assert "max(F_dr) = 1" in capsys.readouterr().out


def _bad(argv, capsys, *expected):
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    for text in expected:
        assert text in err, err
    return err


def test_bad_input_exits_2_and_leaves_outputs_alone(files, capsys):
    folder, start, target = files
    out = folder / "result.json"
    out.write_text("earlier result\n")
    base = ["fit", str(start), "-o", str(out)]
    _bad(base + ["--target", str(target), "--free", "materials.blue.k_dr"], capsys,
         "materials.blue.k_dr", "unknown material")
    _bad(base + ["--target", str(target), "--free", "materials.red.glow"], capsys,
         "materials.red.glow")
    small = folder / "small.npy"
    dh.save_image(small, np.zeros((8, 8, 3)))
    _bad(base + ["--target", str(small), "--free", "materials.red.k_dr"], capsys,
         "small.npy", "16x16")
    four = folder / "four.npy"
    np.save(four, np.zeros((16, 16, 4), dtype=np.float32))
    _bad(base + ["--target", str(four), "--free", "materials.red.k_dr"], capsys, "four.npy")
    broken = folder / "broken.png"
    broken.write_bytes(b"not a png at all")
    _bad(base + ["--target", str(broken), "--free", "materials.red.k_dr"], capsys,
         "broken.png")
    _bad(base + ["--target", str(folder / "missing.exr"), "--free", "materials.red.k_dr"],
         capsys, "missing.exr")
    _bad(base + ["--target", f"top={target}", "--free", "materials.red.k_dr"], capsys,
         "top")
    _bad(["fit", str(start), "--target", str(target), "--free", "materials.red.k_dr",
          "-o", str(folder / "no" / "such" / "r.json")], capsys, "does not exist")
    assert out.read_text() == "earlier result\n"
    assert sorted(p.name for p in folder.iterdir()) == [
        "broken.png", "four.npy", "result.json", "small.npy", "start.toml", "target.npy"]


def test_demo_runs_end_to_end(tmp_path):
    env = dict(os.environ)  # carries the suite's DIFFHALL_CACHE_DIR from conftest
    proc = subprocess.run([sys.executable, "-m", "diffhall", "demo"], cwd=tmp_path,
                          capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "true" in proc.stdout and "start" in proc.stdout and "fitted" in proc.stdout
    folder = tmp_path / "diffhall-demo"
    for name in ("target.png", "start.png", "fitted.png", "fit.png", "result.json",
                 "fitted.toml"):
        assert (folder / name).stat().st_size > 0, name
    result = json.loads((folder / "result.json").read_text())
    assert result["converged"]
    truth = dh.load_scene(folder / "fitted.toml")
    assert float(truth.get("materials.plastic.n")) == pytest.approx(40.0, rel=1e-3)
