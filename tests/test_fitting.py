"""fitting.fit: recovery of Hall parameters from noise-free renders, gauge, identifiability,
bounds and bad input.

Each problem is a scene builder taking the values being fitted; the target is the
render at the true values, the start the scene at values 30 % off (50 % for
exponents). Scenes of one problem share their structure, so LM and GN of a problem
(and the noise and PNG tests) reuse the compiled renders.
"""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

import diffhall as dh
import fitting
from fitting import _params

W = 64


def plastic(k_dr=0.7, k_sr=0.4, n=30.0, *, width=W, ambient=0.1):
    """(a) A plastic sphere under two lights (depth 0: local terms only)."""
    return dh.make_scene(
        cameras=dh.make_camera([0.0, 0.5, 5.0], [0.0, 0.0, 0.0], 30.0, width, width),
        materials={"plastic": dict(k_dr=k_dr, k_sr=k_sr, n=n, F_dr=[0.8, 0.3, 0.2])},
        objects=[dict(type="sphere", center=[0.0, 0.0, 0.0], radius=1.0, material="plastic")],
        lights=[dict(position=[4.0, 4.0, 5.0, 1.0], color=[1.0, 1.0, 1.0]),
                dict(position=[-5.0, 2.0, 3.0, 0.0], color=[0.5, 0.6, 0.8])],
        ambient=ambient, depth=0,
    )


def glass(eta=1.52, k_st=0.8, F_st=(0.9, 0.95, 0.85), *, width=W):
    """(b) A glass sphere resting on a checker floor, seen at an angle (depth 2).

    The floor seen through the sphere is what determines eta: its checker is
    box-filtered over the rays' footprints, so the loss changes smoothly as eta
    moves the refracted rays across cell edges (docs/model.md)."""
    return dh.make_scene(
        cameras=dh.make_camera([2.0, 1.6, 6.5], [2.0, -0.2, 2.0], 40.0, width, width),
        materials={
            "glass": dict(k_sr=0.1, k_st=k_st, n=50.0, n_t=20.0, eta=eta, F_st=list(F_st),
                          T=[0.5, 0.6, 0.7], fresnel="dielectric"),
            "floor": dict(k_dr=0.9, F_dr={"checker": {"colors": [[0.2, 0.2, 0.2],
                                                                 [0.9, 0.9, 0.9]],
                                                      "size": 0.8}}),
        },
        objects=[dict(type="sphere", center=[2.0, 0.0, 2.0], radius=1.0, material="glass"),
                 dict(type="plane", point=[0.0, -1.0, 0.0], normal=[0.0, 1.0, 0.0],
                      material="floor")],
        lights=[dict(position=[3.5, 4.0, 3.0, 1.0], color=[1.0, 1.0, 1.0])],
        ambient=0.1, background=[0.3, 0.4, 0.5], depth=2,
    )


def mirror(k_sr=0.8, medium_T=(0.85, 0.9, 0.95), *, width=W):
    """(c) A mirror sphere over a checker floor in an absorbing medium (depth 1)."""
    return dh.make_scene(
        cameras=dh.make_camera([0.0, 1.5, 5.0], [0.0, 0.0, 0.0], 40.0, width, width),
        materials={
            "mirror": dict(k_dr=0.05, k_sr=k_sr, n=200.0, F_sr=[0.95, 0.9, 0.8]),
            "floor": dict(k_dr=0.8, F_dr={"checker": {"colors": [[0.9, 0.9, 0.9],
                                                                 [0.2, 0.3, 0.2]],
                                                      "size": 0.7}}),
        },
        objects=[dict(type="sphere", center=[0.0, 0.0, 0.0], radius=1.0, material="mirror"),
                 dict(type="plane", point=[0.0, -1.05, 0.0], normal=[0.0, 1.0, 0.0],
                      material="floor")],
        lights=[dict(position=[3.0, 5.0, 4.0, 1.0], color=[1.0, 1.0, 1.0])],
        ambient=0.1, background=[0.4, 0.5, 0.7], medium_T=list(medium_T), depth=1,
    )


def two_views(k_dr=0.6, F_dr=(0.9, 0.4, 0.2), *, width=W):
    """(d) A diffuse sphere seen by two cameras (depth 0)."""
    return dh.make_scene(
        cameras=(dh.make_camera([0.0, 0.5, 5.0], [0.0, 0.0, 0.0], 30.0, width, width,
                                name="front"),
                 dh.make_camera([4.0, 2.0, 2.0], [0.0, 0.0, 0.0], 35.0, width, width,
                                name="side")),
        materials={"clay": dict(k_dr=k_dr, k_sr=0.2, n=20.0, F_dr=list(F_dr))},
        objects=[dict(type="sphere", center=[0.0, 0.0, 0.0], radius=1.0, material="clay")],
        lights=[dict(position=[4.0, 4.0, 5.0, 1.0], color=[1.0, 1.0, 1.0])],
        ambient=0.15, depth=0,
    )


# problem: (builder, true values, start values, free paths, camera names or None)
PROBLEMS = {
    "a_plastic": (plastic, dict(k_dr=0.7, k_sr=0.4, n=30.0),
                  dict(k_dr=0.7 * 1.3, k_sr=0.4 * 0.7, n=30.0 * 1.5),
                  ["materials.plastic.k_dr", "materials.plastic.k_sr", "materials.plastic.n"],
                  None),
    "b_glass": (glass, dict(eta=1.52, k_st=0.8, F_st=(0.9, 0.95, 0.85)),
                dict(eta=1.4, k_st=0.8 * 0.7, F_st=(0.9 * 1.3, 0.95 * 0.7, 0.85 * 1.2)),
                ["materials.glass.eta", "materials.glass.k_st", "materials.glass.F_st"],
                None),
    "c_mirror": (mirror, dict(k_sr=0.8, medium_T=(0.85, 0.9, 0.95)),
                 dict(k_sr=0.8 * 0.7, medium_T=(0.85 * 0.7, 0.9 * 0.7, 0.95 * 0.7)),
                 ["materials.mirror.k_sr", "medium.T"], None),
    "d_two_views": (two_views, dict(k_dr=0.6, F_dr=(0.9, 0.4, 0.2)),
                    dict(k_dr=0.6 * 0.7, F_dr=(0.9 * 0.7, 0.4 * 1.3, 0.2 * 1.3)),
                    ["materials.clay.k_dr", "materials.clay.F_dr"], ("front", "side")),
}


def targets_of(scene, cameras):
    if cameras is None:
        return dh.render(scene)
    return {name: dh.render(scene, name) for name in cameras}


def expected_values(scene, free):
    """The true values in the reported gauge: a (k, F) pair with max(F) = 1."""
    out = {path: np.asarray(scene.get(path), dtype=float) for path in free}
    for k, F in _params.PRODUCTS:
        for path in free:
            if path.endswith("." + k):
                F_path = path[: -len(k)] + F
                if F_path in out:
                    product = out[path] * out[F_path]
                    out[path] = np.asarray(product.max())
                    out[F_path] = product / product.max()
    return out


@pytest.mark.parametrize("solver", ["levenberg-marquardt", "gauss-newton"])
@pytest.mark.parametrize("problem", list(PROBLEMS))
def test_recovers_noise_free_parameters(problem, solver):
    build, true, start, free, cameras = PROBLEMS[problem]
    truth = build(**true)
    result = fitting.fit(build(**start), targets_of(truth, cameras), free, solver=solver,
                         progress=False)
    assert result.converged, result.message
    assert result.undetermined == ()
    expected = expected_values(truth, free)
    for path in free:
        got = np.asarray(result.params[path])
        rel = np.max(np.abs(got - expected[path]) / np.abs(expected[path]))
        assert rel <= 1e-4, f"{path}: fitted {got}, true {expected[path]} (rel. error {rel:.2e})"
    # the fitted scene renders the target
    assert result.loss < 1e-8
    assert len(result.history) == result.steps and result.history[-1] == pytest.approx(
        result.loss, rel=1e-2, abs=1e-10)
    # each parameter's path has one value per step and ends at its fitted value
    for path in free:
        steps = np.asarray(result.param_history[path])
        assert len(steps) == result.steps
        np.testing.assert_allclose(steps[-1], result.params[path], rtol=1e-5)


def test_undetermined_parameter_is_named_and_not_moved():
    # k_st = 0: the plastic sphere is opaque, so its F_st never reaches the image
    build, true, start, free, _ = PROBLEMS["a_plastic"]
    start_scene = build(**start).set("materials.plastic.F_st", [0.3, 0.5, 0.7])
    result = fitting.fit(start_scene, dh.render(build(**true)),
                         free + ["materials.plastic.F_st"], progress=False)
    assert result.undetermined == ("materials.plastic.F_st",)
    held = np.asarray(start_scene.get("materials.plastic.F_st"), dtype=float).tolist()
    assert result.params["materials.plastic.F_st"] == held  # exactly, not nearly
    assert result.std_err["materials.plastic.F_st"] is None
    assert any("materials.plastic.F_st" in note and "start value" in note
               for note in result.notes)
    # the determined ones are still recovered
    assert result.params["materials.plastic.k_dr"] == pytest.approx(0.7, rel=1e-4)
    assert json.loads(result.to_json())["undetermined"] == ["materials.plastic.F_st"]


def test_png_targets_recover_within_a_percent(tmp_path):
    build, true, start, free, _ = PROBLEMS["a_plastic"]
    # dimmer lights keep the highlights below 1: an 8-bit PNG clamps there
    dim = lambda s: s.set("lights.0.color", [0.55, 0.55, 0.55]).set(
        "lights.1.color", [0.25, 0.3, 0.4])
    path = tmp_path / "target.png"
    truth = dim(build(**true))
    target = dh.render(truth)
    assert float(target.max()) < 1.0
    dh.save_image(path, target)
    result = fitting.fit(dim(build(**start)), dh.load_image(path), free, progress=False)
    assert result.converged, result.message
    for path_, value in expected_values(truth, free).items():
        assert result.params[path_] == pytest.approx(float(value), rel=1e-2), path_


def test_result_json_follows_spec():
    build, true, start, free, cameras = PROBLEMS["d_two_views"]
    truth = build(**true)
    result = fitting.fit(build(**start), targets_of(truth, cameras), free, progress=False)
    data = json.loads(result.to_json())
    for key, kind in [("params", dict), ("std_err", dict), ("loss", float), ("steps", int),
                      ("converged", bool), ("solver", str), ("history", list)]:
        assert isinstance(data[key], kind), key
    assert set(data["params"]) == set(free) == set(data["std_err"])
    assert isinstance(data["params"]["materials.clay.F_dr"], list)
    assert max(data["params"]["materials.clay.F_dr"]) == pytest.approx(1.0)
    assert any("max(F_dr) = 1" in note for note in data["notes"])
    assert data["solver"] == "levenberg-marquardt"


@pytest.mark.parametrize("free, match", [
    (["materials.nope.k_dr"], "unknown material"),
    (["materials.plastic.shininess"], "unknown material field"),
    (["lights.7.color"], "index"),
    (["bogus"], "unknown parameter path"),
    (["materials.plastic.k_dr", "materials.plastic.k_dr"], "twice"),
    ([], "no parameter"),
])
def test_bad_free_paths_are_refused(free, match):
    scene = plastic(width=8)
    with pytest.raises(dh.SceneError, match=match):
        fitting.fit(scene, np.zeros((8, 8, 3)), free, progress=False)


def test_mismatched_targets_are_refused():
    scene = plastic(width=8)
    free = ["materials.plastic.k_dr"]
    with pytest.raises(dh.InputError, match=r"expected an image of shape \(8, 8, 3\)"):
        fitting.fit(scene, np.zeros((8, 9, 3)), free, progress=False)
    with pytest.raises(dh.InputError, match=r"shape \(8, 8, 3\).*got shape \(8, 8, 4\)"):
        fitting.fit(scene, np.zeros((8, 8, 4)), free, progress=False)
    with pytest.raises(dh.InputError, match="non-finite"):
        fitting.fit(scene, np.full((8, 8, 3), np.nan), free, progress=False)
    with pytest.raises(dh.SceneError, match="unknown camera"):
        fitting.fit(scene, {"nope": np.zeros((8, 8, 3))}, free, progress=False)
    with pytest.raises(dh.InputError, match="unknown solver"):
        fitting.fit(scene, np.zeros((8, 8, 3)), free, solver="adam", progress=False)


@pytest.mark.parametrize("bound, theta", [
    ("unit", [0.0, 0.2, 0.999, 1.0]),
    ("positive", [0.0, 0.5, 30.0, 2000.0]),
    ("above", [1.0, 1.33, 2.4]),
    ("below", [0.5, 0.9]),
    ("real", [-3.0, 0.0, 4.0]),
])
def test_reparametrisation_round_trips_inside_its_bounds(bound, theta):
    eta_medium = jnp.asarray(1.0)
    theta = jnp.asarray(theta)
    u = _params.to_unconstrained(bound, theta, eta_medium)
    back = _params.to_physical(bound, u, eta_medium)
    assert bool(jnp.all(jnp.isfinite(u)))
    inside = {"unit": (back > 0) & (back < 1), "positive": back > 0,
              "above": back > eta_medium, "below": (back > 0) & (back < eta_medium),
              "real": jnp.isfinite(back)}[bound]
    assert bool(jnp.all(inside))
    # values strictly inside round-trip; those on a bound move START_MARGIN inside
    np.testing.assert_allclose(back, theta, rtol=1e-5, atol=1.01 * _params.START_MARGIN)
    # far out in u the bound holds, not a clip: still a non-zero derivative
    far = _params.to_physical(bound, jnp.asarray([-30.0, 30.0]), eta_medium)
    assert bool(jnp.all(jnp.isfinite(far)))


def test_eta_bound_keeps_the_side_of_the_medium():
    scene = glass(width=8).set("medium.eta", 1.33)
    ps = _params.build_parameters(scene, ["materials.glass.eta", "materials.floor.k_dr"])
    assert {p.name: p.bound for p in ps}["materials.glass.eta"] == "above"
    below = _params.build_parameters(scene.set("materials.glass.eta", 1.0),
                                     ["materials.glass.eta"])
    assert below[0].bound == "below"


def test_products_are_formed_only_when_both_factors_are_free():
    scene = two_views(width=8)
    both = _params.build_parameters(scene, ["materials.clay.F_dr", "materials.clay.k_dr"])
    assert [p.name for p in both] == ["materials.clay.k_dr*F_dr"]
    one = _params.build_parameters(scene, ["materials.clay.F_dr", "materials.clay.k_sr"])
    assert [p.name for p in one] == ["materials.clay.F_dr", "materials.clay.k_sr"]


@pytest.mark.parametrize("solver", ["dogleg", "bfgs"])
def test_dogleg_and_bfgs_fit_too(solver):
    build, true, start, free, _ = PROBLEMS["a_plastic"]
    truth = build(**true)
    result = fitting.fit(build(**start), dh.render(truth), free, solver=solver,
                         max_steps=200, progress=False)
    assert result.solver == solver
    assert result.history[-1] < 1e-3 * result.history[0]
    for path, value in expected_values(truth, free).items():
        assert result.params[path] == pytest.approx(float(value), rel=1e-2), path


@pytest.mark.parametrize("solver", ["levenberg-marquardt", "bfgs"])
def test_a_fit_traces_the_renderer_once(solver, monkeypatch):
    # every solver's steps see the residuals through the one program that renders them
    # and takes their Jacobian (fitting/_fit.py's Linearised): the render is traced,
    # and compiled, once per fit, not again inside the solver's step
    import sys

    import jax

    from diffhall import ray_tree

    traces = []
    trace_rays = ray_tree.trace_rays

    def counted(*args, **kwargs):
        traces.append(1)
        return trace_rays(*args, **kwargs)

    build, true, start, free, _ = PROBLEMS["a_plastic"]
    target = dh.render(build(**true))
    # compiled in an earlier test (the recovery test's size): traced anew here, the
    # compiled programs read back from the suite's compilation cache
    jax.clear_caches()
    monkeypatch.setattr(sys.modules["diffhall.render"], "trace_rays", counted)
    result = fitting.fit(build(**start), target, free, solver=solver,
                         max_steps=200, progress=False)
    assert len(traces) == 1
    assert result.history[-1] < 1e-3 * result.history[0]
    # at most one Jacobian per step: the start's is the first step's (a step that
    # evaluates the point it stands at reuses its), and the last accepted point's
    # gives the std_err
    assert 1 <= result.jacobians == result.renders <= result.steps
    assert all(v is not None and v > 0 for v in result.std_err.values())


def test_solver_messages_and_progress_bar(capsys):
    build, true, start, free, _ = PROBLEMS["a_plastic"]
    # the same compiled start and step as the recovery test: the loop over steps, and
    # the progress bar, are on the host
    result = fitting.fit(build(**start), dh.render(build(**true)), free,
                         max_steps=2, progress=True)
    assert not result.converged and result.steps == 2
    assert "maximum number of steps" in result.message  # optimistix's own words
    err = capsys.readouterr().err
    assert "fit (levenberg-marquardt)" in err and "loss=" in err
