"""The settings of :class:`~sril_trl.transforms.offload.SRILOffload` as a typed, checked config.

:class:`OffloadConfig` holds every number and choice the transform takes (its mode, the ensemble weight
``m``, the offloading threshold and durations, the inference latency); its field defaults are the
transform's (``None``: derived from the chunk size, see :meth:`OffloadConfig.resolved`). It is checked when
made (the transform's messages); ``SRILOffload(**asdict(cfg))`` or ``SRILOffload.from_config(cfg)`` builds
the transform. The policy-derived sizes (``chunk_size``, ``chunk_dim``, ...) may be left out of a config
and given when the transform is built (``SRILOffload.from_policy`` reads them from the policy).

Examples:
    >>> cfg = OffloadConfig(mode="sril", cot=0.8, mcod=4)
    >>> cfg.m, cfg.cot, cfg.mced
    (-0.01, 0.8, None)
    >>> OffloadConfig(chunk_size=10, mode="sril").resolved().mced  # min(5, K - 1)
    5
    >>> OffloadConfig(cot=1.5)
    Traceback (most recent call last):
    ...
    ValueError: SRILOffload: cot must be in (0, 1], got 1.5
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from sril_trl.keys import ACTION_DIM, DT
from sril_trl.transforms.checks import check_float, check_int
from sril_trl.transforms.latency import EXECUTIONS, MEASURED, check_delay, check_execution, max_covering

__all__ = ["MODES", "OffloadConfig"]

#: the execution modes (presets), see :class:`~sril_trl.transforms.offload.SRILOffload`
MODES = ("sril", "act_te", "act_chunk")


def _setting(default, help: str, **cli):
    return field(default=default, metadata={"help": help, **cli})


@dataclass(frozen=True, kw_only=True)
class OffloadConfig:
    """:class:`~sril_trl.transforms.offload.SRILOffload`'s settings (documented there), checked on creation."""

    mode: str = _setting("sril", "execution mode: sril (ensemble + offloading), act_te (ensemble every step) or "
                         "act_chunk (open-loop chunks)", choices=MODES)
    chunk_size: int | None = _setting(None, "K, actions per chunk (default: the policy's)")
    action_dim: int = _setting(ACTION_DIM, "executed (position) dims, the first of the chunk")
    chunk_dim: int | None = _setting(None, "the chunk's last dim C", default_text="action_dim")
    cor_dims: int | None = _setting(None, "executed dims the dispersion averages over", default_text="action_dim")
    # ACT's weighting in both ensembling modes by default, so that sril differs from act_te by offloading alone
    # (the paper gives no m)
    m: float = _setting(-0.01, "ensemble weight exponent, w_k = exp(-m k), k=0 newest")
    cot: float = _setting(0.9, "cognitive offloading threshold in (0, 1]")
    mced: int | None = _setting(None, "minimum predictions covering the next step",
                                default_text="min(5, the most that can cover it)")
    mcod: int = _setting(10, "maximum offloaded steps in a row")
    delay: int | str = _setting(0, "control steps between the observation a call sees and its chunk's arrival: an "
                                "int >= 0, or 'measured'")
    execution: str = _setting("sync", "during the delay: sync holds the last command, async executes the chunks "
                              "already received", choices=EXECUTIONS)
    dt: float = _setting(DT, "control period (s) for delay='measured'")

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"SRILOffload: unknown mode {self.mode!r}, expected one of {list(MODES)}")
        K = None if self.chunk_size is None else check_int("chunk_size", self.chunk_size, low=1)
        A = check_int("action_dim", self.action_dim, low=1)
        if self.chunk_dim is not None:
            check_int("chunk_dim", self.chunk_dim, low=A)
        if self.cor_dims is not None:
            check_int("cor_dims", self.cor_dims, low=1, high=A)
        m = check_float("m", self.m)
        if K is not None and -m * (K - 1) > 50:  # the online sums hold relative weights up to exp(-m (K-1))
            raise ValueError(
                f"SRILOffload: m={m} with chunk_size={K} gives the oldest prediction a relative "
                f"weight exp({-m * (K - 1):.3g}); use m >= {-50 / (K - 1):.3g}"
            )
        cot = check_float("cot", self.cot)
        if not 0.0 < cot <= 1.0:
            raise ValueError(f"SRILOffload: cot must be in (0, 1], got {cot!r}")
        check_delay(self.delay)
        check_execution(self.execution)
        if self.mced is not None:
            check_int("mced", self.mced, low=1, high=K)
        check_int("mcod", self.mcod, low=1)
        dt = check_float("dt", self.dt)
        if dt <= 0:
            raise ValueError(f"SRILOffload: dt must be > 0, got {self.dt!r}")
        for name, value in (("m", m), ("cot", cot), ("dt", dt)):
            object.__setattr__(self, name, value)

    def covering(self) -> int:
        """The most predictions that can cover the step a decision is for: ``K - 1``, fewer with a fixed async
        delay (:func:`~sril_trl.transforms.latency.max_covering`)."""
        K = check_int("chunk_size", self.chunk_size, low=1)
        return K - 1 if self.delay == MEASURED else max_covering(K, self.delay, self.execution)

    def resolved(self) -> OffloadConfig:
        """The config with the derived settings explicit (needs ``chunk_size``): ``chunk_dim`` and ``cor_dims``
        (``action_dim``) and ``mced`` (as many predictions as can cover the step, up to 5)."""
        covering = self.covering()
        return dataclasses.replace(
            self, chunk_dim=self.action_dim if self.chunk_dim is None else self.chunk_dim,
            cor_dims=self.action_dim if self.cor_dims is None else self.cor_dims,
            mced=max(1, min(5, covering)) if self.mced is None else self.mced)
