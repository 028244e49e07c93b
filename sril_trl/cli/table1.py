"""``sril table1``: the paper's Table I layout from bench summaries, each cell ours (paper)."""
from __future__ import annotations


def _key(text: str) -> tuple[str, str, str]:
    parts = text.split(":")
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"--extra {text!r}: expected VARIANT:DOWNSAMPLE:GAINS, e.g. sril:stride3:high")
    return tuple(parts)


def register(sub) -> None:
    p = sub.add_parser(
        "table1", help="lay bench summaries out as the paper's Table I, beside the paper's figures",
        description="Merge sril bench summaries (a row is taken from the first summary that has it) and write "
        "OUT/table.md: the paper's Table I layout with every cell as ours (paper), speed-ups against ACT (TE) of "
        "the same run, the mean SRIL speed-up over the tasks, and each cell's 95 percent interval.",
    )
    p.add_argument("summaries", nargs="+", help="benchmarks/results/<name>/summary.json files")
    p.add_argument("--extra", action="append", default=[], metavar="VARIANT:DOWNSAMPLE:GAINS",
                   help="a further row beyond the paper's five, e.g. sril:stride3:high (repeatable)")
    p.add_argument("--out", default="benchmarks/results/table1_six", help="output folder")
    p.set_defaults(func=run)


def run(args) -> int:
    from sril_trl.evaluation.table1 import write_table1

    print(write_table1(args.summaries, args.out, [_key(e) for e in args.extra]))
    return 0
