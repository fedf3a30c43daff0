"""Every recipe, benchmark and script imports against the present library (a renamed or
moved function once broke ``recipes/reproduce_paper.py`` unnoticed: no test imported it)."""

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FILES = sorted(p for d in ("recipes", "benchmarks", "scripts") for p in (ROOT / d).glob("*.py"))


@pytest.mark.parametrize("path", FILES, ids=[str(p.relative_to(ROOT)) for p in FILES])
def test_module_imports(path):
    spec = importlib.util.spec_from_file_location(f"_check_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # module level only: __main__ blocks do not run
    assert callable(getattr(module, "main", None)) or path.parent.name == "recipes"
