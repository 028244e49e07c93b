"""Evaluation of chunk policies: seeded rollouts, metrics and the Table I benchmark."""
from sril_trl.evaluation.metrics import EpisodeResult, aggregate, loop_time, wilson_interval  # noqa: F401
from sril_trl.evaluation.rollout import VARIANTS, evaluate, make_eval_env, sweep_cot  # noqa: F401

__all__ = ["EpisodeResult", "aggregate", "loop_time", "wilson_interval", "VARIANTS", "evaluate",
           "make_eval_env", "sweep_cot"]
