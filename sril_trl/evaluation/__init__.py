"""Evaluation of chunk policies: seeded rollouts, metrics and the Table I benchmark.

The layers, each importing only those below it: :mod:`~sril_trl.evaluation.rows` (the registry of modes and
bench rows), :mod:`~sril_trl.evaluation.rollout` (the serial rollout), :mod:`~sril_trl.evaluation.sharded`
(on local worker processes), :mod:`~sril_trl.evaluation.api` (the public :func:`evaluate`); above them
:mod:`~sril_trl.evaluation.store` (the result cache, lock and summary writer of the bench and the latency
sweep), :mod:`~sril_trl.evaluation.report` (tables and plots), :mod:`~sril_trl.evaluation.bench` and
:mod:`~sril_trl.evaluation.latency` (the pipelines) and :mod:`~sril_trl.evaluation.table1` (the paper's layout).

Examples:
    >>> from sril_trl.evaluation import VARIANTS, evaluate
    >>> sorted(VARIANTS), evaluate.__module__
    (['act_chunk', 'act_te', 'sril'], 'sril_trl.evaluation.api')
"""
from sril_trl.evaluation.metrics import EpisodeResult, aggregate, loop_time, wilson_interval  # noqa: F401
from sril_trl.evaluation.rows import VARIANTS  # noqa: F401
from sril_trl.evaluation.rollout import make_eval_env  # noqa: F401
from sril_trl.evaluation.api import evaluate, sweep_cot  # noqa: F401

__all__ = ["EpisodeResult", "aggregate", "loop_time", "wilson_interval", "VARIANTS", "evaluate",
           "make_eval_env", "sweep_cot"]
