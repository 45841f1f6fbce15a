"""Interval estimates over training seeds (rliable): IQM and mean with stratified-bootstrap CIs, probability
of improvement over ``funnel-lin``, performance profiles, sample-efficiency curves, time to success.

``funnel-arm aggregate --runs-csv runs.csv --out DIR`` recomputes everything from ``runs.csv`` (written
by ``funnel-arm compare --runs``), and reads ``episodes.csv`` and ``evals.csv`` beside it if they are
there. It writes into ``DIR`` (replaced when complete) a copy of its inputs and:

==========================  ==========================================================================
``aggregate.csv``           :data:`AGGREGATE_COLUMNS`, from ``runs.csv`` alone (see below)
``profiles.csv``            ``algo,scenario,tau,value,ci_low,ci_high,n_runs``: fraction of episodes with
                            RMS error <= tau (from ``episodes.csv``)
``sample_efficiency.csv``   ``algo,metric,timesteps,value,ci_low,ci_high,n_runs``: IQM over seeds of the
                            periodic held-out evaluation (from ``evals.csv``)
``intervals.png``           IQM and mean with their CIs per scenario (RMS error, success rate)
``improvement.png``         probability of improvement over ``funnel-lin`` per scenario
``profiles.png``            performance profiles with their bands
``sample_efficiency.png``   sample-efficiency curves with their bands
==========================  ==========================================================================

Statistics (Agarwal et al. 2021, the ``rliable`` library). A *run* is one training seed of an
algorithm; its score on a scenario is the mean over that scenario's held-out episodes (a row of
``runs.csv``). Rows with an empty ``seed`` are scripted reference policies (one deterministic "run").

* ``iqm``: the interquartile mean of the per-run scores (``scipy.stats.trim_mean(x, 0.25)``: with 5
  runs, the mean of the middle 3); ``mean``: their mean. 95 % CIs: percentile bootstrap over runs
  (``rliable.library.get_interval_estimates``; with one task per estimate the stratified bootstrap
  resamples the runs), :data:`BOOTSTRAP_REPS` replications. Metrics: ``rms_error``, ``success_rate``,
  ``violation_fraction``.
* ``poi_over_funnel-lin`` (metric ``rms_error``): rliable's probability of improvement,
  P(X > Y) + P(X = Y)/2 per task by the Mann-Whitney U statistic, averaged over tasks, with X the negated
  per-run RMS errors of the algorithm and Y those of ``funnel-lin``. ``funnel-lin`` is deterministic, so Y
  is one value per task: the estimate is the fraction of the algorithm's runs whose mean RMS error is
  below ``funnel-lin``'s (ties count half), averaged over the tasks; the CI resamples the algorithm's
  runs. Per scenario, the task is that scenario; scenario ``all`` takes the scenarios as tasks.
* Time to success (scenario ``training``): ``time_to_success_s`` and ``time_to_success_steps``, IQM and
  mean over the runs that reached 95 % held-out success during training (``n_runs`` counts them);
  ``reached_success`` (estimator ``fraction``) is the fraction of runs that did. ``wall_time_s``: the
  training wall time of the runs. Runs without ``timesteps`` (the distillations of ``mpc-net``, which
  have no periodic evaluation) have no time to success; their ``wall_time_s`` is labelling plus fitting.
* Profiles (``random`` and ``mismatch``, the scenarios with many episodes): the fraction of all
  episodes of all runs with RMS error <= tau (an episode that ended early, out of B, counts as never
  <= tau); the runs have the same episode seeds, so this is the mean over runs of their fractions. The
  band is rliable's stratified bootstrap with the episode seeds as strata: for every episode seed the
  runs are resampled with replacement independently (as rliable's own performance profiles do with
  tasks).
* Sample efficiency: at every step count at which all runs of an algorithm have been evaluated (each run
  contributes its latest evaluation at or before it), the IQM over runs of ``success_rate`` and
  ``rms_error`` on the training scenario's held-out seeds; the band resamples the runs independently at
  each step count (rliable's stratified bootstrap over (runs x steps)).

Every bootstrap is seeded with ``crc32`` of its key (``algo|scenario|metric``) xor :data:`BOOTSTRAP_SEED`,
so the results do not depend on which other algorithms or scenarios are in the file, and ``aggregate``
reproduces ``compare --runs`` exactly. (rliable 1.2's bootstrap ignores its ``random_state`` and draws from
numpy's global generator; :func:`interval_estimates` seeds that for the call and restores it after.)
"""

from __future__ import annotations

import csv
import math
import shutil
import warnings
import zlib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from funnel_env.errors import ParamError
from funnel_env.extras import require_extra
from funnel_env.numerics import NUMERICS_FILE
from runner.files import StagedDir, write_csv

__all__ = [
    "AGGREGATE_COLUMNS",
    "AGGREGATE_OUTPUTS",
    "BOOTSTRAP_REPS",
    "BOOTSTRAP_SEED",
    "REFERENCE",
    "SCORE_METRICS",
    "read_runs_csv",
    "read_episodes_csv",
    "read_evals_csv",
    "iqm",
    "interval_estimates",
    "aggregate_rows",
    "profile_rows",
    "sample_efficiency_rows",
    "write_aggregate",
    "aggregate_runs",
]

AGGREGATE_COLUMNS = ("algo", "scenario", "metric", "estimator", "value", "ci_low", "ci_high", "n_runs")
PROFILE_COLUMNS = ("algo", "scenario", "tau", "value", "ci_low", "ci_high", "n_runs")
CURVE_COLUMNS = ("algo", "metric", "timesteps", "value", "ci_low", "ci_high", "n_runs")
INPUTS = ("runs.csv", "episodes.csv", "evals.csv")

Figures = Callable[[Path, list[dict[str, str]], list[dict[str, Any]], list[dict[str, Any]]], list[str]]
"""``figures(out, aggregate_rows, profile_rows, curve_rows)``: draws the figures into ``out`` and returns the
file names (:func:`funnel_arm.plots.aggregate_figures`)."""
AGGREGATE_OUTPUTS = (
    *INPUTS,
    "aggregate.csv",
    "profiles.csv",
    "sample_efficiency.csv",
    "intervals.png",
    "improvement.png",
    "profiles.png",
    "sample_efficiency.png",
    NUMERICS_FILE,
)
"""What ``compare --runs`` and ``aggregate`` write into their output directory."""
BOOTSTRAP_REPS = 2000
"""Bootstrap replications of every interval estimate."""
BOOTSTRAP_SEED = 2021
REFERENCE = "funnel-lin"
"""The policy that ``poi_over_funnel-lin`` compares with."""
SCORE_METRICS = ("rms_error", "success_rate", "violation_fraction")
"""The per-run scores of ``runs.csv`` that get IQM and mean with CIs."""
PROFILE_SCENARIOS = ("random", "mismatch")
CURVE_METRICS = ("success_rate", "rms_error")
RUN_KEYS = ("algo", "seed", "scenario", "episodes", *SCORE_METRICS)
TRAINING_KEYS = ("timesteps", "wall_time_s", "time_to_success_steps", "time_to_success_s")


# -- reading ---------------------------------------------------------------------------------------------
def _float(v: Any) -> float:
    return float("nan") if v is None or v == "" else float(v)


_RANGES = {
    "rms_error": (0.0, math.inf),
    "success_rate": (0.0, 1.0),
    "violation_fraction": (0.0, 1.0),
    "timesteps": (0.0, math.inf),
    "wall_time_s": (0.0, math.inf),
    "time_to_success_steps": (0.0, math.inf),
    "time_to_success_s": (0.0, math.inf),
}
"""The allowed range of each number of ``runs.csv`` (an empty cell, NaN, is allowed where a value can be missing)."""


def _open_csv(path: Path, what: str, columns: Sequence[str]) -> list[dict[str, str]]:
    """The rows of a CSV file (a UTF-8 byte-order mark allowed), checked to be whole and to have ``columns``.

    Raises
    ------
    ParamError
        Of ``path``, naming the file: unreadable, not UTF-8, a missing column, or a row with too few or too
        many cells (a file cut mid-line, or glued).
    """
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.DictReader(fh)
            fields = reader.fieldnames or ()
            missing = [c for c in columns if c not in fields]
            if missing:
                raise ParamError("path", f"{{param}}: {path} is not {what} (no column {missing[0]!r})")
            raw = []
            for r in reader:
                if None in r or any(v is None for v in r.values()):
                    raise ParamError(
                        "path",
                        f"{{param}}: {path} line {reader.line_num}: the row does not have the header's {len(fields)} "
                        "cells (a file cut short or glued together?)",
                    )
                raw.append(r)
    except UnicodeDecodeError as exc:
        raise ParamError(
            "path", f"{{param}}: {path} is not a UTF-8 text file ({exc.reason} at byte {exc.start})"
        ) from None
    except (OSError, csv.Error) as exc:
        raise ParamError("path", f"{{param}}: cannot read {path} ({exc})") from None
    return raw


def read_runs_csv(path: str | Path) -> list[dict[str, Any]]:
    """The rows of a ``runs.csv`` with its numbers parsed (``seed`` None for a reference policy).

    Raises
    ------
    ParamError
        Of ``path``, naming the file, if it cannot be read, lacks a column, has a row cut short, a
        value that is not a number or out of its range (:data:`_RANGES`, ``episodes`` an integer >= 1), or
        the same (algo, seed, scenario) twice (with its line).
    """
    path = Path(path)
    raw = _open_csv(path, "a runs.csv of funnel-arm compare --runs", RUN_KEYS + TRAINING_KEYS)
    rows = []
    seen: dict[tuple[str, Any, str], int] = {}
    for line, r in enumerate(raw, start=2):
        try:
            row: dict[str, Any] = {"algo": r["algo"].strip(), "scenario": r["scenario"].strip()}
            row["seed"] = None if r["seed"].strip() == "" else int(r["seed"])
            for k in RUN_KEYS[3:] + TRAINING_KEYS:
                row[k] = _float(r[k].strip())
        except (TypeError, ValueError):
            raise ParamError("path", f"{{param}}: {path} line {line}: a value is not a number") from None
        if not row["algo"] or not row["scenario"]:
            raise ParamError("path", f"{{param}}: {path} line {line}: empty algo or scenario")
        if row["seed"] is not None and row["seed"] < 0:
            raise ParamError("path", f"{{param}}: {path} line {line}: seed must be an integer >= 0, got {row['seed']}")
        eps = row["episodes"]
        if not (math.isfinite(eps) and eps >= 1 and eps == int(eps)):
            raise ParamError(
                "path", f"{{param}}: {path} line {line}: episodes must be an integer >= 1, got {r['episodes']!r}"
            )
        for k, (lo, hi) in _RANGES.items():
            v = row[k]
            if not math.isnan(v) and not lo <= v <= hi:
                raise ParamError(
                    "path", f"{{param}}: {path} line {line}: {k} must lie in [{lo:g}, {hi:g}], got {r[k]!r}"
                )
        key = (row["algo"], row["seed"], row["scenario"])
        if key in seen:
            who = f"{row['algo']} seed {row['seed']}" if row["seed"] is not None else f"{row['algo']} (no seed)"
            raise ParamError(
                "path",
                f"{{param}}: {path} line {line}: {who} on {row['scenario']} is given twice (first on line {seen[key]})",
            )
        seen[key] = line
        rows.append(row)
    if not rows:
        raise ParamError("path", f"{{param}}: {path} has no rows")
    return rows


EPISODE_KEYS = ("algo", "seed", "scenario", "rms_error")
EVAL_KEYS = ("algo", "seed", "timesteps", *CURVE_METRICS)


def read_episodes_csv(path: str | Path) -> list[dict[str, str]]:
    """The rows of the ``episodes.csv`` beside a runs.csv, checked (ValueError naming the file and line)."""
    path = Path(path)
    rows = _open_csv(path, "an episodes.csv of funnel-arm compare --runs", EPISODE_KEYS)
    for line, r in enumerate(rows, start=2):
        v = r["rms_error"].strip()
        try:
            ok = v == "" or float(v) >= 0 or math.isnan(float(v))
        except ValueError:
            ok = False
        if not ok or not r["algo"].strip() or not r["scenario"].strip():
            raise ParamError(
                "path", f"{{param}}: {path} line {line}: rms_error must be a number >= 0 (or empty), got {v!r}"
            )
    return rows


def read_evals_csv(path: str | Path) -> list[dict[str, str]]:
    """The rows of the ``evals.csv`` beside a runs.csv, checked (ValueError naming the file and line)."""
    path = Path(path)
    rows = _open_csv(path, "an evals.csv of funnel-arm compare --runs", EVAL_KEYS)
    for line, r in enumerate(rows, start=2):
        try:
            ts = int(r["timesteps"])
            vals = {m: float(r[m]) for m in CURVE_METRICS}
        except ValueError:
            raise ParamError(
                "path", f"{{param}}: {path} line {line}: timesteps, success_rate and rms_error must be numbers"
            ) from None
        if ts < 0 or not 0.0 <= vals["success_rate"] <= 1.0 or not vals["rms_error"] >= 0.0:
            raise ParamError(
                "path",
                f"{{param}}: {path} line {line}: timesteps must be >= 0, success_rate in [0, 1] and rms_error >= 0",
            )
    return rows


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8-sig") as fh:
        return list(csv.DictReader(fh))


# -- estimators ------------------------------------------------------------------------------------------
def iqm(x: Any) -> float:
    """The interquartile mean of all entries of ``x`` (rliable's ``aggregate_iqm``: 25 % trimmed on each side)."""
    from rliable import metrics

    return float(metrics.aggregate_iqm(np.asarray(x, dtype=float)))


def _seed(key: str) -> int:
    return (zlib.crc32(key.encode()) ^ BOOTSTRAP_SEED) & 0xFFFFFFFF


def _rng(key: str) -> np.random.RandomState:
    return np.random.RandomState(_seed(key))


def interval_estimates(
    scores: Any, func: Callable[..., np.ndarray], key: str, reps: int | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Point estimate and 95 % percentile-bootstrap CI of ``func`` over runs (``rliable``).

    Parameters
    ----------
    scores : ndarray (runs x tasks [x ...]) or list of two of them (for a pairwise ``func``)
    func : callable
        Maps the score array(s) to a 1-D array of estimates.
    key : str
        Seeds the bootstrap (:func:`_rng`).
    reps : int, optional
        Bootstrap replications (default :data:`BOOTSTRAP_REPS`).

    Returns
    -------
    (value, ci_low, ci_high) : three 1-D arrays
    """
    from rliable import library as rly

    reps = BOOTSTRAP_REPS if reps is None else reps
    # rliable 1.2's StratifiedBootstrap draws its indices from numpy's global generator (np.random.choice),
    # not from random_state: seed the global one for the call, and put its state back afterwards
    saved = np.random.get_state()  # noqa: NPY002 - rliable uses the legacy global generator
    np.random.seed(_seed(key))  # noqa: NPY002
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)  # arch: random_state is deprecated in favour of generator
            point, ci = rly.get_interval_estimates({"x": scores}, func, reps=reps, random_state=_rng(key))
    finally:
        np.random.set_state(saved)  # noqa: NPY002
    value = np.atleast_1d(np.asarray(point["x"], dtype=float))
    ci = np.asarray(ci["x"], dtype=float).reshape(2, -1)
    return value, ci[0], ci[1]


def _iqm_and_mean(x: np.ndarray) -> np.ndarray:
    from rliable import metrics

    return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])


def _runs_by(rows: list[dict[str, Any]]) -> dict[str, dict[str, dict[Any, dict[str, Any]]]]:
    """``{algo: {scenario: {seed: row}}}`` in the order of the file."""
    out: dict[str, dict[str, dict[Any, dict[str, Any]]]] = {}
    for r in rows:
        out.setdefault(r["algo"], {}).setdefault(r["scenario"], {})[r["seed"]] = r
    return out


def _row(algo: str, scenario: str, metric: str, estimator: str, v: float, lo: float, hi: float, n: int) -> dict:
    return {
        "algo": algo,
        "scenario": scenario,
        "metric": metric,
        "estimator": estimator,
        "value": float(v),
        "ci_low": float(lo),
        "ci_high": float(hi),
        "n_runs": int(n),
    }


def _estimate_rows(
    algo: str,
    scenario: str,
    metric: str,
    values: Sequence[float],
    reps: int | None,
    estimators: tuple[str, ...] = ("iqm", "mean"),
) -> list[dict[str, Any]]:
    x = np.asarray(values, dtype=float)
    if x.size == 0:
        nan = float("nan")
        return [_row(algo, scenario, metric, e, nan, nan, nan, 0) for e in estimators]
    v, lo, hi = interval_estimates(x.reshape(-1, 1), _iqm_and_mean, f"{algo}|{scenario}|{metric}", reps)
    return [_row(algo, scenario, metric, e, v[i], lo[i], hi[i], x.size) for i, e in enumerate(estimators)]


def aggregate_rows(rows: list[dict[str, Any]], reps: int | None = None) -> list[dict[str, Any]]:
    """The rows of ``aggregate.csv`` (:data:`AGGREGATE_COLUMNS`) from the rows of ``runs.csv``."""
    from rliable import metrics

    by = _runs_by(rows)
    out: list[dict[str, Any]] = []
    ref = by.get(REFERENCE)
    for algo, per_sc in by.items():
        for sc, runs in per_sc.items():
            for m in SCORE_METRICS:
                out += _estimate_rows(algo, sc, m, [r[m] for r in runs.values()], reps)
        if ref is not None and algo != REFERENCE:
            tasks = [sc for sc in per_sc if sc in ref]
            for name, task_list in [(sc, [sc]) for sc in tasks] + ([("all", tasks)] if len(tasks) > 1 else []):
                seeds = [s for s in per_sc[task_list[0]] if all(s in per_sc[t] for t in task_list)]
                x = -np.array([[per_sc[t][s]["rms_error"] for t in task_list] for s in seeds], dtype=float)
                y = -np.array([[next(iter(ref[t].values()))["rms_error"] for t in task_list]], dtype=float)
                v, lo, hi = interval_estimates([x, y], metrics.probability_of_improvement, f"{algo}|{name}|poi", reps)
                out.append(_row(algo, name, "rms_error", f"poi_over_{REFERENCE}", v[0], lo[0], hi[0], len(seeds)))
        first = {}
        for runs in per_sc.values():
            for s, r in runs.items():
                first.setdefault(s, r)
        if all(s is None for s in first):
            continue  # a reference policy: no training
        trained = [r for s, r in first.items() if s is not None]
        stepped = [r for r in trained if math.isfinite(r["timesteps"])]  # not a distillation (no timesteps)
        if stepped:
            reached = [r for r in stepped if math.isfinite(r["time_to_success_s"])]
            out += _estimate_rows(
                algo, "training", "time_to_success_s", [r["time_to_success_s"] for r in reached], reps
            )
            out += _estimate_rows(
                algo, "training", "time_to_success_steps", [r["time_to_success_steps"] for r in reached], reps
            )
            frac = [float(math.isfinite(r["time_to_success_s"])) for r in stepped]
            v, lo, hi = interval_estimates(
                np.asarray(frac).reshape(-1, 1), lambda a: np.array([np.mean(a)]), f"{algo}|training|reached", reps
            )
            out.append(_row(algo, "training", "reached_success", "fraction", v[0], lo[0], hi[0], len(stepped)))
        out += _estimate_rows(algo, "training", "wall_time_s", [r["wall_time_s"] for r in trained], reps)
    return out


def profile_rows(episodes: list[dict[str, str]], reps: int | None = None, n_tau: int = 40) -> list[dict[str, Any]]:
    """Performance profiles from ``episodes.csv`` rows: fraction of episodes with RMS error <= tau, with bands."""
    out: list[dict[str, Any]] = []
    for sc in PROFILE_SCENARIOS:
        eps = [e for e in episodes if e["scenario"] == sc]
        if not eps:
            continue
        per: dict[str, dict[str, list[float]]] = {}
        for e in eps:
            ok = e.get("completed", "True") in ("True", "true", "1")
            v = float(e["rms_error"]) if ok and e["rms_error"] not in ("", None) else math.inf
            per.setdefault(e["algo"], {}).setdefault(e["seed"], []).append(v if math.isfinite(v) else math.inf)
        finite = np.array([v for a in per.values() for r in a.values() for v in r if math.isfinite(v)])
        if finite.size == 0:
            continue
        lo_t, hi_t = float(np.min(finite)), float(np.max(finite))
        taus = np.geomspace(max(lo_t, 1e-9), max(hi_t, lo_t * 1.001, 1e-9), n_tau)
        for algo, runs in per.items():
            lengths = {len(r) for r in runs.values()}
            if len(lengths) != 1:
                continue  # runs with different episode counts cannot be stacked
            m = np.array(list(runs.values()), dtype=float)[:, None, :]

            def frac(a: np.ndarray, taus: np.ndarray = taus) -> np.ndarray:
                return (a[..., None] <= taus).mean(axis=(0, 1, 2))

            v, lo, hi = interval_estimates(m, frac, f"{algo}|{sc}|profile", reps)
            for j, t in enumerate(taus):
                out.append(
                    {
                        "algo": algo,
                        "scenario": sc,
                        "tau": float(t),
                        "value": float(v[j]),
                        "ci_low": float(lo[j]),
                        "ci_high": float(hi[j]),
                        "n_runs": m.shape[0],
                    }
                )
    return out


def sample_efficiency_rows(evals: list[dict[str, str]], reps: int | None = None) -> list[dict[str, Any]]:
    """Sample-efficiency curves from ``evals.csv`` rows: IQM over runs of each periodic evaluation, with bands."""
    from scipy.stats import trim_mean

    per: dict[str, dict[str, list[dict[str, str]]]] = {}
    for e in evals:
        per.setdefault(e["algo"], {}).setdefault(e["seed"], []).append(e)
    out: list[dict[str, Any]] = []
    for algo, runs in per.items():
        series = {s: sorted(rs, key=lambda r: int(r["timesteps"])) for s, rs in runs.items()}
        start = max(int(rs[0]["timesteps"]) for rs in series.values())
        grid = sorted({int(r["timesteps"]) for rs in series.values() for r in rs if int(r["timesteps"]) >= start})
        if not grid:
            continue
        for metric in CURVE_METRICS:
            m = np.empty((len(series), 1, len(grid)))
            for i, rs in enumerate(series.values()):
                ts = np.array([int(r["timesteps"]) for r in rs])
                vals = np.array([float(r[metric]) for r in rs])
                m[i, 0] = vals[np.searchsorted(ts, grid, side="right") - 1]

            def curve(a: np.ndarray) -> np.ndarray:
                return trim_mean(a.reshape(-1, a.shape[-1]), 0.25, axis=0)

            v, lo, hi = interval_estimates(m, curve, f"{algo}|curve|{metric}", reps)
            for j, t in enumerate(grid):
                out.append(
                    {
                        "algo": algo,
                        "metric": metric,
                        "timesteps": t,
                        "value": float(v[j]),
                        "ci_low": float(lo[j]),
                        "ci_high": float(hi[j]),
                        "n_runs": len(series),
                    }
                )
    return out


# -- writing -----------------------------------------------------------------------------------------------
def write_aggregate(
    runs_csv: str | Path, out: str | Path, reps: int | None = None, figures: Figures | None = None
) -> list[str]:
    """Compute the aggregates of ``runs_csv`` (and ``episodes.csv``/``evals.csv`` beside it) into the directory ``out``.

    ``figures`` (:data:`Figures`, default none) draws the figures from the rows written.

    Returns
    -------
    list of str
        The names of the files written.
    """
    runs_csv, out = Path(runs_csv), Path(out)
    rows = read_runs_csv(runs_csv)
    files = ["aggregate.csv"]
    write_csv(out / "aggregate.csv", aggregate_rows(rows, reps), AGGREGATE_COLUMNS, lineterminator="\n")
    prof, curves = [], []
    if (runs_csv.parent / "episodes.csv").is_file():
        prof = profile_rows(read_episodes_csv(runs_csv.parent / "episodes.csv"), reps)
        write_csv(out / "profiles.csv", prof, PROFILE_COLUMNS, lineterminator="\n")
        files.append("profiles.csv")
    if (runs_csv.parent / "evals.csv").is_file():
        curves = sample_efficiency_rows(read_evals_csv(runs_csv.parent / "evals.csv"), reps)
        write_csv(out / "sample_efficiency.csv", curves, CURVE_COLUMNS, lineterminator="\n")
        files.append("sample_efficiency.csv")
    if figures is not None:
        files += figures(out, _read_csv(out / "aggregate.csv"), prof, curves)
    return files


def aggregate_runs(
    runs_csv: str | Path, out: str | Path, reps: int | None = None, figures: Figures | None = None
) -> list[str]:
    """``funnel-arm aggregate``: copy the inputs into a new ``out`` and :func:`write_aggregate` there.

    ``out`` is written in a temporary directory beside it and replaces it when complete (it may be the
    directory of ``runs_csv``: the inputs are read first and copied over). ``figures`` (:data:`Figures`,
    default none) draws the figures.

    Raises
    ------
    ParamError
        Of ``runs_csv`` for a missing or malformed file (or one beside it), of ``out`` for an unusable ``out``.
    """
    runs_csv = Path(runs_csv)
    if not runs_csv.is_file():
        raise ParamError("runs_csv", f"{{param}}: {runs_csv} is not a file")
    try:
        read_runs_csv(runs_csv)
        for name, read in (("episodes.csv", read_episodes_csv), ("evals.csv", read_evals_csv)):
            if (runs_csv.parent / name).is_file():
                read(runs_csv.parent / name)  # checked before any work
    except ParamError as exc:  # the file runs_csv, or one beside it
        raise (exc.renamed("runs_csv") if exc.param == "path" else exc) from None
    if figures is not None:
        require_extra("matplotlib", what="the plots")
    with StagedDir(out, outputs=AGGREGATE_OUTPUTS, command="funnel-arm aggregate") as stage:
        for name in INPUTS:
            src = runs_csv if name == "runs.csv" else runs_csv.parent / name
            if src.is_file():
                shutil.copyfile(src, stage.path / name)
        return write_aggregate(stage.path / "runs.csv", stage.path, reps, figures)
