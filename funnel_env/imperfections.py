"""Imperfections of the loop and the plant, for robustness studies: all off by default.

An :class:`Imperfections` is passed to ``FunnelArm-v0``, the vector env and the SB3 adapter as
``imperfections=Imperfections(...)`` (or a dict of its fields). With every field at its neutral value
(the default) the environments are exactly the ones without it, bit for bit.

What each field does, in the order a step sees them:

1. the agent's command ``u_cmd`` (clipped to the action space, ``info["u"]``);
2. ``input_delay = k``: the torque applied over step ``n`` is the command of step ``n - k`` (zero
   before the first command of the episode);
3. ``actuator_gain = g``: a first-order actuator response ``u = u_prev + g (u_delayed - u_prev)``
   (``u_prev`` starts at 0; ``g = 1`` is ideal, ``g < 1`` lags, ``1 < g <= 2`` overshoots; the result is
   not clipped again);
4. ``torque_noise_std``: Gaussian noise of that standard deviation (N m) added to the torque, drawn
   once per step from the env's generator; the torque that acted is ``info["u_applied"]``;
5. the plant, integrated with the torque held; ``plant_scale`` and ``disturbance_scale`` act on the
   episode itself (its plant's ``l``, ``m``, ``c``, ``d`` and its disturbance ``d(t)``, after the
   scenario's own draw) while ``env.unwrapped.task`` keeps publishing the nominal model;
6. ``obs_noise_std``: Gaussian noise on the measured ``(alpha, beta, alpha_dot, beta_dot)``, drawn for
   every observation (reset and step) from the env's generator; every derived entry of the
   observation (``y``, ``y_dot``, the errors, ``funnel_ratio``, ``beta_margin``) is computed from the
   noisy measurement, while ``info`` (``y``, ``error``, ``funnel_ratio``, ``beta_margin``), the reward
   and the episode end keep using the true state.

The generator draws happen in a fixed order per step (torque noise, then observation noise), so a
seed still fixes the episode.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from numbers import Integral, Real
from typing import Any

from funnel_env.disturbances import SumOfSines
from funnel_env.scenarios import Episode

__all__ = ["Imperfections", "PLANT_SCALE_KEYS", "MAX_INPUT_DELAY", "PLANT_SCALE_RANGE", "as_imperfections"]

PLANT_SCALE_KEYS: tuple[str, ...] = ("l", "m", "c", "d")
"""Parameters that ``plant_scale`` may scale (scaling ``l`` scales the tracking point ``s`` with it)."""
MAX_INPUT_DELAY = 10_000
"""Upper bound of ``input_delay`` in control periods (100 s at dt 0.01 s; the delay line holds that many)."""
PLANT_SCALE_RANGE = (1e-3, 1e3)
"""The allowed range of every ``plant_scale`` factor (beyond it the plant's derived quantities overflow)."""


def _real(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, Real):
        raise ValueError(f"{name} must be a real number, got {v!r}")
    f = float(v)
    if not math.isfinite(f):
        raise ValueError(f"{name} must be finite, got {v!r}")
    return f


@dataclass(frozen=True)
class Imperfections:
    """Imperfections of a FunnelArm-v0 loop (see the module docstring for the order they act in).

    Parameters
    ----------
    obs_noise_std : float or sequence of 4 floats
        Standard deviations of the measurement noise on ``(alpha, beta, alpha_dot, beta_dot)`` in rad and
        rad/s, each >= 0 (a single number applies to all four). Default 0.
    input_delay : int
        Delay of the applied torque in control periods, in [0, :data:`MAX_INPUT_DELAY`]. Default 0.
    actuator_gain : float
        Actuator response ``g`` in ``u = u_prev + g (u_cmd - u_prev)``, in (0, 2]. Default 1 (ideal).
    torque_noise_std : float
        Standard deviation of the torque noise in N m, >= 0. Default 0.
    plant_scale : mapping of str to float
        Factors in :data:`PLANT_SCALE_RANGE` (0.001 to 1000) for the episode's plant parameters ``l``, ``m``,
        ``c``, ``d``. Default none.
    disturbance_scale : float
        Factor (>= 0, finite) of the scenario's disturbance ``d(t)``. Default 1.

    Raises
    ------
    ValueError
        If a field is outside its range; the message names the field and the range.
    """

    obs_noise_std: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    input_delay: int = 0
    actuator_gain: float = 1.0
    torque_noise_std: float = 0.0
    plant_scale: tuple[tuple[str, float], ...] = field(default=())
    disturbance_scale: float = 1.0

    def __post_init__(self) -> None:
        s = self.obs_noise_std
        if isinstance(s, (str, bytes)) or not (isinstance(s, Real) or hasattr(s, "__len__")):
            raise ValueError(f"obs_noise_std must be a number or 4 numbers (rad, rad, rad/s, rad/s), got {s!r}")
        vals = (s,) * 4 if isinstance(s, Real) else tuple(s)
        if len(vals) != 4:
            raise ValueError(f"obs_noise_std must be a number or 4 numbers (rad, rad, rad/s, rad/s), got {s!r}")
        vals = tuple(_real("obs_noise_std", v) for v in vals)
        if min(vals) < 0.0:
            raise ValueError(f"obs_noise_std must be >= 0 (allowed range [0, inf)), got {s!r}")
        object.__setattr__(self, "obs_noise_std", vals)
        k = self.input_delay
        if isinstance(k, bool) or not isinstance(k, Integral) or not 0 <= k <= MAX_INPUT_DELAY:
            raise ValueError(f"input_delay must be an integer in [0, {MAX_INPUT_DELAY}] (control periods), got {k!r}")
        object.__setattr__(self, "input_delay", int(k))
        g = _real("actuator_gain", self.actuator_gain)
        if not 0.0 < g <= 2.0:
            raise ValueError(f"actuator_gain must lie in (0, 2], got {self.actuator_gain!r}")
        object.__setattr__(self, "actuator_gain", g)
        sd = _real("torque_noise_std", self.torque_noise_std)
        if sd < 0.0:
            raise ValueError(f"torque_noise_std must be >= 0 N m (allowed [0, inf)), got {self.torque_noise_std!r}")
        object.__setattr__(self, "torque_noise_std", sd)
        ps = self.plant_scale
        items = ps.items() if isinstance(ps, Mapping) else ps
        try:
            items = tuple((str(key), val) for key, val in items)
        except (TypeError, ValueError):
            raise ValueError(
                f"plant_scale must map parameter names {list(PLANT_SCALE_KEYS)} to factors, got {ps!r}"
            ) from None
        scales = {}
        for key, val in items:
            if key not in PLANT_SCALE_KEYS:
                raise ValueError(f"plant_scale: unknown parameter {key!r}; allowed: {list(PLANT_SCALE_KEYS)}")
            f = _real(f"plant_scale[{key!r}]", val)
            lo, hi = PLANT_SCALE_RANGE
            if not lo <= f <= hi:
                raise ValueError(f"plant_scale[{key!r}] must lie in [{lo:g}, {hi:g}] (allowed range), got {val!r}")
            scales[key] = f
        object.__setattr__(self, "plant_scale", tuple((key, scales[key]) for key in PLANT_SCALE_KEYS if key in scales))
        ds = _real("disturbance_scale", self.disturbance_scale)
        if ds < 0.0:
            raise ValueError(f"disturbance_scale must be >= 0 (allowed range [0, inf)), got {self.disturbance_scale!r}")
        object.__setattr__(self, "disturbance_scale", ds)

    # -- what is on -----------------------------------------------------------------------------------
    @property
    def obs_noise(self) -> bool:
        """Whether the observation is noisy."""
        return max(self.obs_noise_std) > 0.0

    @property
    def actuator(self) -> bool:
        """Whether the torque that acts differs from the command (delay, lag or torque noise)."""
        return self.input_delay > 0 or self.actuator_gain != 1.0 or self.torque_noise_std > 0.0

    @property
    def episode(self) -> bool:
        """Whether the episode's plant or disturbance is changed."""
        return any(f != 1.0 for _, f in self.plant_scale) or self.disturbance_scale != 1.0

    @property
    def neutral(self) -> bool:
        """Whether nothing is changed (the environment is exactly the one without imperfections)."""
        return not (self.obs_noise or self.actuator or self.episode)

    def replace(self, **changes: Any) -> Imperfections:
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)

    def as_dict(self) -> dict[str, Any]:
        """The fields as plain Python values (``plant_scale`` as a dict): JSON- and YAML-friendly."""
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["obs_noise_std"] = list(self.obs_noise_std)
        d["plant_scale"] = dict(self.plant_scale)
        return d

    # -- what they do ---------------------------------------------------------------------------------
    def apply_to_episode(self, episode: Episode) -> Episode:
        """The episode with ``plant_scale`` and ``disturbance_scale`` applied (itself when both are neutral)."""
        if not self.episode:
            return episode
        plant, dist = episode.plant, episode.disturbance
        if self.plant_scale:
            ch = {key: getattr(plant, key) * f for key, f in self.plant_scale}
            if "l" in ch:
                ch["s"] = plant.s * dict(self.plant_scale)["l"]
            plant = plant.replace(**ch)
        if self.disturbance_scale != 1.0:
            g = self.disturbance_scale
            dist = SumOfSines(
                dist.offset * g, tuple(a * g for a in dist.sin_amp), tuple(b * g for b in dist.cos_amp), dist.freq
            )
        return Episode(plant, episode.reference, dist)


def as_imperfections(value: Any) -> Imperfections:
    """``None`` (no imperfections), an :class:`Imperfections` or a dict of its fields, as an :class:`Imperfections`.

    Raises
    ------
    ValueError
        If ``value`` is none of these, names an unknown field, or a field is out of range.
    """
    if value is None:
        return Imperfections()
    if isinstance(value, Imperfections):
        return value
    if isinstance(value, Mapping):
        names = {f.name for f in fields(Imperfections)}
        unknown = sorted(str(k) for k in value if k not in names)
        if unknown:
            raise ValueError(f"imperfections: unknown field(s) {unknown}; allowed: {sorted(names)}")
        return Imperfections(**value)
    raise ValueError(f"imperfections must be None, an Imperfections or a dict of its fields, got {value!r}")
