"""The ``Examples:`` blocks of the scripts under ``benchmarks/`` run too (pytest's ``--doctest-modules`` sees only
the package)."""
import doctest

import pytest
from benchmark_scripts import ROOT, load_benchmark

SCRIPTS = sorted(p.stem for p in (ROOT / "benchmarks").glob("*.py") if ">>>" in p.read_text())


def test_the_scripts_with_examples_are_found():
    assert {"docs_tables", "offload_cost"} <= set(SCRIPTS)


@pytest.mark.parametrize("name", SCRIPTS)
def test_examples(name):
    result = doctest.testmod(load_benchmark(name), optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0
