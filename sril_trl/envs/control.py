"""Servo gains of the ViperX position actuators: the stock scene's, a stiff "high" preset, or custom scales.

Every joint of the scene is driven by a MuJoCo position actuator, ``force = kp * ctrl - kp * q - kv * qd``
(``gainprm[0] = kp``, ``biasprm[1:3] = (-kp, -kv)``), clamped to ``forcerange``. The stock scene has
kp 800/1600/800/10/50/20 per arm joint, 200 per finger, no kv, and force limits 150/300/100/100 on the first
four arm joints. With those servos a demonstration compressed to below ~0.7x of its time is no longer
followed (the arms lag the faster targets, see ``benchmarks/spam_replay.py``); a stiffer servo follows it.

:class:`ServoGains` scales kp (and its bias term, so the servo stays a PD around the target), adds a
damping term ``kv = damping * kp`` (``damping`` in seconds: the servo's velocity time constant) and scales
the force limits. ``"stock"`` leaves the compiled model untouched (bit-identical to the scene).
``"high"`` (kp x3, damping 0.01 s, force limits x3) was picked by a replay sweep on the two ACT tasks: their
scripted demos compressed 2-4x replay with it, with peak arm forces of 36-57 N m (below the stock limits),
while kp x5 oscillates on 5x-compressed demos and damping 0.02 s is numerically unstable at the 2 ms
physics step. The six-task sweep in the README found its limit: on the restore tasks it presses up to
~900 N m and fails some 3-4x replays. ``"firm"`` (kp x2, stock damping and force limits) follows every
replay of that sweep (2-4x compression, all six tasks) without exceeding the stock limits.

Velocity feed-forward (``control="joint_velocity"`` of :class:`~sril_trl.envs.AlohaEnv`): with target
velocities ``qd*`` the servo becomes ``force = kp (q* - q) + kv (qd* - qd)``, realized exactly (up to the
control range) by commanding ``ctrl = q* + (kv / kp) qd* = q* + damping * qd*``; it needs ``damping > 0``.

Examples:
    >>> from sril_trl.envs.control import ServoGains
    >>> ServoGains.resolve("high")
    ServoGains(arm=3.0, gripper=3.0, damping=0.01, force=3.0)
    >>> ServoGains.resolve({"arm": 2}).to_dict()
    {'arm': 2.0, 'gripper': 1.0, 'damping': 0.0, 'force': 1.0}
    >>> ServoGains.resolve("stock").is_stock
    True
    >>> ServoGains.resolve({"arm": -1})
    Traceback (most recent call last):
    ...
    ValueError: gains 'arm' must be a finite number > 0, got -1
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Mapping

import numpy as np

__all__ = ["ServoGains", "GAINS_PRESETS", "apply_gains", "parse_gains"]

#: named presets: scales of kp for the arm joints and the fingers, damping time constant (s), force limits
GAINS_PRESETS: dict[str, dict[str, float]] = {
    "stock": {"arm": 1.0, "gripper": 1.0, "damping": 0.0, "force": 1.0},
    "high": {"arm": 3.0, "gripper": 3.0, "damping": 0.01, "force": 3.0},
    "firm": {"arm": 2.0, "gripper": 2.0, "damping": 0.0, "force": 1.0},
}
_FIELDS = ("arm", "gripper", "damping", "force")


@dataclass(frozen=True)
class ServoGains:
    """Scales of the scene's servos: ``arm`` / ``gripper`` multiply kp (and its bias term), ``damping``
    (s) sets ``kv = damping * kp``, ``force`` multiplies the force limits."""

    arm: float = 1.0
    gripper: float = 1.0
    damping: float = 0.0
    force: float = 1.0

    @classmethod
    def resolve(cls, gains: str | Mapping | ServoGains | None) -> ServoGains:
        """A preset name (``"stock"``, ``"high"``), a mapping of some of the fields, or a ServoGains."""
        if gains is None:
            return cls()
        if isinstance(gains, ServoGains):
            return gains
        if isinstance(gains, str):
            if gains not in GAINS_PRESETS:
                raise ValueError(f"unknown gains preset {gains!r}; known presets: {sorted(GAINS_PRESETS)}")
            return cls(**GAINS_PRESETS[gains])
        if not isinstance(gains, Mapping):
            raise TypeError(f"gains must be a preset name or a mapping, got {type(gains).__name__}")
        unknown = sorted(set(gains) - set(_FIELDS))
        if unknown:
            raise ValueError(f"unknown gains keys {unknown}; expected some of {list(_FIELDS)}")
        values = {}
        for name, value in gains.items():
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            low_ok = ok and (value >= 0 if name == "damping" else value > 0)
            if not low_ok:
                bound = ">= 0" if name == "damping" else "> 0"
                raise ValueError(f"gains {name!r} must be a finite number {bound}, got {value!r}")
            values[name] = float(value)
        return cls(**values)

    @property
    def is_stock(self) -> bool:
        return self == ServoGains()

    @property
    def name(self) -> str:
        """The preset's name, or a compact description of custom gains."""
        for name, preset in GAINS_PRESETS.items():
            if self == ServoGains(**preset):
                return name
        return ",".join(f"{k}={v:g}" for k, v in asdict(self).items())

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


def parse_gains(text: str) -> ServoGains:
    """The CLI syntax: a preset name or ``arm=3,gripper=2,damping=0.01,force=3``.

    Examples:
        >>> parse_gains("arm=2,damping=0.01")
        ServoGains(arm=2.0, gripper=1.0, damping=0.01, force=1.0)
    """
    text = text.strip()
    if "=" not in text:
        return ServoGains.resolve(text)
    values = {}
    for part in text.split(","):
        name, _, value = part.partition("=")
        try:
            values[name.strip()] = float(value)
        except ValueError:
            raise ValueError(f"gains {name.strip()!r}: {value!r} is not a number") from None
    return ServoGains.resolve(values)


def apply_gains(model, gains: ServoGains, finger_actuators: np.ndarray) -> None:
    """Scale the position actuators of a compiled model in place (``model``: a MuJoCo/dm_control MjModel).

    ``finger_actuators`` are the finger actuator ids (scaled by ``gripper``); all others by ``arm``.
    Stock gains leave the model untouched.
    """
    if gains.is_stock:
        return
    nu = model.nu
    scale = np.full(nu, gains.arm)
    scale[np.asarray(finger_actuators, dtype=int)] = gains.gripper
    kp = model.actuator_gainprm[:nu, 0] * scale
    model.actuator_gainprm[:nu, 0] = kp
    model.actuator_biasprm[:nu, 1] = -kp
    model.actuator_biasprm[:nu, 2] = -gains.damping * kp
    model.actuator_forcerange[:nu] = model.actuator_forcerange[:nu] * gains.force
