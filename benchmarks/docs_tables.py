"""Regenerate the result tables of the docs pages (and the README) from the committed benchmark results.

A table in a page is a marked block; everything between the two markers is generated, never typed:

    <!-- table: NAME KIND [key=value ...] -->
    (generated)
    <!-- /table -->

NAME is a folder under ``benchmarks/results/`` (several, comma-separated, for ``fast`` and ``table1``); KIND
picks the renderer, which is the project's own table code:

- ``bench``: ``sril_trl.evaluation.report.bench_table`` of ``NAME/summary.json`` (the bench's ``table.md``);
- ``latency``: ``sril_trl.evaluation.report.latency_table`` of ``NAME/summary.json`` (a latency sweep);
- ``fast``: ``benchmarks/fast_table.py`` (``load_rows`` of every NAME's summary, then ``task_table`` per task);
- ``table1``: ``sril_trl.evaluation.table1.paper_layout_table`` (``intervals``: ``interval_table``) of the
  rows of ``NAME/summary.json`` (a ``sril table1`` merge), ``extra=variant:downsample:gains;...`` as
  ``sril table1 --extra``;
- ``verbatim``: the file ``NAME/<file>`` as it is (``file=table.md`` by default), for results that have no
  summary a renderer reads.

Options: ``tasks=a,b`` keeps those tasks (bench, fast), ``rows=variant[:downsample[:gains]],...`` keeps the
rows whose (variant, downsample, gains) start with one of them (bench, fast). A ``### task`` heading of a
renderer becomes ``**task**``, so that generated blocks add no headings to a page.

    python benchmarks/docs_tables.py            # rewrite the stale blocks of README.md and docs/**/*.md
    python benchmarks/docs_tables.py --check    # rewrite nothing; exit 1 naming each stale block
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
KINDS = ("bench", "latency", "fast", "table1", "verbatim")
BLOCK = re.compile(r"(?m)^(<!-- table: (?P<spec>[^\n]*?) -->\n)(?P<body>.*?)(<!-- /table -->)", re.DOTALL)


class BlockError(ValueError):
    """A block whose marker or results cannot be rendered."""


def parse_spec(spec: str) -> tuple[list[str], str, dict]:
    """``"fast_actnet,fast_new fast tasks=transfer_cube"`` -> (["fast_actnet", "fast_new"], "fast", {"tasks": ...}).

    Examples:
        >>> parse_spec("table1 bench")
        (['table1'], 'bench', {})
        >>> parse_spec("a,b fast rows=act_te:none:stock,sril_act")
        (['a', 'b'], 'fast', {'rows': 'act_te:none:stock,sril_act'})
    """
    parts = spec.split()
    if len(parts) < 2:
        raise BlockError(f"marker '<!-- table: {spec} -->' needs a NAME and a KIND ({', '.join(KINDS)})")
    names, kind, options = parts[0].split(","), parts[1], {}
    if kind not in KINDS:
        raise BlockError(f"unknown table kind {kind!r} in '<!-- table: {spec} -->'; known: {', '.join(KINDS)}")
    for option in parts[2:]:
        key, sep, value = option.partition("=")
        if not sep:
            raise BlockError(f"option {option!r} in '<!-- table: {spec} -->' is not key=value")
        options[key] = value
    return names, kind, options


def _summary(results: Path, name: str) -> dict:
    path = results / name / "summary.json"
    if not path.is_file():
        raise BlockError(f"no summary at {path}")
    return json.loads(path.read_text())


def _keep(rows: list[dict], options: dict) -> list[dict]:
    from sril_trl.evaluation.rows import row_key

    if "tasks" in options:
        tasks = options["tasks"].split(",")
        rows = [r for r in rows if r["task"] in tasks]
    if "rows" in options:
        wanted = [tuple(w.split(":")) for w in options["rows"].split(",")]
        rows = [r for r in rows if any(row_key(r)[:len(w)] == w for w in wanted)]
    if not rows:
        raise BlockError(f"no rows left after {options}")
    return rows


def _demote(text: str) -> str:
    return re.sub(r"^#{1,6} (.+)$", r"**\1**", text, flags=re.MULTILINE)


def render(spec: str, results: Path = RESULTS) -> str:
    """The markdown a block with marker ``spec`` holds (without the markers)."""
    names, kind, options = parse_spec(spec)
    results = Path(results)
    if kind == "verbatim":
        if len(names) != 1:
            raise BlockError(f"verbatim takes one folder, got {names}")
        path = results / names[0] / options.get("file", "table.md")
        if not path.is_file():
            raise BlockError(f"no file at {path}")
        return _demote(path.read_text().strip("\n"))
    if kind in ("bench", "latency"):
        if len(names) != 1:
            raise BlockError(f"{kind} takes one folder, got {names}")
        summary = dict(_summary(results, names[0]))
        from sril_trl.evaluation.report import bench_table, latency_table

        if kind == "bench":
            summary["rows"] = _keep(summary["rows"], options)
        return _demote((bench_table if kind == "bench" else latency_table)(summary).strip("\n"))
    if kind == "fast":
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from fast_table import load_rows, task_table

        rows = _keep(load_rows([results / n / "summary.json" for n in names]), options)
        return "\n\n".join(task_table(rows, t) for t in dict.fromkeys(r["task"] for r in rows))
    # table1: the rows of one or several merged summaries, in the paper's layout
    from sril_trl.evaluation.table1 import interval_table, merge_rows, paper_layout_table

    summaries = [_summary(results, n) for n in names]
    # a ``sril table1`` merge keeps its rows' sources (speed-ups are against the ACT (TE) of the same run)
    rows = summaries[0]["rows"] if len(summaries) == 1 and "sources" in summaries[0] else merge_rows(summaries)
    extra = [tuple(e.split(":")) for e in options["extra"].split(";")] if options.get("extra") else []
    table = interval_table if options.get("layout") == "intervals" else paper_layout_table
    return table(rows, extra).strip("\n")


def rewrite(text: str, results: Path = RESULTS, where: str = "page") -> tuple[str, list[str]]:
    """``text`` with every marked block regenerated, and the stale blocks, as ``"WHERE:LINE: table SPEC"``."""
    stale: list[str] = []

    def fill(match: re.Match) -> str:
        try:
            body = "\n" + render(match["spec"], results) + "\n\n"
        except BlockError as err:
            raise BlockError(f"{where}:{text.count(chr(10), 0, match.start()) + 1}: {err}") from None
        if body != match["body"]:
            stale.append(f"{where}:{text.count(chr(10), 0, match.start()) + 1}: table {match['spec']}")
        return match.group(1) + body + match.group(4)

    return BLOCK.sub(fill, text), stale


def pages(root: Path = ROOT) -> list[Path]:
    """The pages that may hold blocks: README.md and every markdown file under docs/."""
    return [p for p in [root / "README.md", *sorted((root / "docs").rglob("*.md"))] if p.is_file()]


def run(check: bool, root: Path = ROOT, results: Path | None = None) -> list[str]:
    """Regenerate (or, with ``check``, only compare) the blocks of every page; returns the stale blocks."""
    results = Path(results) if results is not None else root / "benchmarks" / "results"
    stale_all: list[str] = []
    for page in pages(root):
        text = page.read_text()
        new, stale = rewrite(text, results, str(page.relative_to(root)))
        stale_all += stale
        if stale and not check:
            page.write_text(new)
    return stale_all


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="rewrite nothing; exit 1 if a block is stale")
    args = parser.parse_args(argv)
    try:
        stale = run(args.check)
    except BlockError as err:
        print(f"docs_tables: {err}", file=sys.stderr)
        return 2
    for line in stale:
        print(f"{line}: {'stale (run python benchmarks/docs_tables.py)' if args.check else 'rewritten'}")
    if args.check and stale:
        return 1
    if not stale:
        print("docs_tables: every table block is up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())
