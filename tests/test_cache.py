"""The persistent compilation cache (diffhall/cache.py, docs/cache.md), in fresh
processes: where its folder is, that a second process compiles nothing the first
compiled, that it changes no result, and that a folder it cannot use costs one
warning and a compilation, never the run."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent

# What a fit, a render, loss_and_grad and derivative_images compile, small: prints
# one JSON line with the compilations JAX asked the cache for and those it found
# there, and saves the results to OUT.npz.
WORK = """
import json, sys
from jax._src import monitoring
events = []
monitoring.register_event_listener(lambda name, **kw: events.append(name))
import numpy as np
import diffhall as dh
import fitting
scene = dh.make_scene(
    cameras=dh.make_camera([0.0, 1.0, 5.0], [0.0, 0.0, 0.0], 40.0, 8, 8),
    materials={"red": dict(k_dr=0.7, k_sr=0.3, n=20.0, F_dr=[0.9, 0.2, 0.1])},
    objects=[dict(type="sphere", center=[0.0, 0.0, 0.0], radius=1.0, material="red")],
    lights=[dict(position=[4.0, 5.0, 5.0, 1.0], color=[1.0, 1.0, 1.0])],
    ambient=0.1, background=[0.05, 0.05, 0.1], depth=0)
image = dh.render(scene)
loss, grad = dh.loss_and_grad(scene, image * 0.5, wrt=lambda s: s.materials.k_dr)
jac = dh.derivative_images(scene, ["materials.red.k_dr"])
# the fit as the command line runs it, its traced programs kept (diffhall/traced.py):
# the traces of its Jacobian's body, none where the program was stored
from diffhall import traced
from fitting import _fit
jacobian_of, fit_traces = _fit._jacobian_of, []
def counting(*args, **kwargs):
    fit_traces.append(1)
    return jacobian_of(*args, **kwargs)
_fit._jacobian_of = counting
with traced.kept():
    result = fitting.fit(scene.set("materials.red.k_dr", 0.5), image, ["materials.red.k_dr"],
                         max_steps=3, progress=False)
_fit._jacobian_of = jacobian_of
np.savez(sys.argv[1], image=image, loss=loss, grad=grad,
         jac=np.asarray(jac["materials.red.k_dr"]), history=np.asarray(result.history),
         k_dr=np.asarray(result.params["materials.red.k_dr"]))
from diffhall import cache
print(json.dumps(dict(
    requests=events.count("/jax/compilation_cache/compile_requests_use_cache"),
    hits=events.count("/jax/compilation_cache/cache_hits"), fit_traces=len(fit_traces),
    folder=str(cache.enabled_dir()) if cache.enabled_dir() else None)))
"""

# A few small programs through diffhall's compiler: for the folder's own behaviour.
TINY = """
import json, sys
import jax.numpy as jnp
from diffhall import cache, compiler
f = compiler.jit(lambda x: jnp.sin(x) * 2.0 + 1.0)
y = f(jnp.linspace(0.0, 1.0, 7))
print(json.dumps(dict(y=[float(v) for v in y],
                      folder=str(cache.enabled_dir()) if cache.enabled_dir() else None)))
"""


def _env(tmp_path: Path, **changes) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("DIFFHALL_CACHE_DIR", "DIFFHALL_CACHE", "JAX_COMPILATION_CACHE_DIR")}
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")  # the platform's cache directory
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env.update({k: str(v) for k, v in changes.items()})
    return env


def _python(code: str, env: dict, *args) -> tuple[dict, str]:
    proc = subprocess.run([sys.executable, "-c", code, *map(str, args)], env=env,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1]), proc.stderr


def _entries(folder: Path) -> list[Path]:
    return sorted(folder.glob("*-cache")) if folder.is_dir() else []


def test_the_folder_is_under_the_platform_cache_directory_and_moved_by_its_variable(
        tmp_path):
    default = tmp_path / "xdg" / "diffhall" / "xla"
    out, _ = _python(TINY, _env(tmp_path))
    assert out["folder"] == str(default) and _entries(default)

    moved = tmp_path / "moved"
    out, _ = _python(TINY, _env(tmp_path, DIFFHALL_CACHE_DIR=moved))
    assert out["folder"] == str(moved) and _entries(moved)

    for off in ("0", "off"):
        out, _ = _python(TINY, _env(tmp_path / off, DIFFHALL_CACHE=off,
                                    DIFFHALL_CACHE_DIR=tmp_path / off / "cache"))
        assert out["folder"] is None
        assert not (tmp_path / off / "cache").exists()
        assert not (tmp_path / off / "xdg").exists()

    # JAX's own cache, where the user has set one, is left to them
    theirs = tmp_path / "theirs"
    out, _ = _python(TINY, _env(tmp_path, DIFFHALL_CACHE_DIR=tmp_path / "ours",
                                JAX_COMPILATION_CACHE_DIR=theirs))
    assert out["folder"] is None and not (tmp_path / "ours").exists()


def test_no_cache_flag_of_the_command_line(tmp_path):
    scene = ROOT / "data" / "scenes" / "mirror_checker.toml"
    folder = tmp_path / "cache"
    proc = subprocess.run(
        [sys.executable, "-m", "diffhall", "render", str(scene), "-o", str(tmp_path / "a.npy"),
         "--width", "8", "--height", "8", "--depth", "0", "--no-cache"],
        env=_env(tmp_path, DIFFHALL_CACHE_DIR=folder), capture_output=True, text=True,
        timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "a.npy").exists() and not folder.exists()


def test_a_second_process_compiles_nothing_and_results_do_not_change(tmp_path):
    folder = tmp_path / "cache"
    env = _env(tmp_path, DIFFHALL_CACHE_DIR=folder)
    # the first process compiles every program, as it would without the cache
    first, _ = _python(WORK, env, tmp_path / "first.npz")
    assert first["requests"] > 0 and first["hits"] < first["requests"] and _entries(folder)
    second, err = _python(WORK, env, tmp_path / "second.npz")
    # every program the second process needs, the first compiled and stored
    assert second["requests"] > 0 and second["hits"] == second["requests"], err
    # and traced: the fit's Jacobian is the stored program, its ray tree not traced again
    assert first["fit_traces"] >= 1 and second["fit_traces"] == 0, (first, second)
    a, b = (np.load(tmp_path / f"{n}.npz") for n in ("first", "second"))
    assert a.files == b.files and len(a.files) == 6
    for name in a.files:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    # damaged kept programs (the Jacobian's, the step's) are traced again, with one
    # warning, to the same result
    kept = _entries(folder / "traced")
    assert len(kept) == 2
    for stored in kept:
        stored.write_bytes(stored.read_bytes()[:100])
    third, err = _python(WORK, env, tmp_path / "third.npz")
    assert third["fit_traces"] >= 1 and len(_warnings(err)) == 1, err
    c = np.load(tmp_path / "third.npz")
    for name in a.files:
        np.testing.assert_array_equal(a[name], c[name], err_msg=name)


def _warnings(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if "CacheWarning" in line]


def test_damaged_entries_are_compiled_again_with_one_warning(tmp_path):
    folder = tmp_path / "cache"
    env = _env(tmp_path, DIFFHALL_CACHE_DIR=folder)
    clean, err = _python(TINY, env)
    assert not _warnings(err)
    entries = _entries(folder)
    assert len(entries) >= 2
    entries[0].write_bytes(entries[0].read_bytes()[: len(entries[0].read_bytes()) // 2])
    for entry in entries[1:]:
        entry.write_bytes(b"not a compiled program")
    out, err = _python(TINY, env)
    assert out == clean
    assert len(_warnings(err)) == 1 and "damaged" in err, err
    # the damaged entries were replaced: the next process is clean again
    out, err = _python(TINY, env)
    assert out == clean and not _warnings(err), err


@pytest.mark.parametrize("how", ["a file", "inside a file"])
def test_an_unusable_folder_costs_one_warning(tmp_path, how):
    (tmp_path / "file").write_text("not a folder")
    folder = tmp_path / "file" if how == "a file" else tmp_path / "file" / "cache"
    out, err = _python(TINY, _env(tmp_path, DIFFHALL_CACHE_DIR=folder))
    assert out["folder"] is None and len(out["y"]) == 7
    assert len(_warnings(err)) == 1 and str(folder) in err, err
    if how == "a file":
        return

    # the command line: one line on stderr, and the image is written
    scene = ROOT / "data" / "scenes" / "mirror_checker.toml"
    proc = subprocess.run(
        [sys.executable, "-m", "diffhall", "render", str(scene), "-o", str(tmp_path / "a.npy"),
         "--width", "8", "--height", "8", "--depth", "0"],
        env=_env(tmp_path, DIFFHALL_CACHE_DIR=folder), capture_output=True, text=True,
        timeout=600)
    assert proc.returncode == 0, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("diffhall: warning: compilation cache"), \
        proc.stderr
    assert (tmp_path / "a.npy").exists()


# Programs through diffhall.traced.call (kept whole, compiled), printing their results
# and whether this process compiled them: a linear solve (LAPACK's kernels, which a
# process that lowers nothing must still find) with fusions, and one that holds a host
# callback (a custom call the store cannot hold).
KEPT = """
import json, sys
import jax, jax.numpy as jnp, numpy as np
from diffhall import cache, traced
cache.enable()
compiled = []
compile_ = traced._compiled
def counting(*args):
    compiled.append(1)
    return compile_(*args)
traced._compiled = counting
def solve(a, b):
    q, r = jnp.linalg.qr(a)
    x = jax.scipy.linalg.solve_triangular(r, q.T @ b)
    return x, jnp.sort(jnp.cumsum(jnp.where(jnp.abs(b) > 0.3, b, 0.0)))
def called_back(b):
    return jax.pure_callback(lambda v: np.asarray(v) * 2.0, b, b) + 1.0
from diffhall import bvh, intersect
rng = np.random.default_rng(0)
centres = jnp.asarray(rng.uniform(-1.0, 1.0, (40, 3)), jnp.float32)
radii = jnp.asarray(rng.uniform(0.05, 0.2, 40), jnp.float32)
tree = bvh.build(np.asarray(centres))
def search(c, r, o, d):
    rows = jnp.concatenate([c, r[:, None]], axis=1)
    table = bvh.node_table(tree, c - r[:, None], c + r[:, None], bvh.in_slots(tree, rows),
                           tree.order)
    return bvh.nearest(tree, table, 4, intersect._sphere_leaf_roots, o, d,
                       intersect._SEARCHED[0][-1])
o = jnp.tile(jnp.asarray([[0.0, 0.0, 4.0]], jnp.float32), (64, 1))
d = centres[jnp.arange(64) % 40] - o
d = d / jnp.linalg.norm(d, axis=1, keepdims=True)
a = jnp.arange(18.0, dtype=jnp.float32).reshape(6, 3) ** 1.5
b = jnp.linspace(-3.0, 3.0, 6, dtype=jnp.float32)
with traced.kept():
    x, s = traced.call("test-solve", solve, a, b)
    y = traced.call("test-callback", called_back, b)
    t, i = traced.call("test-search", search, centres, radii, o, d, static=(tree.digest,))
print(json.dumps(dict(x=np.asarray(x).tolist(), s=np.asarray(s).tolist(),
                      y=np.asarray(y).tolist(), t=np.asarray(t).tolist(),
                      i=np.asarray(i).tolist(), compiled=len(compiled))))
"""


def test_kept_programs_run_in_the_processes_that_load_them(tmp_path):
    """A program diffhall.traced keeps is compiled once and runs, with the same
    results, in the processes that load it: LAPACK's kernels and diffhall._search's
    found, and nothing missing where the program it stored had been compiled after
    JAX's own cache held it; a program with a host callback is not kept, and still
    runs."""
    folder = tmp_path / "cache"
    env = _env(tmp_path, DIFFHALL_CACHE_DIR=folder)
    first, err = _python(KEPT, env)
    assert first["compiled"] == 3 and not _warnings(err), err
    assert min(first["i"]) >= 0  # every ray hits a sphere
    kept = [entry.read_bytes() for entry in _entries(folder / "traced")]
    assert len(kept) == 3 and sum(b"cannot be stored" in entry for entry in kept) == 1
    second, err = _python(KEPT, env)
    # the solve is loaded; the callback's program is compiled by a plain jit
    assert second == dict(first, compiled=0) and not _warnings(err), err
    # kept programs removed, JAX's entries left: compiled again, not read from JAX's
    # cache (what XLA serialises from a loaded program lacks its kernels)
    for entry in _entries(folder / "traced"):
        entry.unlink()
    third, _ = _python(KEPT, env)
    assert third == dict(first, compiled=3)
    fourth, err = _python(KEPT, env)
    assert fourth == dict(first, compiled=0) and not _warnings(err), err


def test_two_processes_can_fill_one_folder_at_once(tmp_path):
    folder = tmp_path / "cache"
    env = _env(tmp_path, DIFFHALL_CACHE_DIR=folder)
    procs = [subprocess.Popen([sys.executable, "-c", TINY], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    assert all(not _warnings(err) for _, err in outs), outs
    results = [json.loads(out.strip().splitlines()[-1]) for out, _ in outs]
    assert results[0] == results[1]
    assert not list(folder.glob(".tmp-*"))  # no half-written entry left behind
    again, err = _python(TINY, env)
    assert again == results[0] and not _warnings(err)


def test_a_render_reporting_progress_is_the_same_image_from_storable_programs(scene):
    import diffhall as dh
    from diffhall import cache

    calls = []
    image = dh.render(scene, tile_size=32, progress=lambda done, total: calls.append(
        (done, total)))
    # 16 x 16 pixels in 8 tiles of 32, one group of tiles a call: no host callback
    # inside a compiled program
    assert calls == [(k, 8) for k in range(1, 9)]
    np.testing.assert_array_equal(image, dh.render(scene, tile_size=32))
    # the suite's own cache folder (conftest) holds the program of a group of tiles
    assert list(cache.enabled_dir().glob("jit__render_group-*-cache"))


def test_a_kept_traced_program_gives_the_same_image(scene, monkeypatch):
    """The command line's render through a compiled program kept on disk
    (diffhall/traced.py) is the image a plain render gives, and a process that has
    forgotten it loads it from the file, without tracing or compiling it again."""
    import diffhall as dh
    from diffhall import traced

    image = np.asarray(dh.render(scene))
    with traced.kept():
        kept = np.asarray(dh.render(scene))
    np.testing.assert_array_equal(kept, image)

    def not_again(*args, **kwargs):
        raise AssertionError("traced again")

    traced.forget()
    monkeypatch.setattr(traced, "_compiled", not_again)
    with traced.kept():
        loaded = np.asarray(dh.render(scene))
    np.testing.assert_array_equal(loaded, image)
    # outside kept(), nothing goes through the store
    assert not traced.active()
    monkeypatch.setattr(traced, "_store", not_again)
    assert np.asarray(dh.render(scene.set("ambient.color", 0.2))).shape == image.shape


def test_a_hinted_run_loads_the_programs_the_last_one_called_ahead(scene, monkeypatch):
    """``kept(hint)`` (the command line's, named by its arguments) stores the keys of
    the programs called within it; the next ``kept`` of that hint loads them in a
    thread before they are asked for, and gives the same image. A hint naming programs
    that are not there, or not keys at all, loads nothing and changes nothing."""
    import diffhall as dh
    from diffhall import traced

    image = np.asarray(dh.render(scene))
    traced.forget()
    with traced.kept(hint="test-hint"):
        assert not traced._pending  # nothing stored under the hint yet
        np.testing.assert_array_equal(np.asarray(dh.render(scene)), image)
    store = traced._store()
    hint_key = traced._hint_key("test-hint")
    keys = store.get(hint_key).decode().split("\n")
    assert len(keys) == 1 and store.get(keys[0]) is not None

    traced.forget()
    loads = []
    loaded = traced._loaded
    monkeypatch.setattr(traced, "_loaded", lambda data, key: (
        loads.append((key, threading.current_thread().name)), loaded(data, key))[1])
    with traced.kept(hint="test-hint"):
        assert list(traced._pending) == keys
        np.testing.assert_array_equal(np.asarray(dh.render(scene)), image)
    assert loads == [(keys[0], "diffhall-prefetch")]  # once, and not by the caller

    traced.forget()
    store.put(hint_key, b"\n".join([b"0" * 64, b"not a key", bytes([0xff])]))
    loads.clear()
    with traced.kept(hint="test-hint"):
        np.testing.assert_array_equal(np.asarray(dh.render(scene)), image)
    assert loads == [(keys[0], "MainThread")]
    assert store.get(hint_key).decode().split("\n") == keys  # the hint made right
