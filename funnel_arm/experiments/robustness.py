"""Robustness sweep: every policy against sensor noise, delay, actuator lag, torque noise, plant mismatch,
disturbance strength and control period, one criterion at a time.

``funnel-arm robustness --out DIR`` runs, for every policy (default: the scripted policies of
:data:`baselines.POLICIES` and the shipped agents in ``train/agents/``), every criterion of
:data:`CRITERIA` at each of its levels with the other criteria at their nominal values, on the held-out
seeds ``COMPARE_SEED_BASE + i`` of the base scenario (default ``random``). Each (policy, criterion,
level) is one job: its seeds run as one batch in the vector env, built with the level's imperfections
(``imperfections=``, :class:`funnel_env.imperfections.Imperfections`) or control period (``dt``). The jobs
run in local worker processes or on a Ray cluster (:mod:`funnel_arm.experiments.executor`); the results do not depend on
which.

A level *passes* if more than half of its episodes succeed (the double_pendulum leaderboard's rule); a
policy's score on a criterion is the fraction of its levels that pass, and its score is the mean over the
criteria. A 2-D map per policy shows the success rate over (mismatch scale of m, c and d together) x
(disturbance strength).

Outputs (written into ``OUT.partial`` beside ``--out`` and moved into place when every job has succeeded;
``--out`` is checked, and locked against a second writer, before any job runs):
``robustness.csv`` (:data:`CSV_COLUMNS`), ``scores.csv`` (``policy,score`` and one column per criterion),
``breaking.csv`` (:data:`BREAKING_COLUMNS`: where each policy first fails on each criterion),
``map.csv`` (:data:`MAP_COLUMNS`), ``criterion_<name>.png`` (success rate against the level, a line per
policy), ``criteria.png`` (all of them in one figure), ``map_<policy>.png`` and ``maps.png``.

A job that fails (or a Ray cluster that is lost, or Ctrl-C) never replaces an earlier complete ``--out``:
the results of the finished jobs are written into ``OUT.partial`` instead, beside a cache of every
finished job (``OUT.partial/jobs/``, keyed by the job's policy, agent file contents, environment, seeds,
scenario and horizon, and by the code that runs it: :func:`~funnel_arm.experiments.executor.code_digest`), and
running the same command again runs only the jobs that are missing. A cache entry whose values are out of
range (a damaged file) is run again.
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from funnel_env.checks import check_int, check_positive
from funnel_env.errors import PARAM, ParamError
from funnel_env.imperfections import MAX_INPUT_DELAY
from funnel_env.numerics import NUMERICS_FILE
from runner.files import StagedDir, write_csv, write_json
from runner.rollout import policy_reference
from runner.seeds import COMPARE_SEED_BASE

__all__ = [
    "CSV_COLUMNS",
    "MAP_COLUMNS",
    "CRITERIA",
    "Criterion",
    "QUICK",
    "MAP_SCALES",
    "MAP_DISTURBANCES",
    "default_policies",
    "check_policies",
    "parse_levels",
    "build_jobs",
    "run_cell",
    "scores",
    "breaking_points",
    "BREAKING_COLUMNS",
    "RobustnessConfig",
    "run_robustness",
]

CSV_COLUMNS = (
    "policy",
    "criterion",
    "level",
    "value",
    "episodes",
    "success_rate",
    "rms_error",
    "violation_fraction",
    "beta_exit_fraction",
    "max_abs_u",
    "tv_per_s",
    "cpu_us_median",
    "cpu_us_p99",
)
"""Columns of ``robustness.csv``. ``level`` is the level's index (0, 1, ...), ``value`` its physical value
in the criterion's unit; the metrics are means over the level's episodes (``beta_exit_fraction``: the
fraction of episodes in which beta left B; ``max_abs_u``: the mean of the episodes' largest |u|;
``tv_per_s``: the mean total variation of the torque per second, N m/s). ``cpu_us_median`` and
``cpu_us_p99`` are the policy's CPU time per control step and environment over the level's episodes, in µs
(:data:`funnel_env.metrics.TIMING_COLUMNS`; measured when the job ran, so a resumed sweep keeps those of its
finished jobs)."""

BREAKING_COLUMNS = ("policy", "criterion", "nominal_success_rate", "fails_below", "fails_above")
"""Columns of ``breaking.csv``: the first level below and above the nominal value (moving away from it) at
which the success rate is 0.5 or less (empty: none in the range)."""

MAP_COLUMNS = (
    "policy",
    "mismatch_scale",
    "disturbance_scale",
    "episodes",
    "success_rate",
    "rms_error",
    "cpu_us_median",
    "cpu_us_p99",
)
"""Columns of ``map.csv`` (the CPU times as in :data:`CSV_COLUMNS`)."""

_SUMMARY_KEYS = CSV_COLUMNS[CSV_COLUMNS.index("episodes") :]
"""What a job reports for its level: the metric columns of :data:`CSV_COLUMNS`."""

RATE_SCALE = 10.0
"""Measurement noise: sigma of the measured rates (rad/s) = RATE_SCALE x sigma of the angles (rad)."""

PLANT_FIELDS = ("m", "c", "d", "l")

MAX_SEEDS = 10_000
"""Upper bound of ``--seeds`` (episodes per level; they run as one batch in one worker)."""
MAX_STEPS = 100_000
"""Upper bound of the steps of one episode (horizon / dt) for the ``dt`` criterion and ``--dt``/``--horizon``."""
ROBUSTNESS_OUTPUTS = ("robustness.csv", "scores.csv", "breaking.csv", "map.csv", "*.png", NUMERICS_FILE)
"""What ``funnel-arm robustness --out DIR`` writes."""
CACHE = "jobs"
"""The job cache's directory inside ``OUT.partial``."""


def _finite(name: str, v: float) -> float:
    v = float(v)
    if not math.isfinite(v):
        raise ParamError("levels", f"{{param}}: {name} levels must be finite, got {v!r}")
    return v


def _nonneg(name: str, v: float) -> float:
    v = _finite(name, v)
    if v < 0:
        raise ParamError("levels", f"{{param}}: {name} levels must be >= 0, got {v!r}")
    return v


def _positive(name: str, v: float) -> float:
    v = _finite(name, v)
    if v <= 0:
        raise ParamError("levels", f"{{param}}: {name} levels must be > 0, got {v!r}")
    return v


def _delay(name: str, v: float) -> float:
    v = _nonneg(name, v)
    if v != int(v):
        raise ParamError("levels", f"{{param}}: {name} levels are whole control periods (integers >= 0), got {v!r}")
    if v > MAX_INPUT_DELAY:
        raise ParamError(
            "levels", f"{{param}}: {name} levels must lie in [0, {MAX_INPUT_DELAY}] control periods, got {v!r}"
        )
    return float(int(v))


def _gain(name: str, v: float) -> float:
    v = _finite(name, v)
    if not 0.0 < v <= 2.0:
        raise ParamError("levels", f"{{param}}: {name} levels (the actuator response k) must lie in (0, 2], got {v!r}")
    return v


@dataclass(frozen=True)
class Criterion:
    """One robustness criterion.

    Attributes
    ----------
    name : str
        As in ``--criteria`` and the CSVs.
    label : str
        Axis label with the unit.
    levels : tuple of float
        The default levels (physical values, increasing).
    nominal : float
        The value with no imperfection (the level at which every criterion equals the base scenario).
    meaning : str
        One line: what a level does to the episode.
    check : callable
        ``check(name, value) -> value``; raises ``ValueError`` naming ``--levels``.
    to_env : callable
        ``to_env(value) -> dict`` of environment keyword arguments (``{}`` at the nominal value).
    xscale : str
        ``"linear"``, ``"log"`` or ``"symlog"`` for the plot.
    """

    name: str
    label: str
    levels: tuple[float, ...]
    nominal: float
    meaning: str
    check: Callable[[str, float], float]
    to_env: Callable[[float], dict[str, Any]]
    xscale: str = "linear"

    def env_kwargs(self, value: float) -> dict[str, Any]:
        """Environment keyword arguments of ``value`` (none at the nominal value: the base scenario bit for bit)."""
        value = self.check(self.name, value)
        return {} if value == self.nominal else self.to_env(value)


def _imp(**fields: Any) -> dict[str, Any]:
    return {"imperfections": fields}


def _mismatch(p: str) -> Criterion:
    what = {"m": "link mass m", "c": "spring constant c", "d": "damping d", "l": "link length l"}[p]
    return Criterion(
        f"mismatch_{p}",
        f"true {p} / nominal {p}",
        (0.25, 0.33, 0.5, 0.67, 0.8, 1.0, 1.25, 1.5, 2.0, 3.0, 4.0),
        1.0,
        f"the plant's {what} is the nominal value times the level; the task (and every model-based "
        "controller) keeps the nominal model",
        _positive,
        lambda v, p=p: _imp(plant_scale={p: v}),
        "log",
    )


CRITERIA: dict[str, Criterion] = {
    c.name: c
    for c in (
        Criterion(
            "obs_noise",
            f"measurement noise σ (rad; rates {RATE_SCALE:g} σ rad/s)",
            (0.0, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.2),
            0.0,
            f"Gaussian noise on the measured α and β (σ rad) and on α̇ and β̇ ({RATE_SCALE:g} σ rad/s), drawn "
            "afresh for every observation; every derived observation entry uses the noisy measurement",
            _nonneg,
            lambda v: _imp(obs_noise_std=(v, v, RATE_SCALE * v, RATE_SCALE * v)),
            "symlog",
        ),
        Criterion(
            "delay",
            "input delay k (control periods = 10 k ms at dt 0.01 s)",
            (0.0, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 10.0, 12.0, 15.0, 20.0, 25.0, 30.0),
            0.0,
            "the torque applied over step n is the command of step n - k (zero before the first command)",
            _delay,
            lambda v: _imp(input_delay=int(v)),
        ),
        Criterion(
            "actuator",
            "actuator response k (1 = ideal)",
            (0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 1.5, 1.75, 1.9, 1.95, 2.0),
            1.0,
            "first-order actuator: u_applied = u_prev + k (u_cmd - u_prev); k < 1 lags, k > 1 overshoots",
            _gain,
            lambda v: _imp(actuator_gain=v),
        ),
        Criterion(
            "torque_noise",
            "torque noise σ (N m)",
            (0.0, 0.5, 1.0, 2.0, 3.0, 5.0, 7.5, 10.0, 15.0, 20.0, 30.0),
            0.0,
            "Gaussian noise (σ N m) added to the applied torque of every step, after the actuator",
            _nonneg,
            lambda v: _imp(torque_noise_std=v),
        ),
        *(_mismatch(p) for p in PLANT_FIELDS),
        Criterion(
            "disturbance",
            "disturbance strength (x the scenario's d(t))",
            (0.0, 1.0, 2.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 40.0, 50.0, 70.0),
            1.0,
            "the scenario's disturbance torque d(t) multiplied by the level",
            _nonneg,
            lambda v: _imp(disturbance_scale=v),
        ),
        Criterion(
            "dt",
            "control period dt (s)",
            (0.001, 0.002, 0.003, 0.004, 0.005, 0.0075, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15),
            0.01,
            "the control period (zero-order hold); scripted policies are built for the task's dt, the agents "
            "were trained at 0.01 s and see the other periods unchanged",
            _positive,
            lambda v: {"dt": v},
            "log",
        ),
    )
}
"""The criteria by name, in report order."""

MAP_SCALES = (0.25, 0.5, 1.0, 2.0, 3.0, 4.0, 6.0)
"""Default mismatch scales of the 2-D map (m, c and d of the plant multiplied together)."""
MAP_DISTURBANCES = (0.0, 1.0, 5.0, 10.0, 20.0, 30.0, 40.0)
"""Default disturbance strengths of the 2-D map."""


@dataclass(frozen=True)
class Preset:
    """Levels per criterion (None: all), seeds per level and the map's grid."""

    levels: int | None
    seeds: int
    map_scales: tuple[float, ...]
    map_disturbances: tuple[float, ...]


DEFAULT = Preset(None, 20, MAP_SCALES, MAP_DISTURBANCES)
QUICK = Preset(4, 8, (0.5, 1.0, 4.0), (0.0, 10.0, 40.0))
"""``--quick``: 4 levels per criterion, 8 seeds, a 3 x 3 map."""


# -- policies ------------------------------------------------------------------------------------------
DEFAULT_MPCS = ("mpc",)
"""The MPCs among the default policies (the funnel MPC, of about the same cost, only when named)."""


def default_policies() -> list[str]:
    """Every scripted policy but the funnel MPC, then every shipped agent and distilled network."""
    from baselines import POLICIES, SLOW_POLICIES
    from runner.agents import AGENTS_DIR, shipped_agents
    from runner.netpolicy import shipped_nets

    scripted = [n for n in POLICIES if n not in SLOW_POLICIES or n in DEFAULT_MPCS]
    return scripted + [p.stem for p in shipped_agents()] + sorted(shipped_nets(AGENTS_DIR))


def check_policies(names: Sequence[str], load: bool = False) -> list[tuple[str, str]]:
    """``(label, reference)`` of each policy; ``ValueError`` naming ``--policies`` for an unknown one.

    With ``load``, every agent is loaded here (once per process), so that a damaged agent file is named
    before any job runs rather than by its jobs after the others ran.
    """
    if not names:
        raise ParamError("policies", "{param}: give at least one policy")
    try:
        refs = [policy_reference(n) for n in names]
    except ParamError as exc:
        raise exc.renamed("policies") from None
    labels = [r[0] for r in refs]
    if len(set(labels)) != len(labels):
        raise ParamError("policies", f"{{param}}: a policy is given twice ({labels})")
    if load:
        for label, ref in refs:
            try:
                _spec(ref)
            except ValueError as exc:
                raise ParamError("policies", f"{{param}}: {label}: {exc}") from None
    return refs


_SPECS: dict[str, Any] = {}


def _spec(ref: str) -> Any:
    """The :class:`~runner.rollout.PolicySpec` of ``ref``, loaded once per process."""
    from runner.rollout import resolve_policy

    if ref not in _SPECS:
        _SPECS[ref] = resolve_policy(ref)
    return _SPECS[ref]


# -- levels ----------------------------------------------------------------------------------------------
def _check_criteria(names: Sequence[str]) -> list[str]:
    if not names:
        raise ParamError("criteria", "{param}: give at least one criterion")
    for n in names:
        if n not in CRITERIA:
            raise ParamError("criteria", f"{{param}}: unknown criterion {n!r} (one of {list(CRITERIA)})")
    return list(dict.fromkeys(names))


def _subset(levels: tuple[float, ...], n: int) -> tuple[float, ...]:
    """``n`` of ``levels`` spread evenly over them (first and last included)."""
    if n >= len(levels):
        return levels
    idx = sorted({int(round(x)) for x in np.linspace(0, len(levels) - 1, n)})
    return tuple(levels[i] for i in idx)


def parse_levels(
    specs: Sequence[str] | None, criteria: Sequence[str], count: int | None
) -> dict[str, tuple[float, ...]]:
    """The levels of each criterion.

    Parameters
    ----------
    specs : list of str or None
        ``--levels`` entries: one integer ``N`` (that many of each criterion's default levels, spread over
        its range) and/or ``CRITERION=V1,V2,...`` (explicit values for that criterion).
    criteria : list of str
        The criteria of the sweep (already checked).
    count : int or None
        The preset's number of levels (``--quick``), used where ``specs`` gives no integer.

    Raises
    ------
    ValueError
        Naming ``--levels``: a malformed entry, an unknown criterion, a value outside the criterion's range.
    """
    explicit: dict[str, tuple[float, ...]] = {}
    for s in specs or ():
        s = s.strip()
        if "=" not in s:
            try:
                count = int(s)
            except ValueError:
                raise ParamError("levels", f"{{param}}: expected N or CRITERION=V1,V2,..., got {s!r}") from None
            if count < 1:
                raise ParamError("levels", f"{{param}}: the number of levels must be >= 1, got {count}")
            continue
        name, _, vals = s.partition("=")
        name = name.strip()
        if name not in CRITERIA:
            raise ParamError("levels", f"{{param}}: unknown criterion {name!r} (one of {list(CRITERIA)})")
        try:
            values = [float(v) for v in vals.split(",") if v.strip()]
        except ValueError:
            raise ParamError("levels", f"{{param}}: {name} levels must be numbers, got {vals!r}") from None
        if not values:
            raise ParamError("levels", f"{{param}}: no values given for {name}")
        if name not in criteria:
            raise ParamError(
                "levels",
                f"{{param}}: {name} is not among the criteria of the sweep ({', '.join(criteria)}); add it to "
                "{param:criteria} or drop its levels",
            )
        crit = CRITERIA[name]
        explicit[name] = tuple(crit.check(name, v) for v in values)
    out = {}
    for name in criteria:
        crit = CRITERIA[name]
        levels = explicit.get(name) or (_subset(crit.levels, count) if count else crit.levels)
        for v in levels:
            kw = crit.env_kwargs(v)  # validates the level, then the imperfections it makes
            if "imperfections" in kw:
                from funnel_env.imperfections import as_imperfections

                try:
                    as_imperfections(kw["imperfections"])
                except ValueError as exc:
                    raise ParamError("levels", f"{{param}}: {name} = {v:g}: {exc}") from None
        out[name] = levels
    return out


def _check_dt(levels: tuple[float, ...], horizon: float, name: str = "levels", also: str | None = None) -> None:
    """A ParamError of ``name`` (and the parameter ``also``) unless each ``dt`` of ``levels`` divides ``horizon``
    into whole steps, at most :data:`MAX_STEPS`."""
    who = PARAM + (f"/{{param:{also}}}" if also else "")
    for dt in levels:
        n = round(horizon / dt)
        if n > MAX_STEPS:
            raise ParamError(
                name,
                f"{who}: dt = {dt} s makes {n} steps of the horizon {horizon} s; at most {MAX_STEPS} are allowed "
                f"(dt >= {horizon / MAX_STEPS:g} s)",
            )
        if n < 1 or abs(n * dt - horizon) > 1e-9 * max(1.0, horizon):
            raise ParamError(name, f"{who}: dt = {dt} s does not divide the horizon {horizon} s into whole steps")


# -- jobs --------------------------------------------------------------------------------------------------
def run_cell(
    ref: str, env_overrides: dict[str, Any], seeds: list[int], scenario: str, horizon: float | None
) -> dict[str, Any]:
    """Run the seeds of one cell as one batch and return its summary (runs in a worker).

    Parameters
    ----------
    ref : str
        A scripted policy name or an agent's ``.zip`` path.
    env_overrides : dict
        Environment keyword arguments of the cell (``imperfections``, ``dt``); they take precedence over
        the agent's own evaluation keywords.
    seeds : list of int
    scenario : str
    horizon : float or None

    Returns
    -------
    dict
        ``episodes``, ``success_rate``, ``rms_error``, ``violation_fraction``, ``beta_exit_fraction``,
        ``max_abs_u``, ``tv_per_s``, ``cpu_us_median`` and ``cpu_us_p99``.
    """
    from runner.rollout import run_episodes

    spec = _spec(ref)
    spec = replace(spec, env_kwargs={**spec.env_kwargs, **env_overrides})
    s = run_episodes(spec, scenario, seeds, horizon=horizon).summary()
    return {
        "episodes": s["episodes"],
        "success_rate": s["success_rate"],
        "rms_error": s["rms_error"],
        "violation_fraction": s["violation_fraction"],
        "beta_exit_fraction": s["left_B_rate"],
        "max_abs_u": s["max_abs_u"],
        "tv_per_s": s["tv_per_s"],
        "cpu_us_median": s["cpu_us_median"],
        "cpu_us_p99": s["cpu_us_p99"],
    }


@dataclass
class Plan:
    """The sweep's jobs and how to read their results back."""

    jobs: list[Any] = field(default_factory=list)
    labels: list[dict[str, Any]] = field(default_factory=list)


def build_jobs(
    policies: Sequence[tuple[str, str]],
    levels: dict[str, tuple[float, ...]],
    seeds: list[int],
    scenario: str = "random",
    horizon: float | None = None,
    map_scales: Sequence[float] = (),
    map_disturbances: Sequence[float] = (),
    dt: float = 0.01,
) -> Plan:
    """One job per (policy, criterion, level) and per (policy, map cell).

    Parameters
    ----------
    policies : list of (label, reference)
        From :func:`check_policies`.
    levels : dict
        Criterion name -> levels (:func:`parse_levels`).
    seeds : list of int
        The seeds of every cell.
    scenario, horizon
        The base scenario and an optional horizon override.
    map_scales, map_disturbances : sequence of float
        The map's grid (empty: no map).
    dt : float
        The control period of every cell except those of the ``dt`` criterion (which set their own).
    """
    from funnel_arm.experiments.executor import Job

    plan = Plan()
    for label, ref in policies:
        for name, vals in levels.items():
            crit = CRITERIA[name]
            for i, v in enumerate(vals):
                params = {"policy": label, "criterion": name, "level": i, "value": v}
                env = {"dt": v} if name == "dt" else {"dt": dt, **crit.env_kwargs(v)}
                plan.jobs.append(Job(run_cell, (ref, env, seeds, scenario, horizon), params=params))
                plan.labels.append(params)
        for s in map_scales:
            for d in map_disturbances:
                imp = {}
                if s != 1.0:
                    imp["plant_scale"] = {"m": s, "c": s, "d": s}
                if d != 1.0:
                    imp["disturbance_scale"] = d
                env = {"dt": dt, "imperfections": imp} if imp else {"dt": dt}
                params = {"policy": label, "criterion": "map", "mismatch_scale": s, "disturbance_scale": d}
                plan.jobs.append(Job(run_cell, (ref, env, seeds, scenario, horizon), params=params))
                plan.labels.append(params)
    return plan


# -- scores -------------------------------------------------------------------------------------------------
def scores(rows: Sequence[dict[str, Any]], criteria: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Per policy: the fraction of each criterion's levels that pass (success rate > 0.5) and their mean.

    Parameters
    ----------
    rows : list of dict
        Rows of ``robustness.csv`` (``policy``, ``criterion``, ``success_rate``).
    criteria : list of str, optional
        Columns in this order (default: in order of appearance).

    Returns
    -------
    list of dict
        ``{"policy": ..., "score": ..., <criterion>: ...}`` in order of appearance of the policies; a
        criterion a policy has no rows for is NaN and left out of its mean.
    """
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    if criteria is None:
        criteria = list(dict.fromkeys(r["criterion"] for r in rows))
    out = []
    for p in policies:
        row: dict[str, Any] = {"policy": p}
        for c in criteria:
            rates = [float(r["success_rate"]) for r in rows if r["policy"] == p and r["criterion"] == c]
            row[c] = sum(x > 0.5 for x in rates) / len(rates) if rates else float("nan")
        vals = [row[c] for c in criteria if not math.isnan(row[c])]
        row["score"] = sum(vals) / len(vals) if vals else float("nan")
        out.append({"policy": p, "score": row["score"], **{c: row[c] for c in criteria}})
    return out


def breaking_points(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per policy and criterion: the first failing level below and above the nominal value.

    A level fails if its success rate is 0.5 or less. Moving away from the criterion's nominal value in
    each direction, the first failing level is reported (None if every level on that side passes).

    Parameters
    ----------
    rows : list of dict
        Rows of ``robustness.csv``.

    Returns
    -------
    list of dict
        :data:`BREAKING_COLUMNS`, in order of appearance of the policies and criteria;
        ``nominal_success_rate`` is None if the nominal value is not among the levels.
    """
    out = []
    keys = dict.fromkeys((r["policy"], r["criterion"]) for r in rows)
    for p, c in keys:
        nominal = CRITERIA[c].nominal if c in CRITERIA else None
        pts = sorted(
            (float(r["value"]), float(r["success_rate"])) for r in rows if r["policy"] == p and r["criterion"] == c
        )
        below = [v for v, sr in pts if nominal is not None and v < nominal and sr <= 0.5]
        above = [v for v, sr in pts if nominal is not None and v > nominal and sr <= 0.5]
        nom = [sr for v, sr in pts if v == nominal]
        out.append(
            {
                "policy": p,
                "criterion": c,
                "nominal_success_rate": nom[0] if nom else None,
                "fails_below": max(below) if below else None,
                "fails_above": min(above) if above else None,
            }
        )
    return out


def format_scores(table: Sequence[dict[str, Any]], markdown: bool = False) -> str:
    """The score table as aligned text or Markdown."""
    if not table:
        return ""
    cols = list(table[0])
    cells = [[r[c] if c == "policy" else f"{r[c]:.2f}" for c in cols] for r in table]
    if markdown:
        lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
        return "\n".join(lines + ["| " + " | ".join(c) + " |" for c in cells])
    w = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(cols)]
    lines = ["  ".join(h.ljust(x) for h, x in zip(cols, w, strict=True))]
    return "\n".join(lines + ["  ".join(v.ljust(x) for v, x in zip(c, w, strict=True)) for c in cells])


# -- the sweep -------------------------------------------------------------------------------------------------
@dataclass
class SweepResult:
    """What :func:`run_robustness` produced.

    ``partial`` is None when every job succeeded and ``out`` holds the results; otherwise ``out`` is
    unchanged and ``partial`` (``OUT.partial``) holds the results of the finished jobs and their cache.
    """

    rows: list[dict[str, Any]]
    map_cells: list[dict[str, Any]]
    scores: list[dict[str, Any]]
    failures: list[Any]
    episodes: int
    seconds: float
    files: list[str]
    out: Path | None = None
    partial: Path | None = None
    cached: int = 0
    lost: str | None = None
    jobs: int = 0

    @property
    def throughput(self) -> float:
        """Episodes per second of wall time (of the jobs that ran in this call)."""
        return self.episodes / self.seconds if self.seconds > 0 else float("nan")


# -- the job cache -----------------------------------------------------------------------------------------------
def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _ref_identity(ref: str) -> Any:
    """A scripted policy's name, or an agent's path with the digests of its files (a retrained agent differs)."""
    zpath = Path(ref)
    if zpath.suffix != ".zip" or not zpath.is_file():
        return ref
    return {
        "path": str(zpath),
        **{
            ext: _file_digest(zpath.with_suffix(ext))
            for ext in (".zip", ".pkl", ".json")
            if zpath.with_suffix(ext).is_file()
        },
    }


def job_key(job: Any, identity: dict[str, Any] | None = None) -> str:
    """The cache key of a robustness job: a digest of everything its result depends on, the code included."""
    from funnel_arm.experiments.executor import code_digest
    from funnel_env import __version__

    ref, env, seeds, scenario, horizon = job.args
    ident = identity[ref] if identity is not None else _ref_identity(ref)
    doc = {"v": __version__, "code": code_digest(), "ref": ident, "env": env, "seeds": seeds, "scenario": scenario}
    doc["horizon"] = horizon
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=repr).encode()).hexdigest()[:40]


_RATES = ("success_rate", "violation_fraction", "beta_exit_fraction")


def _valid_summary(value: Any, episodes: int) -> bool:
    """Whether ``value`` is a job's summary as :func:`run_cell` returns it for ``episodes`` episodes."""
    if not isinstance(value, dict) or set(value) != set(_SUMMARY_KEYS):
        return False
    if isinstance(value["episodes"], bool) or value["episodes"] != episodes:
        return False
    for k in _SUMMARY_KEYS[1:]:
        v = value[k]
        if v is None and k != "success_rate":
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0:
            return False
        if k in _RATES and not v <= 1:  # a rate is in [0, 1]; an error or a torque may be inf or nan (diverged)
            return False
    return True


def _load_cached(path: Path, episodes: int) -> dict[str, Any] | None:
    """The cached summary at ``path``; None if absent, cut by a kill or not a valid summary (the job runs again)."""
    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return value if _valid_summary(value, episodes) else None


def _save_cached(path: Path, value: dict[str, Any]) -> None:
    write_json(path, value, indent=None)


@dataclass(frozen=True)
class RobustnessConfig:
    """What one robustness sweep runs, checked when made (every bad value is a ParamError naming its field).

    Parameters
    ----------
    policies : sequence of str, optional
        Scripted policy names, shipped agent names (``ppo``) or agent paths (default :func:`default_policies`).
    criteria : sequence of str, optional
        Names of :data:`CRITERIA` (default all).
    levels : sequence of str, optional
        Level entries (:func:`parse_levels`): ``N`` and/or ``CRITERION=V1,V2,...``.
    seeds : int, optional
        Episodes per level, seeds ``COMPARE_SEED_BASE + i`` (default 20; 8 with ``quick``), at most
        :data:`MAX_SEEDS`.
    scenario : str
        The base scenario.
    quick : bool
        :data:`QUICK`: 4 levels per criterion, 8 seeds, a 3 x 3 map.
    horizon : float, optional
        Override the scenario's horizon (short test runs).
    dt : float
        The base control period (every criterion but ``dt`` itself runs at it; the ``delay`` criterion
        counts in periods of it).
    map_grid : bool
        Run the (mismatch scale x disturbance strength) map.

    Attributes
    ----------
    refs : tuple of (str, str)
        ``(label, reference)`` of each policy (:func:`check_policies`).
    names : tuple of str
        The criteria, each once.
    level_values : dict
        The levels of each criterion (:func:`parse_levels`).
    n_seeds : int
        Episodes per level.
    """

    policies: tuple[str, ...] | None = None
    criteria: tuple[str, ...] | None = None
    levels: tuple[str, ...] | None = None
    seeds: int | None = None
    scenario: str = "random"
    quick: bool = False
    horizon: float | None = None
    dt: float = 0.01
    map_grid: bool = True
    refs: tuple[tuple[str, str], ...] = field(init=False, repr=False)
    names: tuple[str, ...] = field(init=False, repr=False)
    level_values: dict[str, tuple[float, ...]] = field(init=False, repr=False, compare=False)
    n_seeds: int = field(init=False, repr=False)

    def __post_init__(self) -> None:
        from funnel_arm.experiments.evaluate import check_scenario

        def put(name: str, value: Any) -> None:
            object.__setattr__(self, name, value)

        for name in ("policies", "criteria", "levels"):
            if getattr(self, name) is not None:
                put(name, tuple(getattr(self, name)))
        preset = QUICK if self.quick else DEFAULT
        sc = check_scenario(self.scenario)
        horizon = self.horizon
        if horizon is not None:
            horizon = check_positive("horizon", horizon)
        put("refs", tuple(check_policies(default_policies() if self.policies is None else list(self.policies))))
        put("names", tuple(_check_criteria(list(CRITERIA) if self.criteria is None else list(self.criteria))))
        put("level_values", parse_levels(self.levels, list(self.names), preset.levels))
        put("dt", check_positive("dt", self.dt))
        hz = sc.horizon if horizon is None else horizon
        _check_dt((self.dt,), hz, "dt", None if horizon is None else "horizon")
        if "dt" in self.level_values:
            _check_dt(self.level_values["dt"], hz)
        put("n_seeds", check_int("seeds", preset.seeds if self.seeds is None else self.seeds, 1, MAX_SEEDS))

    @property
    def seed_list(self) -> list[int]:
        """The seeds of every level."""
        return list(range(COMPARE_SEED_BASE, COMPARE_SEED_BASE + self.n_seeds))

    @property
    def policy_names(self) -> list[str]:
        """The policies as given (or the defaults)."""
        return default_policies() if self.policies is None else list(self.policies)


def run_robustness(
    config: RobustnessConfig,
    out: str | Path,
    workers: int | None = None,
    ray_address: str | None = None,
    figures: Callable[[Path, list[dict[str, Any]], list[dict[str, Any]], list[str]], list[str]] | None = None,
    progress: Any = "stderr",
) -> SweepResult:
    """Run the robustness sweep of ``config`` and write its files into ``out``.

    Parameters
    ----------
    config : RobustnessConfig
        What to run (checked when made).
    out : path
        Output directory (locked; staged in ``OUT.partial`` beside it and moved into place when every job
        has succeeded; otherwise ``out`` is unchanged and ``OUT.partial`` keeps the finished jobs).
    workers, ray_address
        Where the jobs run (:func:`funnel_arm.experiments.executor.iter_results`).
    figures : callable, optional
        ``figures(out, rows, map_cells, criteria)`` draws the figures into the output directory once every job
        has succeeded and returns the file names (:func:`funnel_arm.plots.robustness_figures`); default none.
    progress : file or None
        Where progress lines go (default ``"stderr"``: ``sys.stderr`` as it is at the call).

    Raises
    ------
    ParamError
        For bad input, naming the parameter (``out``, ``workers``, ``ray_address``; ``config`` is checked when
        made), and for an agent that does not load (``policies``).
    """
    if isinstance(progress, str) and progress == "stderr":
        progress = sys.stderr
    if not isinstance(config, RobustnessConfig):
        raise ParamError("config", f"{{param}} must be a RobustnessConfig, got {type(config).__name__}")
    if not str(out).strip():
        raise ParamError("out", "{param}: empty; give a directory")
    preset = QUICK if config.quick else DEFAULT
    plan = build_jobs(
        list(config.refs),
        config.level_values,
        config.seed_list,
        config.scenario,
        config.horizon,
        preset.map_scales if config.map_grid else (),
        preset.map_disturbances if config.map_grid else (),
        config.dt,
    )
    check_policies(config.policy_names, load=True)  # every agent loads, before any job
    stage = StagedDir(
        out,
        outputs=ROBUSTNESS_OUTPUTS,
        command="funnel-arm robustness",
        resumable=True,
        stage_entries=(CACHE,),
    )
    try:
        return _run_plan(stage, plan, config, workers, ray_address, figures, progress)
    except BaseException as exc:
        cache = stage.path / CACHE
        if cache.is_dir() and any(cache.iterdir()):
            stage.keep()
            if progress is not None and not isinstance(exc, ValueError):
                n = sum(1 for _ in cache.glob("[!.]*.json"))
                print(
                    f"robustness: stopped; {stage.out} is unchanged, the {n} finished jobs are kept in {stage.path} "
                    "(run the same command again to run only the missing jobs)",
                    file=progress,
                    flush=True,
                )
        else:
            stage.discard()
        raise


def _run_plan(
    stage: StagedDir,
    plan: Plan,
    config: RobustnessConfig,
    workers: int | None,
    ray_address: str | None,
    figures: Callable[[Path, list[dict[str, Any]], list[dict[str, Any]], list[str]], list[str]] | None,
    progress: Any,
) -> SweepResult:
    from funnel_arm.experiments.executor import ClusterLost, iter_results

    refs, names, n_seeds, scenario = config.refs, list(config.names), config.n_seeds, config.scenario

    if figures is not None:
        from funnel_env.extras import require_extra

        require_extra("matplotlib", what="the figures")
    stage.clear()  # what an earlier run wrote, but its job cache
    cache = stage.path / CACHE
    cache.mkdir(exist_ok=True)
    identity = {ref: _ref_identity(ref) for _, ref in refs}
    keys = [job_key(job, identity) for job in plan.jobs]
    results: list[Any] = [None] * len(plan.jobs)
    damaged = 0
    for i, k in enumerate(keys):
        value = _load_cached(cache / f"{k}.json", len(plan.jobs[i].args[2]))
        if value is not None:
            results[i] = value
        elif (cache / f"{k}.json").exists():
            damaged += 1
    other = sum(1 for f in cache.glob("[!.]*.json") if f.stem not in set(keys))
    if progress is not None and (damaged or other):
        print(
            f"robustness: of the jobs cached in {cache}, {damaged} hold no valid result and {other} were run by other "
            "code or settings; they are run again",
            file=progress,
            flush=True,
        )
    todo = [i for i, v in enumerate(results) if v is None]
    cached = len(plan.jobs) - len(todo)
    t0 = time.perf_counter()
    it = iter_results([plan.jobs[i] for i in todo], workers=workers, ray_address=ray_address)  # ValueError first
    if progress is not None:
        print(
            f"robustness: {len(refs)} policies x {len(names)} criteria, {len(plan.jobs)} jobs of {n_seeds} "
            f"episodes on {scenario}" + (f"; {cached} finished jobs taken from {stage.path}" if cached else ""),
            file=progress,
            flush=True,
        )
    failures = []
    episodes = 0
    lost = None
    last = t0
    try:
        for k, r in enumerate(it, start=1):
            i = todo[r.index]
            r.index = i
            if r.ok:
                results[i] = r.value
                episodes += r.value["episodes"]
                _save_cached(cache / f"{keys[i]}.json", r.value)
            else:
                failures.append(r)
                if progress is not None:
                    print(f"  job failed ({r.params}): {r.error}", file=progress, flush=True)
            now = time.perf_counter()
            if progress is not None and (now - last > 10 or k == len(todo)):
                last = now
                print(f"  {k}/{len(todo)} jobs done, {now - t0:.0f} s", file=progress, flush=True)
    except ClusterLost as exc:
        lost = str(exc)
    seconds = time.perf_counter() - t0
    rows, cells = [], []
    for params, value in zip(plan.labels, results, strict=True):
        if value is None:
            continue
        if params["criterion"] == "map":
            cells.append({**params, **value})
        else:
            rows.append({**params, **value})
    table = scores(rows, [c for c in names if any(r["criterion"] == c for r in rows)])
    tmp = stage.path
    write_csv(tmp / "robustness.csv", rows, CSV_COLUMNS, lineterminator="\n")
    score_columns = ["policy", "score", *[c for c in names if table and c in table[0]]]
    write_csv(tmp / "scores.csv", table, score_columns, lineterminator="\n")
    write_csv(tmp / "breaking.csv", breaking_points(rows), BREAKING_COLUMNS, lineterminator="\n")
    files = ["robustness.csv", "scores.csv", "breaking.csv"]
    if cells:
        write_csv(tmp / "map.csv", cells, MAP_COLUMNS, lineterminator="\n")
        files.append("map.csv")
    complete = lost is None and all(v is not None for v in results)
    if figures is not None and complete:
        files += figures(tmp, rows, cells, names)
    res = SweepResult(
        rows, cells, table, failures, episodes, seconds, files, stage.out, None, cached, lost, len(plan.jobs)
    )
    if complete:
        shutil.rmtree(cache)
        stage.commit()
    else:
        res.partial = stage.keep()
    return res
