"""SRIL execution strategy (paper eq. 13-15): temporal ensembling of action chunks with cognitive offloading.

:class:`SRILOffload` is a TorchRL env transform. The policy writes a chunk ``("vla_action", "chunk")``
``[*B, K, C]`` at every outer step; the transform keeps, per env, an online temporal ensemble of the
predictions made so far, executes the ensembled action, and when the past predictions for the next step
agree (high *cognitive offloading readiness*) it executes the following steps from the buffer without
calling the policy and without rendering their observations (paper "skip").

Conventions (``docs/design.md``, "Ensembling and cognitive offloading"):

* an inference at step ``s`` adds predictions ``a_s[t]`` for ``t = s .. s+K-1`` (the first is for ``s``);
* executed action ``A_t = sum_k w_k a_{s_k}[t] / sum_k w_k`` over the predictions covering ``t``,
  ``w_k = exp(-m k)``, ``k = 0`` the newest (eq. 13); only the first ``action_dim`` dims are executed;
* dispersion ``D_t = mean_j std_k(a_{s_k}[t, j]) / sigma_j`` (population std over the covering
  predictions, ``sigma_j`` the training-set std of action dim ``j``) and ``COR_t = exp(-D_t)`` (eq. 14);
* after the inference at step ``T``: offload when ``COR_{T+1} > cot`` and at least ``mced`` predictions
  cover ``T+1`` (eq. 15); offloading executes ``min(mcod, K-1)`` more steps (``K-1`` = the steps the
  newest chunk still covers) in the same outer step.

Inference latency (``delay``, ``execution``): the timeline of a chunk that arrives ``d`` control steps
after its observation, executed ``"sync"`` (the robot holds while the policy computes) or ``"async"`` (it
keeps executing the chunks it has), is in :mod:`sril_trl.transforms.latency`. The sub-steps run in
:mod:`sril_trl.transforms.substeps`, the diagnostics are in :mod:`sril_trl.transforms.diagnostics`.

Transforms under this one (nearer the base env) see every executed step, the offloaded ones included, but
the sub-steps run through ``self.parent``, and TorchRL builds a transform's parent env from *clones* of the
transforms before it. Such a transform must carry per-episode state in the tensordict, as
:class:`~torchrl.envs.transforms.StepCounter` does (see :class:`~sril_trl.transforms.lead.CommandLead`), not
on the instance, or the outer steps and the sub-steps would each see half of it.

Examples:
    >>> from tensordict.nn import TensorDictModule
    >>> from torchrl.envs import TransformedEnv
    >>> from sril_trl.envs import make_env
    >>> from sril_trl.transforms.offload import SRILOffload, episode_totals
    >>> env = TransformedEnv(
    ...     make_env("transfer_cube", obs="state", seed=0, max_steps=20),
    ...     SRILOffload(chunk_size=8, mode="sril", cot=0.5, mced=2, mcod=4),
    ... )
    >>> hold = TensorDictModule(  # a "policy" that predicts holding the current command
    ...     lambda q: q.unsqueeze(-2).expand(*q.shape[:-1], 8, 14).clone(),
    ...     in_keys=[("observation", "last_action")], out_keys=[("vla_action", "chunk")])
    >>> rollout = env.rollout(100, hold)
    >>> rollout["next", "sril", "steps"].squeeze(-1).tolist()  # control steps per policy call
    [1, 5, 5, 5, 4]
    >>> {k: int(v) for k, v in episode_totals(rollout).items()}
    {'control_steps': 20, 'policy_calls': 5, 'offloaded_steps': 15, 'rendered_frames': 0}
"""
from __future__ import annotations

import dataclasses
import warnings
from typing import NamedTuple, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform

from sril_trl.keys import (
    ACTION_CHUNK_KEY,
    ACTION_DIM,
    ACTION_KEY,
    LAST_ACTION,
    POLICY_TIME,
    RENDERED,
    SKIP_RENDER,
    STAGE,
    SUCCESS,
)
from sril_trl.transforms.checks import check_chunk, check_int
from sril_trl.transforms.diagnostics import DIAG_KEY, diagnostics_spec, episode_totals, write_diagnostics
from sril_trl.transforms.ensemble import ChunkEnsemble
from sril_trl.transforms.latency import (
    MEASURED,
    DelayedStep,
    measured_delay,
    plan_delayed_step,
)
from sril_trl.transforms.offload_config import OffloadConfig
from sril_trl.transforms.substeps import flat, leaf, run_sub_steps, sub_step_fn

__all__ = ["SRILOffload", "OffloadConfig", "episode_totals", "DIAG_KEY"]


#: per mode, the settings it never reads (see the table of modes in :class:`SRILOffload`)
_UNUSED_SETTINGS = {"sril": (), "act_te": ("cot", "mced", "mcod"), "act_chunk": ("m", "cot", "mced", "mcod")}


class _Plan(NamedTuple):
    """What the inverse pass decided for one outer step (read back by ``_step``)."""

    actions: torch.Tensor  # [N, n_max, A] ensembled actions, action-spec dtype
    n_plan: torch.Tensor  # [N] int64 steps to execute (0 for envs the caller does not step)
    n_max: int
    cor: torch.Tensor  # [N] COR of the next step, seen by the decision
    outer: torch.Tensor | None  # [N] bool caller "_step" mask, None = all envs step
    delayed: DelayedStep | None = None  # the delayed timeline (delay != 0), None = the undelayed loop


class _State:
    """Runtime state: the ensemble buffers and the pending plan (a plain object: ``nn.Module`` attribute
    writes are slow). ``buf`` is the ensemble's buffer."""

    __slots__ = ("ensemble", "plan")

    def __init__(self, ensemble: ChunkEnsemble):
        self.ensemble, self.plan = ensemble, None

    @property
    def buf(self) -> torch.Tensor | None:
        return self.ensemble.buf

    @buf.setter
    def buf(self, value: torch.Tensor | None) -> None:
        self.ensemble.buf = value


class SRILOffload(Transform):
    """Temporal ensembling of action chunks with cognitive offloading (SRIL, paper eq. 13-15).

    Used as ``TransformedEnv(env, SRILOffload(...))`` with a policy that writes ``chunk_key``
    ``[*B, K, C]`` (positions first, physical units). Like :class:`~torchrl.envs.transforms.MultiAction`
    it replaces the env's action spec by the chunk spec, turns the chunk into the executed action on
    the inverse path and steps ``self.parent`` for the offloaded sub-steps; unlike ``MultiAction`` the
    executed actions are an ensemble over past chunks and the number of sub-steps is decided per env
    (``MultiAction`` replays one chunk verbatim; ``ActionChunkTransform`` executes only its first action).

    Modes (presets, one checkpoint reproduces the paper's rows):

    ========== ============================================ =======================================
    mode       per outer step (one policy call)             defaults
    ========== ============================================ =======================================
    act_chunk  the whole chunk open loop (K steps)          (no ensembling; m/cot/mced/mcod unused)
    act_te     one ensembled step, never offloads           ``m = -0.01`` (ACT's exact weighting)
    sril       one step + ``min(mcod, K-1)`` offloaded      ``m = -0.01, cot = 0.9, mced = min(5,
               steps when ``COR_{T+1} > cot`` and at least  K-1), mcod = 10``
               ``mced`` predictions cover ``T+1``
    ========== ============================================ =======================================

    Weights: the paper's ``w_k = exp(-m k)`` has ``k = 0`` the newest prediction. ACT weights
    ``exp(-0.01 i)`` with ``i = 0`` the oldest: with ``n`` predictions covering a step, ``i = n-1-k`` so
    ``exp(-0.01 i) = exp(-0.01 (n-1)) * exp(+0.01 k)``; the first factor is common to all weights of
    that step and cancels in the normalization, hence ACT is ``m = -0.01`` here.

    Online ensemble (no loop over the history): per env and future step ``T+i`` (``i = 0..K-1``) the
    buffer holds ``S = sum_k w_k a_k``, ``W = sum_k w_k``. A new prediction becomes ``k = 0`` and every
    older one moves from ``k`` to ``k+1``, i.e. its weight is multiplied by ``exp(-m)``:
    ``S <- exp(-m) S + a_new``, ``W <- exp(-m) W + 1`` (LeRobot's ACTTemporalEnsembler keeps the same
    online sums, with cumulative weights in the oldest-first convention). The dispersion keeps the
    count ``c``, ``sum a`` and ``sum a^2`` of the covering predictions (unweighted: ``D`` uses the plain
    population std), all in float64. Each executed step shifts the buffers by one. Work per step is
    O(K * A).

    Args:
        chunk_size (int): ``K``, the number of actions per chunk.
        action_dim (int): the executed (position) dims, the first ``action_dim`` of the chunk. Default 14.

    Keyword Args (the settings, checked by and defaulting to :class:`~sril_trl.transforms.offload_config.OffloadConfig`,
    where ``None`` is its default; :meth:`from_config` builds the transform from one, ``offload_config`` is the
    resolved one):
        mode (str): ``"sril"`` (default), ``"act_te"`` or ``"act_chunk"``.
        m (float, optional): ensemble weight exponent, ``w_k = exp(-m k)``, ``k = 0`` newest.
        cot (float, optional): cognitive offloading threshold in ``(0, 1]`` (sril).
        mced (int, optional): minimum number of predictions covering ``T+1`` before offloading,
            ``1 <= mced <= K`` (at most ``K-1`` predictions can cover ``T+1``: ``mced = K`` never
            offloads). Default ``min(5, K-1)``; with a fixed ``delay`` capped at
            :func:`~sril_trl.transforms.latency.max_covering` (e.g. 4 for ``K = 50``, ``delay=12`` async), the
            most predictions that can then cover the step; a larger value warns that it never offloads.
        mcod (int, optional): maximum cognitive offloading duration (offloaded steps), ``>= 1``.
        action_std (sequence of float or Tensor, optional): ``sigma_j`` for the ``action_dim`` dims
            (training-set std); ``None`` = 1.
        chunk_dim (int, optional): ``C``, the chunk's last dim (e.g. 28 = positions + velocities);
            defaults to ``action_dim``.
        cor_dims (int, optional): the dispersion ``D`` averages over the first ``cor_dims`` executed dims
            (default ``action_dim``). With ``action_dim = 28`` (positions and velocities executed, for an
            env with ``control="joint_velocity"``) the paper's COR over the 14 positions is ``cor_dims=14``.
        chunk_key (NestedKey): the policy's chunk key. Default ``("vla_action", "chunk")``.
        action_key (NestedKey): the base env's action key. Default ``"action"``.
        skip_render_key (NestedKey): the env input telling it not to render; set for every sub-step
            when the parent env declares it in its state spec, and then removed from the transformed
            env's state spec (the transform owns it; the caller cannot set it).
        rendered_key (NestedKey): the env output flag counted into ``("sril", "rendered")``.
        max_keys (sequence of NestedKey): outputs aggregated over sub-steps by max (default ``stage``).
        any_keys (sequence of NestedKey): outputs aggregated by logical or (default ``success``).
            Reward keys are summed (as ``FrameSkipTransform``); every other output is the last
            executed step's.
        delay (int or str): inference latency ``d`` in control steps: the chunk computed on the
            observation of step ``T`` is delivered at ``T+d``. An int >= 0, or ``"measured"``: per call and
            env ``d = ceil(compute / dt) - 1`` from the policy's wall time at ``timing_key``. Default 0,
            the undelayed loop. Timeline: :mod:`sril_trl.transforms.latency`.
        execution (str): what the robot does during the ``d`` steps: ``"sync"`` holds the last command
            (the loop blocks; the plan waits with the robot and the chunk is executed from its first
            prediction), ``"async"`` keeps executing the chunks it already has (the chunk's predictions
            for the steps already run are dropped). Default ``"sync"``.
        dt (float): the control period (s) for ``delay="measured"``. Default 0.02.
        timing_key (NestedKey): the policy call's wall time (s), ``delay="measured"``. Default
            ``("timing", "policy_s")`` (written by the evaluation's ``TimedPolicy``).
        hold_key (NestedKey): the last command, read from the outer step's input to hold it (``delay !=
            0``). Default ``("observation", "last_action")``.

    Diagnostics written into ``"next"`` at each outer step (declared in the observation spec):
    ``("sril", "cor")`` float [1] the ``COR_{T+1}`` the decision compared with ``cot`` (0 when no
    prediction covers ``T+1``, i.e. ``K = 1``), ``("sril", "steps")`` int64 [1] control steps executed,
    ``("sril", "offloaded")`` int64 [1] steps executed without a policy call (``steps - 1``),
    ``("sril", "rendered")`` int64 [1] frames the base env rendered during the outer step; with
    ``delay != 0`` also ``("sril", "delay")`` int64 [1] the call's ``d`` and ``("sril", "held")`` int64
    [1] the steps that held the last command (``offloaded`` then counts the steps past the call's own:
    ``d + 1`` in sync, ``max(d, 1)`` in async). See :func:`episode_totals`.

    An episode that ends inside an offload stops there. Sub-steps are planned at inference time, so
    if it ends early its terminal observation had ``skip_render=True`` (stale images; a terminal
    observation is never fed to the policy).

    Examples:
        >>> t = SRILOffload(chunk_size=10, mode="sril", mcod=4)
        >>> t.config  # doctest: +NORMALIZE_WHITESPACE
        {'mode': 'sril', 'chunk_size': 10, 'action_dim': 14, 'chunk_dim': 14, 'cor_dims': 14,
         'm': -0.01, 'cot': 0.9, 'mced': 5, 'mcod': 4, 'delay': 0, 'execution': 'sync'}
        >>> SRILOffload(chunk_size=10, mode="act_te", delay=2, execution="async").config["delay"]
        2
        >>> SRILOffload(chunk_size=10, mode="act_te").m
        -0.01
        >>> SRILOffload(chunk_size=10, cot=0.0)
        Traceback (most recent call last):
        ...
        ValueError: SRILOffload: cot must be in (0, 1], got 0.0
    """

    def __init__(
        self,
        chunk_size: int,
        action_dim: int = ACTION_DIM,
        *,
        mode: str | None = None,
        m: float | None = None,
        cot: float | None = None,
        mced: int | None = None,
        mcod: int | None = None,
        action_std: Sequence[float] | torch.Tensor | None = None,
        chunk_dim: int | None = None,
        cor_dims: int | None = None,
        chunk_key: NestedKey = ACTION_CHUNK_KEY,
        action_key: NestedKey = ACTION_KEY,
        skip_render_key: NestedKey = SKIP_RENDER,
        rendered_key: NestedKey = RENDERED,
        max_keys: Sequence[NestedKey] = (STAGE,),
        any_keys: Sequence[NestedKey] = (SUCCESS,),
        delay: int | str | None = None,
        execution: str | None = None,
        dt: float | None = None,
        timing_key: NestedKey = POLICY_TIME,
        hold_key: NestedKey = LAST_ACTION,
    ):
        super().__init__(in_keys_inv=[action_key], out_keys_inv=[chunk_key])
        # the settings, checked and resolved by their config (None: its default)
        optional = dict(mode=mode, m=m, cot=cot, mced=mced, mcod=mcod, chunk_dim=chunk_dim, cor_dims=cor_dims,
                        delay=delay, execution=execution, dt=dt)
        cfg = OffloadConfig(chunk_size=check_int("chunk_size", chunk_size, low=1), action_dim=action_dim,
                            **{k: v for k, v in optional.items() if v is not None}).resolved()
        self.offload_config = cfg
        self.mode, self.chunk_size, self.action_dim, self.chunk_dim = cfg.mode, cfg.chunk_size, cfg.action_dim, cfg.chunk_dim
        K, A, n_cor = cfg.chunk_size, cfg.action_dim, cfg.cor_dims
        self.cor_dims, self.m, self.cot, self.mced, self.mcod = n_cor, cfg.m, cfg.cot, cfg.mced, cfg.mcod
        self.delay, self.execution = cfg.delay, cfg.execution
        covering = cfg.covering()
        if self.mced > covering and self.mode == "sril":
            late = "" if self.delay in (0, MEASURED) else f" with delay={self.delay} ({self.execution})"
            warnings.warn(
                f"SRILOffload: mced={self.mced} never offloads{late}: at most {covering} "
                f"{'prediction covers' if covering == 1 else 'predictions cover'} the step it decides for",
                stacklevel=2,
            )
        if action_std is None:
            sigma = torch.ones(n_cor, dtype=torch.float64)
        else:
            sigma = torch.as_tensor(action_std, dtype=torch.float64).flatten()
            if sigma.numel() not in (n_cor, A):
                raise ValueError(
                    f"SRILOffload: action_std must have cor_dims={n_cor} (or action_dim={A}) values, got "
                    f"{sigma.numel()}"
                )
            sigma = sigma[:n_cor]
            if not (torch.isfinite(sigma).all() and (sigma > 0).all()):
                raise ValueError(
                    f"SRILOffload: action_std must be finite and > 0, got {sigma.tolist()}"
                )
        # D_t = sum_j std_j / (n sigma_j): one mat-vec with this
        self.register_buffer("_dispersion_weights", 1.0 / (n_cor * sigma), persistent=False)
        self.chunk_key = chunk_key
        self.action_key = action_key
        self.skip_render_key = skip_render_key
        self.rendered_key = rendered_key
        self.max_keys = tuple(max_keys)
        self.any_keys = tuple(any_keys)
        self._offload_len = min(self.mcod, K - 1)
        self.dt = cfg.dt
        self.timing_key = timing_key
        self.hold_key = hold_key
        # the online ensemble (sril_trl.transforms.ensemble): S | W | c | s1 | s2 per env and future step
        self._state = _State(ChunkEnsemble(K, A, self.m, cor_dims=n_cor, open_loop=mode == "act_chunk"))
        self._env_info: dict | None = None

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_config(cls, config: OffloadConfig, **kwargs) -> SRILOffload:
        """The transform of an :class:`~sril_trl.transforms.offload_config.OffloadConfig`; ``kwargs``: the other
        arguments (``action_std``, the keys) and the sizes the config leaves unset (e.g. ``chunk_size``).

        Examples:
            >>> SRILOffload.from_config(OffloadConfig(mode="act_te", delay=2), chunk_size=10).config["delay"]
            2
        """
        settings = {k: v for k, v in dataclasses.asdict(config).items() if v is not None}
        return cls(**{**settings, **kwargs})

    @classmethod
    def from_policy(cls, policy, mode: str | None = None, **overrides) -> SRILOffload:
        """Build the transform from a trained chunk policy's attributes.

        Reads ``policy.chunk_size``, ``policy.action_dim``, ``policy.chunk_dim`` (if present) and
        ``policy.action_std`` (if present); ``overrides`` win. ``action_dim=policy.chunk_dim`` executes the
        velocities too (``control="joint_velocity"`` envs); COR then stays over the policy's position dims.

        Examples:
            >>> from types import SimpleNamespace
            >>> policy = SimpleNamespace(chunk_size=20, action_dim=14, chunk_dim=28, action_std=[0.5] * 14)
            >>> t = SRILOffload.from_policy(policy, mode="act_te")
            >>> (t.chunk_size, t.chunk_dim, t.mode)
            (20, 28, 'act_te')
        """
        kwargs = {}
        for name in ("chunk_size", "action_dim"):
            if name not in overrides:
                if not hasattr(policy, name):
                    raise AttributeError(
                        f"SRILOffload.from_policy: the policy has no attribute {name!r} "
                        f"(expected a trained chunk policy; pass {name}= explicitly)"
                    )
                kwargs[name] = getattr(policy, name)
        for name in ("chunk_dim", "action_std"):
            value = getattr(policy, name, None)
            if value is not None:
                kwargs[name] = value
        if "action_dim" in overrides and hasattr(policy, "action_dim") and "cor_dims" not in overrides:
            kwargs["cor_dims"] = min(int(policy.action_dim), int(overrides["action_dim"]))
        kwargs.update(overrides)
        return cls(mode=mode, **kwargs)

    @property
    def config(self) -> dict:
        """The effective settings (mode presets resolved); a setting the mode never uses is ``None`` (``act_te``
        never offloads, so its report holds no COT that a reader could take for the one it ran with).

        Examples:
            >>> modes = ("sril", "act_te", "act_chunk")
            >>> [SRILOffload(chunk_size=10, mode=mode, cot=0.5).config["cot"] for mode in modes]
            [0.5, None, None]
            >>> [SRILOffload(chunk_size=10, mode=mode).config["m"] for mode in modes]
            [-0.01, -0.01, None]
        """
        unused = _UNUSED_SETTINGS[self.mode]
        settings = {
            "mode": self.mode,
            "chunk_size": self.chunk_size,
            "action_dim": self.action_dim,
            "chunk_dim": self.chunk_dim,
            "cor_dims": self.cor_dims,
            "m": self.m,
            "cot": self.cot,
            "mced": self.mced,
            "mcod": self.mcod,
            "delay": self.delay,
            "execution": self.execution,
        }
        return {k: None if k in unused else v for k, v in settings.items()}

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.config.items())
        return f"{type(self).__name__}({args})"

    def clone(self) -> SRILOffload:
        out = super().clone()
        out._state = _State(self._state.ensemble.empty_copy())  # a copy gets its own (empty) per-env buffers
        out._env_info = None
        return out

    def set_container(self, container) -> None:
        self._env_info = None
        super().set_container(container)

    def empty_cache(self) -> None:
        self._env_info = None
        super().empty_cache()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("SRILOffload can only be used when appended to a TransformedEnv.")

    # ------------------------------------------------------------------ specs
    def transform_action_spec(self, action_spec: Composite) -> Composite:
        if self.action_key not in action_spec.keys(True, True):
            raise KeyError(
                f"SRILOffload: the env has no action {self.action_key!r}; its action keys are "
                f"{list(action_spec.keys(True, True))}"
            )
        leaf = action_spec[self.action_key]
        batch = tuple(action_spec.shape)
        if tuple(leaf.shape) != (*batch, self.action_dim):
            raise ValueError(
                f"SRILOffload: the env action {self.action_key!r} has shape {list(leaf.shape)}, "
                f"expected [*batch, action_dim] = {[*batch, self.action_dim]}"
            )
        shape = (*batch, self.chunk_size, self.chunk_dim)
        if isinstance(leaf, Bounded) and self.chunk_dim == self.action_dim:
            low = leaf.space.low.unsqueeze(-2).expand(shape).clone()
            high = leaf.space.high.unsqueeze(-2).expand(shape).clone()
            chunk_spec = Bounded(low=low, high=high, shape=shape, dtype=leaf.dtype, device=leaf.device)
        else:  # the extra (velocity) dims have no env bounds
            chunk_spec = Unbounded(shape=shape, dtype=leaf.dtype, device=leaf.device)
        del action_spec[self.action_key]
        action_spec[self.chunk_key] = chunk_spec
        return action_spec

    def transform_state_spec(self, state_spec: Composite) -> Composite:
        # the transform decides skip_render for every sub-step: it is no longer an input of the outer env
        if self.skip_render_key in state_spec.keys(True, True):
            del state_spec[self.skip_render_key]
        return state_spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[DIAG_KEY] = diagnostics_spec(observation_spec.shape, observation_spec.device,
                                                      delayed=self.delay != 0)
        return observation_spec

    # ------------------------------------------------------------------ buffers
    def _ensure_buffer(self, n_envs: int, device, dtype) -> torch.Tensor:
        """The ensemble's [N, K, F] buffer on ``device``/``dtype`` (kept if it exists, else zeros)."""
        return self._state.ensemble.ensure(n_envs, device, dtype, self._dispersion_weights)

    def _info(self) -> dict:
        info = self._env_info
        if info is None:
            parent = self.parent
            state_keys = set(parent.full_state_spec.keys(True, True))
            skip = self.skip_render_key
            skip_key = skip if (skip in state_keys or (skip,) in state_keys) else None
            skip_shape = parent.full_state_spec[skip].shape if skip_key else None
            info = self._env_info = {
                "batch": parent.batch_size,
                "n_envs": max(1, parent.batch_size.numel()),
                "action_dtype": parent.full_action_spec[self.action_key].dtype,
                "reward_keys": list(parent.reward_keys),
                # "done" leaves are terminated | truncated (TorchRL completes them): enough to stop on
                "done_keys": [k for k in parent.done_keys if leaf(k) == "done"] or list(parent.done_keys),
                "reset_keys": list(parent.reset_keys),
                "skip_key": skip_key,
                "state_keys": [k for k in parent.full_state_spec.keys(True, True) if k != skip_key],
                "skip_shape": skip_shape,
                "no_skip": (
                    torch.zeros(skip_shape, dtype=torch.bool, device=parent.device) if skip_key else None
                ),
                "diag_shape": (*parent.batch_size, 1),
                **sub_step_fn(parent),
            }
        return info

    # ------------------------------------------------------------------ env hooks
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        info = self._info()
        n = info["n_envs"]
        mask = None
        if tensordict is not None:
            for key in info["reset_keys"]:
                value = tensordict.get(key, None)
                if value is not None:
                    value = value.reshape(n, -1).any(-1)
                    mask = value if mask is None else mask | value
        buf = self._state.buf
        if buf is None:
            self._ensure_buffer(n, tensordict_reset.device or torch.device("cpu"), torch.float64)
        elif mask is None or bool(mask.all()):
            self._state.buf = torch.zeros_like(buf)
        else:
            self._state.buf = buf.masked_fill(mask.to(buf.device).view(n, 1, 1), 0.0)
        self._state.plan = None
        if info["skip_key"] is not None:
            tensordict_reset.pop(info["skip_key"], None)
        zeros = torch.zeros(info["diag_shape"], dtype=torch.int64, device=tensordict_reset.device)
        delayed = (zeros, zeros) if self.delay != 0 else ()
        write_diagnostics(tensordict_reset, info["batch"], zeros.float(), zeros, zeros, zeros, *delayed)
        return tensordict_reset

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        info = self._info()
        batch, n = tensordict.batch_size, info["n_envs"]
        if batch != info["batch"]:
            raise RuntimeError(
                f"SRILOffload: got a tensordict of batch size {list(batch)} but the env has "
                f"{list(info['batch'])} (stepping a subset of a non-batch-locked env is not supported)"
            )
        K, C, A = self.chunk_size, self.chunk_dim, self.action_dim
        chunk = check_chunk(tensordict, self.chunk_key, batch, K, C)

        buf = self._ensure_buffer(n, chunk.device, torch.float64)
        outer = tensordict.get("_step", None)
        if outer is not None:
            outer = outer.reshape(n).to(buf.device)
            if bool(outer.all()):
                outer = None
        x = (chunk if C == A else chunk[..., :A]).reshape(n, K, A)
        if x.dtype != buf.dtype:
            x = x.to(buf.dtype)
        ensemble = self._state.ensemble
        if self.delay != 0:
            return self._inv_call_delayed(tensordict, info, buf, x, outer)
        new = ensemble.add(buf, x)
        if outer is not None:
            new = torch.where(outer.view(n, 1, 1), new, buf)
        self._state.buf = new

        cor, count = ensemble.cor_next(new)
        if outer is not None:  # an env the caller does not step may have no prediction: 0 / 0
            cor = cor.nan_to_num_(0.0)
        if self.mode == "act_te":
            n_max, n_plan = 1, ensemble.one_step
        elif self.mode == "act_chunk":
            n_max, n_plan = K, ensemble.one_step * K
        else:
            offload = (cor > self.cot) & (count[:, 0] >= self.mced)
            if outer is not None:
                offload &= outer
            if bool(offload.any()):
                n_max, n_plan = 1 + self._offload_len, 1 + offload.long() * self._offload_len
            else:
                n_max, n_plan = 1, ensemble.one_step
        if outer is not None:
            n_plan = n_plan * outer
        actions = ensemble.mean(new, n_max)
        if actions.dtype != info["action_dtype"]:
            actions = actions.to(info["action_dtype"])
        return self._start(tensordict, info, _Plan(actions, n_plan, n_max, cor, outer))

    def _start(self, tensordict: TensorDictBase, info: dict, plan: _Plan) -> TensorDictBase:
        """Keep the plan for ``_step`` and set the first step's action (and skip flag) for the base env."""
        self._state.plan = plan
        tensordict.set(self.action_key, plan.actions[:, 0].reshape(*info["batch"], self.action_dim))
        if info["skip_key"] is not None:
            skip = info["no_skip"] if plan.n_max == 1 else (plan.n_plan > 1).reshape(info["skip_shape"])
            tensordict.set(info["skip_key"], skip)
        return tensordict

    def _inv_call_delayed(self, tensordict, info, buf, x, outer) -> TensorDictBase:
        """The plan of a call whose chunk arrives ``d`` steps late (:func:`~sril_trl.transforms.latency.plan_delayed_step`)."""
        n = info["n_envs"]
        if self.delay == MEASURED:
            compute = tensordict.get(self.timing_key, None)
            if compute is None:
                raise KeyError(
                    f"SRILOffload: delay='measured' reads the policy call's wall time (s) from "
                    f"{self.timing_key!r}, which the tensordict lacks (time the policy, e.g. with "
                    "sril_trl.evaluation.rollout.TimedPolicy)"
                )
            delay = measured_delay(compute.reshape(n, -1)[:, 0], self.dt).to(buf.device)
        else:
            delay = torch.full((n,), self.delay, dtype=torch.int64, device=buf.device)
        last = tensordict.get(self.hold_key, None)
        if last is None:
            raise KeyError(
                f"SRILOffload: delay={self.delay!r} holds the last command, read from {self.hold_key!r}, "
                f"which the tensordict lacks (pass hold_key=)"
            )
        step = plan_delayed_step(
            self._state.ensemble, buf, x, delay, last.reshape(n, -1).to(buf.device), mode=self.mode,
            execution=self.execution, cot=self.cot, mced=self.mced, mcod=self.mcod, outer=outer,
        )
        self._state.buf = step.buffer
        actions = step.actions.to(info["action_dtype"])
        return self._start(tensordict, info, _Plan(actions, step.n_plan, step.n_max, step.cor, outer, step))

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        plan = self._state.plan
        if plan is None:
            raise RuntimeError("SRILOffload: env.step was called without the transform's inverse pass")
        self._state.plan = None
        info = self._info()
        n = info["n_envs"]
        executed = plan.n_plan.clamp_max(1)  # the base env already ran the first step (0: not stepped)
        rendered = next_tensordict.get(self.rendered_key, None)
        rendered = torch.zeros_like(executed) if rendered is None else flat(rendered, n).long() * executed
        current, shift = next_tensordict, 1 if plan.outer is None else executed
        if plan.n_max > 1:
            current, executed, rendered, shift = run_sub_steps(
                self, tensordict, current, plan, info, executed, rendered
            )
        if info["skip_key"] is not None:
            current.pop(info["skip_key"], None)  # an env echoing its input: not an outer-env key
        cor = plan.cor if plan.outer is None else plan.cor * plan.outer
        shape = info["diag_shape"]
        delayed = plan.delayed
        if delayed is None:
            offloaded, extra = (executed - 1).clamp_min_(0), ()
        else:
            # the buffer starts at the join (T + d): it moves by the steps executed after it
            shift = (executed - delayed.delay).clamp_min_(0)
            offloaded = (executed - delayed.mandatory).clamp_min_(0)
            ran = torch.arange(plan.n_max, device=executed.device) < executed.unsqueeze(-1)
            held = (delayed.held & ran).sum(-1)
            extra = ((delayed.delay * (executed > 0)).reshape(shape), held.reshape(shape))
        self._state.buf = self._state.ensemble.shift(self._state.buf, shift)
        write_diagnostics(current, info["batch"], cor.to(torch.float32).reshape(shape), executed.reshape(shape),
                          offloaded.reshape(shape), rendered.reshape(shape), *extra)
        return current
