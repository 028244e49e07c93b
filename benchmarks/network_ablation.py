"""The paper's pattern-augmented network against ACT's, one factor at a time (issue 25.2).

On the same every-3rd-target demos (re-simulated on the ``high`` servos, the fast recipe's data), each factor
trains the ``sril`` network once with one change and evaluates it beside ACT's network, both with SRIL's
temporal ensemble and no offloading (``sril_no_sil`` against ``sril_act_no_sil``: the executor is the same,
so only the network differs, and no COT needs calibrating). The factors (:data:`FACTORS`):

* ``none``: the paper's network as it is (the reference);
* ``no_last_action``, ``no_qvel``, ``no_eeft``: that input zeroed after normalization
  (``SRILConfig.hidden_inputs``; the previous command is the suspected copycat shortcut);
* ``l1``: ACT's std-scaled L1 instead of the MSE (``SRILConfig.loss``);
* ``cvae``: ACT's CVAE latent and KL term (``SRILConfig.cvae``).

Each factor is one ``sril bench`` (:func:`sril_trl.evaluation.bench.run_bench`) named ``ablation_<factor>``,
with its own cache folder ``<cache>/ablation_<factor>``. The datasets and ACT's-network checkpoints are
shared: they are hard-linked / copied from ``--source`` (a bench cache with the same recipe, e.g.
``runs/bench/fast_actnet``; the ``none`` factor also takes its ``sril`` checkpoints) or, where it has none,
from the first factor's cache once that has made them. Knobs are chosen on validation seeds: by default the
episodes start at seed 200000 (``--eval-seed``), not the reported 100000.

Writes ``--out``/``summary.json`` (one row per factor, task and executor: success, its 95% interval, steps)
and ``table.md``; each factor's bench report is in ``--out``/``ablation_<factor>/``.

    python benchmarks/network_ablation.py --tasks transfer_cube,bimanual_insertion --source runs/bench/fast_actnet

``--smoke``: a tiny model, 4 demos, 4 training steps, 1 episode of 10 steps, two factors (a minutes-long check).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
from pathlib import Path

#: factor name -> the sril-network settings it changes
FACTORS = {
    "none": {},
    "no_last_action": {"hidden_inputs": ["last_action"]},
    "no_qvel": {"hidden_inputs": ["qvel"]},
    "no_eeft": {"hidden_inputs": ["eeft"]},
    "l1": {"loss": "l1"},
    "cvae": {"cvae": True},
}
#: the bench's training recipe (docs/results_fast.md's fast_actnet command)
RECIPE = dict(steps=3000, batch_size=16, lr=3e-4, chunk_size=50, d_model=128,
              policy={"nheads": 4, "enc_layers": 2, "ff_dim": 256})
SMOKE = dict(steps=4, batch_size=4, lr=3e-4, chunk_size=5, d_model=16,
             policy={"nheads": 2, "enc_layers": 1, "dec_layers": 1, "ff_dim": 32})
#: the two rows of every factor: the paper's network (changed) and ACT's network, same executor
VARIANTS = ("sril_no_sil", "sril_act_no_sil")
VALIDATION_SEED = 200_000

logger = logging.getLogger("network_ablation")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", default="transfer_cube,bimanual_insertion")
    p.add_argument("--factors", default=",".join(FACTORS), help=f"some of {', '.join(FACTORS)}")
    p.add_argument("--train-seeds", default="0")
    p.add_argument("--episodes", type=int, default=20, help="episodes per row and training seed")
    p.add_argument("--eval-seed", type=int, default=VALIDATION_SEED)
    p.add_argument("--downsample", default="stride3")
    p.add_argument("--gains", default="high", help="the servos the demos are re-simulated on and the rows run on")
    p.add_argument("--source", help="a bench cache (runs/bench/NAME) whose data and ACT-net checkpoints to reuse")
    p.add_argument("--cache", default="runs/bench")
    p.add_argument("--out", default="benchmarks/results/network_ablation")
    p.add_argument("--smoke", action="store_true")
    p.add_argument("--debug", action="store_true")
    args = p.parse_args(argv)
    args.tasks = [t for t in args.tasks.split(",") if t]
    args.factors = [f for f in args.factors.split(",") if f]
    bad = [f for f in args.factors if f not in FACTORS]
    if bad:
        p.error(f"--factors: {bad[0]!r} is not a factor; expected some of {', '.join(FACTORS)}")
    args.train_seeds = [int(s) for s in args.train_seeds.split(",")]
    return args


def _link_tree(src: Path, dst: Path) -> None:
    """``cp -al``: the same files under ``dst`` (datasets are read-only once complete)."""
    shutil.copytree(src, dst, copy_function=os.link, dirs_exist_ok=True)


def seed_cache(work: Path, source: Path | None, factor: str) -> None:
    """Give the factor's cache the shared datasets and ACT's-network checkpoints (``act_*``) of ``source``
    (and, for ``none``, its ``sril_*`` checkpoints: the unchanged network); what it already has is kept."""
    if source is None or not source.exists():
        return
    if (source / "data").exists() and not (work / "data").exists():
        _link_tree(source / "data", work / "data")
    for task_dir in sorted((source / "runs").glob("*")) if (source / "runs").exists() else []:
        for run in sorted(task_dir.iterdir()):
            wanted = run.name.startswith("act_") or (factor == "none" and run.name.startswith("sril_"))
            target = work / "runs" / task_dir.name / run.name
            if wanted and not target.exists() and (run / "checkpoint.pt").exists():
                shutil.copytree(run, target)


def bench_config(args, factor: str):
    from sril_trl.evaluation.bench import BenchConfig

    recipe = SMOKE if args.smoke else RECIPE
    extra = dict(demos=4, episodes=1, max_steps=10) if args.smoke else dict(episodes=args.episodes)
    return BenchConfig(
        name=f"ablation_{factor}", tasks=args.tasks, variants=list(VARIANTS), train_seeds=args.train_seeds,
        eval_seed=args.eval_seed, steps=recipe["steps"], batch_size=recipe["batch_size"], lr=recipe["lr"],
        chunk_size=recipe["chunk_size"], d_model=recipe["d_model"], policy={**recipe["policy"], **FACTORS[factor]},
        resimulate=True, downsample=[args.downsample], gains=[args.gains], sril_gains=[args.gains],
        root=args.out, cache=args.cache, **extra)


def factor_rows(factor: str, summary: dict) -> list[dict]:
    rows = []
    for r in summary["rows"]:
        rows.append({"factor": factor, "settings": FACTORS[factor], "task": r["task"], "variant": r["variant"],
                     "train_seed": r["train_seed"], "episodes": r["episodes"], "successes": r["successes"],
                     "steps_mean": r["steps_mean"]})
    return rows


def merge(rows: list[dict]) -> list[dict]:
    """One row per factor, task and variant: the training seeds' episodes pooled (Wilson 95% interval)."""
    from sril_trl.evaluation.metrics import wilson_interval

    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["factor"], r["task"], r["variant"]), []).append(r)
    out = []
    for (factor, task, variant), rs in groups.items():
        n, k = sum(r["episodes"] for r in rs), sum(r["successes"] for r in rs)
        steps = [r["steps_mean"] for r in rs if r["steps_mean"] is not None]
        out.append({"factor": factor, "task": task, "variant": variant, "episodes": n, "successes": k,
                    "success_rate": k / n, "success_ci95": list(wilson_interval(k, n)),
                    "per_seed": [r["successes"] for r in rs],
                    "steps_mean": sum(steps) / len(steps) if steps else None})
    return out


def table(merged: list[dict], tasks: list[str]) -> str:
    by = {(r["factor"], r["task"], r["variant"]): r for r in merged}
    factors = list(dict.fromkeys(r["factor"] for r in merged))
    head = "| factor | " + " | ".join(f"{t}: paper net | {t}: ACT net" for t in tasks) + " |"
    lines = [head, "|---|" + "---:|---:|" * len(tasks)]

    def cell(r):
        if r is None:
            return "-"
        lo, hi = r["success_ci95"]
        return f"{100 * r['success_rate']:.0f}% ({100 * lo:.0f}-{100 * hi:.0f}), {r['successes']}/{r['episodes']}"

    for f in factors:
        cells = []
        for t in tasks:
            cells += [cell(by.get((f, t, "sril_no_sil"))), cell(by.get((f, t, "sril_act_no_sil")))]
        lines.append(f"| {f} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    import torch

    torch.set_num_threads(1)
    from sril_trl.errors import UserError
    from sril_trl.evaluation.bench import run_bench

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    source = Path(args.source) if args.source else None
    rows: list[dict] = []
    first_work = None
    try:
        for factor in args.factors:
            cfg = bench_config(args, factor)
            seed_cache(cfg.work, source, factor)
            if first_work is not None:  # the datasets and ACT-net checkpoints the first factor made
                seed_cache(cfg.work, first_work, factor="")
            logger.info("factor %s: %s", factor, FACTORS[factor] or "the paper's network")
            summary = run_bench(cfg, command="python benchmarks/network_ablation.py " + " ".join(sys.argv[1:]))
            rows += factor_rows(factor, summary)
            first_work = first_work or cfg.work
    except UserError as err:
        if args.debug:
            raise
        print(f"network_ablation: {err}", file=sys.stderr)
        return 2
    merged = merge(rows)
    command = "python benchmarks/network_ablation.py " + " ".join(sys.argv[1:] if argv is None else argv)
    (out / "summary.json").write_text(json.dumps({"command": command, "rows": merged, "per_seed_rows": rows},
                                                 indent=1))
    episodes = bench_config(args, args.factors[0]).episodes
    seeds = "Validation seeds" if args.eval_seed == VALIDATION_SEED else "Seeds"
    text = (f"Command: `{command}`\n\n{seeds} from {args.eval_seed}; {episodes} episodes per "
            f"training seed ({len(args.train_seeds)}); success (95% interval), successes/episodes; both networks "
            f"run with SRIL's temporal ensemble, no offloading.\n\n" + table(merged, args.tasks))
    (out / "table.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
