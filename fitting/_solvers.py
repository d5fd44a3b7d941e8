"""The names of the solvers :func:`fitting.fit` accepts, apart from the solvers
themselves, so that the command line lists them without importing optimistix."""

SOLVERS = ("levenberg-marquardt", "gauss-newton", "dogleg", "bfgs")
"""Solver names accepted by :func:`fitting.fit` (and ``diffhall fit --solver``)."""
