"""``fit``: optimistix solvers on the residuals between renders and target images.

``fn(y, args)`` takes ``y``, the unconstrained free parameters (a dict keyed by
parameter name), and ``args = (scene, targets, theta0)``: the frozen scene, the
target images and the start values. The solver's loop runs on the host over three
compiled programs: the residuals and their Jacobian at a point (``_jacobian``, the
only one that renders), the solver's start and one step (see ``_solve``), which
report each step's loss to the progress bar; everything static (which parameters,
which cameras, the scene's structure) is part of the compiled programs' keys, every
value is traced, so a second fit of a scene with the same structure and different
values reuses them, in this process and, through the persistent cache, in the next.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.flatten_util import ravel_pytree
from jaxtyping import Array

import diffhall as dh
from diffhall import traced
from diffhall.compiler import COMPILER_OPTIONS
from diffhall.sharding import to_host

from . import _camera, _loss, _params, _targets
from ._progress import default_progress, progress_bar
from ._result import FitResult
from ._solvers import SOLVERS
from ._uncertainty import Identifiability, identifiability, standard_errors

_LEAST_SQUARES_OPTIONS = {"jac": "fwd"}  # forward mode: p JVPs, p = a handful of parameters


def make_solver(name: str, *, rtol: float, atol: float) -> Any:
    """The optimistix solver called ``name`` (one of :data:`SOLVERS`)."""
    if name == "levenberg-marquardt":
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    if name == "gauss-newton":
        return optx.GaussNewton(rtol=rtol, atol=atol)
    if name == "dogleg":
        return optx.Dogleg(rtol=rtol, atol=atol)
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    raise dh.InputError(f"unknown solver {name!r} (known: {', '.join(SOLVERS)})")


class Residuals(eqx.Module):
    """fn(y, args): each target view's residuals, flattened and concatenated: the
    render through the view's camera (gains, response) minus the stored values, 0 at
    pixels not fitted, rewritten for a robust loss (fitting/_camera.py, _loss.py)."""

    params: tuple[_params.Parameter, ...] = eqx.field(static=True)
    cameras: tuple[int, ...] = eqx.field(static=True)  # camera index of each target
    mesh: Any = eqx.field(static=True, default=None)  # devices to split pixels over, or None
    views: tuple[_camera.ViewModel, ...] = eqx.field(static=True, default=())
    loss: _loss.Loss = eqx.field(static=True, default=_loss.Loss())

    def scene(self, y: Mapping[str, Array], args: tuple) -> dh.Scene:
        scene, _, theta0 = args
        return _params.apply(scene, self.params, y, theta0)

    def __call__(self, y: Mapping[str, Array], args: tuple) -> tuple[Array, None]:
        base, targets, theta0 = args
        scene = self.scene(y, args)
        theta = _params.physical_values(base, self.params, y, theta0)
        parts = []
        # without views: plain linear images, every pixel fitted (benchmarks/ build these)
        views = self.views or tuple(_camera.ViewModel(c, "", None, None)
                                    for c in self.cameras)
        for cam, target, view in zip(self.cameras, targets, views):
            if not isinstance(target, _camera.Target):
                linear = _camera.Response("linear").as_array(target.dtype)
                target = _camera.Target(target, jnp.ones((), target.dtype), linear)
            g = _camera.gain(view, theta, scene.n_channels, scene.ambient.dtype)
            image = dh.render(scene, cam, mesh=self.mesh)
            parts.append(_camera.compare(view, image, g, target).ravel())
        return self.loss.residuals(jnp.concatenate(parts)), None


class Linearised(eqx.Module):
    """fn(y, args) with ``args = (r, J, y_at)``: r + J (y - y_at), the residuals'
    first-order expansion at y_at (y flattened as ``ravel_pytree`` does), which equals
    the residuals and their Jacobian at y_at. What the solver's steps see: a step
    evaluates its function at one point only, its state's ``y_eval``, where the host
    has computed r and J with ``_jacobian``; so ``_step`` holds no render, and the
    fit compiles one program with a render in it, not two."""

    def __call__(self, y: Mapping[str, Array], args: tuple) -> tuple[Array, None]:
        r, J, y_at = args
        flat, _ = ravel_pytree(y)
        return r + J @ (flat - y_at), None


class _HalfSumOfSquares(eqx.Module):
    """The scalar 0.5 |r|^2 that minimisers (BFGS) see."""

    residuals: Residuals | Linearised

    def __call__(self, y, args):
        r, aux = self.residuals(y, args)
        return 0.5 * jnp.sum(r**2), aux


def _loss_of_state(state: Any, m: int) -> Array:
    """The mean squared residual at the last accepted point, from the solver state."""
    f_info = state.f_info
    if hasattr(f_info, "residual"):
        return jnp.mean(f_info.residual**2)
    return 2.0 * f_info.f / m


# diffhall's compiler options (512-bit vectors on CPUs with AVX-512) for the fit's own
# compilations, which hold the renders (fits are not traced inside other jits)
_jit = eqx.filter_jit(compiler_options=COMPILER_OPTIONS or None)

# The solver loop: optimistix's own (``optimistix._iterate.iterative_solve``, which
# ``optx.least_squares`` and ``optx.minimise`` run in a ``lax.while_loop``), here in
# Python over compiled programs: ``_jacobian`` (the residuals and their Jacobian at the
# point the next step evaluates), ``_start`` (``solver.init`` and ``solver.terminate``)
# and ``_step`` (``solver.step`` and ``solver.terminate``), the last two on the
# residuals' expansion at that point (``Linearised``), which is exact there.
# Why not call ``optx.least_squares``: a loop on the host shows progress and records
# each step's loss and y without a host callback inside a compiled program, and JAX's
# persistent cache stores no program that holds a callback (docs/cache.md): with one,
# the biggest program of a fit is compiled again in every process. Why the expansion:
# the Jacobian is computed by one program, which the identifiability checks at the
# start and at the solution call too, instead of by a second copy of the render and
# its derivatives inside ``_step``. Each step waits for the last to decide whether to
# go on, which costs nothing next to a step (a render and its Jacobian). What is
# copied: the init / step / terminate sequence, and the result of a loop that ran out
# of steps (``nonlinear_max_steps_reached``). What is added: a step into non-finite
# values ends the solve at the last finite point. The state crosses between the
# programs as its array leaves; the rest of it (static parts) is rebuilt inside
# ``_step`` from a traced ``solver.init``, so every step calls the same compiled
# ``_step``. A fit sharded over a mesh runs the same loop: only ``_jacobian``'s render
# is split over the devices.

_TAGS = frozenset()


def _objective(solver, fn):
    """(the function the solver sees, its options)."""
    if isinstance(solver, optx.AbstractMinimiser):
        return _HalfSumOfSquares(fn), {}
    return fn, dict(_LEAST_SQUARES_OPTIONS)


def _template(solver, objective, y, args, options):
    """A solver state of the structure the loop carries. Traced inside ``_step`` for
    its structure only: its arrays are unused, and compiled away. (An abstract
    evaluation, ``eqx.filter_eval_shape``, gives a state of another structure where
    the residuals are sharded over a mesh.)"""
    f_struct, aux_struct = jax.eval_shape(objective, y, args)
    return solver.init(objective, y, args, options, f_struct, aux_struct, _TAGS)


def _state_leaves(state, where: tuple[bool, ...]) -> list:
    """The state's array leaves: those ``where`` marks, in the order of its leaves."""
    return [x for x, keep in zip(jax.tree_util.tree_leaves(state), where, strict=True)
            if keep]


def _state_of(template, leaves, where: tuple[bool, ...]):
    """The state from its array leaves, the rest from ``template``."""
    flat, treedef = jax.tree_util.tree_flatten(template)
    arrays = iter(leaves)
    flat = [next(arrays) if keep else x for x, keep in zip(flat, where, strict=True)]
    return jax.tree_util.tree_unflatten(treedef, flat)


@_jit
def _start(solver, fn, y0, args):
    """The solver state at ``y0`` (its array leaves, and which of its leaves they are),
    whether to stop there, and the point its first step evaluates."""
    objective, options = _objective(solver, fn)
    f_struct, aux_struct = jax.eval_shape(objective, y0, args)
    state = solver.init(objective, y0, args, options, f_struct, aux_struct, _TAGS)
    terminate, result = solver.terminate(objective, y0, args, options, state, _TAGS)
    # static (a tuple of bools): the state's own shapes and structures
    # (ShapeDtypeStructs in it included) are told apart from its arrays
    where = tuple(bool(eqx.is_array(x)) for x in jax.tree_util.tree_leaves(state))
    return _state_leaves(state, where), where, terminate, result, state.y_eval


def _step_of(solver, fn, y, args, leaves, where, good_y):
    """One solver step from ``y``: the new y, state leaves, whether to stop, the
    result, the mean squared residual, the last y with finite residuals, and the
    point the next step evaluates."""
    objective, options = _objective(solver, fn)
    state = _state_of(_template(solver, objective, y, args, options), leaves, where)
    m = jax.eval_shape(fn, y, args)[0].shape[0]
    y, state, _ = solver.step(objective, y, args, options, state, _TAGS)
    terminate, result = solver.terminate(objective, y, args, options, state, _TAGS)
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v))
                                for v in jax.tree_util.tree_leaves(y)]))
    result = optx.RESULTS.where(finite, result, optx.RESULTS.nonfinite)
    loss = _loss_of_state(state, m)
    # a step into non-finite residuals ends the solve; report the last finite point
    good_y = jax.tree_util.tree_map(lambda a, b: jnp.where(jnp.isfinite(loss), a, b),
                                    y, good_y)
    return y, _state_leaves(state, where), terminate, result, loss, good_y, state.y_eval


_step = _jit(_step_of)


def _stepped(solver, fn, y, args, leaves, where, good_y):
    """:func:`_step`; in the command line, by a compiled program kept on disk."""
    if not traced.active():
        return _step(solver, fn, y, args, leaves, where, good_y)

    def step(y, args, leaves, good_y):
        out = _step_of(solver, fn, y, args, leaves, where, good_y)
        # the result as its array: an enumeration's node does not survive pickling
        return out[:3] + (out[3]._value,) + out[4:]

    # the solver and the residuals' function are static: their printed form, values of
    # their arrays included, goes into the key
    static = (eqx.tree_pformat(solver, short_arrays=False),
              eqx.tree_pformat(fn, short_arrays=False), where)
    out = traced.call("fit-step", step, y, args, leaves, good_y, static=static,
                      compiler_options=COMPILER_OPTIONS or None)
    result = jax.tree_util.tree_unflatten(
        jax.tree_util.tree_structure(optx.RESULTS.successful), [out[3]])
    return out[:3] + (result,) + out[4:]


def _flat_on_host(y) -> np.ndarray:
    """``ravel_pytree(y)[0]`` as a NumPy array, made on the host (each of JAX's own
    operations outside a program is a program of its own to look up)."""
    leaves = jax.tree_util.tree_leaves(y)
    if not leaves:
        return np.asarray(ravel_pytree(y)[0])
    return np.concatenate([np.ravel(np.asarray(x)) for x in leaves])


class _Evaluation:
    """The residuals r and their Jacobian J at a point y, and y flattened."""

    def __init__(self, fn, y, args):
        self.y = _flat_on_host(y)
        if fn.mesh is None and traced.active():
            # the command line's: traced once per structure, across processes too
            self.r, self.J = traced.call("fit-jacobian", _jacobian_of, fn, y, args,
                                         compiler_options=COMPILER_OPTIONS or None)
        else:
            self.r, self.J = _jacobian(fn, y, args)

    def at(self, y) -> bool:
        return np.array_equal(_flat_on_host(y), self.y)


def _solve(solver, fn, y0, args, max_steps, on_step=None, at_y0=None):
    """Run ``solver`` from ``y0`` for at most ``max_steps`` steps; ``on_step(loss)``
    after each. ``at_y0``: the :class:`_Evaluation` at y0, if made already. Returns
    (y, steps, terminate, result, losses, ys, evaluations, at_y): y the last point with
    finite residuals, losses and ys one per step, the number of evaluations of the
    residuals and their Jacobian made, and the one at y (None where y is not among
    them)."""
    linear = Linearised()
    made = 0
    if at_y0 is None or not at_y0.at(y0):
        at_y0 = _Evaluation(fn, y0, args)
        made += 1
    # the solver moves z = y / scale (see column_scale)
    flat0, unravel = ravel_pytree(y0)
    scale_on_host = np.asarray(column_scale(to_host(at_y0.J)), dtype=flat0.dtype)
    scale = jax.device_put(scale_on_host)  # (jnp.asarray would be a program of its own)

    def to_y(z):
        return unravel(z * scale)

    def expansion(at):
        """``Linearised``'s args: the expansion at ``at``, in the solver's coordinates."""
        return at.r, at.J * scale, jax.device_put(np.asarray(at.y, at.J.dtype) / scale_on_host)

    z0 = jax.device_put(at_y0.y / scale_on_host)  # at_y0 is at y0 by now
    leaves, where, terminate, result, z_eval = _start(solver, linear, z0, expansion(at_y0))
    z = good_z = z0
    at_y = at_good = at_last = at_y0
    losses, ys, steps = [], [], 0
    while (steps < max_steps and not bool(terminate)
           and bool(result == optx.RESULTS.successful)):
        y_eval = to_y(z_eval)
        if at_y.at(y_eval):
            at_eval = at_y
        elif at_last.at(y_eval):
            # a rejected step can propose the point it proposed before (near a float
            # floor, the damped step barely shrinks): evaluated once
            at_eval = at_last
        else:
            at_eval = at_last = _Evaluation(fn, y_eval, args)
            made += 1
        z, leaves, terminate, result, loss, good_z, z_eval = _stepped(
            solver, linear, z, expansion(at_eval), leaves, where, good_z)
        if at_eval.at(to_y(z)):  # the step accepted the point it evaluated
            at_y = at_eval
        if np.isfinite(float(loss)):
            at_good = at_y
        steps += 1
        losses.append(loss)
        ys.append(to_y(z))
        if on_step is not None:
            on_step(loss)
    if bool(result == optx.RESULTS.successful) and not bool(terminate):
        result = optx.RESULTS.nonlinear_max_steps_reached
    good_y = to_y(good_z)
    return (good_y, steps, bool(terminate), result, losses, ys, made,
            at_good if at_good.at(good_y) else None)


COLUMN_RATIO_FLOOR = 1e-2
"""The solver's coordinates are scaled so that no Jacobian column is weaker than this
fraction of the strongest (:func:`column_scale`)."""


def column_scale(J: np.ndarray) -> np.ndarray:
    """Per coordinate, the scale s of the coordinates z = y / s the solver moves: a
    Jacobian column weaker than :data:`COLUMN_RATIO_FLOOR` times the strongest is
    scaled up to about that ratio, the others keep s = 1 (the fit as unscaled); each s
    is a power of two, so that y = s z is exact.

    Without it a fit of parameters of very different sensitivity stalls: an index n_d
    changes the image ~1e4 times more per unit than an Abbe number does, and the
    damped steps of Levenberg-Marquardt (a multiple of the identity, in float32) never
    move the insensitive one. Equalising every column instead changes which minimum
    fits of moderately different sensitivities (1e-2 and above) reach."""
    norms = np.sqrt(np.sum(np.square(np.asarray(J, dtype=np.float64)), axis=0))
    used = np.isfinite(norms) & (norms > 0)
    if not np.any(used):
        return np.ones(norms.shape)
    floor = COLUMN_RATIO_FLOOR * np.max(norms[used])
    ratio = np.where(used, floor / np.where(used, norms, 1.0), 1.0)
    return np.exp2(np.round(np.log2(np.maximum(ratio, 1.0))))


def _jacobian_of(fn, y, args):
    """The residuals and their Jacobian (m, p) with respect to the flat y (forward mode)."""
    flat, unravel = ravel_pytree(y)

    def residual(v):
        r = fn(unravel(v), args)[0]
        return r, r  # the residuals once, from the primal of jacfwd's JVPs

    J, r = jax.jacfwd(residual, has_aux=True)(flat)
    return r, J


_jacobian = _jit(_jacobian_of)


@_jit
def _reported(params, scene, y, theta0):
    """The reported values (flat, in path order) and their Jacobian with respect to y."""
    flat, unravel = ravel_pytree(y)

    def values(v):
        out = _params.reported_values(scene, params, unravel(v), theta0)
        return ravel_pytree(out)[0]

    return values(flat), jax.jacfwd(values)(flat)


# ------------------------------------------------------------------------------ fit


def fit(
    scene: dh.Scene,
    targets: Any,
    free: Sequence[str],
    *,
    solver: str = "levenberg-marquardt",
    max_steps: int = 100,
    rtol: float = 1e-6,
    atol: float = 1e-6,
    progress: bool | None = None,
    mesh: Any = None,
    camera: Mapping[str, bool] | None = None,
    response: str | Mapping[str, str] | None = None,
    masks: Any = None,
    loss: str = "l2",
) -> FitResult:
    """Fit the parameters ``free`` of ``scene`` so that its renders match ``targets``.

    ``targets`` is one image (H, W, C) for the scene's first camera, or a mapping
    camera name -> image (the views are fitted jointly, their residuals concatenated).
    ``free`` lists parameter paths (docs/cli.md): ``materials.NAME.FIELD``,
    ``lights.I.color``, ``ambient.color``, ``medium.T`` and any other path
    ``scene.get`` knows. ``scene`` holds the start values. ``solver`` is one of
    :data:`SOLVERS`; ``rtol``/``atol`` are optimistix's tolerances on the
    unconstrained parameters and the residuals. ``progress`` shows a tqdm bar over
    steps (default: on in a terminal or notebook). ``mesh``
    (:func:`diffhall.sharding.make_mesh`) splits every view's pixels, so the residuals
    and the Jacobian's rows, over its devices.

    Camera images (docs/photographs.md): ``camera={"exposure": True,
    "white_balance": True}`` fits each view's gains; ``response`` (``"linear"``,
    ``"srgb"``, ``"gamma:G"``, or camera name -> one of them) is the curve applied to
    the render before it is compared with the target (default: ``srgb`` for integer
    targets, uint8 or uint16 as stored in a PNG or JPEG, whose clipped pixels are left
    out; ``linear`` for float ones); ``masks`` is one mask (H, W) or camera name ->
    mask, nonzero where pixels are fitted; ``loss`` is ``"l2"``, ``"huber:D"`` or
    ``"cauchy:D"`` (fitting/_loss.py).

    Parameters the images do not determine at the start (their Jacobian columns are
    zero, or a combination of them is) are held at their start values, named in
    ``FitResult.undetermined`` and given no std_err.
    Raises :class:`diffhall.InputError` (or its subclass :class:`diffhall.SceneError`)
    for bad input.
    """
    if solver not in SOLVERS:
        raise dh.InputError(f"unknown solver {solver!r} (known: {', '.join(SOLVERS)})")
    if int(max_steps) < 1:
        raise dh.InputError(f"max_steps: expected an integer >= 1, got {max_steps}")
    max_steps = int(max_steps)
    started = time.perf_counter()
    prepared = _targets.prepare(scene, targets, response=response, masks=masks)
    cameras, images = prepared.cameras, prepared.targets
    loss_fn = _loss.parse_loss(loss)
    exposure, white_balance = _camera.parse_camera(camera)
    params = _params.build_parameters(scene, free) + _params.camera_parameters(
        scene, prepared.names, exposure=exposure, white_balance=white_balance)
    views = tuple(_camera.ViewModel(
        cam, name, _camera.exposure_path(name) if exposure else None,
        _camera.white_balance_path(name) if white_balance else None)
        for cam, name in zip(cameras, prepared.names))
    theta0, y0 = _start_point(scene, params)
    args = (scene, images, theta0)
    renders = jacobians = 0

    # which coordinates the images determine, from the Jacobian at the start
    fn = Residuals(params, cameras, mesh, views, loss_fn)
    at_start = _Evaluation(fn, y0, args)
    renders, jacobians = renders + 1, jacobians + 1
    start_check = identifiability(to_host(at_start.J), _coordinate_index(params))
    if start_check.frozen:
        at_start = None  # the residuals below are of fewer parameters
        params = _params.with_fitted(params, start_check.keep(params))
        # a parameter held whole is at its start value in ``scene`` already: leaving it
        # out of the residuals keeps their structure that of the fit without it
        active = tuple(p for p in params if p.fitted)
        fn = Residuals(active, cameras, mesh, views, loss_fn)
        args = (scene, images, {p.name: theta0[p.name] for p in active})
        y0 = _params.initial_y(scene, active, theta0)

    history: list[float] = []
    y_history = None
    if y0:
        enabled = default_progress() if progress is None else bool(progress)
        bar = progress_bar(total=max_steps, desc=f"fit ({solver})", enabled=enabled)

        def on_step(loss) -> None:
            if enabled:
                bar.update(1)
                bar.set_postfix(loss=f"{float(loss):.3e}", refresh=False)

        try:
            y, steps, terminate, result, losses, ys, made, at_end = _solve(
                make_solver(solver, rtol=rtol, atol=atol), fn, y0, args, max_steps, on_step,
                at_start)
        finally:
            bar.close()
        # a step that met non-finite residuals has no loss to record
        # the solver's mean runs over pixels not fitted too (their residuals are 0)
        scale = sum(int(t.values.size) for t in images) / prepared.n_residuals
        history = [scale * float(v) for v in losses if np.isfinite(float(v))]
        if ys:
            y_history = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *ys)
        renders, jacobians = renders + made, jacobians + made
        converged = terminate and bool(result == optx.RESULTS.successful)
        message = optx.RESULTS[result] or "converged"
    else:
        y, steps, converged, at_end = y0, 0, True, None
        message = "nothing to fit: the images determine none of the free parameters"

    # uncertainty and identifiability at the solution
    index = _coordinate_index(params)
    if y:
        if at_end is None:
            at_end = _Evaluation(fn, y, args)
            renders, jacobians = renders + 1, jacobians + 1
        residual, J = at_end.r, to_host(at_end.J)
        end_check = identifiability(J, index)
    else:
        residual, J, end_check = fn(y, args)[0], None, Identifiability()
        renders += 1
    residual = to_host(residual)
    if y:
        values, G = _reported(params, scene, y, theta0)
    else:
        values = ravel_pytree(_params.reported_values(scene, params, y, theta0))[0]
        G = np.zeros((values.shape[0], 0), dtype=values.dtype)
    std = standard_errors(residual, J, np.asarray(G), index, end_check,
                          m=prepared.n_residuals)
    result_values, result_std = _by_path(params, scene, values, std)
    undetermined = []
    for check in (start_check, end_check):
        for path, flat in _undetermined_entries(params, check):
            label = path if flat is None else _indexed(path, flat, result_std[path])
            if label not in undetermined:
                undetermined.append(label)
            _blank(result_std, path, flat)
    notes = _params.product_notes(params) + _params.gauge_notes(scene, params) + \
        start_check.notes + [f"{n} (at the solution: its value there is not reliable)"
                             for n in end_check.notes]
    notes += [n for n in [loss_fn.std_err_note()] if n]
    camera_result, gauge = _camera_results(params, scene, result_values, result_std)
    param_history = _param_history(params, scene, y_history, len(history), theta0)
    scene_paths = [path for p in params for path in p.paths if not _camera.is_camera_path(path)]
    fitted_scene = scene
    for path, value in result_values.items():  # in the reported gauge, max(F) = 1
        if path not in scene_paths:
            continue
        fitted_scene = fitted_scene.set(path, jnp.asarray(value, dtype=scene.ambient.dtype))
    return FitResult(
        scene=fitted_scene,
        params={k: result_values[k] for k in scene_paths},
        std_err={k: result_std[k] for k in scene_paths},
        start={path: np.asarray(_params.value_of(scene, path), dtype=float).tolist()
               for p in params for path in p.paths},
        loss=float(np.sum(residual**2)) / prepared.n_residuals,
        steps=int(steps),
        converged=bool(converged),
        solver=solver,
        history=tuple(history),
        param_history=param_history,
        undetermined=tuple(undetermined),
        message=message,
        notes=tuple(notes),
        renders=renders,
        jacobians=jacobians,
        singular_values=tuple(end_check.singular_values),
        wall_time=time.perf_counter() - started,
        camera=camera_result,
        gauge=gauge,
        targets=prepared.info,
        loss_function=loss_fn.label,
    )


def _camera_results(params, scene, values, std):
    """RESULT.json's "camera" (view -> gains and their std_err) and "gauge" entries."""
    camera: dict[str, dict] = {}
    for p in params:
        if _camera.is_camera_path(p.name):
            view, field = p.name[len("camera."):].rsplit(".", 1)
            entry = camera.setdefault(view, {"std_err": {}})
            entry[field] = values[p.name]
            entry["std_err"][field] = std[p.name]
    gauge = {name: {"value": values[name], "std_err": std[name]}
             for name, _, _ in _params.gauge_products(scene, params)}
    return camera, gauge


def _coordinate_index(params: Sequence[_params.Parameter]) -> list[tuple[str, int, str]]:
    """(parameter name, flat index, readable name) of each fitted coordinate, in y order."""
    out = []
    # y is a dict: ravel_pytree orders it by sorted key
    for p in sorted(params, key=lambda p: p.name):
        names = p.coordinate_names()
        out += [(p.name, i, names[i] if len(names) > 1 else p.name) for i in p.fitted]
    return out


def _param_history(params, scene, y_history, steps, theta0) -> dict[str, list]:
    """Each reported value (by path, in the result's gauge) after each solver step."""
    out: dict[str, list] = {path: [] for p in params for path in p.paths}
    if y_history is None:
        return out
    history = jax.tree_util.tree_map(to_host, _reported_history(params, scene, y_history,
                                                                theta0))
    for path in out:
        out[path] = [np.asarray(v, dtype=float).tolist() for v in history[path][:steps]]
    return out


# the bookkeeping around the solve, one compiled program each: as operations one by
# one, each would be a program of its own to look up in every process


@_jit
def _start_point(scene, params):
    """(theta0, y0): the free parameters' start values and the unconstrained start."""
    theta0 = _params.start_values(scene, params)
    return theta0, _params.initial_y(scene, params, theta0)


@_jit
def _reported_history(params, scene, y_history, theta0):
    """:func:`_params.reported_values` at each step's y (stacked along axis 0)."""
    return jax.vmap(lambda y: _params.reported_values(scene, params, y, theta0))(y_history)


def _by_path(params, scene, values, std):
    """Reported values and std_err by scene path, as floats or (nested) lists."""
    shapes = _params.reported_shapes(scene, params)
    out_values, out_std, offset = {}, {}, 0
    # ravel_pytree of a dict: keys in sorted order
    for path in sorted(shapes):
        size = int(np.prod(shapes[path], dtype=int))
        out_values[path] = np.asarray(values[offset:offset + size], dtype=float).reshape(
            shapes[path]).tolist()
        out_std[path] = np.asarray(std[offset:offset + size], dtype=float).reshape(
            shapes[path]).tolist()
        offset += size
    order = list(shapes)
    return {k: out_values[k] for k in order}, {k: out_std[k] for k in order}


def _undetermined_entries(params, check: Identifiability):
    """(path, flat index or None for all of it) of each value ``check`` froze."""
    by_name = {p.name: p for p in params}
    frozen: dict[str, set[int]] = {}
    for name, i, _ in check.frozen:
        frozen.setdefault(name, set()).add(i)
    for name, indices in frozen.items():
        p = by_name[name]
        whole = len(indices) == p.size
        if p.is_product:
            if whole:
                yield p.paths[0], None
                yield p.paths[1], None
            else:
                for i in sorted(indices):
                    yield p.paths[1], i
        elif whole or p.shape == ():
            yield p.paths[0], None
        else:
            for i in sorted(indices):
                yield p.paths[0], i


def _indexed(path: str, flat: int, value: Any) -> str:
    shape = np.shape(value)
    return f"{path}[{', '.join(str(int(i)) for i in np.unravel_index(flat, shape))}]"


def _blank(std: dict, path: str, flat: int | None) -> None:
    """No std_err (None) where the images do not determine a value."""
    if flat is None or not isinstance(std[path], list):
        std[path] = None
        return
    shape = np.shape(std[path])
    *outer, last = np.unravel_index(flat, shape)
    target = std[path]
    for j in outer:
        target = target[int(j)]
    target[int(last)] = None
