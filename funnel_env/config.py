"""One validated configuration of a FunnelArm-v0 environment, shared by the single and the vector env.

``gym.make("FunnelArm-v0", **kwargs)``, ``FunnelArmVectorEnv(num_envs, **kwargs)`` and the SB3 adapter
all build an :class:`EnvConfig` from their keyword arguments, so every argument is checked in one
place and the reward weights travel by name (:class:`RewardWeights`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from numbers import Integral, Real
from typing import Any

import numpy as np

from funnel_env.imperfections import Imperfections, as_imperfections
from funnel_env.kernels import BETA_COS_BOUND
from funnel_env.scenarios import Scenario, get_scenario

__all__ = [
    "EnvConfig",
    "RewardWeights",
    "MAX_SUBSTEP",
    "default_substeps",
    "as_float",
    "as_bool",
    "resolve",
    "ENV_ATTRIBUTES",
    "ConfiguredEnv",
]

MAX_SUBSTEP = 0.01
"""Largest integrator step (s) of the default integration."""
MIN_DT = 1e-6
"""Smallest control period (s)."""
MAX_DT = 1.0
"""Largest control period (s)."""
MAX_STEPS = 10**7
"""Largest number of control steps per episode (``horizon / dt``)."""
MAX_SUBSTEPS = 10_000
"""Largest number of integrator steps per control period."""


def default_substeps(dt: float) -> int:
    """Integrator steps per control period: ``ceil(dt / MAX_SUBSTEP)`` (at least 1)."""
    return max(1, math.ceil(dt / MAX_SUBSTEP - 1e-9))


def as_float(name: str, v: Any, *, low: float | None = None, low_open: bool = False) -> float:
    """``v`` as a finite float (Python or numpy real number, not a bool), optionally bounded below.

    numpy scalars of less than double precision are taken at their shortest decimal representation
    (``np.float32(0.01)`` is 0.01, not 0.009999999776...), which is the value their user wrote.

    Raises
    ------
    ValueError
        Naming ``name`` and the allowed range.
    """
    rng = "" if low is None else f" {'>' if low_open else '>='} {low:g}"
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, Real):
        raise ValueError(f"{name} must be a finite number{rng}, got {v!r}")
    f = float(str(v)) if isinstance(v, np.floating) and v.dtype.itemsize < 8 else float(v)
    if not math.isfinite(f) or (low is not None and (f <= low if low_open else f < low)):
        raise ValueError(f"{name} must be a finite number{rng}, got {v!r}")
    return f


def as_bool(name: str, v: Any) -> bool:
    """``v`` if it is a bool (Python or numpy); otherwise ``ValueError`` naming ``name``."""
    if not isinstance(v, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, got {v!r}")
    return bool(v)


@dataclass(frozen=True)
class RewardWeights:
    """The weights of the reward ``alive_bonus - tracking_weight min(|phi0 e|, ratio_clip)**2 -
    effort_weight (u/u_max)**2``, minus ``termination_penalty`` on the step that terminates.

    Parameters
    ----------
    alive_bonus, tracking_weight, effort_weight, termination_penalty : float
        Finite, >= 0. Defaults 1, 1, 0.01, 50.
    ratio_clip : float
        Finite, > 0. Default 2.
    """

    alive_bonus: float = 1.0
    tracking_weight: float = 1.0
    effort_weight: float = 0.01
    ratio_clip: float = 2.0
    termination_penalty: float = 50.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = as_float(f.name, getattr(self, f.name), low=0.0, low_open=f.name == "ratio_clip")
            object.__setattr__(self, f.name, v)

    def as_dict(self) -> dict[str, float]:
        """The weights by name."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


_REWARD_NAMES = tuple(f.name for f in fields(RewardWeights))


@dataclass(frozen=True)
class EnvConfig:
    """Everything that defines a FunnelArm-v0 environment besides its render mode, validated.

    The fields are the keyword arguments of ``gym.make("FunnelArm-v0", ...)`` (the reward weights
    grouped in ``reward``); build one from those with :meth:`from_kwargs`.

    Parameters
    ----------
    scenario : Scenario
        A :class:`~funnel_env.scenarios.Scenario` (``from_kwargs`` also takes its name).
    dt : float
        Control period in s, in (0, 1].
    horizon : float
        Episode length in s, a positive multiple of ``dt`` of at most 10**7 steps (``from_kwargs``: None
        takes the scenario's).
    u_max : float
        Torque bound in N m, > 0.
    substeps : int
        Integrator steps per control period, in [1, 10000] (``from_kwargs``: None takes ``ceil(dt / 0.01)``).
    normalize_action : bool
        Actions in [-1, 1], torque ``u_max * action``.
    terminate_on_violation : bool
        End the episode when the output leaves its funnel.
    x0 : tuple of 4 floats
        Initial state (alpha, beta, alpha_dot, beta_dot): in B and inside the output funnel.
    reward : RewardWeights
    imperfections : Imperfections
        Off by default (:mod:`funnel_env.imperfections`).

    Raises
    ------
    ValueError
        If an argument is invalid; the message names it and what is allowed.
    """

    scenario: Scenario
    dt: float = 0.01
    horizon: float = 3.0
    u_max: float = 5.0
    substeps: int = 1
    normalize_action: bool = False
    terminate_on_violation: bool = False
    x0: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    reward: RewardWeights = field(default_factory=RewardWeights)
    imperfections: Imperfections = field(default_factory=Imperfections)

    def __post_init__(self) -> None:
        sc = self.scenario
        if isinstance(sc, str):
            sc = get_scenario(sc)
        if not isinstance(sc, Scenario):
            raise ValueError(f"scenario must be a scenario name or a Scenario, got {self.scenario!r}")
        set_ = object.__setattr__
        set_(self, "scenario", sc)
        dt = as_float("dt", self.dt, low=0.0, low_open=True)
        if not MIN_DT <= dt <= MAX_DT:
            raise ValueError(f"dt must lie in [{MIN_DT:g}, {MAX_DT:g}] s, got {self.dt!r}")
        set_(self, "dt", dt)
        horizon = as_float("horizon", self.horizon, low=0.0, low_open=True)
        if horizon / dt > MAX_STEPS:
            raise ValueError(f"horizon must be at most {MAX_STEPS} steps of dt = {dt:g} s, got {self.horizon!r}")
        n_steps = round(horizon / dt)
        if n_steps < 1 or abs(n_steps * dt - horizon) > 1e-9 * max(1.0, horizon):
            raise ValueError(f"horizon must be a positive multiple of dt = {dt:g} s, got {self.horizon!r}")
        set_(self, "horizon", n_steps * dt)
        set_(self, "u_max", as_float("u_max", self.u_max, low=0.0, low_open=True))
        s = self.substeps
        if isinstance(s, (bool, np.bool_)) or not isinstance(s, Integral) or not 1 <= s <= MAX_SUBSTEPS:
            raise ValueError(f"substeps must be an integer in [1, {MAX_SUBSTEPS}], got {s!r}")
        set_(self, "substeps", int(s))
        set_(self, "normalize_action", as_bool("normalize_action", self.normalize_action))
        set_(self, "terminate_on_violation", as_bool("terminate_on_violation", self.terminate_on_violation))
        set_(self, "x0", self._check_x0(self.x0, sc))
        if isinstance(self.reward, Mapping):
            set_(self, "reward", RewardWeights(**self.reward))
        elif not isinstance(self.reward, RewardWeights):
            raise ValueError(f"reward must be a RewardWeights, got {self.reward!r}")
        set_(self, "imperfections", as_imperfections(self.imperfections))

    @staticmethod
    def _check_x0(x0: Any, sc: Scenario) -> tuple[float, float, float, float]:
        what = "x0 must be 4 finite numbers (alpha, beta, alpha_dot, beta_dot)"
        if x0 is None:
            return (0.0, 0.0, 0.0, 0.0)
        if isinstance(x0, (str, bytes, Mapping)):
            raise ValueError(f"{what}, got {x0!r}")
        try:
            arr = np.asarray(x0, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{what}, got {x0!r}") from None
        if arr.shape != (4,) or not np.all(np.isfinite(arr)):
            raise ValueError(f"{what}, got {x0!r}")
        if not math.cos(arr[1]) > BETA_COS_BOUND:
            raise ValueError(f"x0: beta must lie in B = {{cos(beta) > 2/3}} (|beta| < 0.8411), got {arr[1]!r}")
        p, r, f0 = sc.nominal, sc.reference, sc.funnels[0]
        err = arr[0] + p.sigma * arr[1] - float(r(0.0))
        if abs(err) * float(f0.phi(0.0)) >= 1.0:
            raise ValueError(
                f"x0: the initial error y(0) - y_ref(0) = {err:.6g} lies outside the output funnel "
                f"(|error| must be < 1/phi0(0) = {float(f0.width(0.0)):.6g})"
            )
        return (float(arr[0]), float(arr[1]), float(arr[2]), float(arr[3]))

    # -- construction from keyword arguments ----------------------------------------------------------
    @classmethod
    def from_kwargs(
        cls,
        scenario: str | Scenario = "paper",
        dt: float = 0.01,
        horizon: float | None = None,
        u_max: float = 5.0,
        substeps: int | None = None,
        normalize_action: bool = False,
        terminate_on_violation: bool = False,
        x0: Any = None,
        alive_bonus: float = 1.0,
        tracking_weight: float = 1.0,
        effort_weight: float = 0.01,
        ratio_clip: float = 2.0,
        termination_penalty: float = 50.0,
        imperfections: Imperfections | Mapping[str, Any] | None = None,
    ) -> EnvConfig:
        """The configuration of ``gym.make("FunnelArm-v0", **kwargs)``: the env's keyword arguments."""
        sc = get_scenario(scenario) if isinstance(scenario, str) else scenario
        if not isinstance(sc, Scenario):
            raise ValueError(f"scenario must be a scenario name or a Scenario, got {scenario!r}")
        dt_f = as_float("dt", dt, low=0.0, low_open=True)
        if not MIN_DT <= dt_f <= MAX_DT:
            raise ValueError(f"dt must lie in [{MIN_DT:g}, {MAX_DT:g}] s, got {dt!r}")
        return cls(
            scenario=sc,
            dt=dt_f,
            horizon=sc.horizon if horizon is None else horizon,
            u_max=u_max,
            substeps=default_substeps(dt_f) if substeps is None else substeps,
            normalize_action=normalize_action,
            terminate_on_violation=terminate_on_violation,
            x0=x0,
            reward=RewardWeights(alive_bonus, tracking_weight, effort_weight, ratio_clip, termination_penalty),
            imperfections=as_imperfections(imperfections),
        )

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The keyword arguments :meth:`from_kwargs` takes."""
        return (
            "scenario",
            "dt",
            "horizon",
            "u_max",
            "substeps",
            "normalize_action",
            "terminate_on_violation",
            "x0",
            *_REWARD_NAMES,
            "imperfections",
        )

    @classmethod
    def check_names(cls, kwargs: Mapping[str, Any], where: str = "FunnelArm-v0") -> None:
        """``ValueError`` naming any key of ``kwargs`` that is not an argument of :meth:`from_kwargs`."""
        unknown = sorted(str(k) for k in kwargs if k not in cls.names())
        if unknown:
            raise ValueError(f"{where}: unknown argument(s) {unknown}; allowed: {list(cls.names())}")

    # -- derived --------------------------------------------------------------------------------------
    @property
    def n_steps(self) -> int:
        """Control steps per episode, ``horizon / dt``."""
        return round(self.horizon / self.dt)

    @property
    def action_bound(self) -> float:
        """The bound of the action space: 1 with ``normalize_action``, else ``u_max``."""
        return 1.0 if self.normalize_action else self.u_max

    def replace(self, **changes: Any) -> EnvConfig:
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)


ENV_ATTRIBUTES: tuple[str, ...] = (
    "scenario",
    "dt",
    "horizon",
    "n_steps",
    "u_max",
    "substeps",
    "normalize_action",
    "terminate_on_violation",
    "imperfections",
    "x0",
)
"""The configuration entries that the environments expose as attributes of the same name."""


class ConfiguredEnv:
    """The attributes :func:`resolve` sets on an environment (:data:`ENV_ATTRIBUTES` and ``config``), declared."""

    config: EnvConfig
    scenario: Scenario
    dt: float
    horizon: float
    n_steps: int
    u_max: float
    substeps: int
    normalize_action: bool
    terminate_on_violation: bool
    imperfections: Imperfections
    x0: tuple[float, float, float, float]


def resolve(
    config: EnvConfig | None, scenario: Any, kwargs: Mapping[str, Any], where: str, env: Any = None
) -> EnvConfig:
    """The configuration of an environment built with ``config=...`` or with keyword arguments (not both).

    With ``env``, also sets its attributes :data:`ENV_ATTRIBUTES` and ``config``.

    Raises
    ------
    ValueError
        If a keyword is unknown or invalid, or both ``config`` and keywords are given.
    """
    if config is None:
        EnvConfig.check_names(kwargs, where)
        config = EnvConfig.from_kwargs(scenario, **kwargs)
    elif not isinstance(config, EnvConfig) or kwargs or scenario != "paper":
        raise ValueError(f"{where}: pass either config=EnvConfig(...) alone or the keyword arguments, not both")
    if env is not None:
        env.config = config
        for name in ENV_ATTRIBUTES:
            setattr(env, name, getattr(config, name))
    return config
