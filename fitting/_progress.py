"""The progress bar over solver steps: on in a terminal and in notebooks, off otherwise."""

from __future__ import annotations

import sys
from typing import Any


def in_notebook() -> bool:
    """Whether this process is a Jupyter kernel."""
    # a kernel has imported IPython already; importing it here to ask would cost a
    # command-line fit some 0.4 s
    ipython = sys.modules.get("IPython")
    if ipython is None or not hasattr(ipython, "get_ipython"):
        return False
    shell = ipython.get_ipython()
    return shell is not None and "IPKernelApp" in getattr(shell, "config", {})


def default_progress() -> bool:
    """On where someone watches: stderr is a terminal, or we run in a notebook."""
    return bool(getattr(sys.stderr, "isatty", lambda: False)()) or in_notebook()


def progress_bar(*, total: int, desc: str, enabled: bool) -> Any:
    """A tqdm bar (the notebook widget in a notebook, when ipywidgets is installed)."""
    bar_class = None
    if enabled and in_notebook():
        try:
            import ipywidgets  # noqa: F401  (tqdm's notebook bar needs it)
            from tqdm.notebook import tqdm as bar_class
        except ImportError:
            bar_class = None
    if bar_class is None:
        from tqdm.std import tqdm as bar_class
    return bar_class(total=total, desc=desc, disable=not enabled, unit="step",
                     dynamic_ncols=True, leave=True)
