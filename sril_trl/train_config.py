"""The training configuration, :class:`TrainConfig` (``sril_trl.train.train`` runs it; ``sril train`` builds it).

Its policy is either the dict form (``preset``, ``obs``, ``chunk_size``, ``d_model``, ``policy`` kwargs, ``paper``)
or a preset's typed config (:mod:`sril_trl.modules.config`), checked when the TrainConfig is made.

Examples:
    >>> from sril_trl.modules.config import ACTConfig
    >>> cfg = TrainConfig(policy=ACTConfig(chunk_size=5, d_model=32, nheads=4))
    >>> cfg.preset, cfg.chunk_size, cfg.to_json()["policy"]["nheads"]
    ('act', 5, 4)
    >>> TrainConfig(policy={"enc_layers": 2}).policy_config.enc_layers
    2
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from typing import Any, Sequence

from sril_trl.envs.control import ServoGains
from sril_trl.modules.config import PAPER_CONFIG, PolicyConfig, config_class, field_default

__all__ = ["TrainConfig"]


@dataclass
class TrainConfig:
    """Training configuration (every field has a CLI flag of ``sril train``).

    Args:
        data: dataset directory (``sril_trl.data.load_demos``) or an in-memory flat TED tensordict.
        preset, obs: policy preset (``"sril"``/``"act"``/``"diffusion"``) and observation mode
            (``"state"``/``"pixels"``).
        out: run directory (checkpoints, ``log.json``, ``config.json``).
        steps: total optimizer steps (a resumed run continues up to it).
        chunk_size, d_model: K and the transformer width (default: :class:`~sril_trl.modules.config.PolicyConfig`'s,
            100 and 256, or the paper's with ``paper``).
        policy: further ``make_policy`` kwargs (nheads, enc_layers, backbone, cameras, image_size, ...; in pixel
            mode the cameras default to the dataset's), or a preset's typed config
            (:class:`~sril_trl.modules.config.ACTConfig`, ...): it then sets ``preset``, ``obs``, ``chunk_size``
            and ``d_model`` (given ones must agree; ``paper`` must be off), every setting of it explicit (its
            cameras are used whatever the dataset's). :attr:`policy_config` is the checked config either way
            (checked when the TrainConfig is made); :meth:`to_json` writes the dict form.
        paper: start from ``PAPER_CONFIG`` (ResNet34, d_model 512, 480x640, K = 100).
        lr, lr_backbone (default: lr), weight_decay, grad_clip: AdamW and gradient-norm clipping.
        val_episodes: episodes held out for validation (0: none); val_samples: at most this many
            fixed validation start steps (evenly spaced).
        eval_every, ckpt_every, log_every: periods in steps.
        save_at: steps at which a copy of the weights is kept as its own run folder, ``RUN/steps/<step>``
            (``checkpoint.pt`` + ``config.json``, loadable by ``load_policy`` and ``sril eval --run``): the
            points of a learning curve from one training. Each must be in ``1..steps``.
        task: the task name saved in the checkpoint (default: the dataset's meta.json).
        gains: the servos the policy is meant to run on, saved in the checkpoint (a preset name or a
            mapping, :class:`~sril_trl.envs.control.ServoGains`; default: the dataset's ``"gains"``, i.e. the
            servos its demonstrations were recorded or re-simulated with, else ``"stock"``).
        device: torch device; progress: show a tqdm bar; resume: continue ``out/checkpoint.pt``.
        allow_data_change: let ``resume`` continue on a dataset other than the checkpoint's (by default a
            dataset whose content differs from the one recorded in the checkpoint, ``data_fingerprint``, is
            refused); the checkpoint then records the new one.
        threads: torch intra-op threads while training (``torch.set_num_threads``; default: the current
            count, ``sril`` sets 1). The count is saved in the checkpoint and reused on ``resume``, since a
            bit-exact resume needs the same one (a different explicit value is used with a warning).
    """

    data: Any = None
    preset: str = "sril"
    obs: str = "state"
    out: str = "runs/train"
    steps: int = 2000
    batch_size: int = 8
    lr: float = 1e-4
    lr_backbone: float | None = None
    weight_decay: float = 1e-4
    grad_clip: float = 10.0
    chunk_size: int | None = None
    d_model: int | None = None
    policy: dict | PolicyConfig = field(default_factory=dict)
    paper: bool = False
    val_episodes: int = 1
    val_samples: int = 256
    eval_every: int = 200
    ckpt_every: int = 500
    log_every: int = 20
    save_at: Sequence[int] = ()
    seed: int = 0
    task: str | None = None
    gains: Any = None
    device: str = "cpu"
    progress: bool = True
    resume: bool = False
    threads: int | None = None
    allow_data_change: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.policy, PolicyConfig):
            self._adopt(self.policy)
        self.policy_config  # noqa: B018  (a bad policy setting fails here, before any data is read)

    def _adopt(self, cfg: PolicyConfig) -> None:
        """Take preset, obs, chunk_size, d_model and task from a typed policy config (given ones must agree)."""
        if cfg.preset is None:
            raise ValueError("TrainConfig.policy: give a preset's config (SRILConfig, ACTConfig, DiffusionConfig), "
                             "not the PolicyConfig base")
        if self.paper:
            raise ValueError("TrainConfig: paper=True applies to the dict form of policy; with a typed config "
                             "write its sizes (e.g. ACTConfig(**PAPER_CONFIG))")
        defaults = {"preset": "sril", "obs": "state", "chunk_size": None, "d_model": None, "task": None}
        for name, unset in defaults.items():
            given, value = getattr(self, name), getattr(cfg, name)
            if name == "task" and value is None:
                continue
            if given != unset and given != value:
                raise ValueError(f"TrainConfig: {name}={given!r} but policy is a {type(cfg).__name__} with "
                                 f"{name}={value!r}")
            setattr(self, name, value)

    @property
    def policy_config(self) -> PolicyConfig:
        """The policy this config trains, checked (in pixel mode the dataset's cameras, when not given, are
        set at training time)."""
        if isinstance(self.policy, PolicyConfig):
            return self.policy
        return config_class(self.preset).build(self.policy_kwargs(), caller="make_policy()")

    def _policy_dict(self) -> dict:
        """``policy`` in its dict form (a typed config: its settings other than the ones TrainConfig holds)."""
        if not isinstance(self.policy, PolicyConfig):
            return self.policy
        skip = ("obs", "chunk_size", "d_model", "task")
        return {k: v for k, v in self.policy.settings().items() if k not in skip and v is not None}

    def policy_kwargs(self) -> dict:
        """The ``make_policy`` kwargs of this config (the given settings, with ``obs``, ``chunk_size``, ``d_model``)."""
        kwargs = dict(PAPER_CONFIG) if self.paper else {}
        kwargs.update(obs=self.obs)
        kwargs.setdefault("chunk_size", field_default(PolicyConfig, "chunk_size"))
        kwargs.setdefault("d_model", field_default(PolicyConfig, "d_model"))
        if self.chunk_size is not None:
            kwargs["chunk_size"] = self.chunk_size
        if self.d_model is not None:
            kwargs["d_model"] = self.d_model
        kwargs.update(self._policy_dict())
        return kwargs

    def to_json(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        if not isinstance(d["data"], (str, os.PathLike, type(None))):
            d["data"] = f"<in-memory {type(d['data']).__name__}>"
        elif d["data"] is not None:
            d["data"] = str(d["data"])
        d["policy"] = {k: list(v) if isinstance(v, tuple) else v for k, v in self._policy_dict().items()}
        d["save_at"] = [int(x) for x in d["save_at"]]
        if isinstance(d["gains"], ServoGains):
            d["gains"] = d["gains"].to_dict()
        return d
