"""Training losses of the chunk policies, with the ``action_is_pad`` mask honoured.

* ``sril``: torchrl's :class:`~torchrl.objectives.BCLoss` with a masked, std-scaled MSE (eq. 12):
  mean over the valid (non-padded) chunk steps and the C dims of ((pred - target) / sigma)^2,
  sigma the training-set std (the MSE of the normalized actions), output ``"loss_bc"``; with
  ``SRILConfig.loss="l1"`` the same with |pred - target| / sigma (ACT's reconstruction term); with
  ``SRILConfig.cvae`` :class:`MaskedACTLoss` with that error and ACT's KL term (outputs as ``act``'s).
* ``act``: :class:`MaskedACTLoss`, ACT's L1 (std-scaled, masked the same way) + kl_weight * KL,
  outputs ``"loss_act"`` (total), ``"loss_reconstruction"``, ``"loss_kl"``. In eval mode the
  policy uses z = 0, so the reconstruction term is then the inference-time error and KL = 0.
* ``diffusion``: :class:`~sril_trl.modules.diffusion.MaskedDiffusionLoss`, the epsilon-prediction
  DDPM loss masked the same way, output ``"loss_diffusion_bc"``.

The masked mean divides by the number of valid elements (BCLoss's reduction), where ACT's code
divided the masked sum by all elements, padded ones included.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from sril_trl.modules import make_policy, make_loss, total_loss
    >>> policy = make_policy("act", chunk_size=3, d_model=16, nheads=2, enc_layers=1, env_state_dim=7)
    >>> batch = TensorDict({"observation": {"qpos": torch.zeros(2, 14), "env_state": torch.zeros(2, 7)},
    ...     "vla_action": {"chunk": torch.zeros(2, 3, 14)}, "action_is_pad": torch.zeros(2, 3, dtype=torch.bool)},
    ...     batch_size=[2])
    >>> total_loss(make_loss(policy)(batch)).shape
    torch.Size([])
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import ACTLoss, BCLoss, LossModule

from sril_trl import keys
from sril_trl.modules.config import ACTConfig, field_default

__all__ = ["MaskedACTLoss", "make_loss", "total_loss", "TOTAL_LOSS_KEYS"]

#: the differentiable total of each preset's loss output (the first one present is the total)
TOTAL_LOSS_KEYS = ("loss_act", "loss_bc", "loss_diffusion_bc")


class _ScaledError:
    """Elementwise |pred - target|^p / std^p with the policy's chunk std (read at call time)."""

    def __init__(self, policy, p: int) -> None:
        self.policy, self.p = policy, p

    def __call__(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return ((pred - target) / self.policy.module.chunk_std).abs().pow(self.p)


class MaskedACTLoss(ACTLoss):
    """:class:`~torchrl.objectives.ACTLoss` honouring ``action_is_pad`` and scaling errors by the action std.

    ACTLoss averages its L1 over every chunk step, padded ones included, and passes the actor only
    ``"observation"`` and ``"action_chunk"``; this keeps its keys, KL term and outputs and fixes both.
    ``p=2`` makes the reconstruction term the std-scaled MSE (the ``sril`` preset with ``cvae``).
    """

    @dataclass
    class _AcceptedKeys(ACTLoss._AcceptedKeys):
        action_pred: NestedKey = keys.ACTION_CHUNK_KEY
        pad_mask: NestedKey = keys.ACTION_IS_PAD_KEY

    default_keys = _AcceptedKeys()

    def __init__(self, actor_network, *, kl_weight: float = field_default(ACTConfig, "kl_weight"), p: int = 1) -> None:
        super().__init__(actor_network, kl_weight=kl_weight, reduction="mean")
        self._error = _ScaledError(actor_network, p=p)

    @property
    def in_keys(self):
        return [*self.actor_network.in_keys, self.tensor_keys.action_chunk, self.tensor_keys.pad_mask]

    @in_keys.setter
    def in_keys(self, value):
        self._in_keys = value

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        tensordict = tensordict.copy()
        target = tensordict.get(self.tensor_keys.action_chunk)
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            tensordict = self.actor_network(tensordict)
            error = self._error(tensordict.get(self.tensor_keys.action_pred), target)
        pad = tensordict.get(self.tensor_keys.pad_mask, None)
        recon = self._reduce_loss(error, mask=None if pad is None else ~pad)
        mu = tensordict.get(self.tensor_keys.mu, None)
        if mu is None:  # eval mode: z = 0, no posterior
            kl = recon.new_zeros(())
        else:
            log_var = tensordict.get(self.tensor_keys.log_var)
            kl = (-0.5 * (1.0 + log_var - mu.pow(2) - log_var.exp())).sum(-1).mean()
        return TensorDict(
            {"loss_act": recon + self.kl_weight * kl, "loss_reconstruction": recon.detach(), "loss_kl": kl.detach()},
            batch_size=[],
        )


def make_loss(policy) -> LossModule:
    """The training loss of a :class:`~sril_trl.modules.ChunkPolicy` (per its preset)."""
    if policy.preset == "diffusion":
        from sril_trl.modules.diffusion import MaskedDiffusionLoss

        return MaskedDiffusionLoss(policy)
    if policy.preset == "sril" and policy.config.get("cvae"):
        p = 1 if policy.config.get("loss") == "l1" else 2
        return MaskedACTLoss(policy, kl_weight=policy.config["kl_weight"], p=p)
    if policy.preset == "sril":
        with warnings.catch_warnings():
            # BCLoss lacks the target_actor_network_params annotation torchrl's LossModule checks for
            warnings.filterwarnings("ignore", message="The name target_actor_network_params")
            loss = BCLoss(policy, loss_function=_ScaledError(policy, p=1 if policy.config.get("loss") == "l1" else 2))
        loss.set_keys(action=keys.ACTION_CHUNK_KEY, pad_mask=keys.ACTION_IS_PAD_KEY)
        return loss
    return MaskedACTLoss(policy, kl_weight=policy.config["kl_weight"])


def total_loss(loss_td: TensorDictBase) -> torch.Tensor:
    """The differentiable total of a :func:`make_loss` output (the first of :data:`TOTAL_LOSS_KEYS`)."""
    present = loss_td.keys()
    for key in TOTAL_LOSS_KEYS:
        if key in present:
            return loss_td[key]
    raise KeyError(f"the loss output has none of {TOTAL_LOSS_KEYS}; its keys are {sorted(present)}")
