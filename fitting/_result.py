"""``FitResult``: what a fit found, how sure it is, and what the images do not say."""

from __future__ import annotations

import json
from typing import Any

import equinox as eqx

import diffhall as dh

Value = float | list  # a scalar, or a colour / checker as (nested) lists


class FitResult(eqx.Module):
    """The outcome of :func:`fitting.fit`.

    ``params`` and ``std_err`` map each freed scene path to its fitted value and
    standard error (floats, or lists for colours); a std_err is ``None`` where the
    images do not determine the value. Where both a k and its F were freed they are
    reported with max(F) = 1 (a line in ``notes`` says so). ``loss`` is the mean
    squared residual over every pixel and channel of every target; ``history`` the
    loss after each solver step and ``param_history`` each parameter's value after each
    step (its path through the fit; not part of RESULT.json).
    """

    scene: dh.Scene  # the fitted scene
    params: dict[str, Value]  # fitted value by path
    std_err: dict[str, Value | None]  # standard error by path; None: undetermined
    start: dict[str, Value]  # the start value by path
    loss: float  # mean squared residual at the solution
    steps: int  # solver steps taken
    converged: bool  # the solver met its tolerances
    solver: str  # the solver's name
    history: tuple[float, ...]  # loss after each step
    param_history: dict[str, list]  # each reported value by path after each step
    undetermined: tuple[str, ...]  # paths (or path[i]) the images do not determine
    message: str  # the solver's own message (optimistix's result text)
    notes: tuple[str, ...]  # the gauge of products, what was held and why
    renders: int  # renders of every target view evaluated
    jacobians: int  # the residuals' Jacobians evaluated (each with its render)
    singular_values: tuple[float, ...]  # of the scaled Jacobian at the solution
    wall_time: float  # seconds, compiling included
    # view -> {"exposure": e, "white_balance": [...], "std_err": {...}}, the gains fitted
    camera: dict[str, dict] = eqx.field(default_factory=dict)
    # gauge product name -> {"value": [...], "std_err": [...]} (a camera gain · a colour)
    gauge: dict[str, dict] = eqx.field(default_factory=dict)
    # view -> {"response", "pixels" fitted, "clipped", "masked", "channels"}
    targets: dict[str, dict] = eqx.field(default_factory=dict)
    loss_function: str = "l2"  # "l2", "huber:D" or "cauchy:D"

    def to_dict(self) -> dict[str, Any]:
        """docs/cli.md's RESULT.json as a dict, plus what the images do not determine."""
        return {
            "params": self.params,
            "std_err": self.std_err,
            "loss": self.loss,
            "steps": self.steps,
            "converged": self.converged,
            "solver": self.solver,
            "history": list(self.history),
            "undetermined": list(self.undetermined),
            "notes": list(self.notes),
            "message": self.message,
            "camera": self.camera,
            "gauge": self.gauge,
            "targets": self.targets,
            "loss_function": self.loss_function,
        }

    def to_json(self) -> str:
        """The text of RESULT.json (docs/cli.md)."""
        return json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n"

    def summary(self) -> str:
        """A few readable lines: each parameter with its std_err, then the notes."""
        lines = [f"{self.solver}: {self.steps} steps, loss {self.loss:.4g}, "
                 f"{'converged' if self.converged else 'NOT converged'} ({self.message})"]
        for path, value in self.params.items():
            std = self.std_err.get(path)
            lines.append(f"  {path} = {format_value(value)}  ± {format_value(std)}")
        for view, gains in self.camera.items():
            for field in ("exposure", "white_balance"):
                if field in gains:
                    lines.append(f"  camera.{view}.{field} = {format_value(gains[field])}  "
                                 f"± {format_value(gains['std_err'][field])}")
        for name, entry in self.gauge.items():
            lines.append(f"  gauge {name} = {format_value(entry['value'])}  "
                         f"± {format_value(entry['std_err'])}")
        for path in self.undetermined:
            lines.append(f"  undetermined: {path}")
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


def format_value(value: Any, digits: int = 6) -> str:
    """A reported value or std_err as text: a float, a (nested) list, or undetermined."""
    if value is None:
        return "undetermined"
    if isinstance(value, list):
        return "[" + ", ".join(format_value(v, digits) for v in value) + "]"
    return f"{value:.{digits}g}"
