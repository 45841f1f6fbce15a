"""Safety filters around controller (23): one batched interface, ``certify(obs, action) -> (action, intervened)``.

Each is built from the task the environment publishes (``env.unwrapped.task``); ``obs`` has shape (N, 17),
``action`` (N, 1) in the task's action units (as safe-control-gym's ``certify_action``). By name:
:data:`baselines.safety.registry.FILTERS`, :func:`~baselines.safety.registry.make_filter`.

* ``threshold`` (:class:`ThresholdFilter`) hands over to (23) whenever (23)'s own errors are large *now*:
  some ``phi_i |e_i| > ratio_bound`` (default 0.3) or ``cos(beta) - 2/3 < beta_bound`` (default 0.1).
  Cheap, but not safe against an arbitrary agent: the agent can push the unstable internal
  dynamics into states from which (23) cannot recover before the threshold notices.
* ``predictive`` (:class:`PredictiveFilter`) accepts the agent's torque for the next control step only if,
  on the **nominal** model, (23) started from the state that torque leads to keeps every funnel and B over
  the look-ahead window (default: until the end of the episode); otherwise it applies (23)'s torque, or,
  where (23)'s torque fails the check too, the best torque of a one-step search with (23) as the base
  policy. The prediction and what it knows: :mod:`baselines.safety.lookahead`.
* ``robust`` (:class:`RobustFilter`) runs the predictive check on every model of the task's published
  uncertainty set (the nominal plant, and the vertices of its parameter box with the constant
  disturbances +-D), in one batch; a torque passes only if, for one of its backups (:data:`BACKUPS`: (23),
  then (23) at higher gains), every model keeps the output funnel and B. ``robust-single``
  (:class:`SingleBackupRobustFilter`) has the one backup (23).

What a filter reports per step (``filter_reason``, ``filter_verified``, ...): :mod:`baselines.safety.shield`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from baselines.base import Policy
from baselines.safety._checks import action_batch, check_same_task, check_torques, obs_batch
from baselines.safety.lookahead import REASONS, NominalLoop
from funnel_env.env import OBS_INDEX, TaskSpec

__all__ = [
    "DEFAULT_SEARCH",
    "MAX_SEARCH",
    "DEFAULT_SEARCH_WITHIN",
    "SafetyFilter",
    "ThresholdFilter",
    "PredictiveFilter",
    "RobustFilter",
    "SingleBackupRobustFilter",
    "BACKUPS",
    "DEFAULT_BACKUPS",
    "DEFAULT_BACKUP_MARGINS",
    "check_backups",
    "backup_policy",
    "funnel_lin_tight",
    "check_same_task",
]

DEFAULT_SEARCH = 21
"""Grid torques the predictive filter tries where (23)'s own torque fails the look-ahead."""

DEFAULT_SEARCH_WITHIN = 30
"""The predictive filter searches only where (23)'s own predicted violation is at most this many steps ahead."""

MAX_SEARCH = 1001
"""Largest search grid of the predictive filter (steps of 0.01 N m at u_max = 5)."""

_T, _Y0, _YF = OBS_INDEX["t"], OBS_INDEX["ref_y0"], OBS_INDEX["ref_yf"]
_X = slice(OBS_INDEX["alpha"], OBS_INDEX["beta_dot"] + 1)
_REASONS = np.array(REASONS, dtype=object)


class SafetyFilter(ABC):
    """A batched safety filter around controller (23): ``certify(obs, action) -> (action, intervened)``.

    Parameters
    ----------
    task : TaskSpec
        ``env.unwrapped.task``; the filter's kernel is built for its ``dt`` (and horizon, u_max).
    substeps : int, optional
        Integrator steps per control period (the env's ``substeps``; default ``ceil(dt / 0.01)``).
    backend : {"auto", "numba", "numpy"}
        Of the kernel (:mod:`baselines.safety.lookahead`).
    **loop_kwargs
        ``margin``, ``beta_min``, ``disturbance_bound``, ``gain_cap`` of
        :class:`~baselines.safety.lookahead.NominalLoop`.
    """

    name = "filter"

    def __init__(self, task: TaskSpec, substeps: int | None = None, backend: str = "auto", **loop_kwargs: Any) -> None:
        self.task = Policy.check_task(task)
        self.loop = NominalLoop(task, substeps=substeps, backend=backend, **loop_kwargs, **self._loop_kwargs())
        self.dt = self.loop.dt
        self.substeps = self.loop.substeps
        self.last: dict[str, NDArray] = {}

    def _loop_kwargs(self) -> dict[str, Any]:
        """Extra arguments of the kernel (:class:`~baselines.safety.lookahead.NominalLoop`) a subclass adds."""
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
        o = obs_batch(obs)
        shape = np.shape(action)
        a = action_batch(action, o.shape[0])
        u = a * self.task.u_max if self.task.normalize_action else a
        u_out, intervened, details = self.certify_torque(o, u)
        check_torques(u_out, self.name)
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

    def __init__(
        self,
        task: TaskSpec,
        ratio_bound: float = 0.3,
        beta_bound: float = 0.1,
        substeps: int | None = None,
        backend: str = "auto",
    ) -> None:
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
        for c, bad in (
            (3, ~(R[:, 2] <= self.ratio_bound)),
            (2, ~(R[:, 1] <= self.ratio_bound)),
            (1, ~(R[:, 0] <= self.ratio_bound)),
            (5, ~(R[:, 4] >= self.beta_bound)),
        ):
            code[bad] = c
        hand_over = code != 0
        u_in = np.clip(u, -self.task.u_max, self.task.u_max)
        out = np.where(hand_over, u23, u_in)
        return out, hand_over, {"u_in": u_in, "u": out, "u23": u23, "code": code, "reason": _REASONS[code], "ratios": R}


class PredictiveFilter(SafetyFilter):
    """Accept the agent's torque only if (23), started from the state it leads to, keeps every funnel (nominal model).

    See :mod:`baselines.safety.lookahead` for the check, what the prediction knows and how the disturbance is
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
        if search_within is not None and (
            isinstance(search_within, bool) or not isinstance(search_within, (int, np.integer)) or search_within < 0
        ):
            raise ValueError(f"search_within must be None (always) or an integer >= 0 (steps), got {search_within!r}")
        self.search_within = None if search_within is None else int(search_within)
        if window is not None and (isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 0):
            raise ValueError(f"window must be None (until the horizon) or an integer >= 0 (steps), got {window!r}")
        if (
            isinstance(search, bool)
            or not isinstance(search, (int, np.integer))
            or search < 0
            or search == 1
            or search > MAX_SEARCH
        ):
            raise ValueError(
                f"search must be 0 (no search) or an integer in [2, {MAX_SEARCH}] (grid torques), got {search!r}"
            )
        self.window = None if window is None else int(window)
        self.search = int(search)
        self.exit_counts: dict[str, int] = {"rows": 0, "searched": 0, "search_known": 0}
        self.verify_fallback = bool(verify_fallback) or self.search > 0
        super().__init__(
            task,
            substeps=substeps,
            backend=backend,
            margin=margin,
            beta_min=beta_min,
            disturbance_bound=disturbance_bound,
        )

    def check(self, obs: ArrayLike, u: ArrayLike) -> Any:
        """The look-ahead verdict on the torques ``u`` (N m, clipped to u_max) at ``obs``: a ``LookaheadResult``."""
        o = obs_batch(obs)
        return self._check(o, np.clip(action_batch(u, o.shape[0], "u"), -self.task.u_max, self.task.u_max))

    def _check(self, o: NDArray, uu: NDArray) -> Any:
        """:meth:`check` on a validated batch ``o`` (N, 17) and clipped torques ``uu`` (N,)."""
        loop = self.loop
        k = loop.step_index(o[:, _T])
        return loop.lookahead(k, o[:, _X], uu, o[:, _Y0], o[:, _YF], loop.windows(k, self.window), self.verify_fallback)

    def search_torques(
        self, obs: NDArray, u23: NDArray, known: tuple[NDArray, NDArray] | None = None
    ) -> tuple[NDArray, NDArray]:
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
            out[need], verified[need] = self.search_torques(
                obs[need], r.u23[need], (r.k_fail_fallback[need], r.model_fallback[need])
            )
            fallback[need] = "search"
        counts = self.exit_counts
        counts["rows"] += obs.shape[0]
        if self.search:
            counts["searched"] += need.size
            counts["search_known"] += int((r.model_fallback[need] >= 0).sum())
        t_fail = np.where(r.k_fail >= 0, r.k_fail * self.dt, np.nan)
        return (
            out,
            rejected,
            {
                "u_in": u_in,
                "u": out,
                "u23": r.u23,
                "code": r.code,
                "reason": _REASONS[r.code],
                "verified": verified,
                "violation_time": t_fail,
                "code_fallback": r.code_fallback,
                "ratios": r.ratios,
                "fallback": fallback,
            },
        )

    @property
    def grid(self) -> NDArray:
        """The search's grid torques, N m (empty when ``search = 0``)."""
        return np.linspace(-self.task.u_max, self.task.u_max, self.search)


BACKUPS: dict[str, float] = {"funnel-lin": 1.0, "funnel-lin-tight": 0.25}
"""The robust filter's backups by name: controller (23) with the width of its ``e1`` funnel (``1 / phi1``) times
this factor (``funnel-lin`` is (23) itself; ``funnel-lin-tight`` has a quarter of the width, so higher gains on e1:
it keeps the heavy, soft corner of the ``mismatch`` box, where (23) leaves B)."""

DEFAULT_BACKUPS: tuple[str, ...] = ("funnel-lin", "funnel-lin-tight")
"""The backups of the ``robust`` filter, in the order they are tried."""

DEFAULT_BACKUP_MARGINS: tuple[float, float] = (0.9, 0.05)
"""The bounds the further backups are held to on the set's models other than the nominal one: the output funnel
ratio ``< 0.9`` and ``cos(beta) - 2/3 > 0.05`` (cushions against what the set's constant disturbances and
vertices do not bound; without them, 1 and 0, the second backup accepted torques after which time-varying
disturbances on ``random`` led out of B)."""


def backup_policy(name: str, task: TaskSpec) -> Policy:
    """The backup ``name`` of :data:`BACKUPS` as a policy for ``task`` (:class:`~baselines.policies.FunnelLinPolicy`
    with that e1 funnel), e.g. to run it alone."""
    from baselines.policies import FunnelLinPolicy

    if name not in BACKUPS:
        raise ValueError(f"backup must be one of {sorted(BACKUPS)}, got {name!r}")
    return FunnelLinPolicy(task, e1_funnel_scale=BACKUPS[name])


def funnel_lin_tight(task: TaskSpec) -> Policy:
    """The backup ``funnel-lin-tight`` alone, as a policy (``--adversaries
    baselines.safety.filters:funnel_lin_tight`` of ``funnel-arm attack``)."""
    return backup_policy("funnel-lin-tight", task)


def check_backups(backups: Any) -> tuple[str, ...]:
    """``backups`` as a tuple of distinct names of :data:`BACKUPS` beginning with ``"funnel-lin"``; else ValueError."""
    ok = isinstance(backups, (tuple, list)) and len(backups) > 0 and all(isinstance(b, str) for b in backups)
    if not ok or backups[0] != "funnel-lin" or len(set(backups)) != len(backups) or not set(backups) <= set(BACKUPS):
        raise ValueError(
            f"backups must be a sequence of distinct names of {sorted(BACKUPS)} beginning with 'funnel-lin' "
            f"(controller (23), the search's base), got {backups!r}"
        )
    return tuple(backups)


class RobustFilter(PredictiveFilter):
    """The predictive filter checked on every model of the task's published uncertainty set, with several backups.

    A torque is accepted if, for at least one backup of ``backups`` (:data:`BACKUPS`, tried in order; the first is
    (23)), the look-ahead of :class:`PredictiveFilter` with that backup acting after the torque passes for
    **each** of the models (:attr:`~baselines.safety.lookahead.NominalLoop.models`): the nominal plant with d =
    0, and every vertex plant of the parameter box of ``task.uncertainty``
    (:class:`~funnel_env.scenarios.UncertaintySet`: ``2**3`` corners of m, c, d in ``mismatch``, the nominal
    plant elsewhere) with the constant disturbances ``+D`` and ``-D``, ``D = task.uncertainty.disturbance_bound``.
    Each backup's check is the full check to the horizon. Per row the backup that certified the row's last
    torque is tried first, then the others in order, each only on the rows the earlier ones rejected (which
    backup certifies does not change whether the torque is accepted). On the nominal model (23) (the first
    backup) is also held to its own funnels of e0, e1, e2; the further backups only to the output funnel and B
    (with ``margin``, ``beta_min``). Of a further backup only whether it passes is used, so its look-ahead checks
    the nominal model last (``nominal_last`` of :class:`~baselines.safety.lookahead.NominalLoop`: where it
    rejects, a model of the set is the one that fails far more often, and is found sooner).

    Where no backup certifies the agent's torque, the filter applies a backup's own torque at the current
    observation: first that of the backup that certified the row's last accepted or applied torque (the
    first backup at an episode's start, ``t = 0``), then the others in order, the first whose own torque
    passes its check. Where none passes, the last certifying backup's own torque is applied unverified, or,
    where (23)'s predicted violation is within ``search_within`` steps, the search of :class:`PredictiveFilter`
    chooses as with one backup: the search's candidates (held for one step, then (23)) must pass every model; where
    none does (some model of the set cannot be kept from this state by any torque followed by (23)), it
    takes, with ``nominal_fallback`` (the default), the pick of the predictive filter's search on the
    nominal model alone (the same ``margin``, ``beta_min``, grid), and only where none passes even that,
    the candidate whose violation on the set comes latest; the step stays unverified either way.
    ``exit_counts["nominal_fallback"]`` counts those rows.

    The details (:attr:`last`) add ``backup``: per row the name of the backup that certified the applied
    torque (the agent's, or a backup's own), ``"funnel-lin"`` where (23) or the search was applied.
    :attr:`exit_counts` adds ``further_rows`` (rows whose first backup rejected the agent's torque, so that a
    further backup was simulated) and, per backup name, ``certified:NAME`` (agent's torques it certified) and
    ``applied:NAME`` (rows where its own torque, or for ``funnel-lin`` the search's pick, was applied, verified).

    With ``backups=("funnel-lin",)`` (the ``robust-single`` filter) the decisions are those of one backup,
    (23), bit for bit.

    What it guarantees: for every model of that finite set, the backup named in ``backup`` from the state
    the applied torque leads to keeps the output funnel ratio below ``margin`` (on the vertex models
    ``set_margin``, for the further backups ``backup_margin``) and ``cos(beta) - 2/3`` above ``beta_min``
    (``set_beta_min``, ``backup_beta_min``) at every sample to the
    horizon (up to the integrator's accuracy), whenever ``filter_verified`` is True. It does not bound
    interior plants or time-varying disturbances |d(t)| <= D exactly (the trajectory is not monotone in
    them); that they are kept too is measured (``funnel-arm attack``). Delay, sensor noise, actuator lag
    are outside the set.

    Parameters
    ----------
    task : TaskSpec
    disturbance_bound : float, optional
        ``D`` in N m; default ``task.uncertainty.disturbance_bound``.
    set_margin, set_beta_min : float
        The bounds checked on the models of the set other than the nominal one: the output funnel ratio
        ``< set_margin`` (in (0, 1], default 1) and ``cos(beta) - 2/3 > set_beta_min`` (in [0, 1/3), default 0).
    nominal_fallback : bool
        Where no search candidate passes every model, take the nominal-model search's pick (default True;
        False: the candidate with the latest violation on the set).
    backups : sequence of str, optional
        Names of :data:`BACKUPS`, distinct, the first ``"funnel-lin"``; default :attr:`default_backups`
        (:data:`DEFAULT_BACKUPS`).
    backup_margin, backup_beta_min : float
        The bounds of the further backups' check on the models other than the nominal one (the output funnel
        ratio, in (0, 1], and the cushion of B, in [0, 1/3)); default :data:`DEFAULT_BACKUP_MARGINS`.
    **kwargs
        As :class:`PredictiveFilter` (``window``, ``margin``, ``beta_min``, ``search``, ...).
    """

    name = "robust"
    default_backups: tuple[str, ...] = DEFAULT_BACKUPS

    def __init__(
        self,
        task: TaskSpec,
        disturbance_bound: float | None = None,
        set_margin: float = 1.0,
        set_beta_min: float = 0.0,
        nominal_fallback: bool = True,
        backups: Any = None,
        backup_margin: float = DEFAULT_BACKUP_MARGINS[0],
        backup_beta_min: float = DEFAULT_BACKUP_MARGINS[1],
        **kwargs: Any,
    ) -> None:
        from baselines.safety.lookahead import _in_range

        Policy.check_task(task)
        self.backups = check_backups(self.default_backups if backups is None else backups)
        self.backup_margin = _in_range("backup_margin", backup_margin, 0.0, 1.0, lo_open=True)
        self.backup_beta_min = _in_range("backup_beta_min", backup_beta_min, 0.0, 1.0 / 3.0, hi_open=True)
        self.uncertainty = task.uncertainty
        d = self.uncertainty.disturbance_bound if disturbance_bound is None else disturbance_bound
        self._plants = self.uncertainty.vertices(task.params)
        self.set_margin = _in_range("set_margin", set_margin, 0.0, 1.0, lo_open=True)
        self.set_beta_min = _in_range("set_beta_min", set_beta_min, 0.0, 1.0 / 3.0, hi_open=True)
        if not isinstance(nominal_fallback, (bool, np.bool_)):
            raise ValueError(f"nominal_fallback must be True or False, got {nominal_fallback!r}")
        self.nominal_fallback = bool(nominal_fallback)
        super().__init__(task, disturbance_bound=d, **kwargs)
        self.exit_counts["nominal_fallback"] = 0
        self.exit_counts["further_rows"] = 0
        for b in self.backups:
            self.exit_counts[f"certified:{b}"] = 0
            self.exit_counts[f"applied:{b}"] = 0
        loop = self.loop
        self.backup_loops = [loop] + [
            NominalLoop(
                task,
                substeps=self.substeps,
                margin=loop.margin,
                beta_min=loop.beta_min,
                disturbance_bound=loop.disturbance_bound,
                backend=loop.backend,
                lockstep=loop.lockstep,
                threads=loop.threads,
                e1_funnel_scale=BACKUPS[b],
                internal=False,
                plants=self._plants,
                vertex_dists_only=True,
                set_margins=(self.backup_margin, self.backup_beta_min),
                nominal_last=True,
            )
            for b in self.backups[1:]
        ]
        """One look-ahead per backup (the first is :attr:`loop`), the same models."""
        self._names = np.array(self.backups, dtype=object)
        self._last_backup = np.zeros(0, np.int64)  # per row: the backup that certified its last torque
        # the predictive filter on the nominal model alone, with this filter's margins, grid and window
        self._nominal = PredictiveFilter(task, **kwargs) if self.nominal_fallback and self.search else None

    def search_torques(
        self, obs: NDArray, u23: NDArray, known: tuple[NDArray, NDArray] | None = None
    ) -> tuple[NDArray, NDArray]:
        """:meth:`PredictiveFilter.search_torques` on every model; where none passes, the nominal model's pick.

        ``verified`` is that of the search on every model (a pick on the nominal model alone is not verified).
        """
        u, ok = super().search_torques(obs, u23, known)
        failed = np.flatnonzero(~ok)
        if self._nominal is not None and failed.size:
            u_nom, ok_nom = self._nominal.search_torques(obs[failed], u23[failed])
            take = failed[ok_nom]
            u[take] = u_nom[ok_nom]
            self.exit_counts["nominal_fallback"] += int(take.size)
        return u, ok

    def _lookahead(self, b: int, rows: NDArray, u: NDArray, verify: bool, at: tuple[NDArray, ...]) -> Any:
        """Backup ``b``'s look-ahead of the torques ``u`` on the rows ``rows`` (``at``: k, x, y0, yf, windows)."""
        lb = self.backup_loops[b]
        lb.threads, lb.lockstep = self.loop.threads, self.loop.lockstep  # as the first (a benchmark may set them)
        k, x, y0, yf, win = at
        return lb.lookahead(k[rows], x[rows], u, y0[rows], yf[rows], win[rows], verify)

    def certify_torque(self, obs: NDArray, u: NDArray) -> tuple[NDArray, NDArray, dict[str, NDArray]]:
        """See :meth:`SafetyFilter.certify_torque` and the class docstring (the backups in order).

        The agent's torque is checked with the row's last certifying backup first, then the others in the
        family's order, each only on the rows the earlier ones rejected (which backup certifies does not change
        whether the torque is accepted). The backups' own torques are checked only on the rows where none
        certified the agent's. With one backup: (23)'s own torque is checked in the same kernel call as the
        agent's, as by :class:`PredictiveFilter` (the same decisions, bit for bit).
        """
        u_in = np.clip(u, -self.task.u_max, self.task.u_max)
        n, nb = obs.shape[0], len(self.backups)
        k = self.loop.step_index(obs[:, _T])
        at = (k, obs[:, _X], obs[:, _Y0], obs[:, _YF], self.loop.windows(k, self.window))
        if self._last_backup.shape[0] != n:
            self._last_backup = np.zeros(n, np.int64)
        last = self._last_backup
        last[k == 0] = 0  # an episode's start
        counts = self.exit_counts
        own_u = np.empty((nb, n))  # each backup's own torque at the current observation
        u23, ratios = np.empty(n), np.empty((n, 5))  # (23)'s torque and ratios (backup 1's look-ahead)
        code1, kf1 = np.zeros(n, np.int64), np.full(n, -1, np.int64)  # backup 1's verdict on the agent's torque
        code_fb, kf_fb, model_fb = np.zeros(n, np.int64), np.full(n, -1, np.int64), np.full(n, -1, np.int64)
        first = last.copy() if nb > 1 else np.zeros(n, np.int64)
        order = [first] + [np.full(n, b) for b in range(nb)]  # per row: its last certifying backup, then the family
        tried = np.zeros((nb, n), bool)
        cert = np.full(n, -1)  # the backup that certified the agent's torque
        pending = np.arange(n)
        for p, pos in enumerate(order):  # the agent's torque, each backup on the rows the earlier ones rejected
            for b in range(nb):
                sel = pending[(pos[pending] == b) & ~tried[b, pending]]
                if not sel.size:
                    continue
                tried[b, sel] = True
                # with one backup, (23)'s own torque in the same call where the agent's fails (PredictiveFilter)
                rb = self._lookahead(b, sel, u_in[sel], b == 0 and nb == 1 and self.verify_fallback, at)
                own_u[b, sel] = rb.u23
                if b == 0:
                    u23[sel], ratios[sel], code1[sel], kf1[sel] = rb.u23, rb.ratios, rb.code, rb.k_fail
                    code_fb[sel], kf_fb[sel], model_fb[sel] = rb.code_fallback, rb.k_fail_fallback, rb.model_fallback
                cert[sel[rb.code == 0]] = b
            pending = pending[cert[pending] < 0]
            if p == 0 and nb > 1:
                counts["further_rows"] += int(pending.size)
            if not pending.size:
                break
        miss = np.flatnonzero(~tried[0])  # accepted by a further backup: (23)'s torque and ratios (no simulation)
        if miss.size:
            u23[miss], ratios[miss] = self.loop.law(at[0][miss], at[1][miss], at[2][miss], at[3][miss])
        rejected = cert < 0
        out = np.where(rejected, u23, u_in)
        verified = ~rejected
        fallback = np.where(rejected, "funnel-lin", "none").astype(object)
        used = np.where(rejected, 0, cert)  # the backup whose plan the applied torque follows
        if nb == 1:
            verified |= (code_fb == 0) if self.verify_fallback else False  # 0 also where not run
        else:  # the backups' own torques where none certified the agent's: the last certifying one first
            left = np.flatnonzero(rejected)
            checked = np.zeros((nb, n), bool)
            for pos in order:
                if not left.size:
                    break
                for b in range(nb):
                    sel = left[(pos[left] == b) & ~checked[b, left]]
                    if not sel.size:
                        continue
                    checked[b, sel] = True
                    rb = self._lookahead(b, sel, own_u[b, sel], True, at)  # its own torque: fallback = its verdict
                    if b == 0:
                        code_fb[sel], kf_fb[sel], model_fb[sel] = rb.code, rb.k_fail, rb.model_fallback
                    ok = sel[rb.code == 0]
                    out[ok], verified[ok], used[ok], fallback[ok] = own_u[b, ok], True, b, self._names[b]
                left = left[~verified[left]]
        need = rejected & ~verified
        if nb > 1:  # nothing verified: the last certifying backup's own torque (unless the search below picks)
            none = np.flatnonzero(need & (first != 0))
            out[none], used[none], fallback[none] = own_u[first[none], none], first[none], self._names[first[none]]
        if self.search_within is not None:  # search only where (23)'s predicted violation is near
            need &= kf_fb - k <= self.search_within
        rows = np.flatnonzero(need)
        if self.search and rows.size:
            out[rows], verified[rows] = self.search_torques(obs[rows], u23[rows], (kf_fb[rows], model_fb[rows]))
            fallback[rows] = "search"
            used[rows] = 0
        counts["rows"] += n
        if self.search:
            counts["searched"] += rows.size
            counts["search_known"] += int((model_fb[rows] >= 0).sum())
        for b, name in enumerate(self.backups):
            counts[f"certified:{name}"] += int((cert == b).sum())
            counts[f"applied:{name}"] += int((rejected & verified & (used == b)).sum())
        last[verified] = used[verified]
        code = np.where(rejected, code1, 0)
        t_fail = np.where(rejected & (kf1 >= 0), kf1 * self.dt, np.nan)
        return (
            out,
            rejected,
            {
                "u_in": u_in,
                "u": out,
                "u23": u23,
                "code": code,
                "reason": _REASONS[code],
                "verified": verified,
                "violation_time": t_fail,
                "code_fallback": code_fb,
                "ratios": ratios,
                "fallback": fallback,
                "backup": self._names[used],
            },
        )

    def _loop_kwargs(self) -> dict[str, Any]:
        return {"plants": self._plants, "vertex_dists_only": True, "set_margins": (self.set_margin, self.set_beta_min)}


class SingleBackupRobustFilter(RobustFilter):
    """:class:`RobustFilter` with one backup, (23) (``backups=("funnel-lin",)``): the robust filter of one backup."""

    name = "robust-single"
    default_backups = ("funnel-lin",)
