"""Load a script of ``benchmarks/`` as a module (the scripts are not a package), for the tests of their parts."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_benchmark(name: str):
    """``benchmarks/<name>.py`` as a fresh module, registered under its name (as an import would be), so that its
    functions belong to it even when a script that put ``benchmarks/`` on ``sys.path`` imported it before."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module
