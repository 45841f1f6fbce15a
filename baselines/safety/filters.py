"""Safe RL on the funnel: residual policies on a scripted controller and safety filters around (23).

Three batched pieces, each built from the task the environment publishes (``env.unwrapped.task``):

:class:`ResidualLaw`
    ``u = clip(u_base(obs) + r_max * a, -u_max, u_max)`` for an agent action ``a`` in [-1, 1]; ``u_base``
    is any scripted policy of :data:`baselines.POLICIES` (default ``funnel-lin``, controller (23)),
    ``r_max`` the residual bound in N m (default :data:`DEFAULT_RESIDUAL_BOUND`).
:class:`ThresholdFilter`, :class:`PredictiveFilter`, :class:`RobustFilter` (:func:`make_filter`, :data:`FILTERS`)
    One interface, ``certify(obs, action) -> (action, intervened)`` (as safe-control-gym's
    ``certify_action``), batched: ``obs`` of shape (N, 17), ``action`` (N, 1) in the task's action units.

    * ``threshold`` hands over to (23) whenever (23)'s own errors are large *now*: some
      ``phi_i |e_i| > ratio_bound`` (default 0.3) or ``cos(beta) - 2/3 < beta_bound`` (default 0.1).
      Cheap, but not safe against an arbitrary agent: the agent can push the unstable internal
      dynamics into states from which (23) cannot recover before the threshold notices.
    * ``predictive`` accepts the agent's torque for the next control step only if, on the **nominal**
      model, (23) started from the state that torque leads to keeps every funnel and B over the
      look-ahead window (default: until the end of the episode); otherwise it applies (23)'s torque,
      or, where (23)'s torque fails the check too, the best torque of a one-step search with (23) as the
      base policy (:class:`PredictiveFilter`). The prediction and what it knows: :mod:`baselines.lookahead`.
    * ``robust`` (:class:`RobustFilter`) runs the predictive check on every model of the task's published
      uncertainty set (the nominal plant, and the vertices of its parameter box with the constant
      disturbances +-D), in one batch; a torque passes only if every model keeps the output funnel and B.
:class:`Shield`
    Residual and/or filter in one step ``shield(obs, action) -> (env_actions, info)``; the wrappers of
    :mod:`baselines.safe_env` (FunnelArm-v0, the vector env) and ``train.safe_vec`` (SB3) use it.

Info (arrays, one entry per sub-environment)
--------------------------------------------
``u_agent``
    The torque the agent asked for: ``u_base + r_max * a`` with a residual (before any bound or clip),
    else the agent's action in N m.
``u_applied``
    The torque sent to the environment (after the residual's bound, the clip and the filter).
``intervened``
    ``u_applied`` differs from what the agent asked for: the residual hit its bound or the clip, or the
    filter replaced the torque. ``|u_applied - u_agent|`` is the correction.
``u_base``, ``u_residual``, ``residual_intervened``
    With a residual: the base policy's torque, ``r_max * a`` and whether the bound (``|a| > 1``) or
    the torque clip was active.
``filter_intervened``, ``filter_reason``
    With a filter: whether it replaced the torque by (23)'s, and why (:data:`~baselines.lookahead.REASONS`:
    ``accepted``, ``e0_funnel``, ``e1_funnel``, ``e2_funnel``, ``output_funnel``, ``beta``).
``filter_verified``, ``filter_violation_time``, ``filter_fallback``
    ``predictive`` and ``robust``: whether the torque applied passed the look-ahead (False when the agent's
    torque was rejected and neither (23)'s nor a torque of the search passed), the predicted time of the
    agent torque's first violation (NaN if none), and what replaced a rejected torque: ``"funnel-lin"``
    ((23)'s torque: it passed, or it failed with its violation more than ``search_within`` steps ahead),
    ``"search"`` ((23)'s torque failed, its violation near; the search chose) or ``"none"`` (accepted).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any

import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike, NDArray

from baselines.base import OBS_DIM, Policy
from baselines.safety.lookahead import REASONS, NominalLoop
from funnel_env.env import OBS_INDEX, TaskSpec

__all__ = [
    "DEFAULT_RESIDUAL_BOUND",
    "DEFAULT_SEARCH",
    "MAX_SEARCH",
    "DEFAULT_SEARCH_WITHIN",
    "RobustFilter",
    "FILTERS",
    "ResidualLaw",
    "SafetyFilter",
    "ThresholdFilter",
    "PredictiveFilter",
    "make_filter",
    "Shield",
    "check_same_task",
]

DEFAULT_SEARCH = 21
"""Grid torques the predictive filter tries where (23)'s own torque fails the look-ahead."""

DEFAULT_SEARCH_WITHIN = 30
"""The predictive filter searches only where (23)'s own predicted violation is at most this many steps ahead."""

MAX_SEARCH = 1001
"""Largest search grid of the predictive filter (steps of 0.01 N m at u_max = 5)."""

DEFAULT_RESIDUAL_BOUND = 2.0
"""Default residual bound r_max in N m: (23) plus a uniformly random residual in [-2, 2] N m succeeds on the
``random`` seeds on which (23) alone succeeds (``benchmarks/bench_filter.py --residual-check``)."""

_T, _Y0, _YF = OBS_INDEX["t"], OBS_INDEX["ref_y0"], OBS_INDEX["ref_yf"]
_X = slice(OBS_INDEX["alpha"], OBS_INDEX["beta_dot"] + 1)
_REASONS = np.array(REASONS, dtype=object)


def _obs_batch(obs: ArrayLike) -> NDArray:
    """``obs`` as a float batch (N, 17) of finite observations; ValueError naming the first bad entry otherwise."""
    try:
        o = np.asarray(obs, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"obs must be numbers of shape ({OBS_DIM},) or (N, {OBS_DIM}), got {obs!r:.80}") from None
    shape = o.shape
    if o.ndim == 1:
        o = o[None, :]
    Policy.check_obs(o, shape, who="filters and residuals")
    return o


def _action_batch(action: ArrayLike, n: int, name: str = "action") -> NDArray:
    """``action`` as floats of shape (n,); ValueError naming ``name`` unless (n,), (n, 1) or, for n = 1, (1,)/()."""
    try:
        a = np.asarray(action, dtype=float)
    except (TypeError, ValueError):
        got = " ".join(repr(action).split())
        raise ValueError(f"{name} must be numbers of shape ({n}, 1), got {got:.100}") from None
    if a.size != n or a.ndim > 2 or (a.ndim == 2 and a.shape[1] != 1):
        raise ValueError(f"{name} must have shape ({n}, 1) or ({n},), got shape {a.shape}")
    a = a.reshape(n)
    if not np.isfinite(a).all():
        raise ValueError(
            f"{name} must be finite, got non-finite values at rows {np.flatnonzero(~np.isfinite(a)).tolist()}"
        )
    return a


def _check_torques(u: NDArray, name: str) -> None:
    """ValueError naming the rows where a filter's torque is not finite (a finite but absurd state, e.g. 1e308)."""
    bad = ~np.isfinite(u)
    if bad.any():
        raise ValueError(
            f"obs: the {name} filter has no finite torque at rows {np.flatnonzero(bad)[:5].tolist()} (controller "
            f"(23) is not finite there: the state is far outside the funnels)"
        )


def check_same_task(expected: TaskSpec, got: TaskSpec, what: str = "filter") -> None:
    """ValueError naming the first field (dt, horizon, u_max, normalize_action, scenario) that differs."""
    for field in ("dt", "horizon", "u_max", "normalize_action"):
        a, b = getattr(expected, field), getattr(got, field)
        if (abs(a - b) > 1e-12 * max(1.0, abs(a))) if isinstance(a, float) else a != b:
            raise ValueError(
                f"{field}: the {what} was built for {field} = {a!r}, the environment has {field} = {b!r}; "
                f"build it from this environment's task"
            )
    s, t = expected.scenario, got.scenario
    if (s.nominal, s.reference.t0, s.reference.tf, s.funnels) != (t.nominal, t.reference.t0, t.reference.tf, t.funnels):
        raise ValueError(
            f"scenario: the {what} was built for the nominal model, reference timing and funnels of scenario "
            f"{s.name!r}, the environment's scenario {t.name!r} publishes others"
        )


# -- residual ----------------------------------------------------------------------------------------
class ResidualLaw:
    """``u = clip(u_base(obs) + r_max * a, -u_max, u_max)`` for agent actions ``a`` in [-1, 1] (batched).

    Parameters
    ----------
    task : TaskSpec
        ``env.unwrapped.task``.
    base : str
        A scripted policy of :data:`baselines.POLICIES` (default ``funnel-lin``, controller (23)).
    residual_bound : float
        ``r_max`` in N m, finite and > 0 (default :data:`DEFAULT_RESIDUAL_BOUND`).
    **base_kwargs
        Arguments of the base policy.

    Attributes
    ----------
    action_space : gymnasium.spaces.Box
        ``Box(-1, 1, (1,))``: the agent's action space. Actions outside are clipped to it (and flagged).
    policy : Policy
        The base policy (stateful per sub-environment, e.g. the observer of ``funnel-hg``).

    Raises
    ------
    ValueError
        ``residual_bound`` not finite and > 0, or ``base`` not one of the policy names (the message lists them).
    """

    def __init__(self, task: TaskSpec, base: str = "funnel-lin", residual_bound: float = DEFAULT_RESIDUAL_BOUND,
                 **base_kwargs: Any) -> None:  # fmt: skip
        from baselines import POLICIES, make_policy

        try:
            r = float(residual_bound)
        except (TypeError, ValueError):
            r = math.nan
        if not (math.isfinite(r) and r > 0.0):
            raise ValueError(f"residual_bound must be a finite number > 0 (N m), got {residual_bound!r}")
        if base not in POLICIES:
            raise ValueError(f"residual base policy must be one of {sorted(POLICIES)}, got {base!r}")
        self.task = Policy.check_task(task)
        self.base = base
        self.residual_bound = r
        self.policy: Policy = make_policy(base, task, **base_kwargs)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float64)

    def reset(self, n_envs: int = 1) -> None:
        """Forget the base policy's episodes."""
        self.policy.reset(n_envs)

    def __call__(self, obs: ArrayLike, action: ArrayLike, episode_start: ArrayLike | None = None) -> dict[str, NDArray]:
        """Torques for agent actions ``action`` (shape (N, 1) or (N,)) at ``obs`` (N, 17).

        Returns
        -------
        dict of ndarray (N,)
            ``u`` (the torque, N m), ``u_base``, ``u_residual`` (``r_max * clip(a, -1, 1)``), ``u_agent``
            (``u_base + r_max * a``, unbounded) and ``intervened`` (``u != u_agent``).
        """
        o = _obs_batch(obs)
        n = o.shape[0]
        a = _action_batch(action, n)
        act, _ = self.policy.predict(o, episode_start=episode_start)
        u_base = np.asarray(act, dtype=float).reshape(n)
        if self.task.normalize_action:
            u_base = u_base * self.task.u_max
        res = self.residual_bound * np.clip(a, -1.0, 1.0)
        u_agent = u_base + self.residual_bound * a
        u = np.clip(u_base + res, -self.task.u_max, self.task.u_max)
        return {"u": u, "u_base": u_base, "u_residual": res, "u_agent": u_agent, "intervened": u != u_agent}


# -- filters -----------------------------------------------------------------------------------------
class SafetyFilter(ABC):
    """A batched safety filter around controller (23): ``certify(obs, action) -> (action, intervened)``.

    Parameters
    ----------
    task : TaskSpec
        ``env.unwrapped.task``; the filter's kernel is built for its ``dt`` (and horizon, u_max).
    substeps : int, optional
        Integrator steps per control period (the env's ``substeps``; default ``ceil(dt / 0.01)``).
    backend : {"auto", "numba", "numpy"}
        Of the kernel (:mod:`baselines.lookahead`).
    **loop_kwargs
        ``margin``, ``beta_min``, ``disturbance_bound``, ``gain_cap`` of :class:`~baselines.lookahead.NominalLoop`.
    """

    name = "filter"

    def __init__(self, task: TaskSpec, substeps: int | None = None, backend: str = "auto", **loop_kwargs: Any) -> None:
        self.task = Policy.check_task(task)
        self.loop = NominalLoop(task, substeps=substeps, backend=backend, **loop_kwargs, **self._loop_kwargs())
        self.dt = self.loop.dt
        self.substeps = self.loop.substeps
        self.last: dict[str, NDArray] = {}

    def _loop_kwargs(self) -> dict[str, Any]:
        """Extra arguments of the kernel (:class:`~baselines.lookahead.NominalLoop`) a subclass adds."""
        return {}

    def check_env(self, task: TaskSpec, substeps: int | None = None) -> None:
        """ValueError naming ``dt`` (or the other field) if ``task`` is not the task this filter was built for."""
        check_same_task(self.task, task, f"{self.name} filter")
        if substeps is not None and int(substeps) != self.substeps:
            raise ValueError(
                f"substeps: the {self.name} filter integrates with {self.substeps} steps per dt, the environment "
                f"with {substeps}"
            )

    def certify(self, obs: ArrayLike, action: ArrayLike) -> tuple[NDArray, NDArray]:
        """The certified actions (the shape of ``action``, the task's action units, clipped) and ``intervened`` (N,).

        The details of the last call (``u_in``, ``u``, ``reason``, ...) are kept in :attr:`last`.

        Raises
        ------
        ValueError
            Bad shapes, non-finite actions, or observation times off this filter's ``dt`` grid (naming ``dt``).
        """
        o = _obs_batch(obs)
        shape = np.shape(action)
        a = _action_batch(action, o.shape[0])
        u = a * self.task.u_max if self.task.normalize_action else a
        u_out, intervened, details = self.certify_torque(o, u)
        _check_torques(u_out, self.name)
        self.last = details
        out = self.task.torque_to_action(u_out)
        return out.reshape(shape) if len(shape) else out.reshape(()), intervened

    @abstractmethod
    def certify_torque(self, obs: NDArray, u: NDArray) -> tuple[NDArray, NDArray, dict[str, NDArray]]:
        """Torques (N m) in, ``(torques, intervened, details)`` out; ``obs`` of shape (N, 17), ``u`` (N,)."""


class ThresholdFilter(SafetyFilter):
    """Hand over to (23) while some ``phi_i |e_i| > ratio_bound`` or ``cos(beta) - 2/3 < beta_bound`` (now).

    ``e_i`` are (23)'s internal errors at the current observation (nominal model). Memoryless: the agent's
    torque passes as soon as both are back within their bounds.

    Parameters
    ----------
    task : TaskSpec
    ratio_bound : float
        In (0, 1]; default 0.3.
    beta_bound : float
        In [0, 1/3); default 0.1.
    substeps, backend
        As :class:`SafetyFilter`.
    """

    name = "threshold"

    def __init__(self, task: TaskSpec, ratio_bound: float = 0.3, beta_bound: float = 0.1,
                 substeps: int | None = None, backend: str = "auto") -> None:  # fmt: skip
        from baselines.safety.lookahead import _in_range

        self.ratio_bound = _in_range("ratio_bound", ratio_bound, 0.0, 1.0, lo_open=True)
        self.beta_bound = _in_range("beta_bound", beta_bound, 0.0, 1.0 / 3.0, hi_open=True)
        super().__init__(task, substeps=substeps, backend=backend)

    def certify_torque(self, obs: NDArray, u: NDArray) -> tuple[NDArray, NDArray, dict[str, NDArray]]:
        """See :meth:`SafetyFilter.certify_torque`."""
        k = self.loop.step_index(obs[:, _T])
        y0 = obs[:, _Y0]
        u23, R = self.loop.law_numpy(k, obs[:, _X], y0, obs[:, _YF] - y0)
        code = np.zeros(k.shape[0], dtype=np.int64)
        for c, bad in ((3, ~(R[:, 2] <= self.ratio_bound)), (2, ~(R[:, 1] <= self.ratio_bound)),
                       (1, ~(R[:, 0] <= self.ratio_bound)), (5, ~(R[:, 4] >= self.beta_bound))):  # fmt: skip
            code[bad] = c
        hand_over = code != 0
        u_in = np.clip(u, -self.task.u_max, self.task.u_max)
        out = np.where(hand_over, u23, u_in)
        return out, hand_over, {"u_in": u_in, "u": out, "u23": u23, "code": code, "reason": _REASONS[code],
                                "ratios": R}  # fmt: skip


class PredictiveFilter(SafetyFilter):
    """Accept the agent's torque only if (23), started from the state it leads to, keeps every funnel (nominal model).

    See :mod:`baselines.lookahead` for the check, what the prediction knows and how the disturbance is
    treated. A rejected torque is replaced by (23)'s torque at the current observation (``fallback =
    "funnel-lin"``) whenever that torque passes the same check. On the nominal model this is recursively
    safe: once a torque was accepted, (23)'s next torque is exactly the first step of the trajectory that
    was checked, so the fallback passes the next check (up to the window).

    Where (23)'s own torque fails the check too (the disturbance or a mismatched plant moved the state, or
    the task asks more of (23) than it can give: on ``random`` with a target ``yf`` above about 1.12 rad,
    (23) alone leaves B at about 1.1 s), the filter **searches** (``fallback = "search"``): it checks the
    ``search`` torques of the grid ``linspace(-u_max, u_max, search)`` and (23)'s torque, each held for one
    step and followed by (23), and applies the passing torque closest to (23)'s; if none passes, the one
    whose predicted first violation comes latest ((23)'s torque on a tie). This is one step of the rollout
    algorithm with (23) as the base policy: on the nominal model the predicted violation time of the
    applied torque is never earlier than that of (23)'s, so the loop does at least as well as (23) and
    usually far better. ``filter_verified`` is False on a step where no torque passed. The search runs only
    where (23)'s predicted violation is at most ``search_within`` steps ahead (default 30); further away
    (23)'s torque is applied unverified and the search waits. The candidates are checked from the closest
    to (23)'s torque on, and the first that passes ends the search (the same pick as checking them all);
    (23)'s own torque, the first of them, keeps the verdict the look-ahead just found for it.

    Parameters
    ----------
    task : TaskSpec
    window : int, optional
        Steps of (23) checked after the agent's step; default None: until the end of the episode.
    margin : float
        Bound of every funnel ratio, in (0, 1]; default 0.99 ((23) itself reaches phi1 |e1| = 0.975 on ``paper``).
    beta_min : float
        ``cos(beta) - 2/3 > beta_min``; default 0.02.
    disturbance_bound : float
        0 (default: d = 0 in the prediction) or D > 0 (constant d = 0, +D, -D all checked).
    verify_fallback : bool
        Check (23)'s own torque where the agent's is rejected (for ``filter_verified``); default True.
        Always done when ``search > 0``.
    search : int
        Grid torques tried where (23)'s torque fails its check: 0 (apply (23) anyway) or >= 2; default 21
        (steps of 0.5 N m at u_max = 5); at most :data:`MAX_SEARCH`.
    substeps, backend
        As :class:`SafetyFilter`.
    search_within : int or None
        Search only where (23)'s own predicted violation is at most this many steps ahead (default
        :data:`DEFAULT_SEARCH_WITHIN`); None: wherever (23)'s torque fails.
    """

    name = "predictive"

    def __init__(
        self,
        task: TaskSpec,
        window: int | None = None,
        margin: float = 0.99,
        beta_min: float = 0.02,
        disturbance_bound: float = 0.0,
        verify_fallback: bool = True,
        search: int = DEFAULT_SEARCH,
        substeps: int | None = None,
        backend: str = "auto",
        search_within: int | None = DEFAULT_SEARCH_WITHIN,
    ) -> None:
        if search_within is not None and (isinstance(search_within, bool)
                                          or not isinstance(search_within, (int, np.integer)) or search_within < 0):
            raise ValueError(f"search_within must be None (always) or an integer >= 0 (steps), got {search_within!r}")
        self.search_within = None if search_within is None else int(search_within)
        if window is not None and (isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 0):
            raise ValueError(f"window must be None (until the horizon) or an integer >= 0 (steps), got {window!r}")
        if (isinstance(search, bool) or not isinstance(search, (int, np.integer)) or search < 0 or search == 1
                or search > MAX_SEARCH):  # fmt: skip
            raise ValueError(
                f"search must be 0 (no search) or an integer in [2, {MAX_SEARCH}] (grid torques), got {search!r}"
            )
        self.window = None if window is None else int(window)
        self.search = int(search)
        self.verify_fallback = bool(verify_fallback) or self.search > 0
        super().__init__(task, substeps=substeps, backend=backend, margin=margin, beta_min=beta_min,
                         disturbance_bound=disturbance_bound)  # fmt: skip

    def check(self, obs: ArrayLike, u: ArrayLike) -> Any:
        """The look-ahead verdict on the torques ``u`` (N m, clipped to u_max) at ``obs``: a ``LookaheadResult``."""
        o = _obs_batch(obs)
        return self._check(o, np.clip(_action_batch(u, o.shape[0], "u"), -self.task.u_max, self.task.u_max))

    def _check(self, o: NDArray, uu: NDArray) -> Any:
        """:meth:`check` on a validated batch ``o`` (N, 17) and clipped torques ``uu`` (N,)."""
        loop = self.loop
        k = loop.step_index(o[:, _T])
        return loop.lookahead(k, o[:, _X], uu, o[:, _Y0], o[:, _YF], loop.windows(k, self.window),
                              self.verify_fallback)  # fmt: skip

    def search_torques(self, obs: NDArray, u23: NDArray, known: tuple[NDArray, NDArray] | None = None
                       ) -> tuple[NDArray, NDArray]:  # fmt: skip
        """The search of the class docstring at ``obs`` (M, 17) with (23)'s torques ``u23`` (M,).

        ``known``: (23)'s torques' verdicts already found by :meth:`check` (``(k_fail_fallback,
        model_fallback)`` of its rows), so that the search does not simulate them again.

        Returns
        -------
        u : ndarray (M,)
            The torque chosen in each row.
        verified : ndarray of bool (M,)
            Whether it passed the look-ahead.
        """
        m = obs.shape[0]
        grid = np.concatenate([u23[:, None], np.broadcast_to(self.grid, (m, self.grid.size))], axis=1)
        loop = self.loop
        k = loop.step_index(obs[:, _T])
        pick, ok = loop.search(k, obs[:, _X], grid, obs[:, _Y0], obs[:, _YF], loop.windows(k, self.window), known)
        return grid[np.arange(m), pick], ok

    def certify_torque(self, obs: NDArray, u: NDArray) -> tuple[NDArray, NDArray, dict[str, NDArray]]:
        """See :meth:`SafetyFilter.certify_torque`.

        Adds to :attr:`exit_counts` the rows checked (``rows``), those searched (``searched``) and the searches
        that took (23)'s verdict from the look-ahead instead of simulating it again (``search_known``).
        """
        u_in = np.clip(u, -self.task.u_max, self.task.u_max)
        r = self._check(obs, u_in)  # obs is validated (certify, Shield): not again
        rejected = r.code != 0
        out = np.where(rejected, r.u23, u_in)
        verified = ~rejected | (r.code_fallback == 0) if self.verify_fallback else ~rejected
        fallback = np.where(rejected, "funnel-lin", "none").astype(object)
        need = rejected & (r.code_fallback != 0)
        if self.search_within is not None:  # search only where (23)'s predicted violation is near
            need &= r.k_fail_fallback - self.loop.step_index(obs[:, _T]) <= self.search_within
        need = np.flatnonzero(need)
        if self.search and need.size:
            out[need], verified[need] = self.search_torques(obs[need], r.u23[need],
                                                            (r.k_fail_fallback[need], r.model_fallback[need]))
            fallback[need] = "search"
        counts = getattr(self, "exit_counts", None)
        if counts is None:
            counts = self.exit_counts = {"rows": 0, "searched": 0, "search_known": 0}
        counts["rows"] += obs.shape[0]
        if self.search:
            counts["searched"] += need.size
            counts["search_known"] += int((r.model_fallback[need] >= 0).sum())
        t_fail = np.where(r.k_fail >= 0, r.k_fail * self.dt, np.nan)
        return out, rejected, {
            "u_in": u_in, "u": out, "u23": r.u23, "code": r.code, "reason": _REASONS[r.code], "verified": verified,
            "violation_time": t_fail, "code_fallback": r.code_fallback, "ratios": r.ratios, "fallback": fallback,
        }  # fmt: skip

    @property
    def grid(self) -> NDArray:
        """The search's grid torques, N m (empty when ``search = 0``)."""
        return np.linspace(-self.task.u_max, self.task.u_max, self.search)


class RobustFilter(PredictiveFilter):
    """The predictive filter checked on every model of the task's published uncertainty set (its vertices).

    A torque is accepted only if the look-ahead of :class:`PredictiveFilter` passes for **each** of the
    models (:attr:`~baselines.lookahead.NominalLoop.models`): the nominal plant with d = 0, and every vertex
    plant of the parameter box of ``task.uncertainty`` (:class:`~funnel_env.scenarios.UncertaintySet`:
    ``2**3`` corners of m, c, d in ``mismatch``, the nominal plant elsewhere) with the constant
    disturbances ``+D`` and ``-D``, ``D = task.uncertainty.disturbance_bound``. The same fallback ((23)'s
    torque where it passes every model) and search (candidates that pass every model) follow.

    What it guarantees: for every model of that finite set, (23) from the state the applied torque leads
    to keeps all funnel ratios below ``margin`` and ``cos(beta) - 2/3`` above ``beta_min`` at every
    sample to the horizon (up to the integrator's accuracy), whenever ``filter_verified`` is True. It does
    not bound interior plants or time-varying disturbances |d(t)| <= D exactly (the trajectory is not
    monotone in them); that they are kept too is measured (``funnel-arm attack``). Delay, sensor noise,
    actuator lag are outside the set.

    Parameters
    ----------
    task : TaskSpec
    disturbance_bound : float, optional
        ``D`` in N m; default ``task.uncertainty.disturbance_bound``.
    **kwargs
        As :class:`PredictiveFilter` (``window``, ``margin``, ``beta_min``, ``search``, ...).
    """

    name = "robust"

    def __init__(self, task: TaskSpec, disturbance_bound: float | None = None, set_margin: float = 1.0,
                 set_beta_min: float = 0.0, **kwargs: Any) -> None:  # fmt: skip
        from baselines.safety.lookahead import _in_range

        Policy.check_task(task)
        self.uncertainty = task.uncertainty
        d = self.uncertainty.disturbance_bound if disturbance_bound is None else disturbance_bound
        self._plants = self.uncertainty.vertices(task.params)
        self.set_margin = _in_range("set_margin", set_margin, 0.0, 1.0, lo_open=True)
        self.set_beta_min = _in_range("set_beta_min", set_beta_min, 0.0, 1.0 / 3.0, hi_open=True)
        super().__init__(task, disturbance_bound=d, **kwargs)

    def _loop_kwargs(self) -> dict[str, Any]:
        return {"plants": self._plants, "vertex_dists_only": True,
                "set_margins": (self.set_margin, self.set_beta_min)}  # fmt: skip


FILTERS: dict[str, type[SafetyFilter]] = {"threshold": ThresholdFilter, "predictive": PredictiveFilter,
                                          "robust": RobustFilter}  # fmt: skip
"""Safety filters by name."""


def make_filter(name: str, task: TaskSpec, **kwargs: Any) -> SafetyFilter:
    """The filter called ``name`` (:data:`FILTERS`) for ``task``; ``kwargs`` go to its constructor.

    Raises
    ------
    ValueError
        If ``name`` is not one of :data:`FILTERS` (the message lists them).
    """
    try:
        cls = FILTERS[name]
    except (KeyError, TypeError):
        raise ValueError(f"filter must be one of {sorted(FILTERS)}, got {name!r}") from None
    return cls(task, **kwargs)


# -- residual and filter together ----------------------------------------------------------------------
class Shield:
    """A residual and/or a safety filter between an agent and FunnelArm-v0: ``shield(obs, action)``.

    Order: the agent's action -> residual (if any) -> filter (if any) -> the environment.

    Parameters
    ----------
    task : TaskSpec
        ``env.unwrapped.task``.
    residual : str, optional
        Base policy of a :class:`ResidualLaw` (e.g. ``"funnel-lin"``); None: the agent acts directly.
    residual_bound : float
        r_max in N m.
    filter : str or SafetyFilter, optional
        ``"threshold"``, ``"predictive"`` or a built filter (checked against ``task``); None: no filter.
    substeps : int, optional
        The env's integrator steps per dt (for the filter's kernel).
    **filter_kwargs
        Arguments of the filter (``window``, ``margin``, ``backend``, ...).

    Attributes
    ----------
    action_space : gymnasium.spaces.Box
        The agent's action space: ``Box(-1, 1)`` with a residual, else the task's.
    """

    def __init__(
        self,
        task: TaskSpec,
        residual: str | None = None,
        residual_bound: float = DEFAULT_RESIDUAL_BOUND,
        filter: str | SafetyFilter | None = None,  # noqa: A002 - the CLI's name
        substeps: int | None = None,
        **filter_kwargs: Any,
    ) -> None:
        self.task = Policy.check_task(task)
        self.residual = None if residual is None else ResidualLaw(task, residual, residual_bound)
        if isinstance(filter, SafetyFilter):
            if filter_kwargs:
                raise ValueError(f"filter_kwargs {sorted(filter_kwargs)} given with a built filter")
            filter.check_env(task, substeps)
            self.filter: SafetyFilter | None = filter
        elif filter is None:
            if filter_kwargs:
                raise ValueError(f"filter_kwargs {sorted(filter_kwargs)} given without a filter")
            self.filter = None
        else:
            self.filter = make_filter(filter, task, substeps=substeps, **filter_kwargs)
        u_max = task.u_max
        hi = 1.0 if (self.residual is not None or task.normalize_action) else u_max
        self.action_space = spaces.Box(-hi, hi, shape=(1,), dtype=np.float64)

    def check_env(self, task: TaskSpec, substeps: int | None = None) -> None:
        """ValueError naming ``dt`` (or another field) if ``task`` is not this shield's task."""
        check_same_task(self.task, task, "shield")
        if self.filter is not None:
            self.filter.check_env(task, substeps)

    def reset(self, n_envs: int = 1) -> None:
        """Forget the residual base policy's episodes."""
        if self.residual is not None:
            self.residual.reset(n_envs)

    def __call__(
        self, obs: ArrayLike, action: ArrayLike, episode_start: ArrayLike | None = None
    ) -> tuple[NDArray, dict[str, NDArray]]:
        """The environment's actions, shape (N, 1) in the task's units, and the info arrays (module docstring)."""
        o = _obs_batch(obs)
        n = o.shape[0]
        info: dict[str, NDArray] = {}
        if self.residual is not None:
            r = self.residual(o, action, episode_start)
            u, u_agent = r["u"], r["u_agent"]
            info.update(u_base=r["u_base"], u_residual=r["u_residual"], residual_intervened=r["intervened"])
        else:
            a = _action_batch(action, n)
            u_agent = a * self.task.u_max if self.task.normalize_action else a
            u = np.clip(u_agent, -self.task.u_max, self.task.u_max)
        intervened = np.zeros(n, dtype=bool)
        if self.filter is not None:
            u, intervened, d = self.filter.certify_torque(o, u)
            _check_torques(u, self.filter.name)
            info.update(filter_intervened=intervened, filter_reason=d["reason"])
            if "verified" in d:
                info.update(filter_verified=d["verified"], filter_violation_time=d["violation_time"],
                            filter_fallback=d["fallback"])  # fmt: skip
        info["u_agent"] = u_agent
        info["u_applied"] = u
        info["intervened"] = (u != u_agent) | intervened
        return self.task.torque_to_action(u)[:, None], info
