"""FunnelArm-v0: end-effector tracking with the non-minimum phase two-link arm of Berger & Lanza (2021).

## Description

A two-link arm moves in a horizontal plane (Seifried & Blajer). A torque drives the first link; the
second hangs on a passive joint with a linear spring ``c`` and damper ``d``. The end-effector angle
``y = alpha + beta/2`` (eq. (6)) must follow a degree-9 transition ``y_ref`` from ``y0`` to ``yf``
within the output funnel ``|y - y_ref| < 1/phi0(t)``, while the passive angle stays in
B = {cos(beta) > 2/3}, where the model has relative degree 2. The internal dynamics are unstable
(non-minimum phase): pushing ``y`` straight to its reference makes ``beta`` run away.

## Action space

``Box(-u_max, u_max, (1,), float64)``: the torque ``u`` in N m (default ``u_max = 5``). With
``normalize_action=True`` the space is ``Box(-1, 1)`` and the torque is ``u_max * action``. Out-of-range
actions are clipped (``info["saturated"]``); an action that is not one finite number raises ``ValueError``
and leaves the state unchanged. The torque is held over the control period ``dt`` (zero-order hold);
the disturbance ``d(t)`` acts continuously.

## Observation space

``Box(-inf, inf, (17,), float64)``; the names are in :data:`OBS_NAMES` (index: name):

===  ==============  ==========================================================
 0   t               time in s
 1   alpha           actuated angle (rad)
 2   beta            passive angle (rad)
 3   alpha_dot       (rad/s)
 4   beta_dot        (rad/s)
 5   y               output alpha + s/(s+l) beta, eq. (6)
 6   y_dot
 7   y_ref           reference at t
 8   y_ref_dot
 9   y_ref_ddot
10   error           y - y_ref
11   error_dot       y_dot - y_ref_dot
12   funnel_ratio    phi0(t) (y - y_ref): the funnel-normalised error, |.| < 1 inside
13   funnel_width    1/phi0(t)
14   beta_margin     cos(beta) - 2/3, > 0 inside B
15   ref_y0          the reference's start value y0
16   ref_yf          the reference's end value yf (drawn per episode in ``random``)
===  ==============  ==========================================================

Together with the published :attr:`FunnelArmEnv.task` (nominal model, reference timing, funnels), the
observation is all that a scripted controller needs.

## Reward

``r = alive_bonus - tracking_weight * min(|funnel_ratio|, ratio_clip)**2
- effort_weight * (u / u_max)**2``, and ``- termination_penalty`` on the step that terminates.
Defaults: 1, 1, 0.01, 2, 50.

## Starting state

``x0`` (default 0: the arm at rest, y = y_ref(0)). It must lie in B and inside the output funnel.

## Episode end

Terminated when beta leaves B (cos beta <= 2/3), when the state becomes non-finite, or, with
``terminate_on_violation=True``, when ``|y - y_ref| >= 1/phi0(t)``. Truncated at the horizon.

## Arguments

``gym.make("FunnelArm-v0", scenario="paper", dt=0.01, horizon=None, u_max=5.0, substeps=None,
normalize_action=False, terminate_on_violation=False, x0=None, imperfections=None, render_mode=None,
**reward weights)``, or ``FunnelArmEnv(config=EnvConfig(...))`` (:class:`~funnel_env.config.EnvConfig`,
which validates every argument). ``scenario`` is one of ``paper``, ``long``, ``random``, ``mismatch``
(:mod:`funnel_env.scenarios`) or a ``Scenario``; ``horizon`` defaults to the scenario's and must be a
positive multiple of ``dt``; ``substeps`` is the number of fixed fifth-order Dormand-Prince steps per
control period (default ``ceil(dt / 0.01)``, which keeps the state within 1e-10 of a tight DOP853
solution over the paper episode); ``imperfections`` (an :class:`~funnel_env.imperfections.Imperfections`
or a dict of its fields) adds measurement noise, input delay, actuator response, torque noise and
plant or disturbance scaling, all off by default. Numbers may be Python or numpy scalars; the two
switches must be booleans. An invalid argument raises ``ValueError`` naming it and what is allowed.

## Info

Every step (and reset): ``t``, ``y``, ``y_ref``, ``error``, ``funnel_ratio`` (phi0 |y - y_ref|),
``violation`` (funnel_ratio >= 1), ``beta_margin``, ``u`` (the commanded torque of the step that led
here, after clipping), ``saturated`` (whether it was clipped), ``disturbance`` (d at the start of that
step). With a delay, an actuator response or torque noise also ``u_applied``, the torque that acted.
Under measurement noise these entries are the true values, the observation the measured ones.
"""

from __future__ import annotations

import math
import operator
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from funnel_env.config import MAX_SUBSTEP, ConfiguredEnv, EnvConfig, default_substeps, resolve
from funnel_env.disturbances import SumOfSines
from funnel_env.dynamics import dopri5_step, stage_time_grid
from funnel_env.funnels import Funnel
from funnel_env.kernels import (
    IDX_BETA_MARGIN,
    IDX_ERROR,
    IDX_FUNNEL_RATIO,
    IDX_Y,
    IDX_Y_REF,
    OBS_INDEX,
    OBS_NAMES,
    observation,
    step_outcome,
)
from funnel_env.params import ArmParams
from funnel_env.reference import TransitionReference
from funnel_env.scenarios import Episode, Scenario, UncertaintySet

__all__ = [
    "FunnelArmEnv",
    "TaskSpec",
    "OBS_NAMES",
    "OBS_INDEX",
    "MAX_SUBSTEP",
    "default_substeps",
    "observation",
    "step_outcome",
]


@dataclass(frozen=True)
class TaskSpec:
    """What the environment publishes to a controller: the nominal model, its uncertainty set and the task.

    Attributes
    ----------
    scenario : Scenario
        The scenario (its ``nominal`` parameters, reference timing and funnels).
    dt : float
        Control period in s.
    horizon : float
        Episode length in s.
    u_max : float
        Torque bound in N m.
    normalize_action : bool
        Whether actions are in [-1, 1] (torque = u_max * action).
    """

    scenario: Scenario
    dt: float
    horizon: float
    u_max: float
    normalize_action: bool

    @property
    def params(self) -> ArmParams:
        """The nominal plant parameters."""
        return self.scenario.nominal

    @property
    def funnels(self) -> tuple[Funnel, Funnel, Funnel]:
        """(phi0, phi1, phi2)."""
        return self.scenario.funnels

    @property
    def uncertainty(self) -> UncertaintySet:
        """The published uncertainty set of the scenario: the ranges of l, m, c, d it draws and a bound on |d(t)|.

        Every episode the scenario draws lies in it (:class:`~funnel_env.scenarios.UncertaintySet`); the
        env's imperfections (noise, delay, plant scaling, ...) are outside it.
        """
        return self.scenario.uncertainty

    def reference_from_obs(self, obs: NDArray) -> TransitionReference:
        """The episode's reference, rebuilt from an observation (its ``ref_y0``, ``ref_yf`` entries)."""
        obs = np.asarray(obs, dtype=float)
        r = self.scenario.reference
        return TransitionReference(
            float(obs[..., OBS_INDEX["ref_y0"]]), float(obs[..., OBS_INDEX["ref_yf"]]), r.t0, r.tf
        )

    def torque_to_action(self, u: NDArray | float) -> NDArray:
        """Map a torque (N m) to this task's action units (clipped to the action space)."""
        a = np.clip(np.asarray(u, dtype=float), -self.u_max, self.u_max)
        return a / self.u_max if self.normalize_action else a


class FunnelArmEnv(ConfiguredEnv, gym.Env[NDArray[np.float64], NDArray[np.float64]]):
    """The FunnelArm-v0 environment; see the module docstring for spaces, reward and episode end."""

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 100}

    def __init__(
        self,
        scenario: str | Scenario = "paper",
        render_mode: str | None = None,
        *,
        config: EnvConfig | None = None,
        **kwargs: Any,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        config = resolve(config, scenario, kwargs, "FunnelArm-v0", env=self)
        sc, imp = self.scenario, self.imperfections
        self.render_mode = render_mode
        # play back in real time: one frame per control step
        self.metadata = {**type(self).metadata, "render_fps": max(1, round(1.0 / self.dt))}
        w = config.reward
        self._w = (w.alive_bonus, w.tracking_weight, w.effort_weight, w.ratio_clip, w.termination_penalty)
        self.task = TaskSpec(sc, self.dt, self.horizon, self.u_max, self.normalize_action)

        a_hi = config.action_bound
        self.action_space = spaces.Box(-a_hi, a_hi, shape=(1,), dtype=np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(len(OBS_NAMES),), dtype=np.float64)

        self.episode: Episode = Episode(sc.nominal, sc.reference, SumOfSines())
        self._x: tuple[float, float, float, float] = self.x0
        self._k = 0
        self._t = 0.0
        self._last: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
        f0 = sc.funnels[0]
        self._f0 = (f0.a, f0.b, f0.c_f)
        self._sigma = sc.nominal.sigma
        self._renderer: Any = None
        self._dist: Callable[[float], float] = self.episode.disturbance
        self._dist_source: Any = None
        # imperfections: what is on, and the actuator's state (delay line, last output)
        self._imp_obs = imp.obs_noise
        self._imp_act = imp.actuator
        self._obs_std = np.array(imp.obs_noise_std)
        self._delay: deque[float] = deque()
        self._u_prev = 0.0
        self._u_applied = 0.0

    # -- helpers -------------------------------------------------------------------------------------
    def _observe(self) -> NDArray[np.float64]:
        """Build the observation and remember what ``info`` reports (one pass over plain floats)."""
        t = self._t
        ref = self.episode.reference
        f0a, f0b, f0c = self._f0
        width = f0a * math.exp(-f0b * t) + f0c
        r = ref.scalar(t)
        obs = observation(t, *self._x, self._sigma, *r, width, ref.y0, ref.yf)
        self._last = _INFO_ENTRIES(obs)
        if self._imp_obs:  # the agent sees a noisy measurement; info, reward and episode end the true state
            a, b, ad, bd = np.add(self._x, self.np_random.standard_normal(4) * self._obs_std).tolist()
            obs = observation(t, a, b, ad, bd, self._sigma, *r, width, ref.y0, ref.yf)
        return np.array(obs, dtype=np.float64)

    def _actuate(self, u: float) -> float:
        """The torque that acts over this step for the command ``u``: delay, actuator response, noise."""
        imp = self.imperfections
        if imp.input_delay:
            self._delay.append(u)
            u = self._delay.popleft()
        if imp.actuator_gain != 1.0:
            u = self._u_prev + imp.actuator_gain * (u - self._u_prev)
            self._u_prev = u
        if imp.torque_noise_std > 0.0:
            u = u + imp.torque_noise_std * float(self.np_random.standard_normal())
        return u

    def _info(self, u: float, saturated: bool, dist: float) -> dict[str, Any]:
        y, yr, err, ratio, margin = self._last
        r = abs(ratio)
        info = {
            "t": self._t,
            "y": y,
            "y_ref": yr,
            "error": err,
            "funnel_ratio": r,
            "violation": r >= 1.0,
            "beta_margin": margin,
            "u": u,
            "saturated": saturated,
            "disturbance": dist,
        }
        if self._imp_act:
            info["u_applied"] = self._u_applied
        return info

    # -- Gymnasium API -------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[NDArray, dict]:
        """Start an episode: draw plant, reference and disturbance from the scenario with ``self.np_random``.

        ``seed`` is None or an integer >= 0 (Python or numpy); anything else raises ``ValueError`` and
        changes nothing. ``options={"plant_factors": (f_m, f_c, f_d)}`` sets the episode's plant to
        ``m, c, d = f x nominal``, a plant of the scenario's published set (``task.uncertainty``; a factor
        outside it raises ``ValueError`` naming its range and changes nothing); the reference and the
        disturbance are drawn as without it (the same seed gives the same ones).
        """
        if seed is not None:
            if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or seed < 0:
                raise ValueError(f"seed must be None or an integer >= 0, got {seed!r}")
            seed = int(seed)
        plant = None
        if options is not None and "plant_factors" in options:
            plant = self.scenario.uncertainty.plant(
                self.scenario.nominal, options["plant_factors"], "options['plant_factors']"
            )
        super().reset(seed=seed)
        episode = self.scenario.sample(self.np_random)
        if plant is not None:
            episode = Episode(plant, episode.reference, episode.disturbance)
        self.episode = self.imperfections.apply_to_episode(episode)
        if self.episode.disturbance != self._dist_source:  # the same d(t) as last episode keeps its table
            self._dist_source = self.episode.disturbance
            self._dist = _grid_disturbance(self._dist_source, self.n_steps, self.dt, self.substeps)
        self._x = self.x0
        self._k = 0
        self._t = 0.0
        self._sigma = self.episode.plant.sigma
        if self._imp_act:
            self._delay = deque([0.0] * self.imperfections.input_delay)
            self._u_prev = self._u_applied = 0.0
        obs = self._observe()
        if self.render_mode == "human":
            self.render()
        return obs, self._info(0.0, False, self._dist(0.0))

    def step(self, action: Any) -> tuple[NDArray, SupportsFloat, bool, bool, dict]:
        """Apply the torque for one control period; see the module docstring."""
        try:
            # fast path: a size-1 float array (what agents pass); anything else goes through np.asarray
            arr = action if type(action) is np.ndarray else np.asarray(action)
            if arr.dtype.kind not in "fiu":  # "1.0", True, complex, objects: not a torque
                raise TypeError
            a = float(arr.item())
        except (TypeError, ValueError):
            raise ValueError(f"action must be one finite number in {self.action_space}, got {action!r}") from None
        if not math.isfinite(a):
            raise ValueError(f"action must be finite, got {action!r}; the episode state is unchanged")
        u_max = self.u_max
        u = u_max * a if self.normalize_action else a
        saturated = abs(u) > u_max
        if saturated:
            u = math.copysign(u_max, u)
        t0 = self._t
        dist = self._dist
        ua = u
        if self._imp_act:
            self._u_applied = ua = self._actuate(u)
        self._x = x = dopri5_step(self.episode.plant, self._x, ua, dist, t0, self.dt, self.substeps)
        self._k = k = self._k + 1
        self._t = k * self.dt
        obs = self._observe()
        last = self._last
        finite = math.isfinite(x[0] + x[1] + x[2] + x[3])
        reward, terminated, truncated = step_outcome(
            abs(last[3]), last[4], finite, u, k >= self.n_steps, self.terminate_on_violation, u_max, *self._w
        )
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, truncated, self._info(u, saturated, dist(t0))

    def render(self) -> NDArray[np.uint8] | None:
        """Draw the arm, the target direction and the error against its funnel (pygame)."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        if self._renderer is None:
            from funnel_env.rendering import ArmRenderer

            self._renderer = ArmRenderer(self.render_mode, self.metadata["render_fps"])
        return self._renderer.draw(self)

    def close(self) -> None:
        """Close the pygame window if one is open."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    @property
    def state(self) -> NDArray[np.float64]:
        """The plant state (alpha, beta, alpha_dot, beta_dot) as a copy."""
        return np.array(self._x)

    @property
    def time(self) -> float:
        """The current time in s."""
        return self._t


_INFO_ENTRIES = operator.itemgetter(IDX_Y, IDX_Y_REF, IDX_ERROR, IDX_FUNNEL_RATIO, IDX_BETA_MARGIN)
"""The observation entries that ``info`` reports: y, y_ref, error, funnel_ratio, beta_margin."""

MAX_GRID = 200_000
"""Largest number of disturbance values tabulated per episode (see :func:`_grid_disturbance`)."""


def _grid_disturbance(
    dist: Callable[[float], float], n_steps: int, dt: float, substeps: int
) -> Callable[[float], float]:
    """``dist`` as a lookup on the times at which :func:`~funnel_env.dynamics.dopri5_step` evaluates it.

    The keys are :func:`~funnel_env.dynamics.stage_time_grid` (the same floating-point operations as
    the integrator's calls), the values one vectorised call of ``dist.evaluate``; any other time falls
    back to ``dist`` itself. This removes the per-stage Python call of the disturbance.
    """
    evaluate = getattr(dist, "evaluate", None)
    if evaluate is None or (n_steps + 1) * (5 * substeps + 1) > MAX_GRID:
        return dist
    keys = stage_time_grid(n_steps + 1, dt, substeps).ravel()
    table = _Table(zip(keys.tolist(), np.asarray(evaluate(keys), dtype=float).tolist(), strict=True))
    table.fallback = dist
    return table.__getitem__


class _Table(dict):
    """A dict whose missing keys are computed by ``fallback`` (and not stored)."""

    fallback: Callable[[float], float]

    def __missing__(self, t: float) -> float:
        return self.fallback(t)
