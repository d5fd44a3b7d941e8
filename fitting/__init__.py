"""fitting: recover Hall material parameters from images with optimistix.

``fit(scene, targets, free)`` moves the scene values named by ``free`` (docs/cli.md
paths) until the scene's renders match the target images, and returns a
:class:`FitResult` with the fitted values, their standard errors, and the
parameters the images do not determine.
"""

from ._fit import SOLVERS, fit
from ._result import FitResult

__all__ = ["FitResult", "SOLVERS", "fit"]
