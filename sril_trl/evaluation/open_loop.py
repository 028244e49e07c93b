"""Open-loop execution of a chunk policy with torchrl's ``MultiStepActorWrapper`` (one call every K steps).

Examples:
    >>> from sril_trl.envs import make_env
    >>> from sril_trl.evaluation.open_loop import rollout_open_loop
    >>> from sril_trl.modules import make_policy
    >>> policy = make_policy("act", chunk_size=5, d_model=16, nheads=2, enc_layers=1)
    >>> result = rollout_open_loop(policy, make_env("transfer_cube", max_steps=12))
    >>> result["steps"], result["policy_calls"]
    (12, 3)
"""
from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential

from sril_trl import keys
from sril_trl.modules import ChunkPolicy

__all__ = ["rollout_open_loop"]


def _positions(chunk: torch.Tensor) -> torch.Tensor:
    return chunk[..., : keys.ACTION_DIM]


def rollout_open_loop(policy: ChunkPolicy, env, max_steps: int | None = None) -> dict:
    """Run one episode executing each predicted chunk open loop (one policy call every K steps).

    Built from torchrl's :class:`~torchrl.modules.tensordict_module.MultiStepActorWrapper` (the
    policy's first 14 chunk dims are the cached actions) on ``env`` plus an ``InitTracker``; when
    the env takes ``"skip_render"``, only the step before the next inference renders.

    Args:
        policy: a ChunkPolicy (used in eval mode, without gradients).
        env: an unbatched torchrl env with the observation keys the policy reads.
        max_steps: step limit (default: ``env.max_steps``).

    Returns:
        ``dict(success, steps, stage, policy_calls, rendered)`` (``rendered``: frames rendered, or
        None when the env has no ``"rendered"`` output).
    """
    from torchrl.envs import BatchSizeTransform, Compose, InitTracker, TransformedEnv
    from torchrl.modules.tensordict_module.actors import MultiStepActorWrapper

    if max_steps is None:
        max_steps = getattr(env, "max_steps", None)
        if max_steps is None:
            raise ValueError("max_steps is required: the env has no max_steps attribute")
    transforms = [] if "is_init" in env.observation_spec.keys() else [InitTracker()]
    if env.batch_size == ():
        # MultiStepActorWrapper indexes the tensordict with its [1]-shaped is_init: it needs a batch dim
        transforms.append(BatchSizeTransform(reshape_fn=lambda data: data.unsqueeze(0)))
    if transforms:
        env = TransformedEnv(env, Compose(*transforms), auto_unwrap=False)
    k = policy.chunk_size
    position_chunk = "action_chunk"
    actor = MultiStepActorWrapper(
        TensorDictSequential(policy, TensorDictModule(_positions, [keys.ACTION_CHUNK_KEY], [position_chunk])),
        n_steps=k, chunk_keys=[position_chunk], action_keys=[env.action_key],
    )
    modules = [actor]
    if keys.SKIP_RENDER in env.full_state_spec.keys(True, True):
        # counter = index + 1 of the cached action about to run; the K-th one's result feeds the next call
        modules.append(TensorDictModule(lambda c: c < k, [actor.counter_key], [keys.SKIP_RENDER]))
    was_training = policy.training
    policy.eval()
    try:
        with torch.no_grad():
            rollout = env.rollout(max_steps, policy=TensorDictSequential(*modules), break_when_any_done=True)
    finally:
        policy.train(was_training)
    nxt = rollout["next"]
    success = nxt.get(keys.SUCCESS, None)
    stage = nxt.get(keys.STAGE, None)
    rendered = nxt.get(keys.RENDERED, None)
    return {
        "success": bool(success.any()) if success is not None else False,
        "steps": int(rollout.shape[-1]),
        "stage": int(stage.max()) if stage is not None else None,
        "policy_calls": int((rollout[actor.counter_key] == 1).sum()),
        "rendered": int(rendered.sum()) if rendered is not None else None,
    }
