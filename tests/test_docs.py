"""The docs pages: generated result tables are current (``benchmarks/docs_tables.py --check``), the marker
rewriting itself, and every relative link and image of README.md and docs/ points at a file."""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from benchmark_scripts import load_benchmark

ROOT = Path(__file__).resolve().parents[1]


def _load():
    return load_benchmark("docs_tables")


docs_tables = _load()


def test_committed_pages_are_current(capsys):
    stale = docs_tables.run(check=True)
    assert not stale, ("stale table blocks (run python benchmarks/docs_tables.py):\n" + "\n".join(stale))
    assert docs_tables.main(["--check"]) == 0


def test_pages_have_blocks():
    specs = [m["spec"] for p in docs_tables.pages() for m in docs_tables.BLOCK.finditer(p.read_text())]
    assert len(specs) >= 10
    for spec in specs:  # every block names committed results and a known renderer
        names, kind, _ = docs_tables.parse_spec(spec)
        assert kind in docs_tables.KINDS
        assert all((ROOT / "benchmarks" / "results" / n).is_dir() for n in names), spec


PAGE = """# A page

Text before.

<!-- table: tiny verbatim -->
| old | table |
<!-- /table -->

Text between.

<!-- table: tiny verbatim file=other.md -->

| b |
|---|
| 2 |

<!-- /table -->

    <!-- table: NAME KIND -->   (an indented example is not a block)

Text after.
"""


@pytest.fixture
def tiny(tmp_path):
    results = tmp_path / "benchmarks" / "results" / "tiny"
    results.mkdir(parents=True)
    (results / "table.md").write_text("| a |\n|---|\n| 1 |\n")
    (results / "other.md").write_text("### heading\n\n| b |\n|---|\n| 2 |\n")
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "page.md").write_text(PAGE)
    return tmp_path


def test_rewrite_tiny_page(tiny):
    results = tiny / "benchmarks" / "results"
    new, stale = docs_tables.rewrite(PAGE, results, "page.md")
    assert stale == ["page.md:5: table tiny verbatim", "page.md:11: table tiny verbatim file=other.md"]
    assert "<!-- table: tiny verbatim -->\n\n| a |\n|---|\n| 1 |\n\n<!-- /table -->" in new
    assert "| old | table |" not in new
    assert "**heading**\n\n| b |" in new  # a renderer's heading adds no heading to the page
    for text in ("Text before.", "Text between.", "Text after.", "    <!-- table: NAME KIND -->"):
        assert text in new
    again, stale = docs_tables.rewrite(new, results, "page.md")
    assert again == new and stale == []


def test_check_names_stale_blocks_and_writes_nothing(tiny):
    page = tiny / "docs" / "page.md"
    stale = docs_tables.run(check=True, root=tiny)
    assert stale == ["docs/page.md:5: table tiny verbatim", "docs/page.md:11: table tiny verbatim file=other.md"]
    assert page.read_text() == PAGE
    assert docs_tables.run(check=False, root=tiny) == stale
    assert docs_tables.run(check=True, root=tiny) == []
    # a changed result makes exactly its block stale again
    (tiny / "benchmarks" / "results" / "tiny" / "table.md").write_text("| a |\n|---|\n| 3 |\n")
    assert docs_tables.run(check=True, root=tiny) == ["docs/page.md:5: table tiny verbatim"]


def test_bad_markers(tiny):
    results = tiny / "benchmarks" / "results"
    for spec, message in [("tiny nosuchkind", "unknown table kind"), ("tiny", "needs a NAME and a KIND"),
                          ("missing verbatim", "no file at"), ("tiny bench", "no summary at"),
                          ("tiny verbatim oops", "not key=value")]:
        with pytest.raises(docs_tables.BlockError, match=message):
            docs_tables.rewrite(f"<!-- table: {spec} -->\n<!-- /table -->\n", results, "p.md")


def test_bench_block_is_the_bench_table(tmp_path):
    """A ``bench`` block is the bench's own ``markdown_table`` (headings demoted); filters keep rows."""
    from sril_trl.evaluation.bench import markdown_table

    summary = json.loads((ROOT / "benchmarks/results/table1_pixels/summary.json").read_text())
    expected = re.sub(r"^### (.+)$", r"**\1**", markdown_table(summary).strip("\n"), flags=re.M)
    assert docs_tables.render("table1_pixels bench") == expected
    kept = docs_tables.render("table1_pixels bench rows=act_te")
    assert "| ACT [high] |" in kept and "SRIL" not in kept and "No Integration" not in kept


def test_links_resolve():
    link = re.compile(r"\]\(([^)\s]+)\)")
    missing = []
    for page in docs_tables.pages():
        text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
        for target in link.findall(text):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue
            path = (page.parent / target.split("#")[0]).resolve()
            if not path.exists():
                missing.append(f"{page.relative_to(ROOT)}: {target}")
    assert not missing, "\n".join(missing)
