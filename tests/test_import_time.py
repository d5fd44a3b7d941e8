"""What ``import diffhall`` and ``diffhall --help`` load: nothing heavy (JAX,
numpy, matplotlib, OpenEXR, optimistix) until it is used; and the core never
imports ``fitting``, which registers its commands through entry points."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
HEAVY = ("jax", "numpy", "matplotlib", "OpenEXR", "optimistix", "equinox", "imageio",
         "fitting._fit")

LOADED = """
import io, json, sys
from contextlib import redirect_stdout
{setup}
print(json.dumps(sorted(m for m in {heavy!r} if m in sys.modules)))
"""


def _loaded(setup: str) -> list[str]:
    code = LOADED.format(setup=setup, heavy=HEAVY)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_import_diffhall_and_fitting_load_nothing_heavy():
    assert _loaded("import diffhall, fitting; fitting.SOLVERS") == []


def test_render_help_loads_nothing_heavy():
    setup = """
import diffhall.cli
out = io.StringIO()
with redirect_stdout(out):
    assert diffhall.cli.main(["render", "--help"]) == 0
assert "--no-cache" in out.getvalue() and "--force" in out.getvalue()
"""
    assert _loaded(setup) == []


def test_help_lists_the_registered_commands_and_loads_nothing_heavy():
    setup = """
import diffhall.cli
out = io.StringIO()
with redirect_stdout(out):
    for argv in (["--help"], ["fit", "--help"], ["demo", "--help"]):
        assert diffhall.cli.main(argv) == 0
text = out.getvalue()
assert "fit scene parameters" in text and "--max-steps" in text and "--output-dir" in text
"""
    assert _loaded(setup) == []


def test_a_name_of_the_package_loads_what_it_needs():
    assert "jax" in _loaded("import diffhall; diffhall.render")
    # the function, also once the submodule of the same name is imported
    setup = "import diffhall, diffhall.render; assert callable(diffhall.render)"
    assert "jax" in _loaded(setup)


def test_the_core_does_not_import_fitting():
    for path in sorted((ROOT / "diffhall").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(n == "fitting" or n.startswith("fitting.") for n in names), path
