"""``python -m diffhall``: the same as the ``diffhall`` command."""

from .cli import run

run()
