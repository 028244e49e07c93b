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
from dataclasses import dataclass
from typing import Mapping

import numpy as np

__all__ = ["ServoGains", "GAINS_PRESETS", "apply_gains", "parse_gains"]

#: named presets: scales of kp for the arm joints and the fingers, damping time constant (s), force limits
GAINS_PRESETS: dict[str, dict[str, float]] = {
    "stock": {"arm": 1.0, "gripper": 1.0, "damping": 0.0, "force": 1.0},
    "high": {"arm": 3.0, "gripper": 3.0, "damping": 0.01, "force": 3.0},
    "firm": {"arm": 2.0, "gripper": 2.0, "damping": 0.0, "force": 1.0},
}
_FIELDS = ("arm", "gripper", "damping", "force", "boost", "boost_clip", "boost_gripper")
#: the fields of the servos themselves (the rest is the software boost of the commands)
_SERVO_FIELDS = _FIELDS[:4]
#: fields that may be 0 (the others must be > 0)
_ZERO_OK = ("damping", "boost", "boost_gripper")


@dataclass(frozen=True, repr=False)
class ServoGains:
    """Scales of the scene's servos: ``arm`` / ``gripper`` multiply kp (and its bias term), ``damping``
    (s) sets ``kv = damping * kp``, ``force`` multiplies the force limits.

    The ``boost`` fields change no servo: they are a stiffer servo made in the command, what a user whose
    servos cannot be retuned can do in the robot's driver. Each control step the arm joints are sent
    ``a + boost * clip(a - q, -boost_clip, boost_clip)`` and the grippers ``g + boost_gripper * (g - g_obs)``
    (``q``, ``g_obs``: the observed positions when the command is sent). The clip keeps a large move from being
    amplified into the force limits (an unclipped boost of 0.5 on the stock arms rings until nothing works);
    the small errors that the slow stock joints leave behind get the push.
    """

    arm: float = 1.0
    gripper: float = 1.0
    damping: float = 0.0
    force: float = 1.0
    boost: float = 0.0
    boost_clip: float = 0.02
    boost_gripper: float = 0.0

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
            low_ok = ok and (value >= 0 if name in _ZERO_OK else value > 0)
            if not low_ok:
                bound = ">= 0" if name in _ZERO_OK else "> 0"
                raise ValueError(f"gains {name!r} must be a finite number {bound}, got {value!r}")
            values[name] = float(value)
        return cls(**values)

    def __repr__(self) -> str:
        return f"ServoGains({', '.join(f'{k}={v!r}' for k, v in self.to_dict().items())})"

    @property
    def is_stock(self) -> bool:
        return self == ServoGains()

    @property
    def boosted(self) -> bool:
        """Whether the commands are boosted in software (see the class docstring)."""
        return self.boost > 0 or self.boost_gripper > 0

    @property
    def servos(self) -> ServoGains:
        """The servos alone, without the software boost."""
        return ServoGains(**{k: getattr(self, k) for k in _SERVO_FIELDS})

    @property
    def name(self) -> str:
        """The preset's name, or a compact description of custom gains; a boost is appended to either
        (``"stock,boost=1,boost_gripper=1"``, which :func:`parse_gains` reads back)."""
        servos = self.servos
        base = next((name for name, preset in GAINS_PRESETS.items() if servos == ServoGains(**preset)), None)
        if base is None:
            base = ",".join(f"{k}={getattr(servos, k):g}" for k in _SERVO_FIELDS)
        return base + "".join(f",{k}={v:g}" for k, v in self._boost_items().items())

    def _boost_items(self) -> dict[str, float]:
        if not self.boosted:
            return {}
        items = {"boost": self.boost, "boost_clip": self.boost_clip, "boost_gripper": self.boost_gripper}
        return {k: v for k, v in items.items() if v != getattr(ServoGains, k) or k == "boost_clip" and self.boost}

    def to_dict(self) -> dict[str, float]:
        """The fields; the boost's only where the commands are boosted (so unboosted gains read as before)."""
        out = {k: getattr(self, k) for k in _SERVO_FIELDS}
        return {**out, **({k: getattr(self, k) for k in _FIELDS[4:]} if self.boosted else {})}

    def boost_command(self, action: np.ndarray, qpos: np.ndarray) -> np.ndarray:
        """The 14 position commands sent for ``action`` at the observed ``qpos`` (both normalised like the
        observation: 6 arm joints and a gripper per arm); ``action`` itself where nothing is boosted.

        Examples:
            >>> import numpy as np
            >>> g = parse_gains("stock,boost=1,boost_clip=0.02,boost_gripper=2")
            >>> a, q = np.zeros(14), np.zeros(14)
            >>> a[0], a[1], a[6] = 0.01, 0.5, 0.8
            >>> q[6] = 0.5
            >>> sent = g.boost_command(a, q)
            >>> [round(float(v), 4) for v in sent[[0, 1, 6]]]  # 0.01 + 0.01; 0.5 + 0.02 (clipped); 0.8 + 2 * 0.3
            [0.02, 0.52, 1.4]
        """
        if not self.boosted:
            return action
        out = np.array(action, dtype=np.float64, copy=True)
        arm = np.r_[0:6, 7:13]
        out[arm] += self.boost * np.clip(out[arm] - qpos[arm], -self.boost_clip, self.boost_clip)
        grippers = [6, 13]
        out[grippers] += self.boost_gripper * (out[grippers] - qpos[grippers])
        return out


def parse_gains(text: str) -> ServoGains:
    """The CLI syntax: a preset name or ``arm=3,gripper=2,damping=0.01,force=3``, or a preset then the fields it
    changes (``stock,boost=1,boost_gripper=1``).

    Examples:
        >>> parse_gains("arm=2,damping=0.01")
        ServoGains(arm=2.0, gripper=1.0, damping=0.01, force=1.0)
        >>> parse_gains("stock,boost=1,boost_gripper=1").name
        'stock,boost=1,boost_clip=0.02,boost_gripper=1'
    """
    text = text.strip()
    if "=" not in text:
        return ServoGains.resolve(text)
    values = {}
    parts = text.split(",")
    if "=" not in parts[0]:  # a preset, then the fields it changes: "stock,boost=1"
        values = dict(ServoGains.resolve(parts[0].strip()).to_dict())
        parts = parts[1:]
    for part in parts:
        name, _, value = part.partition("=")
        try:
            values[name.strip()] = float(value)
        except ValueError:
            raise ValueError(f"gains {name.strip()!r}: {value!r} is not a number") from None
    return ServoGains.resolve(values)


def apply_gains(model, gains: ServoGains, finger_actuators: np.ndarray) -> None:
    """Scale the position actuators of a compiled model in place (``model``: a MuJoCo/dm_control MjModel).

    ``finger_actuators`` are the finger actuator ids (scaled by ``gripper``); all others by ``arm``.
    Stock gains leave the model untouched (a software boost changes the commands, not the model).
    """
    gains = gains.servos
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
