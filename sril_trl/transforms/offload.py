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
  cover ``T+1`` (eq. 15); offloading executes ``d = min(mcod, K-1)`` more steps (``K-1`` = the steps the
  newest chunk still covers) in the same outer step.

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

import math
import warnings
from typing import NamedTuple, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform

from sril_trl.keys import (
    ACTION_CHUNK_KEY,
    ACTION_DIM,
    ACTION_KEY,
    RENDERED,
    SKIP_RENDER,
    STAGE,
    SUCCESS,
)
from sril_trl.transforms.ensemble import ChunkEnsemble

__all__ = ["SRILOffload", "episode_totals", "DIAG_KEY"]

#: root of the per-outer-step diagnostics written by :class:`SRILOffload`
DIAG_KEY = "sril"

_MODES = ("sril", "act_te", "act_chunk")


class _Plan(NamedTuple):
    """What the inverse pass decided for one outer step (read back by ``_step``)."""

    actions: torch.Tensor  # [N, n_max, A] ensembled actions, action-spec dtype
    n_plan: torch.Tensor  # [N] int64 steps to execute (0 for envs the caller does not step)
    n_max: int
    cor: torch.Tensor  # [N] COR of the next step, seen by the decision
    outer: torch.Tensor | None  # [N] bool caller "_step" mask, None = all envs step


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

    Keyword Args:
        mode (str): ``"sril"``, ``"act_te"`` or ``"act_chunk"``.
        m (float, optional): ensemble weight exponent, ``w_k = exp(-m k)``, ``k = 0`` newest.
        cot (float, optional): cognitive offloading threshold in ``(0, 1]`` (sril).
        mced (int, optional): minimum number of predictions covering ``T+1`` before offloading,
            ``1 <= mced <= K`` (at most ``K-1`` predictions can cover ``T+1``: ``mced = K`` never
            offloads).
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

    Diagnostics written into ``"next"`` at each outer step (declared in the observation spec):
    ``("sril", "cor")`` float [1] the ``COR_{T+1}`` the decision compared with ``cot`` (0 when no
    prediction covers ``T+1``, i.e. ``K = 1``), ``("sril", "steps")`` int64 [1] control steps executed,
    ``("sril", "offloaded")`` int64 [1] steps executed without a policy call (``steps - 1``),
    ``("sril", "rendered")`` int64 [1] frames the base env rendered during the outer step. See
    :func:`episode_totals`.

    An episode that ends inside an offload stops there. Sub-steps are planned at inference time, so
    if it ends early its terminal observation had ``skip_render=True`` (stale images; a terminal
    observation is never fed to the policy).

    Examples:
        >>> t = SRILOffload(chunk_size=10, mode="sril", mcod=4)
        >>> t.config  # doctest: +NORMALIZE_WHITESPACE
        {'mode': 'sril', 'chunk_size': 10, 'action_dim': 14, 'chunk_dim': 14, 'cor_dims': 14,
         'm': -0.01, 'cot': 0.9, 'mced': 5, 'mcod': 4}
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
        mode: str = "sril",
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
    ):
        super().__init__(in_keys_inv=[action_key], out_keys_inv=[chunk_key])
        if mode not in _MODES:
            raise ValueError(f"SRILOffload: unknown mode {mode!r}, expected one of {list(_MODES)}")
        self.mode = mode
        self.chunk_size = K = _check_int("chunk_size", chunk_size, low=1)
        self.action_dim = A = _check_int("action_dim", action_dim, low=1)
        self.chunk_dim = _check_int("chunk_dim", A if chunk_dim is None else chunk_dim, low=A)
        self.cor_dims = n_cor = _check_int("cor_dims", A if cor_dims is None else cor_dims, low=1, high=A)
        # ACT's weighting in both ensembling modes by default, so that sril differs from act_te by
        # offloading alone (the paper gives no m)
        self.m = _check_float("m", -0.01 if m is None else m)
        if -self.m * (K - 1) > 50:  # the online sums hold relative weights up to exp(-m (K-1))
            raise ValueError(
                f"SRILOffload: m={self.m} with chunk_size={K} gives the oldest prediction a relative "
                f"weight exp({-self.m * (K - 1):.3g}); use m >= {-50 / (K - 1):.3g}"
            )
        cot = _check_float("cot", 0.9 if cot is None else cot)
        if not 0.0 < cot <= 1.0:
            raise ValueError(f"SRILOffload: cot must be in (0, 1], got {cot!r}")
        self.cot = cot
        if mced is None:
            mced = min(5, max(1, K - 1))
        self.mced = _check_int("mced", mced, low=1, high=K)
        if self.mced == K and mode == "sril":
            warnings.warn(
                f"SRILOffload: mced={K} = chunk_size never offloads (at most K-1 = {K - 1} "
                "predictions cover the next step)",
                stacklevel=2,
            )
        self.mcod = _check_int("mcod", 10 if mcod is None else mcod, low=1)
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
        # the online ensemble (sril_trl.transforms.ensemble): S | W | c | s1 | s2 per env and future step
        self._state = _State(ChunkEnsemble(K, A, self.m, cor_dims=n_cor, open_loop=mode == "act_chunk"))
        self._env_info: dict | None = None

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_policy(cls, policy, mode: str = "sril", **overrides) -> SRILOffload:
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
        """The effective settings (mode presets resolved)."""
        return {
            "mode": self.mode,
            "chunk_size": self.chunk_size,
            "action_dim": self.action_dim,
            "chunk_dim": self.chunk_dim,
            "cor_dims": self.cor_dims,
            "m": self.m,
            "cot": self.cot,
            "mced": self.mced,
            "mcod": self.mcod,
        }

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
        batch = observation_spec.shape
        device = observation_spec.device
        shape = (*batch, 1)
        observation_spec[DIAG_KEY] = Composite(
            cor=Unbounded(shape=shape, dtype=torch.float32, device=device),
            steps=Unbounded(shape=shape, dtype=torch.int64, device=device),
            offloaded=Unbounded(shape=shape, dtype=torch.int64, device=device),
            rendered=Unbounded(shape=shape, dtype=torch.int64, device=device),
            shape=batch,
            device=device,
        )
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
                "done_keys": [k for k in parent.done_keys if _leaf(k) == "done"] or list(parent.done_keys),
                "reset_keys": list(parent.reset_keys),
                "skip_key": skip_key,
                "state_keys": [k for k in parent.full_state_spec.keys(True, True) if k != skip_key],
                "skip_shape": skip_shape,
                "no_skip": (
                    torch.zeros(skip_shape, dtype=torch.bool, device=parent.device) if skip_key else None
                ),
                "diag_shape": (*parent.batch_size, 1),
                **self._sub_step_fn(parent),
            }
        return info

    @staticmethod
    def _sub_step_fn(parent) -> dict:
        """How to run an offloaded sub-step: ``parent._step``, or straight to the base env's ``_step``
        when no transform precedes this one (same result without the ``TransformedEnv`` layer's
        clone and bookkeeping per sub-step; "_step" masks go to the batch-locked base env as
        ``TransformedEnv._step`` would pass them).
        """
        transforms = getattr(parent, "transform", None)
        if transforms is None or len(getattr(transforms, "transforms", ())) or not parent.batch_locked:
            return {"sub_step": parent._step, "direct": False}
        base, done_spec = parent.base_env, parent.base_env.full_done_spec

        def step(tensordict):
            return base._complete_done(done_spec, base._step(tensordict))

        return {"sub_step": step, "direct": True}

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
        self._write_diagnostics(tensordict_reset, info, zeros.float(), zeros, zeros, zeros)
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
        chunk = tensordict.get(self.chunk_key, None)
        if chunk is None:
            raise KeyError(
                f"SRILOffload: the policy must write {self.chunk_key!r} of shape [*batch, K, C] = "
                f"{[*batch, K, C]} before env.step; keys found: {list(tensordict.keys(True, True))}"
            )
        if chunk.shape != (*batch, K, C):
            raise ValueError(
                f"SRILOffload: {self.chunk_key!r} must have shape [*batch, K, C] = {[*batch, K, C]}, "
                f"got {list(chunk.shape)}"
            )
        if not chunk.is_floating_point():
            raise TypeError(f"SRILOffload: {self.chunk_key!r} must be floating point, got {chunk.dtype}")
        if not math.isfinite(chunk.sum().item()):  # one reduction; NaN/inf anywhere makes the sum non-finite
            bad = (~torch.isfinite(chunk.reshape(n, -1))).any(-1).nonzero().flatten().tolist()
            if bad:
                raise ValueError(f"SRILOffload: {self.chunk_key!r} contains NaN/inf in env rows {bad}")
            # every value is finite but the sum overflows: values near the dtype's limit, far from any action
            flat = chunk.reshape(n, -1).double().abs()
            row_sums = flat.sum(-1)
            rows = (row_sums > torch.finfo(chunk.dtype).max).nonzero().flatten().tolist()
            rows = rows or [int(row_sums.argmax())]
            raise ValueError(
                f"SRILOffload: {self.chunk_key!r} overflows {chunk.dtype} (finite values up to "
                f"{float(flat.max()):.3g}) in env rows {rows}; actions must be in physical units"
            )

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
        self._state.plan = _Plan(actions, n_plan, n_max, cor, outer)

        tensordict.set(self.action_key, actions[:, 0].reshape(*batch, A))
        if info["skip_key"] is not None:
            skip = info["no_skip"] if n_max == 1 else (n_plan > 1).reshape(info["skip_shape"])
            tensordict.set(info["skip_key"], skip)
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        plan = self._state.plan
        if plan is None:
            raise RuntimeError("SRILOffload: env.step was called without the transform's inverse pass")
        self._state.plan = None
        info = self._info()
        n = info["n_envs"]
        executed = plan.n_plan.clamp_max(1)  # the base env already ran the first step (0: not stepped)
        rendered = next_tensordict.get(self.rendered_key, None)
        rendered = torch.zeros_like(executed) if rendered is None else _flat(rendered, n).long() * executed
        current, shift = next_tensordict, 1 if plan.outer is None else executed
        if plan.n_max > 1:
            current, executed, rendered, shift = self._offload(
                tensordict, current, plan, info, executed, rendered
            )
        if info["skip_key"] is not None:
            current.pop(info["skip_key"], None)  # an env echoing its input: not an outer-env key
        self._state.buf = self._state.ensemble.shift(self._state.buf, shift)
        cor = plan.cor if plan.outer is None else plan.cor * plan.outer
        shape = info["diag_shape"]
        self._write_diagnostics(
            current,
            info,
            cor.to(torch.float32).reshape(shape),
            executed.reshape(shape),
            (executed - 1).clamp_min_(0).reshape(shape),
            rendered.reshape(shape),
        )
        return current

    def _offload(self, tensordict, current, plan: _Plan, info, executed, rendered):
        """Run the planned sub-steps 1 .. n_plan-1 of each env (until its episode ends).

        Returns the output after each env's last step (reward summed, ``max_keys``/``any_keys``
        aggregated), executed and rendered step counts [N], and the buffer shift (an int when every
        env executed the same number of steps).
        """
        batch, n, skip_key = info["batch"], info["n_envs"], info["skip_key"]
        device = executed.device
        reward_keys, done_keys = info["reward_keys"], info["done_keys"]
        done = _flat_done(current, done_keys, n, device)
        totals = {key: current.get(key) for key in reward_keys}
        maxima = {k: v for k in self.max_keys if (v := current.get(k, None)) is not None}
        anys = {k: v for k in self.any_keys if (v := current.get(k, None)) is not None}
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
            sub_in.set(self.action_key, plan.actions[:, i].reshape(*batch, self.action_dim))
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
            flag = sub_out.get(self.rendered_key, None)
            if flag is not None:
                rendered = rendered + (_flat(flag, n).to(device) & active)
            sub_done = _flat_done(sub_out, done_keys, n, device)
            done = sub_done if full else done | (sub_done & active)
            executed = executed + active
            n_executed += 1
            current = sub_out if full else torch.where(active.reshape(batch), sub_out, current)
        if n_executed > 1:
            for store in (totals, maxima, anys):
                for key, value in store.items():
                    current.set(key, value)
        return current, executed, rendered, n_executed if uniform else executed

    @staticmethod
    def _write_diagnostics(td, info, cor, steps, offloaded, rendered) -> None:
        diag = TensorDict(
            {"cor": cor, "steps": steps, "offloaded": offloaded, "rendered": rendered},
            batch_size=info["batch"],
        )
        td.set(DIAG_KEY, diag)


def _leaf(key: NestedKey) -> str:
    return key[-1] if isinstance(key, tuple) else key


def _flat(value: torch.Tensor, n: int) -> torch.Tensor:
    """A per-env flag [*B, ...] as [N] (any over the trailing dims)."""
    return value.reshape(n) if value.numel() == n else value.reshape(n, -1).any(-1)


def _flat_done(td: TensorDictBase, done_keys, n: int, device) -> torch.Tensor:
    done = None
    for key in done_keys:
        value = td.get(key, None)
        if value is not None:
            value = _flat(value, n).to(device)
            done = value if done is None else done | value
    return torch.zeros(n, dtype=torch.bool, device=device) if done is None else done


def _expand(mask: torch.Tensor, like: torch.Tensor, batch: torch.Size) -> torch.Tensor:
    """A flat [N] env mask viewed as [*batch, 1, ...] to broadcast against ``like``."""
    return mask.reshape(*batch, *([1] * (like.ndim - len(batch))))


def _check_float(name: str, value) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"SRILOffload: {name} must be a float, got {value!r}") from None
    if not math.isfinite(out):
        raise ValueError(f"SRILOffload: {name} must be finite, got {value!r}")
    return out


def _check_int(name: str, value, *, low: int, high: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"SRILOffload: {name} must be an int, got {value!r}")
    if value < low or (high is not None and value > high):
        bound = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"SRILOffload: {name} must be {bound}, got {value}")
    return value


def episode_totals(rollout: TensorDictBase) -> dict[str, torch.Tensor]:
    """Per-episode totals of a rollout of an env transformed by :class:`SRILOffload`.

    Sums the ``("next", "sril", ...)`` diagnostics over the time dim (the last batch dim) up to and
    including each env's first done step (later steps belong to another episode, or repeat the last
    step of a finished env under ``rollout(break_when_all_done=True)``). Frames rendered by the reset
    are not counted.

    Returns:
        dict of int64 tensors of the rollout's leading batch shape (0-dim for a single env):
        ``control_steps``, ``policy_calls``, ``offloaded_steps``, ``rendered_frames``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> steps = torch.tensor([[1], [5], [5]])
        >>> rollout = TensorDict({"next": {
        ...     "sril": {"steps": steps, "offloaded": steps - 1, "rendered": torch.ones(3, 1).long()},
        ...     "done": torch.tensor([[False], [True], [False]])}}, [3])
        >>> {k: int(v) for k, v in episode_totals(rollout).items()}
        {'control_steps': 6, 'policy_calls': 2, 'offloaded_steps': 4, 'rendered_frames': 2}
    """
    time_dim = rollout.batch_dims - 1
    if time_dim < 0:
        raise ValueError("episode_totals: expected a rollout with a time dim (batch_dims >= 1)")
    diag = rollout.get(("next", DIAG_KEY), None)
    if diag is None:
        raise KeyError(f"episode_totals: the rollout has no ('next', {DIAG_KEY!r}) diagnostics (SRILOffload)")
    steps = diag.get("steps")
    done = rollout.get(("next", "done"), None)
    if done is None:
        valid = torch.ones_like(steps, dtype=torch.bool)
    else:
        done = done.reshape(steps.shape).long()
        valid = (done.cumsum(time_dim) - done) == 0  # no done before this step

    def total(value: torch.Tensor) -> torch.Tensor:
        return (value * valid).sum(time_dim).squeeze(-1)

    return {
        "control_steps": total(steps),
        "policy_calls": total((steps > 0).long()),
        "offloaded_steps": total(diag.get("offloaded")),
        "rendered_frames": total(diag.get("rendered")),
    }
