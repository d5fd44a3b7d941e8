"""``python -m diffhall``: the same as the ``diffhall`` command."""

import sys

from .cli import main

sys.exit(main())
