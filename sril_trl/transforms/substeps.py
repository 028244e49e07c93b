"""Sub-steps of :class:`~sril_trl.transforms.offload.SRILOffload`: the control steps an outer step runs
after its first one (offloaded steps, the rest of an open-loop chunk, delayed-inference steps).

Like :class:`~torchrl.envs.transforms.FrameSkipTransform` the transform steps its parent env once per
planned step, per env until its episode ends (``"_step"`` masks when only some envs of a batch step),
sums the rewards and aggregates ``max_keys`` (max) and ``any_keys`` (logical or) over the sub-steps.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["sub_step_fn", "run_sub_steps", "flat", "flat_done", "leaf"]


def sub_step_fn(parent) -> dict:
    """How to run a sub-step: ``parent._step``, or straight to the base env's ``_step`` when no transform
    precedes this one (same result without the ``TransformedEnv`` layer's clone and bookkeeping per
    sub-step; "_step" masks go to the batch-locked base env as ``TransformedEnv._step`` would pass them).
    """
    transforms = getattr(parent, "transform", None)
    if transforms is None or len(getattr(transforms, "transforms", ())) or not parent.batch_locked:
        return {"sub_step": parent._step, "direct": False}
    base, done_spec = parent.base_env, parent.base_env.full_done_spec

    def step(tensordict):
        return base._complete_done(done_spec, base._step(tensordict))

    return {"sub_step": step, "direct": True}


def run_sub_steps(transform, tensordict, current, plan, info, executed, rendered):
    """Run the planned sub-steps 1 .. n_plan-1 of each env (until its episode ends) for ``transform``
    (a :class:`~sril_trl.transforms.offload.SRILOffload`: its keys), following ``plan`` (``actions``
    [N, n_max, A], ``n_plan`` [N], ``n_max``, ``outer`` mask).

    Returns the output after each env's last step (reward summed, ``max_keys``/``any_keys``
    aggregated), executed and rendered step counts [N], and the buffer shift (an int when every
    env executed the same number of steps).
    """
    batch, n, skip_key = info["batch"], info["n_envs"], info["skip_key"]
    device = executed.device
    reward_keys, done_keys = info["reward_keys"], info["done_keys"]
    done = flat_done(current, done_keys, n, device)
    totals = {key: current.get(key) for key in reward_keys}
    maxima = {k: v for k in transform.max_keys if (v := current.get(k, None)) is not None}
    anys = {k: v for k in transform.any_keys if (v := current.get(k, None)) is not None}
    planned = plan.n_plan.unsqueeze(-1) > torch.arange(plan.n_max + 1, device=device)  # [N, n_max+1]
    # a sub-step's input: the env's state inputs, from the last output when the env echoes
    # them (as step_mdp would carry them), else from this outer step's input
    echoed = [k for k in info["state_keys"] if k in current.keys(True)]
    fixed = tensordict.select(*[k for k in info["state_keys"] if k not in echoed], strict=False)
    if not info["direct"]:  # preceding transforms may read any root entry: start from the last output
        echoed = None
    sub_step = info["sub_step"]
    n_executed, uniform = 1, plan.outer is None
    for i in range(1, plan.n_max):
        active = planned[:, i] & ~done
        full = bool(active.all())
        if not full and not bool(active.any()):
            break
        uniform = uniform and full
        if echoed is None:
            sub_in = current.copy().update(fixed)
        else:  # the base env's _step reads the action and its state inputs only
            sub_in = fixed.copy()
            for key in echoed:
                sub_in.set(key, current.get(key))
        sub_in.set(transform.action_key, plan.actions[:, i].reshape(*batch, transform.action_dim))
        if skip_key is not None:
            sub_in.set(skip_key, planned[:, i + 1].reshape(info["skip_shape"]))
        if not full:
            sub_in.set("_step", active.reshape(batch))
        sub_out = sub_step(sub_in)

        for key in reward_keys:
            new_reward = sub_out.get(key)
            if not full:
                new_reward = torch.where(_expand(active, new_reward, batch), new_reward, 0)
            totals[key] = totals[key] + new_reward
        for store, combine in ((maxima, torch.maximum), (anys, torch.logical_or)):
            for key, value in store.items():
                new_value = sub_out.get(key)
                if not full:
                    new_value = torch.where(_expand(active, new_value, batch), new_value, value)
                store[key] = combine(value, new_value)
        flag = sub_out.get(transform.rendered_key, None)
        if flag is not None:
            rendered = rendered + (flat(flag, n).to(device) & active)
        sub_done = flat_done(sub_out, done_keys, n, device)
        done = sub_done if full else done | (sub_done & active)
        executed = executed + active
        n_executed += 1
        current = sub_out if full else torch.where(active.reshape(batch), sub_out, current)
    if n_executed > 1:
        for store in (totals, maxima, anys):
            for key, value in store.items():
                current.set(key, value)
    return current, executed, rendered, n_executed if uniform else executed


def leaf(key: NestedKey) -> str:
    return key[-1] if isinstance(key, tuple) else key


def flat(value: torch.Tensor, n: int) -> torch.Tensor:
    """A per-env flag [*B, ...] as [N] (any over the trailing dims)."""
    return value.reshape(n) if value.numel() == n else value.reshape(n, -1).any(-1)


def flat_done(td: TensorDictBase, done_keys, n: int, device) -> torch.Tensor:
    done = None
    for key in done_keys:
        value = td.get(key, None)
        if value is not None:
            value = flat(value, n).to(device)
            done = value if done is None else done | value
    return torch.zeros(n, dtype=torch.bool, device=device) if done is None else done


def _expand(mask: torch.Tensor, like: torch.Tensor, batch: torch.Size) -> torch.Tensor:
    """A flat [N] env mask viewed as [*batch, 1, ...] to broadcast against ``like``."""
    return mask.reshape(*batch, *([1] * (like.ndim - len(batch))))
