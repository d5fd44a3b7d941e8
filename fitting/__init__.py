"""fitting: recover Hall material parameters from images with optimistix.

``fit(scene, targets, free)`` moves the scene values named by ``free`` (docs/cli.md
paths) until the scene's renders match the target images, and returns a
:class:`FitResult` with the fitted values, their standard errors, and the
parameters the images do not determine.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from ._solvers import SOLVERS

# imported when first used: the command line registers ``fit`` without JAX
_WHERE = {"fit": "_fit", "FitResult": "_result"}


def __getattr__(name: str):
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'fitting' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


if TYPE_CHECKING:
    from ._fit import fit
    from ._result import FitResult

__all__ = ["FitResult", "SOLVERS", "fit"]
