"""diffhall.compiler: the compiler options of diffhall's entry points, at the top
level only (JAX refuses them on a jit nested in another trace)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import small_scene

import diffhall as dh
from diffhall import compiler

OPTIONS = {"xla_cpu_prefer_vector_width": 512}
REGION = {"xla_cpu_copy_insertion_use_region_analysis": True}


def _materials(s):
    return s.materials


@pytest.fixture
def tuned(monkeypatch):
    """compiler.jit with the options set, whatever this machine's CPU."""
    monkeypatch.setattr(compiler, "COMPILER_OPTIONS", OPTIONS)
    return compiler.jit


def test_options_follow_the_cpu_and_leave_xla_flags_alone(monkeypatch):
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    monkeypatch.setattr(compiler, "_cpu_has_avx512", lambda: True)
    assert compiler._options() == {**OPTIONS, **REGION}
    monkeypatch.setattr(compiler, "_cpu_has_avx512", lambda: False)
    assert compiler._options() == REGION
    monkeypatch.setattr(compiler, "_cpu_has_avx512", lambda: True)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_prefer_vector_width=256")
    assert compiler._options() == REGION
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_copy_insertion_use_region_analysis=false")
    assert compiler._options() == OPTIONS


def test_region_analysis_changes_no_value_of_the_render_or_its_gradient():
    # copy insertion decides where buffers are copied, not what is computed: the same
    # numbers, to the bit (the vector width, by contrast, changes roundings)
    scene = small_scene(24, 16)
    plain_render = jax.jit(dh.render, compiler_options={})
    # the target from the plain render compared below (a top-level dh.render would be a
    # compile of its own)
    target = plain_render(scene.set("materials.red.k_dr", 0.5))
    outputs = []
    for options in ({}, REGION):
        render = jax.jit(dh.render, compiler_options=options) if options else plain_render
        loss_and_grad = jax.jit(lambda s: dh.loss_and_grad(s, target, wrt=_materials),
                                compiler_options=options)
        outputs.append(jax.tree.leaves((render(scene), loss_and_grad(scene))))
    for plain, tuned in zip(*outputs):
        np.testing.assert_array_equal(plain, tuned)


def test_top_level_calls_compile_with_the_options_nested_calls_without(tuned):
    f = tuned(lambda x: jnp.sin(x) * 2.0)
    plain, calls = f._plain, []

    def spy(*args, **kwargs):
        calls.append(args)
        return plain(*args, **kwargs)

    f._plain = spy
    x = jnp.linspace(0.0, 1.0, 64)
    top = f(x)
    assert f._tuned._cache_size() == 1 and not calls
    # inside a jit, a scan and reverse mode: the plain jit, the same values
    nested = jax.jit(lambda x: f(x))(x)
    assert len(calls) == 1
    scanned = jax.lax.scan(lambda c, _: (c, f(c)), x, None, length=2)[1][0]
    grad = jax.grad(lambda x: jnp.sum(f(x)))(x)
    np.testing.assert_allclose(nested, top, rtol=1e-6)
    np.testing.assert_allclose(scanned, top, rtol=1e-6)
    np.testing.assert_allclose(grad, 2.0 * jnp.cos(x), rtol=1e-6)


def test_other_value_errors_are_raised(tuned):
    def bad(x):
        raise ValueError("not about compiler options")

    with pytest.raises(ValueError, match="not about compiler options"):
        tuned(bad)(jnp.ones(3))


def test_static_arguments_pass_through(tuned):
    f = tuned(lambda x, k: x * k, static_argnames=("k",))
    assert float(f(jnp.ones(()), k=3)) == 3.0
    assert float(jax.jit(lambda x: f(x, k=4))(jnp.ones(()))) == 4.0


def test_no_options_means_one_plain_jit(monkeypatch):
    monkeypatch.setattr(compiler, "COMPILER_OPTIONS", {})
    f = compiler.jit(lambda x: x + 1.0)
    assert f._tuned is None
    assert float(f(jnp.zeros(()))) == 1.0 and f._cache_size() == 1
