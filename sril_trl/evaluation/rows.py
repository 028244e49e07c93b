"""The registry of the evaluation: execution modes, bench rows (variants) and their names.

:data:`VARIANTS` are the three execution modes of :class:`~sril_trl.transforms.offload.SRILOffload` that
:func:`~sril_trl.evaluation.evaluate` runs (``act_chunk``: open-loop chunks, ``act_te``: temporal ensemble
every step, ``sril``: ensemble + cognitive offloading). :data:`ROWS` are the rows of ``sril bench`` and
``sril latency-sweep``: each is a (checkpoint preset, mode) pair, e.g. ``sril_no_sil`` is the SRIL checkpoint
executed like ``act_te``. :data:`ACCELERATED` are the rows whose checkpoints are trained on the accelerated
demos, :data:`ROW_NAMES` the rows' names in tables; :func:`row_key` and :func:`row_name` tell the rows of a
summary apart (acceleration, servos) and name them, and :func:`with_train_data` gives a row of an older summary
what its checkpoint was trained on. This module imports nothing of the package: every
layer of the evaluation (rollout, bench, latency sweep, reports, Table I) reads it.

Examples:
    >>> from sril_trl.evaluation.rows import ROWS, VARIANTS, row_name
    >>> ROWS["sril_no_sil"], all(mode in VARIANTS for _, mode in ROWS.values())
    (('sril', 'act_te'), True)
    >>> row_name(("sril_act", "stride3", "high"))
    'SRIL (ACT net) [stride3, high]'
"""
from __future__ import annotations

from typing import Sequence

__all__ = ["VARIANTS", "ROWS", "ACCELERATED", "ROW_NAMES", "row_key", "row_name", "with_train_data"]

#: execution mode of SRILOffload for each evaluation variant
VARIANTS = {"act_chunk": "act_chunk", "act_te": "act_te", "sril": "sril"}

#: variant -> (checkpoint preset, SRILOffload mode)
ROWS = {
    "act_chunk": ("act", "act_chunk"),
    "act_te": ("act", "act_te"),
    "sril_no_sil": ("sril", "act_te"),
    "sril": ("sril", "sril"),
    "diffusion": ("diffusion", "act_chunk"),
    "diffusion_te": ("diffusion", "act_te"),
    "diffusion_sril": ("diffusion", "sril"),
    "sril_act_no_sil": ("act", "act_te"),
    "sril_act": ("act", "sril"),
}
#: the variants whose checkpoints are trained on the accelerated demos (the others on the raw demos)
ACCELERATED = ("sril_no_sil", "sril", "sril_act_no_sil", "sril_act")
ROW_NAMES = {
    "act_chunk": "ACT (No Integration)",
    "act_te": "ACT",
    "sril_no_sil": "SRIL (W/O SIL)",
    "sril": "SRIL",
    "diffusion": "Diffusion Policy",
    "diffusion_te": "Diffusion Policy (TE)",
    "diffusion_sril": "Diffusion Policy + offloading",
    "sril_act_no_sil": "SRIL (ACT net, W/O SIL)",
    "sril_act": "SRIL (ACT net)",
}


def row_key(row: dict) -> tuple[str, str, str]:
    """(variant, downsample, gains) of a summary row (older summaries: SPAM / stock). A checkpoint trained on
    recorded accelerated demos and run on other servos than recorded them is ``"<method> recorded"``, so that
    it is told apart from one trained on demos re-simulated on the servos it runs on.

    Examples:
        >>> row_key({"variant": "sril_act", "downsample": "stride3", "gains": "high", "train_data": "recorded",
        ...          "train_gains": "stock"})
        ('sril_act', 'stride3 recorded', 'high')
        >>> row_key({"variant": "sril_act", "downsample": "stride3", "gains": "high", "train_data": "resimulated",
        ...          "train_gains": "high"})
        ('sril_act', 'stride3', 'high')
    """
    default = "spam" if ROWS.get(row["variant"], ("sril",))[0] == "sril" else "none"
    downsample, gains = row.get("downsample", default), row.get("gains", "stock")
    if row.get("train_data") == "recorded" and row.get("train_gains", gains) != gains:
        downsample = f"{downsample} recorded"
    return row["variant"], downsample, gains


def row_name(key: tuple[str, str, str], keys: Sequence[tuple[str, str, str]] = ()) -> str:
    """The row's Table I name, with its acceleration and servos when the table has several."""
    variant, downsample, gains = key
    name = ROW_NAMES.get(variant, variant)
    several_gains = len({k[2] for k in keys}) > 1 or gains != "stock"
    several_methods = len({k[1] for k in keys if k[1] != "none"}) > 1 or downsample not in ("none", "spam")
    parts = ([downsample] if several_methods and downsample != "none" else []) + ([gains] if several_gains else [])
    return f"{name} [{', '.join(parts)}]" if parts else name


def with_train_data(row: dict, resimulated: bool) -> dict:
    """``row`` with what its checkpoint was trained on: ``train_data`` ("raw", "recorded" or "resimulated") and
    ``train_gains`` (the servos that made those demos). A row of a summary older than these fields gets them from
    its bench's ``resimulate`` setting: re-simulated demos are made on the servos the row runs on, recorded ones
    on the stock servos. A row that has them is returned as it is.

    Examples:
        >>> old = {"variant": "sril_act", "downsample": "stride3", "gains": "high"}
        >>> {k: with_train_data(old, resimulated=r)["train_gains"] for r, k in ((True, "re-simulated"), (False, "recorded"))}
        {'re-simulated': 'high', 'recorded': 'stock'}
        >>> with_train_data({"variant": "act_te", "downsample": "none", "gains": "high"}, True)["train_data"]
        'raw'
    """
    if "train_data" in row:
        return row
    data = ("resimulated" if resimulated else "recorded") if row.get("downsample", "none") != "none" else "raw"
    gains = row.get("gains", "stock") if data == "resimulated" else "stock"
    return {**row, "train_data": data, "train_gains": gains}
